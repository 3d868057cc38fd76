"""The training curve (Fig. 6), drawn by ``schedcp train`` beside each agent's ``curve.json``."""

from __future__ import annotations

import json
from pathlib import Path

from ..figures import LABELS, plt, save_figure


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
    return save_figure(fig, name_dir / "figures" / "return_curve.png")
