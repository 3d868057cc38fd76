"""Figures of the study (PNG): the paper's Figs. 7-10 and Table I in kind, and the sweeps'. Every figure has its
numbers in JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib.ticker
import numpy as np

from ..figures import LABELS, method_styles, plt, save_figure
from .evaluate_names import HEURISTICS, ORACLE, TEACHER, eval_suffix, finite_array, role_of

YLABELS = {"ap50": "AP@0.50", "ap70": "AP@0.70", "rate_mbps": "Average rate (Mbps)", "loss_det": "Detection loss",
           "loss_cls": "Classification loss", "utility": "Label-free utility",
           "objects_detected": "Object cells detected", "cells_delivered": "Cells delivered per interval"}
PAPER_RANGE_KHZ = (200.0, 600.0)


def _errorbars(ax: plt.Axes, x, values, cis, label: str, style: dict[str, Any], bounds=None) -> None:
    """One series with its 95 % intervals: half-widths ``cis``, or ``bounds`` [[lo, hi], ...] where given (AP: the
    interval over what varies, :mod:`schedcp_cli.study.significance`); None values drawn as gaps, None intervals
    as 0."""
    y = [float("nan") if v is None else v for v in values]
    if bounds is not None:
        lo = [0.0 if v is None or b is None or b[0] is None else max(v - b[0], 0.0) for v, b in zip(values, bounds, strict=True)]
        hi = [0.0 if v is None or b is None or b[1] is None else max(b[1] - v, 0.0) for v, b in zip(values, bounds, strict=True)]
        ax.errorbar(x, y, yerr=[lo, hi] if any(lo) or any(hi) else None, label=label, capsize=3, **style)
        return
    e = [0 if c is None else c for c in (cis or [None] * len(y))]
    ax.errorbar(x, y, yerr=e if any(e) else None, label=label, capsize=3, **style)


def _metric_axes(ax: plt.Axes, summary: dict[str, Any], metric: str) -> None:
    bws = summary["bandwidths_khz"]
    styles = method_styles(summary["methods"])
    for name, m in summary["methods"].items():
        ys = m.get(metric)
        if ys is None or all(v is None for v in ys):
            continue
        _errorbars(ax, bws, ys, m.get(f"{metric}_ci95"), LABELS.get(name, name), styles[name],
                   bounds=m.get(f"{metric}_interval"))
    ax.set_xlabel("Bandwidth (kHz)")
    ax.set_ylabel(YLABELS.get(metric, metric))
    ax.grid(alpha=0.3)


def _headroom_band(ax: plt.Axes, summary: dict[str, Any], metric: str, keep: list[int]) -> None:
    """Shade the label-aware reference's headroom: from the best heuristic's mean up to the reference's mean at each
    bandwidth."""
    ms = summary["methods"]
    if ORACLE not in ms:
        return
    bws = [summary["bandwidths_khz"][i] for i in keep]
    best = []
    for i in keep:
        vals = [ms[m][metric][i] for m in HEURISTICS if m in ms and ms[m][metric][i] is not None]
        best.append(max(vals) if vals else float("nan"))
    top = [float("nan") if ms[ORACLE][metric][i] is None else ms[ORACLE][metric][i] for i in keep]
    ax.fill_between(bws, best, top, color="0.5", alpha=0.18, lw=0, label="headroom (label-aware reference - best heuristic)")


def plot_ap_vs_bandwidth(summary: dict[str, Any], path: Path) -> Path:
    """Fig. 7 in kind: AP@0.5 (top) and AP@0.7 (bottom) vs bandwidth; where the grid reaches below the paper's range,
    the binding regime on a log axis (left) beside the paper's 200-600 kHz (right); the label-aware reference's
    headroom shaded."""
    bws = summary["bandwidths_khz"]
    lo = [i for i, b in enumerate(bws) if b <= PAPER_RANGE_KHZ[0]]
    hi = [i for i, b in enumerate(bws) if b >= PAPER_RANGE_KHZ[0]]
    panels = [(lo, "binding regime (log scale)", True), (hi, "the paper's range", False)] \
        if len(lo) >= 2 and len(hi) >= 2 else [(list(range(len(bws))), "", False)]
    fig, axes = plt.subplots(2, len(panels), figsize=(6.2 * len(panels) + 2.5, 8.0), squeeze=False)
    for col, (keep, title, log) in enumerate(panels):
        sub = {**summary, "bandwidths_khz": [bws[i] for i in keep],
               "methods": {n: {k: ([v[i] for i in keep] if isinstance(v, list) and len(v) == len(bws) else v)
                               for k, v in m.items()} for n, m in summary["methods"].items()}}
        for row, metric in enumerate(("ap50", "ap70")):
            ax = axes[row, col]
            _metric_axes(ax, sub, metric)
            _headroom_band(ax, summary, metric, keep)
            if log:
                ax.set_xscale("log")
                ax.set_xticks(sub["bandwidths_khz"])
                ax.set_xticklabels([f"{b:g}" for b in sub["bandwidths_khz"]])
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            if title and row == 0:
                ax.set_title(title)
    axes[0, -1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle(f"AP vs bandwidth ({summary['frames']} test frames, {summary['seeds']} seed(s), "
                 f"{summary['interval_ms']:g} ms interval; error bars: 95% over test scenes, and seeds for agents)")
    return save_figure(fig, path)


def plot_gain_over_best_heuristic(summary: dict[str, Any], path: Path) -> Path | None:
    """What each reference and learned agent gains over the best heuristic (the group rule's paired difference
    and interval, ``paired`` in eval.json), AP@0.5 and AP@0.7 vs bandwidth: the label-aware reference's headroom,
    how much of it the label-free reference and the agents take. None when the evaluation has neither."""
    paired = summary.get("paired", {}).get("methods", {})
    kinds = summary.get("paired", {}).get("kinds", {})
    shown = [m for m in (ORACLE, TEACHER) if m in paired] + [m for m in paired if kinds.get(m) == "trained"]
    if not shown:
        return None
    styles = method_styles(list(summary["methods"]))
    bws = summary["bandwidths_khz"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4))
    for ax, metric in zip(axes, ("ap50", "ap70"), strict=True):
        for m in shown:
            rows = paired[m][metric].get("best_heuristic") or []
            if len(rows) != len(bws) or all(r.get("delta") is None for r in rows):
                continue
            d = np.array([np.nan if r["delta"] is None else r["delta"] for r in rows], float)
            lo = np.array([np.nan if r["lo"] is None else r["lo"] for r in rows], float)
            hi = np.array([np.nan if r["hi"] is None else r["hi"] for r in rows], float)
            st = {k: v for k, v in styles[m].items() if k in ("color", "marker", "ls", "lw", "ms")}
            ax.errorbar(bws, d, yerr=[d - lo, hi - d], capsize=3, label=LABELS.get(m, m), **st)
        ax.axhline(0.0, color="black", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(bws)
        ax.set_xticklabels([f"{b:g}" for b in bws])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("Bandwidth (kHz)")
        ax.set_ylabel(f"{YLABELS.get(metric, metric)} - best heuristic")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle("Gain over the best heuristic (paired, 95 % intervals; above zero: better than each of the six)")
    return save_figure(fig, path)


def plot_eval(summary: dict[str, Any], fig_dir: Path) -> list[Path]:
    """Fig. 7 (AP@0.5 / AP@0.7 vs bandwidth), Table IV as a plot (rate), Fig. 8 (losses), Fig. 9 (utility), and the
    cells delivered per interval (the regime)."""
    fig_dir = Path(fig_dir)
    out = []
    suffix = eval_suffix(summary.get("interval_ms", 200), summary.get("split", "test"), summary.get("subchannels", 1))
    out.append(plot_ap_vs_bandwidth(summary, fig_dir / f"ap_vs_bandwidth{suffix}.png"))
    gain = plot_gain_over_best_heuristic(summary, fig_dir / f"gain_vs_bandwidth{suffix}.png")
    if gain is not None:
        out.append(gain)
    if any("cells_delivered" in m for m in summary["methods"].values()):
        fig, ax = plt.subplots(figsize=(6, 4.2))
        _metric_axes(ax, summary, "cells_delivered")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(summary["bandwidths_khz"])
        ax.set_xticklabels([f"{b:g}" for b in summary["bandwidths_khz"]])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        out.append(save_figure(fig, fig_dir / f"cells_vs_bandwidth{suffix}.png"))
    fig, ax = plt.subplots(figsize=(6, 4.2))
    _metric_axes(ax, summary, "rate_mbps")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    out.append(save_figure(fig, fig_dir / f"rate_vs_bandwidth{suffix}.png"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric in zip(axes, ("loss_det", "loss_cls"), strict=True):
        _metric_axes(ax, summary, metric)
    axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    out.append(save_figure(fig, fig_dir / f"losses_vs_bandwidth{suffix}.png"))
    fig, ax = plt.subplots(figsize=(6, 4.2))
    _metric_axes(ax, summary, "utility")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    out.append(save_figure(fig, fig_dir / f"utility_vs_bandwidth{suffix}.png"))
    return out


def plot_observations(summary: dict[str, Any], path: Path) -> Path:
    """Table I as bars: True-to-False probability by collaborator count, violation probability by threshold xi,
    ours beside the paper's."""
    import numpy as np

    t2f, vio, paper = summary["true_to_false"], summary["violation"], summary.get("paper", {})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    panels = [
        (axes[0], [str(n) for n in t2f["collaborators"]], t2f["probability_pct"],
         [paper.get("true_to_false_pct", {}).get(str(n), np.nan) for n in t2f["collaborators"]],
         "Collaborators", "True-to-False probability (%)", "Observation 2"),
        (axes[1], [f"{xi:g}" for xi in vio["xi"]], vio["probability_pct"],
         [paper.get("violation_pct", {}).get(str(xi), np.nan) for xi in vio["xi"]],
         r"Threshold $\xi$", "Violation probability (%)", "Observation 3"),
    ]
    w = 0.38
    for ax, ticks, ours, ref, xlabel, ylabel, title in panels:
        x = np.arange(len(ticks))
        ax.bar(x - w / 2, [np.nan if v is None else v for v in ours], w, label="this run", color="tab:red")
        ax.bar(x + w / 2, ref, w, label="paper (V2X-Sim)", color="#999999")
        ax.set_xticks(x, ticks)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
    fig.suptitle(f"Table I on {summary['frames']} {summary['split']} frames of {summary['frames_from']}")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_ap_vs_interval(table: dict[str, Any], path: Path) -> Path:
    """Fig. 10: AP@0.5 / AP@0.7 of every method vs the sensor interval, at one bandwidth."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = table["intervals_ms"]
    styles = method_styles(table["methods"])
    for ax, metric in zip(axes, ("ap50", "ap70"), strict=True):
        for name, m in table["methods"].items():
            _errorbars(ax, x, m[metric], m[f"{metric}_ci95"], LABELS.get(name, name), styles[name])
        ax.set_xscale("log")
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.set_xlabel("Sensor interval (ms)")
        ax.set_ylabel(YLABELS[metric])
        ax.grid(alpha=0.3)
    if table["methods"]:  # an interval table of no method (none measured at two intervals) has no legend
        axes[0].legend(fontsize=7)
    fig.suptitle(f"AP vs sensor interval at {table['bandwidth_khz']:g} kHz")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_sweep(summary: dict[str, Any], path: Path) -> Path:
    """AP@0.5 / AP@0.7 of every sweep group vs bandwidth, mean and 95 % interval over seeds."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    groups: dict[str, list[dict]] = {}
    for g in summary["groups"]:
        label = ", ".join(f"{k.split('.', 1)[1]}={json.dumps(g[k])}" for k in summary["group_by"]) or "all"
        label += f" ({g['interval_ms']:g} ms)" if len({x['interval_ms'] for x in summary['groups']}) > 1 else ""
        groups.setdefault(label, []).append(g)
    for ax, metric in zip(axes, ("ap50", "ap70"), strict=True):
        for label, gs in groups.items():
            gs = sorted(gs, key=lambda g: g["bandwidth_khz"])
            _errorbars(ax, [g["bandwidth_khz"] for g in gs], [g[metric] for g in gs],
                       [g[f"{metric}_ci95"] for g in gs], label, dict(marker="o"))
        ax.set_xlabel("Bandwidth (kHz)")
        ax.set_ylabel(YLABELS[metric])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"sweep {summary['sweep']}: {summary['finished']} trial(s), mean ± 95% CI over seeds")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_subchannels(summary: dict[str, Any], path: Path) -> Path:
    """AP@0.7 vs bandwidth at each number K of subchannels per slot (top row, one panel per K, equal total bandwidth),
    and each scheduler's AP@0.7 gain over the smallest K (bottom row; a hollow circle where the Holm-adjusted verdict
    is a tie): from ``results/subchannels*.json``."""

    ks = summary["subchannels"]
    bws = summary["bandwidths_khz"]
    log = min(bws) < PAPER_RANGE_KHZ[0] and len(bws) > 2
    fig, axes = plt.subplots(2, len(ks), figsize=(4.6 * len(ks) + 2.5, 7.6), squeeze=False)
    roles = sorted({role_of(m, int(k)) for k, ms in summary["ap"].items() for m in ms})
    styles = method_styles(roles)
    for col, k in enumerate(ks):
        ax = axes[0, col]
        for m, entry in summary["ap"][str(k)].items():
            role = role_of(m, k)
            _errorbars(ax, bws, entry["ap70"], None, LABELS.get(role, role), styles[role], bounds=entry["ap70_interval"])
        ax.set_title(f"K = {k} subchannel{'s' if k > 1 else ''} of W/{k}")
        ax.set_ylabel(YLABELS["ap70"] if col == 0 else "")
        ax.grid(alpha=0.3)
        gx = axes[1, col]
        if k == summary["base_subchannels"]:  # the row the gains are taken against: no gain panel of its own
            gx.axis("off")
            gx.text(0.5, 0.5, f"gains below are over K = {k}\n(paired: same frames, channel draws, scenes)",
                    ha="center", va="center", transform=gx.transAxes, fontsize=9, color="0.3")
        else:
            gx.axhline(0.0, color="0.3", lw=0.8)
            for role in roles:
                rows = [r for r in summary["gains"] if r["metric"] == "ap70" and r["subchannels"] == k
                        and role_of(r["method"], k) == role]
                if not rows:
                    continue
                rows.sort(key=lambda r: bws.index(r["bandwidth_khz"]))
                x = [r["bandwidth_khz"] for r in rows]
                y = finite_array([r["delta"] for r in rows])
                style = dict(styles[role])
                gx.plot(x, y, label=LABELS.get(role, role), **{k_: v for k_, v in style.items() if k_ != "marker"})
                tie = np.array([r["verdict"] in ("tie", "untested") for r in rows])
                mk = style.get("marker", "o")
                gx.scatter(np.array(x)[~tie], y[~tie], marker=mk, color=style.get("color"), zorder=3)
                gx.scatter(np.array(x)[tie], y[tie], marker="o", facecolors="none", edgecolors=style.get("color"),
                           zorder=3)  # a tie: a hollow circle whatever the method's marker (some have no face)
            gx.set_title(f"AP@0.70 gain over K = {summary['base_subchannels']}")
            gx.set_xlabel("Total bandwidth W (kHz)")
            gx.grid(alpha=0.3)
        for a in (ax, gx) if k != summary["base_subchannels"] else (ax,):
            if log:
                a.set_xscale("log")
                a.set_xticks(bws)
                a.set_xticklabels([f"{b:g}" for b in bws], fontsize=7)
                a.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    gain_axes = [axes[1, c] for c, k in enumerate(ks) if k != summary["base_subchannels"]]
    for row in (list(axes[0]), gain_axes):  # one y scale per row, so that the panels read against each other
        lims = [a.get_ylim() for a in row]
        for a in row:
            a.set_ylim(min(lo for lo, _ in lims), max(hi for _, hi in lims))
    if gain_axes:
        gain_axes[0].set_ylabel("AP@0.70 gain")
    handles: dict[str, Any] = {}  # every method of every panel (the reference is at K = 1 only)
    for a in axes[0]:
        for h, label in zip(*a.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, h)
    axes[0, -1].legend(list(handles.values()), list(handles), fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle(f"Subchannels at equal total bandwidth ({summary['frames']} {summary['split']} frames, "
                 f"{summary['seeds']} seed(s); hollow circle: a tie after Holm over the gains)")
    return save_figure(fig, path)
