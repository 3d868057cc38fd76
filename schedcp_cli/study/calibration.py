"""Error rates of the paired verdicts (:mod:`schedcp_cli.study.significance`), measured on simulated test sets.

A simulated test set is shaped like the quick preset's: S scenes of a few frames, G ground-truth vehicles per frame,
K seeds. A method's detection probability on a frame is a base rate plus a scene difficulty (shared by every method
and seed), a frame difficulty (shared), the frame's channel draw in seed k (shared by the methods, as the paired
draws are), the method's own response to that draw, the method's own per-scene strength (the same in every seed: what
makes frames of one scene correlated in a *difference*), and, for a trained method, its training seed's offset.
Found vehicles score high, false positives lower on average; AP is pooled as in ``schedcp eval``.

``calibration_rates`` runs many such sets through the same replicates and intervals ``schedcp eval`` uses and counts
the verdicts: under no true difference every "better" or "worse" is false; under a known shift the share of "better"
is the power. ``tests/test_calibration.py`` holds the rates to 3-7 % at the 95 % level; ``docs/scheduling.md`` quotes
the figures of a larger run (the command is there).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .significance import (
    VERDICTS,
    PooledMatches,
    ScenePool,
    compare_to_group,
    draw_resamples,
    one_blas_thread,
    paired_difference,
    satterthwaite_df,
    scene_and_seed_variance,
    scene_weighted_average_precision,
    seed_weighted_df,
    t_interval,
    verdict,
)


@dataclass(frozen=True)
class SimulatedMethod:
    shift: float = 0.0  # added to the detection probability: the method's true strength
    seed_sd: float = 0.0  # training-seed offset (0: fixed given the channel draw); 0.02 spreads AP by about 0.02


@dataclass(frozen=True)
class SimulatedTestSet:
    scenes: int = 40
    frames_per_scene: int = 5
    gt_per_frame: int = 4
    seeds: int = 5
    base: float = 0.7  # detection probability of a vehicle
    scene_sd: float = 0.1  # scene difficulty, shared by all
    frame_sd: float = 0.05  # frame difficulty, shared by all
    channel_sd: float = 0.06  # the frame's channel draw in a seed, shared by the methods
    response_sd: float = 0.04  # each method's own response to that draw
    method_scene_sd: float = 0.03  # each method's own strength per scene, the same in every seed
    false_positives: float = 1.0  # per frame (Poisson)
    scene_frames: tuple[int, int] | None = None  # (lo, hi): each scene of each set draws its frame count from lo..hi
    methods: tuple[SimulatedMethod, ...] = field(default_factory=lambda: (SimulatedMethod(), SimulatedMethod()))


def simulate_pools(cfg: SimulatedTestSet, rng: np.random.Generator) -> tuple[list[list[PooledMatches]], np.ndarray]:
    """One simulated test set: per method, per seed, the pooled matches; and the scene of each frame."""
    s, g, k = cfg.scenes, cfg.gt_per_frame, cfg.seeds
    sizes = rng.integers(cfg.scene_frames[0], cfg.scene_frames[1] + 1, s) if cfg.scene_frames else \
        np.full(s, cfg.frames_per_scene)
    scene_of_frame = np.repeat(np.arange(s), sizes)
    f = len(scene_of_frame)
    shared = rng.normal(0, cfg.scene_sd, s)[scene_of_frame] + rng.normal(0, cfg.frame_sd, f)
    channel = rng.normal(0, cfg.channel_sd, (k, f))
    out = []
    for m in cfg.methods:
        own_scene = rng.normal(0, cfg.method_scene_sd, s)[scene_of_frame]
        seed_offset = rng.normal(0, m.seed_sd, k) if m.seed_sd > 0 else np.zeros(k)
        pools = []
        for j in range(k):
            p = cfg.base + m.shift + shared + own_scene + channel[j] + rng.normal(0, cfg.response_sd, f) \
                + seed_offset[j]
            p = np.clip(p, 0.02, 0.98)
            found = rng.random((f, g)) < p[:, None]
            tp_frame = np.nonzero(found)[0]
            n_fp = rng.poisson(cfg.false_positives, f)
            fp_frame = np.repeat(np.arange(f), n_fp)
            scores = np.concatenate([rng.uniform(0.3, 1.0, len(tp_frame)), rng.uniform(0.05, 0.8, len(fp_frame))])
            tp = np.concatenate([np.ones(len(tp_frame), bool), np.zeros(len(fp_frame), bool)])
            frame = np.concatenate([tp_frame, fp_frame])
            order = np.argsort(frame, kind="stable")  # frame order, as a pool of per-frame matches has
            pools.append(PooledMatches.from_arrays(scores[order], tp[order], frame[order], np.full(f, g)))
        out.append(pools)
    return out, scene_of_frame


def _replicates_and_points(pools: list[PooledMatches], resamples) -> tuple[np.ndarray, np.ndarray]:
    reps = np.zeros((resamples.replicates, len(pools)))
    points = np.zeros(len(pools))
    ones = np.ones((1, resamples.scenes))
    for j, pool in enumerate(pools):  # (the caller limits BLAS to one thread)
        prefix = ScenePool.from_pool(pool, resamples.frame_scene, resamples.scenes)
        reps[:, j] = scene_weighted_average_precision(prefix, resamples.scene_counts)
        points[j] = scene_weighted_average_precision(prefix, ones)[0]
    return reps, points


RULES = ("project", "previous", "naive_seed_t", "double_bootstrap")
"""``project``: :func:`~schedcp_cli.study.significance.paired_difference`, as ``schedcp eval`` decides. ``previous``:
the rule before the small-sample corrections (no S / (S - 1), plain Welch-Satterthwaite df), for comparison. Two
wrong rules to show that the simulation can tell them from the project's: ``naive_seed_t``, a t-test over the K
per-seed differences that ignores which scenes were drawn (K - 1 df); ``double_bootstrap``, this project's first
rule, seeds and scenes resampled together with a percentile interval (it counts the seed x frame noise twice)."""


def previous_interval(rep: np.ndarray, point: np.ndarray, *, trained: bool, scenes: int, level: float
                      ) -> tuple[float, float]:
    """The interval before the small-sample corrections: the scene bootstrap's variance as it comes, and for a
    trained pair the plain Welch-Satterthwaite df."""
    k = len(point)
    df_scene = max(scenes - 1, 1)
    if not trained or k < 2:
        lo, hi, _ = t_interval(float(point.mean()), float(rep.mean(1).var(ddof=1)), df_scene, level)
        return lo, hi
    v_scene, v_seed = scene_and_seed_variance(rep, point)
    df = float(satterthwaite_df(v_scene, v_seed, df_scene, k - 1))
    lo, hi, _ = t_interval(float(point.mean()), v_scene + v_seed, df, level)
    return lo, hi


def naive_seed_t_interval(point: np.ndarray, level: float) -> tuple[float, float]:
    """The per-seed t interval: mean +- t_{K-1} sd / sqrt(K) of the K per-seed differences (a point for K = 1)."""
    from scipy.stats import t

    k = len(point)
    if k < 2:
        return float(point.mean()), float(point.mean())
    half = float(t.ppf(0.5 + level / 2, k - 1)) * float(point.std(ddof=1)) / np.sqrt(k)
    return float(point.mean()) - half, float(point.mean()) + half


def double_bootstrap_interval(rep: np.ndarray, level: float, rng: np.random.Generator) -> tuple[float, float]:
    """Each replicate also draws the K seeds with replacement; percentile interval of the drawn seeds' mean."""
    b, k = rep.shape
    draws = rng.integers(0, k, size=(b, k))
    stat = np.take_along_axis(rep, draws, axis=1).mean(1)
    return float(np.quantile(stat, 0.5 - level / 2)), float(np.quantile(stat, 0.5 + level / 2))


def _verdicts(ra, pa, others, *, trained: bool, level: float, scenes: int, group: bool, rules: tuple[str, ...],
              rng: np.random.Generator) -> dict[str, tuple[str, float, float, float]]:
    """(verdict, delta, lo, hi) of method 0 against method 1 (or the best of the others) under each rule."""
    out = {}
    ivs = {f"m{j}": paired_difference(ra, rb, pa, pb, trained=trained, level=level, scenes=scenes)
           for j, (rb, pb) in enumerate(others, start=1)}
    for rule in rules:
        if rule == "project":
            if group:
                row = compare_to_group(ivs, level)
                out[rule] = (row["verdict"], row["delta"], row["lo"], row["hi"])
            else:
                iv = ivs["m1"]
                out[rule] = (iv.verdict, iv.delta, iv.lo, iv.hi)
            continue
        if group:
            raise ValueError(f"rule {rule!r} has no group form")
        rb, pb = others[0]
        if rule == "previous":
            lo, hi = previous_interval(ra - rb, pa - pb, trained=trained, scenes=scenes, level=level)
        elif rule == "naive_seed_t":
            lo, hi = naive_seed_t_interval(pa - pb, level)
        elif rule == "double_bootstrap":
            lo, hi = double_bootstrap_interval(ra - rb, level, rng)
        else:
            raise ValueError(f"unknown rule {rule!r}: one of {', '.join(RULES)}")
        out[rule] = (verdict(lo, hi), float((pa - pb).mean()), lo, hi)
    return out


def calibration_rates(cfg: SimulatedTestSet, sets: int, *, trained: bool, replicates: int = 300, seed: int = 0,
                      level: float = 0.95, group: bool = False, rules: tuple[str, ...] = ("project",)
                      ) -> dict[str, Any]:
    """Verdict rates of method 0 against method 1 (or, with ``group``, against the best of methods 1..M-1) over
    ``sets`` simulated test sets, with the mean estimated difference and the mean interval width: the first rule's
    at the top level, every rule's under ``by_rule`` (all on the same sets)."""
    rng = np.random.default_rng([int(seed), 0xCA1])
    rule_rng = np.random.default_rng([int(seed), 0xB007])
    counts = {r: dict.fromkeys(VERDICTS, 0) for r in rules}
    deltas: dict[str, list[float]] = {r: [] for r in rules}
    widths: dict[str, list[float]] = {r: [] for r in rules}
    scenes = cfg.scenes
    with one_blas_thread():
        for i in range(sets):
            per_method, scene_of_frame = simulate_pools(cfg, rng)
            resamples = draw_resamples(scene_of_frame, replicates, seed=i)
            (ra, pa), *others = [_replicates_and_points(pools, resamples) for pools in per_method]
            for rule, (v, d, lo, hi) in _verdicts(ra, pa, others, trained=trained, level=level,
                                                  scenes=resamples.scenes, group=group, rules=rules,
                                                  rng=rule_rng).items():
                counts[rule][v] += 1
                deltas[rule].append(d)
                widths[rule].append(hi - lo)
    by_rule = {r: {"rates": {k: v / sets for k, v in counts[r].items()},
                   "false_or_power": (counts[r]["better"] + counts[r]["worse"]) / sets,
                   "mean_delta": float(np.mean(deltas[r])), "mean_width": float(np.mean(widths[r]))}
               for r in rules}
    return {"sets": sets, "trained": trained, "group": group, "seeds": cfg.seeds, "scenes": scenes,
            "scene_frames": list(cfg.scene_frames) if cfg.scene_frames else cfg.frames_per_scene,
            "replicates": replicates, "level": level, **by_rule[rules[0]], "by_rule": by_rule}


# ---------------------------------------------------------------------------------------------------------------------
# the df rule alone, on the normal model of its two variance parts


def df_rule_rates(seeds: int, scenes: int, seed_shares: tuple[float, ...] = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.95, 1.0),
                  draws: int = 200_000, seed: int = 0, level: float = 0.95) -> dict[str, list[float]]:
    """False-verdict rates of the trained rule's t interval where both variance parts are exactly what the rule
    assumes: the scene part estimated with S - 1 degrees of freedom, the seed part with K - 1, the true share of the
    seed part in the variance of the mean given (``seed_shares``). Per share: the rate of the plain
    Welch-Satterthwaite df (``plain``) and of :func:`~schedcp_cli.study.significance.seed_weighted_df`
    (``seed_weighted``). No AP in it: what the df rule does on its own, for every mix of the two parts."""
    from scipy.stats import t

    rng = np.random.default_rng([int(seed), int(seeds), int(scenes)])
    df_a, df_b = max(scenes - 1, 1), seeds - 1
    out: dict[str, list[float]] = {"seed_share": list(seed_shares), "plain": [], "seed_weighted": []}
    q = 0.5 + level / 2
    for share in seed_shares:
        z = rng.standard_normal(draws)
        a = (1.0 - share) * rng.chisquare(df_a, draws) / df_a
        b = share * rng.chisquare(df_b, draws) / df_b
        stat = np.abs(z) / np.sqrt(a + b)
        # the project's own functions, on every draw at once
        out["plain"].append(float(np.mean(stat > t.ppf(q, satterthwaite_df(a, b, df_a, df_b)))))
        out["seed_weighted"].append(float(np.mean(stat > t.ppf(q, seed_weighted_df(a, b, df_a, seeds)))))
    return out


def calibration_grid(out: str | None = None, sets: int = 1000, replicates: int = 200) -> dict[str, Any]:
    """The figures ``docs/scheduling.md`` quotes: under no difference, fixed and trained pairs at K = 2, 3, 5 seeds
    and S = 5, 10, 40 scenes, unequal scenes (1-30 frames), the two scenarios that tell the wrong rules, every rule
    on the same sets; the power at a known shift for each K; the df rule on its normal model. Written as JSON to
    ``out`` (through a temporary file) when given. Minutes on one core."""
    from dataclasses import replace as with_

    from ..io import write_json

    base = SimulatedTestSet(frames_per_scene=3, gt_per_frame=3, false_positives=0.5)
    agent = SimulatedMethod(seed_sd=0.02)
    wide = SimulatedMethod(seed_sd=0.05)
    rows: list[dict[str, Any]] = []

    def run(name: str, cfg: SimulatedTestSet, trained: bool, n: int = sets, shift: float = 0.0) -> None:
        r = calibration_rates(cfg, n, trained=trained, replicates=replicates, seed=len(rows), rules=RULES)
        rows.append({"scenario": name, "shift": shift, **r})
        print(f"{name}: " + ", ".join(f"{k} {v['false_or_power']:.3f}" for k, v in r["by_rule"].items()),
              flush=True)

    for trained in (False, True):
        kind = "trained" if trained else "fixed"
        for k in (2, 3, 5):
            for s in (5, 10, 40):
                run(f"{kind} K={k} S={s}", with_(base, seeds=k, scenes=s,
                                                 methods=(agent, agent) if trained else base.methods), trained)
        run(f"{kind} unequal scenes K=3 S=10", with_(base, seeds=3, scenes=10, scene_frames=(1, 30),
                                                      methods=(agent, agent) if trained else base.methods), trained)
    run("scene-dominated fixed K=5 S=20", with_(base, seeds=5, scenes=20, frames_per_scene=5, method_scene_sd=0.1,
                                                response_sd=0.1), False)
    run("spread agents K=2 S=40", with_(base, seeds=2, scenes=40, frames_per_scene=5, method_scene_sd=0.1,
                                        methods=(wide, wide)), True)
    for k in (2, 3, 5):
        run(f"fixed K={k} S=40, shift 0.05", with_(base, seeds=k, methods=(SimulatedMethod(0.05), SimulatedMethod())),
            False, n=sets // 2, shift=0.05)
        run(f"trained K={k} S=40, shift 0.08", with_(base, seeds=k, methods=(SimulatedMethod(0.08, 0.02), agent)),
            True, n=sets // 2, shift=0.08)
    df_rule = {f"K={k} S={s}": df_rule_rates(k, s) for k in (2, 3, 5) for s in (5, 10, 40)}
    result = {"sets": sets, "replicates": replicates, "rules": list(RULES), "scenarios": rows, "df_rule": df_rule}
    if out:
        write_json(out, result)
    return result
