"""Paired comparisons of pooled AP that resample what varies: test scenes, and training seeds where a method has them.

AP is pooled over the test frames (eq. obj1's metric), so it is not a mean of per-frame values, and frames of one scene
are correlated. Everything here works on *replicates*: the AP of seed k's pool with each frame counted as often as its
scene was drawn in a bootstrap resample of the S test scenes (a weighted pooled AP; with integer weights exactly the AP
of the pool with the frames duplicated, ties included: tied scores are one point of the curve). The same scene
resamples serve every method, bandwidth and metric of one evaluation, so a difference is paired twice over: the same
frames and channel draws (seed k's), and the same resample.

Two kinds of method (``docs/scheduling.md``, "Paired verdicts"):

- **Fixed given the channel draw** (the heuristics, the bounds, the label-aware reference): what varies between test
  sets is the scenes and, within them, the frames' channel draws. The seed-averaged difference D(w) = mean_k
  [AP_w(a, k) - AP_w(b, k)] is resampled over scenes only, which covers both; resampling the seeds on top would count
  the seed x frame noise twice. Variance: the replicates' variance of D(w) times S / (S - 1) (a bootstrap over S
  units shrinks the variance of a mean by (S - 1) / S: 0.8 at the paper preset's 5 test scenes); t quantile with S -
  1 degrees of freedom.
- **Trained per seed** (agents, plug-ins with a per-seed model): seed k's difference D_k = mu + S + U_k, with S the
  effect of which scenes were drawn (shared by all seeds: the same frames) and U_k what seed k adds (its training run
  and its channel draw), independent across seeds. Var(mean_k D_k) = Var(S) + Var(U) / K: Var(S) is estimated by the
  mean covariance between two different seeds' replicates, times S / (S - 1) (the channel noise of two seeds is
  independent, so only the shared scene part covaries), Var(U) by the sample variance of the K per-seed differences
  (the shared S cancels). The t quantile's degrees of freedom are Welch-Satterthwaite's (S - 1 for the scene part,
  K - 1 for the seed part) with the seed part weighted at the upper 70 % confidence bound of its variance
  (:func:`seed_weighted_df`): the plain rule is liberal exactly when the K - 1 df estimate of the seed variance comes
  out small (up to 12 % false verdicts at K = 2), this one stays within 2.4-6.6 % at K = 2, 3, 5 and S = 5-40 for any
  share of seed variance (``docs/scheduling.md``). **One seed** of a trained method cannot estimate what training
  varies: its verdict is ``untested`` (no p-value: it never enters a family of claims as holding or failing); its
  interval, kept for reading, covers that one training run only.

A difference is called **better** where its interval lies above zero, **worse** where it lies below, and a **tie**
otherwise; the two-sided p-value of the same t statistic is what a multiplicity adjustment reads
(:mod:`schedcp_cli.study.claims`). Comparisons against a group (the best of several methods) are the member-wise
intersection-union: :func:`compare_to_group`. The error rates are measured by simulation in
``tests/test_calibration.py`` and quoted in ``docs/scheduling.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..perception.ap import average_precision_from_matches, tie_group_ends

BOOTSTRAP_REPLICATES = 2000
ACCUMULATE_MAX_REPLICATES = 512  # the envelope by maximum.accumulate up to this many replicates, by a loop above
BOOTSTRAP_SEED = 0  # compare_methods' default seed: its numbers and schedcp eval's agree
LEVEL = 0.95
VERDICTS = ("better", "tie", "worse", "untested")
UNTESTED = "untested"  # a trained method with one seed: no estimate of what training varies, so no verdict
SEED_DF_CONFIDENCE = 0.7  # the seed variance's weight in the df at its upper 70 % bound (seed_weighted_df)


# ---------------------------------------------------------------------------------------------------------------------
# the weighted pooled AP of a resample


@dataclass
class PooledMatches:
    """One method's matches at one IoU threshold, pooled and sorted once: what a weighted AP needs."""

    tp: np.ndarray  # (D,) bool, detections in descending score order (the order of the pooled AP), ties by frame, box
    frame: np.ndarray  # (D,) int: the test frame (position) each detection belongs to
    num_gt: np.ndarray  # (F,) int: counted GT boxes per frame
    group_end: np.ndarray  # (D,) int: the position of the last detection with the same score (one curve point)

    @classmethod
    def from_frame_matches(cls, matches: Sequence[tuple[np.ndarray, np.ndarray, int]]) -> PooledMatches:
        """From per-frame (scores, is_tp, num_gt) as :func:`~schedcp_cli.perception.ap.match_frame` returns them,
        sorted exactly as :func:`~schedcp_cli.perception.ap.average_precision_from_matches` sorts the pool."""
        scores = np.concatenate([np.asarray(m[0], np.float64) for m in matches]) if matches else np.zeros(0)
        tp = np.concatenate([np.asarray(m[1], bool) for m in matches]) if matches else np.zeros(0, bool)
        frame = np.concatenate([np.full(len(m[0]), i, np.int64) for i, m in enumerate(matches)]) if matches else \
            np.zeros(0, np.int64)
        return cls.from_arrays(scores, tp, frame, np.array([int(m[2]) for m in matches], np.int64))

    @classmethod
    def from_arrays(cls, scores: np.ndarray, tp: np.ndarray, frame: np.ndarray, num_gt: np.ndarray
                    ) -> PooledMatches:
        """From every detection's (score, is_tp, frame) in frame order (box order within a frame) and the counted
        GT boxes per frame."""
        scores = np.asarray(scores, np.float64)
        order = np.argsort(-scores, kind="stable")
        tp, frame, scores = np.asarray(tp, bool)[order], np.asarray(frame, np.int64)[order], scores[order]
        group_end = tie_group_ends(scores)
        # detections after the last true positive's group change no replicate's AP (recall is flat there and
        # precision only falls): drop them
        last = np.flatnonzero(tp)
        keep = int(group_end[last[-1]]) + 1 if len(last) else 0
        return cls(tp[:keep], frame[:keep], np.asarray(num_gt, np.int64), group_end[:keep])

    @property
    def num_frames(self) -> int:
        return int(len(self.num_gt))


def weighted_average_precision_reference(pool: PooledMatches, frame_weights: np.ndarray) -> np.ndarray:
    """All-point interpolated AP of the pool with each frame counted ``frame_weights[..., f]`` times: (...,).

    With all weights 1 this is :func:`~schedcp_cli.perception.ap.average_precision_from_matches` of the pool; with
    integer weights it equals the AP of the pool in which frame f appears w_f times (tied scores are one point, so the
    duplicates' order does not matter). The plain form, over every detection; :func:`scene_weighted_average_precision`
    is the same number from the true positives only."""
    w = np.asarray(frame_weights, dtype=np.float64)
    total_gt = w @ pool.num_gt.astype(np.float64)  # (...,)
    if len(pool.tp) == 0:
        return np.zeros(w.shape[:-1])
    wd = w[..., pool.frame]  # (..., D)
    ctp = np.cumsum(wd * pool.tp, axis=-1)[..., pool.group_end]  # read at the end of each tie group
    cnt = np.cumsum(wd, axis=-1)[..., pool.group_end]
    precision = np.divide(ctp, cnt, out=np.zeros_like(ctp), where=cnt > 0)
    envelope = np.maximum.accumulate(precision[..., ::-1], axis=-1)[..., ::-1]
    d_tp = wd * pool.tp  # the recall step of each detection, times the GT total
    with np.errstate(invalid="ignore", divide="ignore"):
        ap = (d_tp * envelope).sum(-1) / total_gt
    return np.where(total_gt > 0, ap, 0.0)


@dataclass
class ScenePool:
    """A pool reduced to what a scene-weighted AP needs: AP steps only at true positives, where it needs the
    (weighted) counts of true positives and of all detections up to the end of the true positive's tie group; with
    weights constant per scene, both are products of per-scene prefix counts with the scene weights."""

    counts: np.ndarray  # (2T, S) float32: per scene, true positives up to each true positive's curve point (rows
    #                     0..T-1), then detections up to it (rows T..2T-1); true positives in ascending score order
    tp_scene: np.ndarray  # (S, T) float32 one-hot: the scene of each true positive (same order)
    gt: np.ndarray  # (S,) float32: counted GT boxes per scene

    @classmethod
    def from_pool(cls, pool: PooledMatches, frame_scene: np.ndarray, scenes: int) -> ScenePool:
        ds = np.asarray(frame_scene)[pool.frame]  # scene of each detection
        tp_idx = np.flatnonzero(pool.tp)
        at = pool.group_end[tp_idx]  # where each true positive's curve point is read
        det = np.zeros((scenes, len(ds)), np.float32)
        det[ds, np.arange(len(ds))] = 1.0
        all_upto = np.cumsum(det, axis=1)[:, at]  # (S, T)
        tp_upto = np.cumsum(det * pool.tp, axis=1)[:, at]  # (S, T)
        rev = slice(None, None, -1)  # lowest-scoring true positive first: the envelope is then a running max
        counts = np.ascontiguousarray(np.concatenate([tp_upto[:, rev], all_upto[:, rev]], axis=1).T)
        tp_scene = np.ascontiguousarray(det[:, tp_idx][:, rev])
        gt = np.bincount(np.asarray(frame_scene), weights=pool.num_gt, minlength=scenes).astype(np.float32)
        return cls(counts, tp_scene, gt)

    @property
    def true_positives(self) -> int:
        return int(self.tp_scene.shape[1])


class Workspace:
    """A reusable float32 buffer for :func:`scene_weighted_average_precision` (a pool's (2T, B) counts are about
    100 MB on the quick preset; writing into memory already mapped saves a fifth of the product's time)."""

    def __init__(self) -> None:
        self._buf = np.zeros(0, np.float32)

    def get(self, rows: int, cols: int) -> np.ndarray:
        if self._buf.size < rows * cols:
            self._buf = np.empty(rows * cols, np.float32)
        return self._buf[: rows * cols].reshape(rows, cols)


def scene_weighted_average_precision(pool: ScenePool, scene_weights: np.ndarray,
                                     workspace: Workspace | None = None) -> np.ndarray:
    """:func:`weighted_average_precision_reference` for frame weights constant per scene, ``scene_weights`` (B, S):
    (B,). Matrix products give the weighted counts at every true positive for all replicates; float32 (the counts are
    small whole numbers, exact; AP to about 1e-6). Tested equal to the plain form."""
    c = np.ascontiguousarray(np.asarray(scene_weights, np.float32).T)  # (S, B)
    b = c.shape[1]
    total_gt = pool.gt @ c
    t = pool.true_positives
    if t == 0:
        return np.zeros(b)
    # (2T, B): weighted true positives, then detections, up to each true positive's point
    x = np.matmul(pool.counts, c, out=(workspace or Workspace()).get(2 * t, b))
    prec, cnt = x[:t], x[t:]
    np.maximum(cnt, 1.0, out=cnt)  # counts are whole numbers; none yet means no true positive yet either
    np.divide(prec, cnt, out=prec)
    # the precision envelope: the max over every point of higher recall, i.e. every row above (lower scores first).
    # The same values two ways: numpy's maximum.accumulate is about 3x faster for a few hundred replicates (the
    # simulations), a loop over rows in place 2-5x faster for thousands (schedcp eval's 2,000)
    if b <= ACCUMULATE_MAX_REPLICATES:
        np.maximum.accumulate(prec, axis=0, out=prec)
    else:
        for i in range(1, t):
            np.maximum(prec[i - 1], prec[i], out=prec[i])
    per_scene = pool.tp_scene @ prec  # (S, B): the envelope summed over each scene's true positives
    with np.errstate(invalid="ignore", divide="ignore"):
        ap = (c * per_scene).sum(0) / total_gt
    return np.where(total_gt > 0, ap, 0.0).astype(np.float64)


# ---------------------------------------------------------------------------------------------------------------------
# resamples and replicates


def scene_resamples(scene_of_frame: np.ndarray, replicates: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Each replicate draws the distinct scenes with replacement: (scene counts (B, S), scene index of each frame
    (F,)). A frame's weight in a replicate is its scene's count."""
    _, idx = np.unique(np.asarray(scene_of_frame), return_inverse=True)
    idx = idx.reshape(-1)
    s = int(idx.max()) + 1 if len(idx) else 0
    draws = rng.integers(0, s, size=(replicates, s))
    counts = np.zeros((replicates, s), np.float64)
    np.add.at(counts, (np.arange(replicates)[:, None], draws), 1.0)
    return counts, idx


@dataclass
class Resamples:
    """The scene resamples every comparison of one evaluation shares."""

    scene_counts: np.ndarray  # (B, S) how often each scene was drawn
    frame_scene: np.ndarray  # (F,) the scene index of each test frame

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


def draw_resamples(scene_of_frame: np.ndarray, replicates: int = BOOTSTRAP_REPLICATES,
                   seed: int = BOOTSTRAP_SEED) -> Resamples:
    """Scene resamples from one fixed generator: the same evaluation gives the same intervals."""
    rng = np.random.default_rng([int(seed), len(scene_of_frame)])
    counts, frame_scene = scene_resamples(scene_of_frame, replicates, rng)
    return Resamples(counts, frame_scene)


def one_blas_thread():
    """A context in which numpy's BLAS runs on one thread: the replicates' small products are faster so (a pool of
    BLAS threads beside other work spins instead of computing) and the same on every machine."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def replicate_aps(pools: Sequence[PooledMatches], resamples: Resamples,
                  workspace: Workspace | None = None) -> np.ndarray:
    """(B, K) AP of seed k's pool under each replicate's scene weights (``pools[k]``)."""
    out = np.zeros((resamples.replicates, len(pools)))
    workspace = workspace or Workspace()
    with one_blas_thread():
        for k, pool in enumerate(pools):
            prefix = ScenePool.from_pool(pool, resamples.frame_scene, resamples.scenes)
            out[:, k] = scene_weighted_average_precision(prefix, resamples.scene_counts, workspace)
    return out


# ---------------------------------------------------------------------------------------------------------------------
# intervals and verdicts


@dataclass
class Interval:
    """A paired difference (or one method's AP) with its interval, the t statistic's p-value and how it was formed."""

    delta: float  # mean over seeds of the per-seed statistic on the test set as evaluated
    lo: float
    hi: float
    p: float  # two-sided p-value of delta against 0 (the same t statistic as the interval)
    se: float
    df: float
    kind: str  # "fixed" (scenes resampled) or "trained" (scenes + between-seed variance)
    seeds: int
    seed_variance: bool  # False: a trained method with one seed, whose between-seed variance cannot be estimated

    @property
    def tested(self) -> bool:
        """False for a trained method with one seed: what training varies is not in the interval."""
        return self.kind != "trained" or self.seed_variance

    @property
    def verdict(self) -> str:
        return verdict(self.lo, self.hi) if self.tested else UNTESTED

    def as_dict(self) -> dict[str, Any]:
        return {"delta": _num(self.delta), "lo": _num(self.lo), "hi": _num(self.hi), "verdict": self.verdict,
                "p": _p(self.p) if self.tested else None, "se": _num(self.se), "df": _num(self.df),
                "kind": self.kind, "seed_variance": self.seed_variance}


def verdict(lo: float, hi: float) -> str:
    """``better`` when the interval lies above zero, ``worse`` below, ``tie`` when it holds zero."""
    if lo > 0:
        return "better"
    if hi < 0:
        return "worse"
    return "tie"


def t_interval(delta: float, variance: float, df: float, level: float = LEVEL) -> tuple[float, float, float]:
    """(lo, hi, two-sided p) of ``delta`` with standard error sqrt(variance) and a t quantile with ``df`` degrees of
    freedom. A zero variance gives the point itself and p 0 (or 1 for a zero delta)."""
    from scipy.stats import t

    se = float(np.sqrt(max(variance, 0.0)))
    if se == 0.0 or not np.isfinite(se):
        return delta, delta, (1.0 if delta == 0 else 0.0)
    q = float(t.ppf(0.5 + level / 2.0, df))
    return delta - q * se, delta + q * se, float(2.0 * t.sf(abs(delta) / se, df))


def scene_variance_correction(scenes: int) -> float:
    """S / (S - 1): a bootstrap over S resampled units estimates the variance of their mean with the divisor S, the
    unbiased estimate has S - 1 (1 for a single scene, where nothing can be estimated)."""
    return scenes / (scenes - 1) if scenes > 1 else 1.0


def satterthwaite_df(v_scene: Any, v_seed: Any, df_scene: float, df_seed: float) -> Any:
    """Welch-Satterthwaite degrees of freedom of v_scene + v_seed, their parts estimated with ``df_scene`` and
    ``df_seed`` degrees of freedom; ``df_scene`` where both parts are 0. Numbers or arrays alike."""
    if np.ndim(v_scene) == 0 and np.ndim(v_seed) == 0:  # numbers in Python floats (numpy squares arrays as x * x,
        vs, vu = float(v_scene), float(v_seed)            # which may differ from x ** 2 in the last bit)
        denom = vs ** 2 / df_scene + vu ** 2 / df_seed
        return (vs + vu) ** 2 / denom if denom > 0 else float(df_scene)
    a, b = np.asarray(v_scene, np.float64), np.asarray(v_seed, np.float64)
    denom_a = a ** 2 / df_scene + b ** 2 / df_seed
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom_a > 0, (a + b) ** 2 / denom_a, float(df_scene))


def seed_variance_upper(v_seed: Any, seeds: int, confidence: float = SEED_DF_CONFIDENCE) -> Any:
    """The upper ``confidence`` bound of a variance estimated with K - 1 degrees of freedom: v (K - 1) /
    chi2_{1 - confidence}(K - 1)."""
    from scipy.stats import chi2

    return np.asarray(v_seed, np.float64) * (seeds - 1) / float(chi2.ppf(1.0 - confidence, seeds - 1))


def seed_weighted_df(v_scene: Any, v_seed: Any, df_scene: float, seeds: int,
                     confidence: float = SEED_DF_CONFIDENCE) -> Any:
    """Degrees of freedom of v_scene + v_seed: Welch-Satterthwaite's, with the seed part's weight taken at the upper
    ``confidence`` bound of its variance, v_seed (K - 1) / chi2_{1 - confidence}(K - 1), and never more than the plain
    rule's. With K - 1 = 1 or 2 degrees of freedom the seed variance's estimate is usually below its true value, and
    the plain rule then gives both a small variance and many degrees of freedom: liberal (8-12 % false verdicts at
    K = 2 where the seed part dominates). The bound keeps the df near K - 1 until the scene part clearly dominates.
    Numbers give a float, arrays an array (:func:`~schedcp_cli.study.calibration.df_rule_rates`)."""
    upper = seed_variance_upper(v_seed, seeds, confidence)
    if np.ndim(upper) == 0:
        upper = float(upper)
    df = np.minimum(satterthwaite_df(v_scene, upper, df_scene, seeds - 1),
                    satterthwaite_df(v_scene, v_seed, df_scene, seeds - 1))
    return float(df) if np.ndim(df) == 0 else df


def scene_and_seed_variance(replicates: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """(Var(S), Var(U) / K) of a trained pair's K >= 2 seeds, before the S / (S - 1) correction: the mean covariance
    between two different seeds' (B, K) replicates (floored at 0), and the sample variance of the K per-seed
    differences over K (module docstring)."""
    k = int(point.shape[0])
    cov = np.cov(replicates, rowvar=False)  # (K, K) over replicates
    off = (cov.sum() - np.trace(cov)) / (k * (k - 1))
    return max(float(off), 0.0), float(point.var(ddof=1)) / k


def interval_from_replicates(replicates: np.ndarray, point: np.ndarray, *, trained: bool, scenes: int,
                             level: float = LEVEL) -> Interval:
    """The interval of mean_k point[k] from its (B, K) scene replicates (module docstring: which variance for which
    kind). ``point`` (K,): the per-seed statistic on the test set as evaluated; ``scenes``: S, the resampled units
    (the degrees of freedom of the scene part). A trained method with one seed gets the scene interval of that one
    run and the verdict ``untested``."""
    rep = np.asarray(replicates, np.float64)
    point = np.asarray(point, np.float64)
    k = int(point.shape[0])
    s = int(scenes)
    delta = float(point.mean())
    df_scene = max(s - 1, 1)
    correction = scene_variance_correction(s)
    if not trained or k < 2:
        var = float(rep.mean(1).var(ddof=1)) * correction if rep.shape[0] > 1 else 0.0
        lo, hi, p = t_interval(delta, var, df_scene, level)
        return Interval(delta, lo, hi, p, float(np.sqrt(var)), float(df_scene), "trained" if trained else "fixed",
                        k, not trained)
    v_scene, v_seed = scene_and_seed_variance(rep, point)
    v_scene *= correction
    var = v_scene + v_seed
    df = seed_weighted_df(v_scene, v_seed, df_scene, k)
    lo, hi, p = t_interval(delta, var, df, level)
    return Interval(delta, lo, hi, p, float(np.sqrt(var)), df, "trained", k, True)


def paired_difference(method_aps: np.ndarray, reference_aps: np.ndarray, method_point: np.ndarray,
                      reference_point: np.ndarray, *, trained: bool, scenes: int,
                      level: float = LEVEL) -> Interval:
    """Delta = mean over seeds of AP(method) - AP(reference), seed k with seed k, with its paired interval.

    ``*_aps``: (B, K) replicate APs under the same resamples; ``*_point``: (K,) the APs on the test set as evaluated;
    ``trained``: whether either method varies by training seed."""
    return interval_from_replicates(np.asarray(method_aps) - np.asarray(reference_aps),
                                    np.asarray(method_point) - np.asarray(reference_point), trained=trained,
                                    level=level, scenes=scenes)


def compare_to_group(members: dict[str, Interval], level: float = LEVEL) -> dict[str, Any]:
    """A method against the best of a group, from its paired comparison with each member (all at ``level``).

    The quantity is min_g delta_g, the lead over the strongest member. Its lower bound is the smallest member-wise
    lower bound (valid without adjustment: the strongest member's own bound is among them); its upper bound the
    smallest member-wise upper bound at level 1 - (1 - level) / G (Bonferroni over the G members: "worse than the
    best" is a claim about any one of them). So "better" means better than every member (intersection-union) and
    "worse" worse than at least one after the adjustment; a choice of the best by its test mean never enters."""
    if not members:
        raise ValueError("a group needs at least one member")
    g = len(members)
    alpha = 1.0 - level
    best = min(members, key=lambda name: members[name].delta)
    kind = "trained" if any(iv.kind == "trained" for iv in members.values()) else "fixed"
    lo = min(iv.lo for iv in members.values())
    his = []
    for iv in members.values():
        _, hi, _ = t_interval(iv.delta, iv.se ** 2, iv.df, 1.0 - alpha / g)
        his.append(hi)
    hi = min(his)
    # p-value of the same two one-sided decisions: better needs every member's, worse any one's (Bonferroni)
    p_better = max(members[m].p / 2 if members[m].delta > 0 else 1 - members[m].p / 2 for m in members)
    p_worse = min(1.0, g * min(members[m].p / 2 if members[m].delta < 0 else 1 - members[m].p / 2
                              for m in members))
    delta = members[best].delta
    tested = all(iv.tested for iv in members.values())
    return {"delta": _num(delta), "lo": _num(lo), "hi": _num(hi), "verdict": verdict(lo, hi) if tested else UNTESTED,
            "vs": best, "members": list(members), "p": _p(min(1.0, 2 * min(p_better, p_worse))) if tested else None,
            "kind": kind, "seed_variance": tested, "rule": "intersection-union lower bound, Bonferroni upper bound"}


def probability_of_improvement(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float | None:
    """P(X > Y) over runs, X a seed's score of method a and Y one of method b, ties counted half: rliable's
    ``probability_of_improvement`` for one task (the Mann-Whitney U statistic over the K_a x K_b pairs). None with
    no runs."""
    x = np.asarray(a, np.float64)
    y = np.asarray(b, np.float64)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if len(x) == 0 or len(y) == 0:
        return None
    if np.array_equal(x, y):
        return 0.5
    from scipy.stats import mannwhitneyu

    u = mannwhitneyu(x, y, alternative="greater").statistic
    return float(u) / (len(x) * len(y))


def holm_adjust(pvalues: Sequence[float], level: float = LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """Holm-Bonferroni over a family: (reject (n,) bool, adjusted p (n,)); statsmodels' ``multipletests``."""
    p = np.asarray(pvalues, np.float64)
    if len(p) == 0:
        return np.zeros(0, bool), np.zeros(0)
    from statsmodels.stats.multitest import multipletests

    reject, adjusted, _, _ = multipletests(p, alpha=1.0 - level, method="holm")
    return np.asarray(reject, bool), np.asarray(adjusted, np.float64)


# ---------------------------------------------------------------------------------------------------------------------
# the public entry point


Matches = Sequence[tuple[np.ndarray, np.ndarray, int]]


def _pools(method: Sequence[Matches], frames: int, name: str) -> list[PooledMatches]:
    if len(method) == 0:
        raise ValueError(f"{name}: no seeds")
    for k, per_frame in enumerate(method):
        if len(per_frame) != frames:
            raise ValueError(f"{name}: seed {k} has {len(per_frame)} frames, the scenes list {frames}")
    return [PooledMatches.from_frame_matches(list(per_frame)) for per_frame in method]


def compare_methods(a: Sequence[Matches], b: Sequence[Matches], scenes: Sequence[Any] | np.ndarray, *,
                    trained: tuple[bool, bool] = (False, False), level: float = LEVEL,
                    replicates: int = BOOTSTRAP_REPLICATES, seed: int = 0) -> dict[str, Any]:
    """Paired comparison of two methods' AP on the same test frames and seeds, as ``schedcp eval`` makes it.

    ``a[k][f]`` / ``b[k][f]``: seed k's ``(scores, is_tp, num_gt)`` on test frame f at one IoU threshold
    (:func:`~schedcp_cli.perception.ap.match_frame`); seed k of ``a`` is paired with seed k of ``b``; ``scenes[f]``:
    the scene of frame f (the resampled unit); ``trained[i]``: whether method i varies by training seed. Returns
    ``delta`` (mean over seeds of AP(a) - AP(b)), ``lo``, ``hi``, ``verdict`` ("better" / "tie" / "worse", for a
    against b), ``p``, and ``probability_of_improvement`` (over seeds; where both are trained)."""
    scenes = np.asarray(scenes)
    if len(a) != len(b):
        raise ValueError(f"a has {len(a)} seeds, b {len(b)}: seed k of a is paired with seed k of b")
    pa, pb = _pools(a, len(scenes), "a"), _pools(b, len(scenes), "b")
    res = draw_resamples(scenes, replicates, seed)
    ra, rb = replicate_aps(pa, res), replicate_aps(pb, res)
    point_a = np.array([average_precision_from_matches(*_pooled(m)) for m in a])
    point_b = np.array([average_precision_from_matches(*_pooled(m)) for m in b])
    iv = paired_difference(ra, rb, point_a, point_b, trained=any(trained), level=level, scenes=res.scenes)
    out = iv.as_dict()
    out["probability_of_improvement"] = probability_of_improvement(point_a, point_b) if all(trained) else None
    return out


def _pooled(per_frame: Matches) -> tuple[np.ndarray, np.ndarray, int]:
    if not per_frame:
        return np.zeros(0), np.zeros(0, bool), 0
    return (np.concatenate([np.asarray(m[0], np.float64) for m in per_frame]),
            np.concatenate([np.asarray(m[1], bool) for m in per_frame]), int(sum(int(m[2]) for m in per_frame)))


def _num(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 6)


def _p(x: float | None) -> float | None:
    """A p-value to 4 significant digits (small ones stay readable, never rounded to 0)."""
    return None if x is None or not np.isfinite(x) else float(f"{float(x):.4g}")
