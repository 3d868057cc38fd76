"""Figures of the case study (paper Figs. 11-13): the scene in BEV, the per-slot series, the final detections."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..figures import LABELS, plt, save_figure

AGENT_COLOURS = ["#222222", "tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:olive"]


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def to_ego_xy(xy: np.ndarray, ego_global_pose: np.ndarray) -> np.ndarray:
    """Global (x, y) -> ego frame (x, y), given the ego's global pose (x, y, z, yaw)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return (xy - ego_global_pose[:2]) @ _rot(float(ego_global_pose[3]))


def box_corners(box: np.ndarray) -> np.ndarray:
    """(4, 2) BEV corners of a box (x, y, z, w, l, h, yaw); the length runs along the heading."""
    x, y, _, w, l, _, yaw = [float(v) for v in box[:7]]
    local = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]])
    return local @ _rot(yaw).T + [x, y]


def _draw_box(ax, box, **kw) -> None:
    c = box_corners(box)
    ax.fill(c[:, 0], c[:, 1], **kw)
    front = (c[0] + c[1]) / 2
    ax.plot([box[0], front[0]], [box[1], front[1]], color=kw.get("edgecolor", "k"), lw=0.8)


def _draw_map(ax, world_map: dict | None, ego_pose: np.ndarray) -> None:
    if not world_map:
        return
    for b in world_map.get("buildings", []):
        xmin, ymin, xmax, ymax = b[:4]
        c = to_ego_xy(np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]]), ego_pose)
        ax.fill(c[:, 0], c[:, 1], color="#c9c3b8", alpha=0.8, lw=0, zorder=0)
    for lane in world_map.get("lanes", []):
        p = to_ego_xy(np.asarray(lane), ego_pose)
        ax.plot(p[:, 0], p[:, 1], color="#9a9a9a", lw=0.6, ls=(0, (6, 6)), zorder=0)


def _frame_axes(ax, r: float) -> None:
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, ego frame)")
    ax.set_ylabel("y (m)")


def plot_case_scene(scene: dict[str, Any], path: Path) -> Path:
    """Fig. 11: buildings, lanes, every agent and its points, GT boxes, the vehicles hidden from the ego in red."""
    fig, ax = plt.subplots(figsize=(8, 8))
    r = scene["range_m"]
    _draw_map(ax, scene["world_map"], scene["ego_global_pose"])
    labels = scene["labels"]
    for a, pts in enumerate(scene["points"]):
        if not scene["present"][a] or len(pts) == 0:
            continue
        p = pts[::max(1, len(pts) // 6000)]
        ax.scatter(p[:, 0], p[:, 1], s=0.6, color=AGENT_COLOURS[a % len(AGENT_COLOURS)], alpha=0.5, lw=0,
                   label=f"{labels[a]} points", zorder=1)
    hidden = set(int(i) for i in scene["hidden"])
    for i, b in enumerate(scene["gt"]):
        if i in hidden:
            _draw_box(ax, b, facecolor="tab:red", alpha=0.35, edgecolor="tab:red", lw=1.5, zorder=3)
        else:
            _draw_box(ax, b, facecolor="none", edgecolor="#444444", lw=0.9, zorder=2)
    for k, i in enumerate(scene["hidden"]):
        b = scene["gt"][i]
        ax.annotate(scene["hidden_names"][k], (b[0], b[1]), xytext=(3, 3), textcoords="offset points", fontsize=7,
                    color="darkred", zorder=5)
    for a, pose in enumerate(scene["pose"]):
        if not scene["present"][a]:
            continue
        ax.scatter([pose[0]], [pose[1]], marker="*" if a == 0 else "^", s=160, zorder=6,
                   color=AGENT_COLOURS[a % len(AGENT_COLOURS)], edgecolor="white", lw=0.8)
        ax.annotate(labels[a], (pose[0], pose[1]), xytext=(6, -10), textcoords="offset points", fontsize=9,
                    weight="bold", color=AGENT_COLOURS[a % len(AGENT_COLOURS)], zorder=6)
    _frame_axes(ax, r)
    ax.set_title(f"Case-study scene: {len(hidden)} vehicles hidden from the ego (red)")
    ax.legend(loc="upper right", fontsize=7, markerscale=8, framealpha=0.8)
    return save_figure(fig, path)


def plot_case_slots(summary: dict[str, Any], path: Path, method: str | None = None) -> Path:
    """Fig. 12: (a) every link's rate per slot, (b) remaining confidence per collaborator under ``method``, (c) its
    decisions; (d) the decisions of every method on the same channel draw."""
    methods = [m for m, e in summary["methods"].items() if "actions" in e]
    method = method or next((m for m in ("schedcp", "schedcp_wl") if m in methods), methods[0])
    labels = summary["agents"][1:]
    n = len(labels)
    rates = np.asarray(summary["rates_mbps"])
    t = np.arange(1, rates.shape[0] + 1)
    e = summary["methods"][method]
    rem = np.asarray(e["remaining_confidence"])
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True,
                             gridspec_kw={"height_ratios": [3, 3, 1.6, 0.45 * len(methods) + 0.6]})
    for j in range(n):
        col = AGENT_COLOURS[(j + 1) % len(AGENT_COLOURS)]
        axes[0].plot(t, rates[:, j], color=col, label=labels[j], marker=".")
        axes[1].plot(np.arange(0, rem.shape[0]), rem[:, j], color=col, label=labels[j], marker=".")
    axes[0].set_ylabel("Rate (Mbps)")
    axes[0].set_title(f"(a) instantaneous rate of every link, {summary['config']['bandwidth_khz']:g} kHz")
    axes[0].legend(fontsize=8, ncol=n)
    axes[1].set_ylabel(r"$\sum R_j^t(x,y)^2$")
    axes[1].set_title(f"(b) remaining confidence score under {LABELS.get(method, method)}")
    acts = np.asarray(e["actions"])
    axes[2].scatter(t, acts, c=[AGENT_COLOURS[(a + 1) % len(AGENT_COLOURS)] for a in acts], s=40, marker="s")
    axes[2].set_yticks(range(n), labels)
    axes[2].set_ylim(-0.5, n - 0.5)
    axes[2].set_title(f"(c) scheduling decision of {LABELS.get(method, method)}")
    for k, m in enumerate(methods):
        a = np.asarray(summary["methods"][m]["actions"])
        axes[3].scatter(t, np.full(len(a), k), c=[AGENT_COLOURS[(x + 1) % len(AGENT_COLOURS)] for x in a],
                        s=30, marker="s")
    axes[3].set_yticks(range(len(methods)), [LABELS.get(m, m) for m in methods])
    axes[3].set_ylim(-0.6, len(methods) - 0.4)
    axes[3].invert_yaxis()
    axes[3].set_title("(d) decisions of every method (colour = collaborator, as in (a))")
    axes[3].set_xlabel(f"Scheduling slot ({summary['config']['slot_ms']:g} ms)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_case_detections(summary: dict[str, Any], scene: dict[str, Any], path: Path) -> Path:
    """Fig. 13: each method's final detections (blue) against GT (grey; hidden vehicles red, green once found)."""
    methods = list(summary["methods"])
    cols = 3
    rows = int(np.ceil(len(methods) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    r = scene["range_m"]
    hidden = [int(i) for i in scene["hidden"]]
    for ax, m in zip(axes.flat, methods, strict=False):  # the grid may have spare axes
        e = summary["methods"][m]
        _draw_map(ax, scene["world_map"], scene["ego_global_pose"])
        found = set(e["hidden_recovered"])
        for i, b in enumerate(scene["gt"]):
            if i in hidden:
                ok = scene["hidden_names"][hidden.index(i)] in found
                col = "tab:green" if ok else "tab:red"
                _draw_box(ax, b, facecolor=col, alpha=0.35, edgecolor=col, lw=1.2, zorder=2)
            else:
                _draw_box(ax, b, facecolor="none", edgecolor="#666666", lw=0.8, zorder=2)
        for d in e["detections"]:
            _draw_box(ax, np.asarray(d[:7]), facecolor="none", edgecolor="tab:blue", lw=1.1, zorder=3)
        ax.scatter([0], [0], marker="*", s=120, color="black", zorder=4)
        _frame_axes(ax, r)
        ax.set_xlabel("")
        ax.set_ylabel("")
        ap = "-" if e["ap70"] is None else f"{e['ap70']:.2f}"
        ax.set_title(f"{LABELS.get(m, m)}: {e['hidden_recovered_count']}/{e['hidden_total']} hidden found, "
                     f"AP@0.7 {ap}", fontsize=9)
    for ax in list(axes.flat)[len(methods):]:
        ax.axis("off")
    fig.suptitle("Final detections (blue) vs GT; hidden vehicles: green when found, red when missed")
    fig.tight_layout()
    return save_figure(fig, path)
