"""Figures (PNG, matplotlib's Agg backend): the paper's Figs. 6-9 in kind. Every figure has its numbers in JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .io import atomic_path  # noqa: E402

STYLE = {
    "schedcp": dict(color="tab:red", marker="o", lw=2.2),
    "schedcp_wl": dict(color="tab:purple", marker="s", lw=2.2),
    "max_rate": dict(color="tab:blue", marker="^"),
    "round_robin": dict(color="tab:green", marker="v"),
    "nearest": dict(color="tab:orange", marker="D"),
    "random": dict(color="tab:gray", marker="x", ls="--"),
    "proportional_fair": dict(color="tab:cyan", marker="P"),
    "greedy": dict(color="tab:brown", marker="*"),
    "no_collab": dict(color="black", ls=":", marker=""),
    "full_collab": dict(color="black", ls="--", marker=""),
}
LABELS = {"schedcp": "SchedCP", "schedcp_wl": "SchedCP-wl", "max_rate": "Max Rate", "round_robin": "RR",
          "nearest": "Nearest", "random": "Random", "proportional_fair": "Prop. fair", "greedy": "Greedy",
          "no_collab": "No collab.", "full_collab": "Full collab."}
YLABELS = {"ap50": "AP@0.50", "ap70": "AP@0.70", "rate_mbps": "Average rate (Mbps)", "loss_det": "Detection loss",
           "loss_cls": "Classification loss", "utility": "Label-free utility"}


def _save(fig: plt.Figure, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


def _metric_axes(ax: plt.Axes, summary: dict[str, Any], metric: str) -> None:
    bws = summary["bandwidths_khz"]
    for name, m in summary["methods"].items():
        ys = m.get(metric)
        if ys is None or all(v is None for v in ys):
            continue
        ci = m.get(f"{metric}_ci95") or [0] * len(ys)
        y = [float("nan") if v is None else v for v in ys]
        e = [0 if c is None else c for c in ci]
        st = STYLE.get(name, dict(marker="o"))
        ax.errorbar(bws, y, yerr=e if any(e) else None, label=LABELS.get(name, name), capsize=3, **st)
    ax.set_xlabel("Bandwidth (kHz)")
    ax.set_ylabel(YLABELS.get(metric, metric))
    ax.grid(alpha=0.3)


def plot_eval(summary: dict[str, Any], fig_dir: Path) -> list[Path]:
    """Fig. 7 (AP@0.5 / AP@0.7 vs bandwidth), Table IV as a plot (rate), Fig. 8 (losses), Fig. 9 (utility)."""
    fig_dir = Path(fig_dir)
    out = []
    suffix = "" if summary.get("interval_ms", 200) == 200 else f"_{summary['interval_ms']:g}ms"
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric in zip(axes, ("ap50", "ap70")):
        _metric_axes(ax, summary, metric)
    axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle(f"AP vs bandwidth ({summary['frames']} test frames, {summary['seeds']} seed(s), "
                 f"{summary['interval_ms']:g} ms interval)")
    out.append(_save(fig, fig_dir / f"ap_vs_bandwidth{suffix}.png"))
    fig, ax = plt.subplots(figsize=(6, 4.2))
    _metric_axes(ax, summary, "rate_mbps")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    out.append(_save(fig, fig_dir / f"rate_vs_bandwidth{suffix}.png"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric in zip(axes, ("loss_det", "loss_cls")):
        _metric_axes(ax, summary, metric)
    axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    out.append(_save(fig, fig_dir / f"losses_vs_bandwidth{suffix}.png"))
    fig, ax = plt.subplots(figsize=(6, 4.2))
    _metric_axes(ax, summary, "utility")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    out.append(_save(fig, fig_dir / f"utility_vs_bandwidth{suffix}.png"))
    return out


def plot_training_curves(name_dir: Path) -> Path | None:
    """Fig. 6: validation return every 100 episodes, one line per seed, from ``seed_*/curve.json``."""
    name_dir = Path(name_dir)
    curves = []
    for p in sorted(name_dir.glob("seed_*/curve.json")):
        try:
            curves.append(json.loads(p.read_text()))
        except json.JSONDecodeError:
            continue
    if not curves:
        return None
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for c in curves:
        ax.plot(c["episodes"], c["val_return"], label=f"seed {c['seed']}", lw=1.4)
    ax.set_xlabel("Episode")
    ax.set_ylabel(f"Validation return ({curves[0]['val_frames']} frames)")
    ax.set_title(f"{LABELS.get(name_dir.name, name_dir.name)} ({curves[0]['reward']} reward)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, name_dir / "figures" / "return_curve.png")
