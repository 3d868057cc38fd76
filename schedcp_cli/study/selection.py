"""How large a selection split must be: the power of the paired verdicts, measured on a split's own detections.

Choosing between finished candidates (two agents, two settings, two checkpoints) is a paired comparison on the
selection split (docs/training.md, "Which split decides"). Whether the split can tell candidates ``delta`` apart
is measured, not assumed, on the detections of real candidate pairs evaluated on it:

1. Evaluate a pair (A, B) on every frame of the split with ``schedcp eval``'s own code (one channel seed: the pair is
   compared given its training runs, the comparison a selection makes; what training seeds vary is not something a
   larger split can remove).
2. Draw a split of S scenes from the split's scenes with replacement (each drawn scene a cluster of its own), and
   form the project's paired interval of AP(A) - AP(B) on it (:func:`~schedcp_cli.study.significance.compare_methods`,
   the fixed-pair rule ``schedcp eval`` applies).
3. Shift the interval to a known true difference: centred on the pool's own difference d (the interval minus d),
   plus ``delta``. The share of draws whose shifted interval lies above zero is the power at ``delta``; the share of
   draws whose centred interval excludes zero is the false-verdict rate under no difference, on real detections.

The location shift keeps everything a real pair has (its scenes, its unequal scene sizes, the pooled AP's
nonlinearity); it assumes only that a difference of ``delta`` would move the interval and not reshape it, which holds
for differences small against the interval's width. :func:`normal_power` gives the t-approximation beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from ..config import MAX_BANDWIDTHS, MAX_SEED
from ..data.frames import SPLITS
from ..io import write_json
from ..paths import DatasetDir
from ..scheduling.policies import method_label
from ..settings import Int, Name, Positive, Real, Str, one_of, settings
from .evaluate import EvalConfig, evaluate_methods
from .evaluate_names import AP_METRICS, REFERENCES
from .significance import LEVEL, compare_methods

Matches = Sequence[tuple[np.ndarray, np.ndarray, int]]  # per frame: (scores, is_tp, num_gt) at one IoU threshold


def drawn_split(scene_of_frame: np.ndarray, scenes: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A split of ``scenes`` scenes drawn with replacement: (frame positions, the drawn scene label of each frame,
    0..scenes-1, so that a scene drawn twice counts as two clusters)."""
    scene_of_frame = np.asarray(scene_of_frame)
    pool = np.unique(scene_of_frame)
    frames_of = {s: np.flatnonzero(scene_of_frame == s) for s in pool}
    chosen = pool[rng.integers(0, len(pool), scenes)]
    idx = np.concatenate([frames_of[s] for s in chosen])
    labels = np.concatenate([np.full(len(frames_of[s]), i) for i, s in enumerate(chosen)])
    return idx, labels


def resampled_power(a: Matches, b: Matches, scene_of_frame: np.ndarray, *, delta: float, scenes: int,
                    draws: int = 200, replicates: int = 400, seed: int = 0, level: float = LEVEL) -> dict[str, Any]:
    """Power at ``delta`` and the false-verdict rate under no difference of the fixed-pair verdict on splits of
    ``scenes`` scenes drawn from the pool of ``a`` / ``b`` (per-frame matches on the same frames; module docstring)."""
    a, b = list(a), list(b)
    if len(a) != len(b) or len(a) != len(scene_of_frame):
        raise ValueError(f"a has {len(a)} frames, b {len(b)}, the scenes list {len(scene_of_frame)}")
    full = compare_methods([a], [b], scene_of_frame, replicates=replicates, seed=seed, level=level)
    d_pool = float(full["delta"])
    rng = np.random.default_rng([int(seed), int(scenes), 0x5E1])
    better = false = 0
    widths, deltas = [], []
    for i in range(draws):
        idx, labels = drawn_split(scene_of_frame, scenes, rng)
        iv = compare_methods([[a[j] for j in idx]], [[b[j] for j in idx]], labels, replicates=replicates,
                             seed=i, level=level)
        lo, hi = float(iv["lo"]) - d_pool, float(iv["hi"]) - d_pool  # centred: no true difference
        better += lo + delta > 0
        false += lo > 0 or hi < 0
        widths.append(hi - lo)
        deltas.append(float(iv["delta"]))
    half = float(np.median(widths)) / 2
    return {"scenes": int(scenes), "draws": int(draws), "replicates": int(replicates), "delta": float(delta),
            "pool_delta": d_pool, "pool_half_width": (float(full["hi"]) - float(full["lo"])) / 2,
            "power": better / draws, "false_verdicts": false / draws, "median_half_width": half,
            "mean_drawn_delta": float(np.mean(deltas)),
            "normal_power": normal_power(half, delta, scenes, level)}


def normal_power(half_width: float, delta: float, scenes: int, level: float = LEVEL) -> float:
    """P(lower bound > 0) for a true difference ``delta`` when the interval's half-width is ``half_width`` with
    S - 1 degrees of freedom (the t-approximation of the fixed-pair rule)."""
    from scipy.stats import nct, t

    df = max(int(scenes) - 1, 1)
    q = float(t.ppf(0.5 + level / 2, df))
    if half_width <= 0:
        return float(delta > 0)
    se = half_width / q
    return float(nct.sf(q, df, delta / se))


def scenes_for_power(half_width: float, scenes: int, delta: float, power: float = 0.8, level: float = LEVEL,
                     most: int = 10_000) -> int:
    """The fewest scenes whose t-approximate power at ``delta`` reaches ``power``, from a half-width measured on
    ``scenes`` scenes (the half-width scales as 1 / sqrt(S) at equal frames per scene)."""
    for s in range(2, most + 1):
        if normal_power(half_width * np.sqrt(scenes / s), delta, s, level) >= power:
            return s
    return most


@settings
class SelectionSizeConfig:
    """``schedcp selection-size``: which pairs, bandwidths and split sizes; the evaluation's own settings."""

    dataset: Name = "synthetic-quick"
    # (A, B) method names as ``schedcp eval`` takes them
    pairs: Annotated[list[tuple[Str, Str]], Field(min_length=1)] = field(default_factory=list)
    bandwidths_khz: Annotated[list[Positive], Field(min_length=1, max_length=MAX_BANDWIDTHS)] = field(
        default_factory=lambda: [25.0, 50.0, 100.0])
    split: Annotated[Str, one_of(SPLITS)] = "select"
    metric: Annotated[Str, one_of(AP_METRICS)] = "ap70"
    delta: Annotated[Real, Field(gt=0, le=1)] = 0.005
    sizes: Annotated[list[Annotated[Int, Field(ge=2, le=100_000)]], Field(min_length=1)] = field(
        default_factory=lambda: [20, 40, 60])
    draws: Annotated[Int, Field(ge=10, le=100_000)] = 200
    replicates: Annotated[Int, Field(ge=50, le=100_000)] = 400
    seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0
    power: Annotated[Real, Field(gt=0, lt=1)] = 0.8


def run_selection_size(cfg: SelectionSizeConfig, cache_root: str | Path = "cache", progress=None) -> dict[str, Any]:
    """Evaluate every pair on the split, measure the power at each size, write ``results/selection_size.json``."""
    methods = list(dict.fromkeys(m for pair in cfg.pairs for m in pair))
    ecfg = EvalConfig(dataset=cfg.dataset, bandwidths_khz=list(cfg.bandwidths_khz), methods=methods, seeds=1,
                      split=cfg.split, workers=1)
    res = evaluate_methods(ecfg, cache_root, progress)
    label = {m: m if m in REFERENCES else method_label(m) for m in methods}  # how the evaluation names them
    thr = AP_METRICS[cfg.metric]
    scene_of_frame = np.asarray(res.scene_of_frame)
    split_scenes = int(len(np.unique(scene_of_frame)))
    comparisons = []
    for a, b in cfg.pairs:
        for bi, bw in enumerate(cfg.bandwidths_khz):
            ma = [fm[thr] for fm in res.frame_matches[(label[a], 0, bi)]]
            mb = [fm[thr] for fm in res.frame_matches[(label[b], 0, bi)]]
            sizes = [resampled_power(ma, mb, scene_of_frame, delta=cfg.delta, scenes=s, draws=cfg.draws,
                                     replicates=cfg.replicates, seed=cfg.seed) for s in cfg.sizes]
            whole = sizes[0]
            comparisons.append({
                "a": a, "b": b, "bandwidth_khz": float(bw), "delta_on_split": whole["pool_delta"],
                "half_width_on_split": whole["pool_half_width"],
                "scenes_needed": scenes_for_power(whole["pool_half_width"], split_scenes, cfg.delta, cfg.power),
                "by_size": [{k: v for k, v in r.items() if k not in ("pool_delta", "pool_half_width")}
                            for r in sizes]})
    out = {"dataset": cfg.dataset, "split": cfg.split, "metric": cfg.metric, "delta": cfg.delta,
           "target_power": cfg.power, "split_scenes": split_scenes, "split_frames": int(len(scene_of_frame)),
           "method": "scene draws with replacement from the split, the fixed-pair paired interval on each, "
                     "shifted to the known difference (study/selection.py); scenes_needed: the t-approximation "
                     "from the whole split's half-width",
           "comparisons": comparisons}
    path = DatasetDir(Path(cache_root), cfg.dataset).result("selection_size")
    write_json(path, out)
    return {**out, "path": path}
