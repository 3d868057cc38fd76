"""Figures: matplotlib on its Agg backend (no display), written atomically as PNG, one colour and label per method.

Every figure's numbers are also in the JSON of the stage that draws it."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .io import atomic_path  # noqa: E402

STYLE = {
    "schedcp": dict(color="tab:red", marker="o", lw=2.2),
    "schedcp_wl": dict(color="tab:purple", marker="s", lw=2.2),
    "schedcp_plus": dict(color="darkred", marker="*", lw=2.6, ms=9),
    "schedcp_wl_plus": dict(color="indigo", marker="*", lw=2.6, ms=9, ls="--"),
    "schedcp_plus_teacher": dict(color="teal", marker="*", lw=2.6, ms=9, ls="-"),
    "max_rate": dict(color="tab:blue", marker="^"),
    "round_robin": dict(color="tab:green", marker="v"),
    "nearest": dict(color="tab:orange", marker="D"),
    "random": dict(color="tab:gray", marker="x", ls="--"),
    "proportional_fair": dict(color="tab:cyan", marker="P"),
    "greedy": dict(color="tab:brown", marker="*"),
    "no_collab": dict(color="black", ls=":", marker=""),
    "full_collab": dict(color="black", ls="--", marker=""),
    "oracle": dict(color="black", ls="-", marker="_", lw=1.0),
    "teacher": dict(color="dimgray", ls="-.", marker="_", lw=1.0),
    "nearest_any": dict(color="tab:olive", marker="d", ls="--"),
}
LABELS = {"schedcp": "SchedCP", "schedcp_wl": "SchedCP-wl", "schedcp_plus": "SchedCP+", "schedcp_wl_plus": "SchedCP-wl+",
          "schedcp_plus_teacher": "SchedCP+ (teacher term)",
          "max_rate": "Max Rate", "round_robin": "RR",
          "nearest": "Nearest", "random": "Random", "proportional_fair": "Prop. fair", "greedy": "Greedy",
          "no_collab": "No collab.", "full_collab": "Full collab.", "oracle": "Label-aware reference",
          "teacher": "Label-free reference",
          "nearest_any": "Nearest (RSU incl.)"}

# Methods without a style of their own (agent variants, plug-ins) take these in the order they are listed, so no
# two curves of one figure share a colour and marker.
EXTRA_STYLES = [dict(color=c, marker=m, ls="-.", lw=1.8) for c, m in (
    ("crimson", "h"), ("darkviolet", "p"), ("teal", "X"), ("goldenrod", "d"), ("navy", "<"), ("olivedrab", ">"),
    ("hotpink", "8"), ("sienna", "H"))]


def method_styles(names) -> dict:
    """A matplotlib style per method name: the fixed ones of STYLE, then EXTRA_STYLES in order for the rest."""
    out, k = {}, 0
    for name in names:
        if name in STYLE:
            out[name] = STYLE[name]
        else:
            out[name] = EXTRA_STYLES[k % len(EXTRA_STYLES)]
            k += 1
    return out


def save_figure(fig: plt.Figure, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path
