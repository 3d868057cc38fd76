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

BOOTSTRAP_REPLICATES = 1000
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

    @property
    def num_frames(self) -> int:
        return int(len(self.num_gt))


def weighted_average_precision_reference(pool: PooledMatches, frame_weights: np.ndarray) -> np.ndarray:
    """All-point interpolated AP of the pool with each frame counted ``frame_weights[..., f]`` times: (...,).

    With all weights 1 this is :func:`~schedcp_cli.perception.ap.average_precision_from_matches` of the pool; with
    integer weights it equals the AP of the pool in which frame f appears w_f times. The plain form, over every
    detection; :func:`weighted_average_precision` is the same number from the true positives only."""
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


@dataclass
class ScenePrefixCounts:
    """A pool reduced to what a scene-weighted AP needs: AP steps only at true positives, where it needs the
    (weighted) counts of true positives and of all detections so far; with weights constant per scene, both are a
    product of per-scene prefix counts with the scene weights."""

    counts: np.ndarray  # (2T, S) float32: per scene, true positives up to each true positive (rows 0..T-1), then
    #                     detections up to each true positive (rows T..2T-1); true positives in ascending score order
    tp_scene: np.ndarray  # (S, T) float32 one-hot: the scene of each true positive (same order)
    gt: np.ndarray  # (S,) float32: counted GT boxes per scene

    @classmethod
    def from_pool(cls, pool: PooledMatches, frame_scene: np.ndarray, scenes: int) -> "ScenePrefixCounts":
        ds = np.asarray(frame_scene)[pool.frame]  # scene of each detection
        tp_idx = np.flatnonzero(pool.tp)
        det = np.zeros((scenes, len(ds)), np.float32)
        det[ds, np.arange(len(ds))] = 1.0
        all_upto = np.cumsum(det, axis=1)[:, tp_idx]  # (S, T)
        tp_upto = np.cumsum(det[:, tp_idx], axis=1)  # (S, T)
        rev = slice(None, None, -1)  # lowest-scoring true positive first: the envelope is then a running max
        counts = np.ascontiguousarray(np.concatenate([tp_upto[:, rev], all_upto[:, rev]], axis=1).T)
        tp_scene = np.ascontiguousarray(det[:, tp_idx][:, rev])
        gt = np.bincount(np.asarray(frame_scene), weights=pool.num_gt, minlength=scenes).astype(np.float32)
        return cls(counts, tp_scene, gt)

    @property
    def true_positives(self) -> int:
        return int(self.tp_scene.shape[1])


def scene_weighted_average_precision(pool: ScenePrefixCounts, scene_weights: np.ndarray) -> np.ndarray:
    """:func:`weighted_average_precision_reference` for frame weights constant per scene, ``scene_weights`` (B, S):
    (B,). Two matrix products give the weighted counts at every true positive for all replicates; float32 (the
    counts are small integers, exact; AP to about 1e-6). Tested equal to the plain form."""
    c = np.ascontiguousarray(np.asarray(scene_weights, np.float32).T)  # (S, B)
    b = c.shape[1]
    total_gt = pool.gt @ c
    t = pool.true_positives
    if t == 0:
        return np.zeros(b)
    x = pool.counts @ c  # (2T, B): weighted true positives, then detections, up to each true positive
    prec, cnt = x[:t], x[t:]
    np.maximum(cnt, 1.0, out=cnt)  # counts are whole numbers; none yet means no true positive yet either
    np.divide(prec, cnt, out=prec)
    # the precision envelope (max over every point of higher recall: the rows below, which score lower) is final
    # when its row is reached, so it is summed per scene in the same pass
    scene_of = pool.tp_scene.argmax(0)
    per_scene = np.zeros((pool.gt.shape[0], b), np.float32)
    np.add(per_scene[scene_of[0]], prec[0], out=per_scene[scene_of[0]])
    for i in range(1, t):
        np.maximum(prec[i - 1], prec[i], out=prec[i])
        row = per_scene[scene_of[i]]
        np.add(row, prec[i], out=row)
    with np.errstate(invalid="ignore", divide="ignore"):
        ap = (c * per_scene).sum(0) / total_gt
    return np.where(total_gt > 0, ap, 0.0).astype(np.float64)


def scene_resamples(scene_of_frame: np.ndarray, replicates: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each replicate draws the distinct scenes with replacement: (scene counts (B, S), scene index of each frame
    (F,)). A frame's weight in a replicate is its scene's count."""
    _, idx = np.unique(np.asarray(scene_of_frame), return_inverse=True)
    s = int(idx.max()) + 1 if len(idx) else 0
    draws = rng.integers(0, s, size=(replicates, s))
    counts = np.zeros((replicates, s), np.float64)
    np.add.at(counts, (np.arange(replicates)[:, None], draws), 1.0)
    return counts, idx


@dataclass
class Resamples:
    """The replicates every comparison of one evaluation shares."""

    scene_counts: np.ndarray  # (B, S) how often each scene was drawn
    frame_scene: np.ndarray  # (F,) the scene index of each test frame
    seed_draws: np.ndarray  # (B, K) seed indices drawn with replacement

    @property
    def replicates(self) -> int:
        return int(self.scene_counts.shape[0])

    @property
    def scenes(self) -> int:
        return int(self.scene_counts.shape[1])

    @property
    def frame_weights(self) -> np.ndarray:
        """(B, F): each frame counted as often as its scene was drawn."""
        return self.scene_counts[:, self.frame_scene]


def draw_resamples(scene_of_frame: np.ndarray, seeds: int, replicates: int = BOOTSTRAP_REPLICATES,
                   seed: int = BOOTSTRAP_SEED) -> Resamples:
    """Scene and seed resamples from one fixed generator: the same evaluation gives the same intervals."""
    rng = np.random.default_rng([int(seed), len(scene_of_frame), int(seeds)])
    counts, frame_scene = scene_resamples(scene_of_frame, replicates, rng)
    seed_draws = rng.integers(0, seeds, size=(replicates, seeds))
    return Resamples(counts, frame_scene, seed_draws)


def replicate_aps(pools: Sequence[PooledMatches], resamples: Resamples) -> np.ndarray:
    """(B, K) AP of seed k's pool under each replicate's scene weights (``pools[k]``)."""
    out = np.zeros((resamples.replicates, len(pools)))
    for k, pool in enumerate(pools):
        prefix = ScenePrefixCounts.from_pool(pool, resamples.frame_scene, resamples.scenes)
        out[:, k] = scene_weighted_average_precision(prefix, resamples.scene_counts)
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
