"""Paired significance of AP differences: a bootstrap that resamples test scenes and seeds together.

AP is pooled over the test frames (eq. obj1's metric), so it is not a mean of per-frame values and frames of one scene
are correlated. A replicate draws S of the S test scenes with replacement and K of the K seeds with replacement; every
frame then counts with its scene's multiplicity (a weighted pooled AP, exact for integer weights: the same AP as
pooling the duplicated frames), and the statistic is the mean over the drawn seeds of AP(method) - AP(reference).
The same replicates serve every method, bandwidth and metric, so every comparison is paired: the same frames, the same
channel draws (seed k's), the same resample. The 95 % interval is the percentile interval of the replicates; a method
is called better only where the interval lies above zero, worse where it lies below, and a tie otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

BOOTSTRAP_REPLICATES = 2000
BOOTSTRAP_SEED = 0xB007
LEVEL = 0.95


@dataclass
class PooledMatches:
    """One method's matches at one IoU threshold, pooled and sorted once: what a weighted AP needs."""

    tp: np.ndarray  # (D,) bool, detections in descending score order (the order of the pooled AP)
    frame: np.ndarray  # (D,) int: the test frame (position) each detection belongs to
    num_gt: np.ndarray  # (F,) int: counted GT boxes per frame

    @classmethod
    def from_frame_matches(cls, matches: Sequence[tuple[np.ndarray, np.ndarray, int]]) -> "PooledMatches":
        """From per-frame (scores, is_tp, num_gt) as :func:`~schedcp_cli.perception.ap.match_frame` returns them,
        sorted exactly as :func:`~schedcp_cli.perception.ap.average_precision_from_matches` sorts the pool."""
        scores = np.concatenate([np.asarray(m[0], np.float64) for m in matches]) if matches else np.zeros(0)
        tp = np.concatenate([np.asarray(m[1], bool) for m in matches]) if matches else np.zeros(0, bool)
        frame = np.concatenate([np.full(len(m[0]), i, np.int64) for i, m in enumerate(matches)]) if matches else \
            np.zeros(0, np.int64)
        order = np.argsort(-scores, kind="stable")
        tp, frame = tp[order], frame[order]
        # detections after the last true positive change no replicate's AP (recall is flat there and precision only
        # falls): drop them
        last = np.flatnonzero(tp)
        keep = int(last[-1]) + 1 if len(last) else 0
        return cls(tp[:keep], frame[:keep], np.array([int(m[2]) for m in matches], np.int64))


def weighted_average_precision(pool: PooledMatches, frame_weights: np.ndarray) -> np.ndarray:
    """All-point interpolated AP of the pool with each frame counted ``frame_weights[..., f]`` times: (...,).

    With all weights 1 this is :func:`~schedcp_cli.perception.ap.average_precision_from_matches` of the pool; with
    integer weights it equals the AP of the pool in which frame f appears w_f times."""
    w = np.asarray(frame_weights, dtype=np.float64)
    total_gt = w @ pool.num_gt.astype(np.float64)  # (...,)
    if len(pool.tp) == 0:
        return np.zeros(w.shape[:-1])
    wd = w[..., pool.frame]  # (..., D)
    ctp = np.cumsum(wd * pool.tp, axis=-1)
    cnt = np.cumsum(wd, axis=-1)
    precision = np.divide(ctp, cnt, out=np.zeros_like(ctp), where=cnt > 0)
    envelope = np.maximum.accumulate(precision[..., ::-1], axis=-1)[..., ::-1]
    d_tp = wd * pool.tp  # the recall step of each detection, times the GT total
    with np.errstate(invalid="ignore", divide="ignore"):
        ap = (d_tp * envelope).sum(-1) / total_gt
    return np.where(total_gt > 0, ap, 0.0)


def scene_resamples(scene_of_frame: np.ndarray, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """(B, F) frame weights: each replicate draws the distinct scenes with replacement; a frame's weight is the
    number of times its scene was drawn."""
    _, idx = np.unique(np.asarray(scene_of_frame), return_inverse=True)
    s = int(idx.max()) + 1 if len(idx) else 0
    draws = rng.integers(0, s, size=(replicates, s))
    counts = np.zeros((replicates, s), np.float64)
    np.add.at(counts, (np.arange(replicates)[:, None], draws), 1.0)
    return counts[:, idx]


@dataclass
class Resamples:
    """The replicates every comparison of one evaluation shares."""

    frame_weights: np.ndarray  # (B, F)
    seed_draws: np.ndarray  # (B, K) seed indices drawn with replacement

    @property
    def replicates(self) -> int:
        return int(self.frame_weights.shape[0])


def draw_resamples(scene_of_frame: np.ndarray, seeds: int, replicates: int = BOOTSTRAP_REPLICATES,
                   seed: int = BOOTSTRAP_SEED) -> Resamples:
    """Scene and seed resamples from one fixed generator: the same evaluation gives the same intervals."""
    rng = np.random.default_rng([int(seed), len(scene_of_frame), int(seeds)])
    weights = scene_resamples(scene_of_frame, replicates, rng)
    seed_draws = rng.integers(0, seeds, size=(replicates, seeds))
    return Resamples(weights, seed_draws)


def replicate_aps(pools: Sequence[PooledMatches], resamples: Resamples, chunk: int = 250) -> np.ndarray:
    """(B, K) AP of seed k's pool under each replicate's scene weights (``pools[k]``)."""
    b = resamples.replicates
    out = np.zeros((b, len(pools)))
    for k, pool in enumerate(pools):
        for lo in range(0, b, chunk):
            out[lo:lo + chunk, k] = weighted_average_precision(pool, resamples.frame_weights[lo:lo + chunk])
    return out


def seed_mean(per_seed: np.ndarray, resamples: Resamples) -> np.ndarray:
    """(B,) mean over each replicate's drawn seeds of a (B, K) per-seed statistic."""
    return np.take_along_axis(per_seed, resamples.seed_draws, axis=1).mean(1)


def percentile_interval(values: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(np.asarray(values, np.float64), [a, 1.0 - a])
    return float(lo), float(hi)


def verdict(lo: float, hi: float) -> str:
    """``better`` when the interval lies above zero, ``worse`` below, ``tie`` when it holds zero."""
    if lo > 0:
        return "better"
    if hi < 0:
        return "worse"
    return "tie"


def paired_difference(method_aps: np.ndarray, reference_aps: np.ndarray, method_point: np.ndarray,
                      reference_point: np.ndarray, resamples: Resamples) -> dict[str, float | str]:
    """Delta = mean over seeds of AP(method) - AP(reference) with its paired 95 % bootstrap interval.

    ``*_aps``: (B, K) replicate APs; ``*_point``: (K,) the APs on the test set as evaluated."""
    delta = float(np.mean(np.asarray(method_point) - np.asarray(reference_point)))
    lo, hi = percentile_interval(seed_mean(method_aps - reference_aps, resamples))
    return {"delta": delta, "lo": lo, "hi": hi, "verdict": verdict(lo, hi)}
