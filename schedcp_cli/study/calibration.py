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

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .significance import (
    PooledMatches,
    ScenePool,
    compare_to_group,
    draw_resamples,
    one_blas_thread,
    paired_difference,
    scene_weighted_average_precision,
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
    methods: tuple[SimulatedMethod, ...] = field(default_factory=lambda: (SimulatedMethod(), SimulatedMethod()))


def simulate_pools(cfg: SimulatedTestSet, rng: np.random.Generator) -> tuple[list[list[PooledMatches]], np.ndarray]:
    """One simulated test set: per method, per seed, the pooled matches; and the scene of each frame."""
    s, fps, g, k = cfg.scenes, cfg.frames_per_scene, cfg.gt_per_frame, cfg.seeds
    f = s * fps
    scene_of_frame = np.repeat(np.arange(s), fps)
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


def calibration_rates(cfg: SimulatedTestSet, sets: int, *, trained: bool, replicates: int = 300, seed: int = 0,
                      level: float = 0.95, group: bool = False) -> dict[str, Any]:
    """Verdict rates of method 0 against method 1 (or, with ``group``, against the best of methods 1..M-1) over
    ``sets`` simulated test sets, with the mean estimated difference and the mean interval width."""
    rng = np.random.default_rng([int(seed), 0xCA1])
    counts = {"better": 0, "tie": 0, "worse": 0}
    deltas, widths = [], []
    with one_blas_thread():
        for i in range(sets):
            per_method, scene_of_frame = simulate_pools(cfg, rng)
            resamples = draw_resamples(scene_of_frame, replicates, seed=i)
            (ra, pa), *others = [_replicates_and_points(pools, resamples) for pools in per_method]
            ivs = {f"m{j}": paired_difference(ra, rb, pa, pb, trained=trained, level=level, scenes=resamples.scenes)
                   for j, (rb, pb) in enumerate(others, start=1)}
            if group:
                row = compare_to_group(ivs, level)
                v, lo, hi, d = row["verdict"], row["lo"], row["hi"], row["delta"]
            else:
                iv = ivs["m1"]
                v, lo, hi, d = iv.verdict, iv.lo, iv.hi, iv.delta
            counts[v] += 1
            deltas.append(d)
            widths.append(hi - lo)
    return {"sets": sets, "trained": trained, "group": group, "seeds": cfg.seeds, "scenes": cfg.scenes,
            "replicates": replicates, "level": level, "rates": {k: v / sets for k, v in counts.items()},
            "false_or_power": (counts["better"] + counts["worse"]) / sets,
            "mean_delta": float(np.mean(deltas)), "mean_width": float(np.mean(widths))}


def standard_scenarios(sets: int = 1000, replicates: int = 300, agent_seed_sd: float = 0.02,
                       fixed_shift: float = 0.02, trained_shift: float = 0.04) -> dict[str, dict[str, Any]]:
    """The scenarios ``docs/scheduling.md`` quotes: no difference and a known shift, for fixed and trained methods,
    and the best-of-a-group comparison with one seed and four identical methods."""
    base = SimulatedTestSet()
    agent = SimulatedMethod(seed_sd=agent_seed_sd)
    out = {
        "fixed_null": calibration_rates(base, sets, trained=False, replicates=replicates, seed=1),
        "trained_null": calibration_rates(replace(base, methods=(agent, agent)), sets, trained=True,
                                          replicates=replicates, seed=2),
        "fixed_shift": calibration_rates(replace(base, methods=(SimulatedMethod(fixed_shift), SimulatedMethod())),
                                         sets, trained=False, replicates=replicates, seed=3),
        "trained_shift": calibration_rates(
            replace(base, methods=(SimulatedMethod(trained_shift, agent_seed_sd), agent)), sets, trained=True,
            replicates=replicates, seed=4),
        "group_null_one_seed": calibration_rates(replace(base, seeds=1, methods=(SimulatedMethod(),) * 4), sets,
                                                 trained=False, replicates=replicates, seed=5, group=True),
    }
    return out
