"""The evaluation's comparisons: the paired verdicts between methods on the same frames and channel draws
(:func:`paired_comparisons`), whether the learned scheduler's gap grows with bandwidth (:func:`gap_growth`), and where
a method exceeds the label-aware reference (:func:`reference_exceeded`). The statistics are study/significance.py's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..scheduling.policies import PAPER_BASELINES
from .evaluate_names import AP_METRICS, HEURISTICS, ORACLE, PAIRWISE, REFERENCES, TEACHER, finite_or_none
from .significance import (
    BOOTSTRAP_SEED,
    LEVEL,
    compare_to_group,
    interval_from_replicates,
    paired_difference,
    probability_of_improvement,
)


def paired_comparisons(per_seed: dict[str, dict[str, np.ndarray]], reps: dict[tuple[str, str, int], np.ndarray],
                       n_scenes: int, methods: list[str], bandwidths: list[float], seeds: int,
                       trained: dict[str, bool], interval_ms: float = 200.0
                       ) -> tuple[dict[str, Any], dict[str, dict[str, list]]]:
    """The ``paired`` block of eval.json and each method's AP interval over what varies.

    ``reps[(method, metric, b)]``: (B, K) the AP of each seed under the evaluation's scene resamples
    (:func:`seed_replicates`). For every method, bandwidth and AP metric: the paired difference to each of the
    paper's baselines and Greedy (and, for a trained method, to every other trained method, with rliable's
    probability of improvement over seeds), and to the best of two groups (the paper's baselines; every built-in
    heuristic) by :func:`~schedcp_cli.study.significance.compare_to_group`. Intervals resample the test scenes of
    the seed-averaged difference, and add the between-seed variance where a method is trained; with one seed a
    trained method's rows are ``untested`` (:mod:`schedcp_cli.study.significance`). Each row is marked with the
    declared claim it is (:mod:`schedcp_cli.study.claims`) or as exploratory."""
    from .claims import claim_id

    replicates = int(next(iter(reps.values())).shape[0]) if reps else 0

    def compare(m: str, ref: str, k: str, b: int):
        return paired_difference(reps[(m, k, b)], reps[(ref, k, b)], per_seed[m][k][:, b], per_seed[ref][k][:, b],
                                 trained=trained.get(m, False) or trained.get(ref, False), scenes=n_scenes)

    intervals = {m: {k: [interval_from_replicates(reps[(m, k, b)], per_seed[m][k][:, b], trained=trained.get(m, False),
                                                  scenes=n_scenes) for b in range(len(bandwidths))]
                     for k in AP_METRICS} for m in methods}
    groups = {"best_paper_baseline": PAPER_BASELINES, "best_heuristic": HEURISTICS}
    learned = [m for m in methods if trained.get(m, False)]
    out: dict[str, Any] = {
        "references": {name: [m for m in cands if m in per_seed] for name, cands in groups.items()},
        "bootstrap": {"replicates": replicates, "level": LEVEL, "resamples": ["scenes"],
                      "scenes": n_scenes, "seeds": seeds, "seed": BOOTSTRAP_SEED,
                      "interval": "t: fixed methods, the scene resamples' variance of the seed-averaged difference "
                                  "times S / (S - 1) (S - 1 df); trained, plus the between-seed variance "
                                  "(Welch-Satterthwaite df, the seed part weighted at its upper 70 % bound); one seed "
                                  "of a trained method: untested",
                      "groups": "better than every member (intersection-union); worse than at least one "
                                "(Bonferroni over the members)"},
        "kinds": {m: "trained" if trained.get(m, False) else "fixed" for m in methods},
        "methods": {},
    }
    for m in methods:
        entry: dict[str, Any] = {}
        pairwise = [r for r in PAIRWISE if r in per_seed and r != m]
        if trained.get(m, False):
            pairwise += [r for r in learned if r != m and r not in pairwise]
        for k in AP_METRICS:
            entry[k] = {}
            for ref in pairwise:
                rows = []
                for b, bw in enumerate(bandwidths):
                    row = {"bandwidth_khz": bw, "vs": ref, **compare(m, ref, k, b).as_dict()}
                    if trained.get(m, False) and trained.get(ref, False):
                        row["probability_of_improvement"] = finite_or_none(probability_of_improvement(
                            per_seed[m][k][:, b], per_seed[ref][k][:, b]) or np.nan)
                    cid = claim_id(m, ref, k, bw, interval_ms)
                    row["role"] = "claim" if cid else "exploratory"
                    if cid:
                        row["claim"] = cid
                    rows.append(row)
                entry[k][ref] = rows
            for name, cands in groups.items():
                members = [c for c in cands if c in per_seed and c != m]
                rows = []
                for b, bw in enumerate(bandwidths):
                    if not members:
                        rows.append({"bandwidth_khz": bw, "vs": None, "delta": None, "lo": None, "hi": None,
                                     "verdict": None, "role": "exploratory"})
                        continue
                    row = compare_to_group({c: compare(m, c, k, b) for c in members})
                    cid = claim_id(m, name, k, bw, interval_ms)
                    rows.append({"bandwidth_khz": bw, **row, "role": "claim" if cid else "exploratory",
                                 **({"claim": cid} if cid else {})})
                entry[k][name] = rows
        out["methods"][m] = entry
    out["gap_growth"] = gap_growth(per_seed, reps, methods, bandwidths, trained, n_scenes, interval_ms)
    return out, intervals


GAP_GROWTH_RANGE_KHZ = (200.0, 600.0)  # the paper's "the gap grows with bandwidth" is read over its own range


def gap_growth(per_seed: dict[str, dict[str, np.ndarray]], reps: dict[tuple[str, str, int], np.ndarray],
               methods: list[str], bandwidths: list[float], trained: dict[str, bool], scenes: int,
               interval_ms: float = 200.0) -> dict[str, Any]:
    """Does a method's lead over each paper baseline and Greedy grow from 200 to 600 kHz? For every pair: the change
    of the paired difference, [AP(m) - AP(ref)] at 600 kHz minus the same at 200 kHz, with its paired interval (the
    same replicates). Empty when the grid lacks either end."""
    from .claims import claim_id

    lo_bw, hi_bw = GAP_GROWTH_RANGE_KHZ
    idx = {bw: i for i, bw in enumerate(bandwidths)}
    if lo_bw not in idx or hi_bw not in idx:
        return {}
    a, z = idx[lo_bw], idx[hi_bw]
    out: dict[str, Any] = {"from_khz": lo_bw, "to_khz": hi_bw, "methods": {}}
    for m in methods:
        if m in REFERENCES:
            continue
        entry: dict[str, Any] = {}
        for k in AP_METRICS:
            entry[k] = {}
            for ref in PAIRWISE:
                if ref not in per_seed or ref == m:
                    continue
                point = (per_seed[m][k][:, z] - per_seed[ref][k][:, z]) - (per_seed[m][k][:, a] - per_seed[ref][k][:, a])
                rep = (reps[(m, k, z)] - reps[(ref, k, z)]) - (reps[(m, k, a)] - reps[(ref, k, a)])
                iv = interval_from_replicates(rep, point, trained=trained.get(m, False) or trained.get(ref, False),
                                              scenes=scenes)
                cid = claim_id(m, ref, k, hi_bw, interval_ms, kind="gap_growth")
                entry[k][ref] = {**iv.as_dict(), "role": "claim" if cid else "exploratory",
                                 **({"claim": cid} if cid else {})}
        out["methods"][m] = entry
    return out


def reference_exceeded(per_seed: dict[str, dict[str, np.ndarray]], methods: list[str],
                       bandwidths: list[float]) -> list[dict[str, Any]]:
    """Every (method, bandwidth, metric) where a scheduler's mean AP over seeds exceeds the label-aware reference's.
    The reference is at least every method on its own proxy by construction (their schedules are its candidates), not
    on AP: these cells are where the proxy and AP disagree."""
    if ORACLE not in per_seed:
        return []
    out = []
    for m in methods:
        if m in REFERENCES:
            continue
        for k in AP_METRICS:
            for b, bw in enumerate(bandwidths):
                ap, ref = per_seed[m][k][:, b], per_seed[ORACLE][k][:, b]
                if np.nanmean(ap) > np.nanmean(ref):
                    out.append({"method": m, "bandwidth_khz": bw, "metric": k, "ap": finite_or_none(float(np.nanmean(ap))),
                                "reference_ap": finite_or_none(float(np.nanmean(ref))),
                                "seeds_above": int(np.sum(ap > ref)), "seeds": int(len(ap))})
    return out


def label_free_share(per_seed: dict[str, dict[str, np.ndarray]], reps: dict[tuple[str, str, int], np.ndarray],
                     bandwidths: list[float], scenes: int) -> dict[str, list[dict[str, Any]]]:
    """How much of the label-aware reference's headroom the label-free one takes, per AP metric and bandwidth: the
    heuristic of the highest mean AP there (``best``), the share (AP(teacher) - AP(best)) / (AP(oracle) - AP(best))
    of the means (None where the headroom is not positive), and the paired interval of AP(oracle) - AP(teacher) on
    the same frames, draws and scene resamples. Empty unless both references were evaluated."""
    if TEACHER not in per_seed or ORACLE not in per_seed:
        return {}
    heuristics = [h for h in HEURISTICS if h in per_seed]
    out: dict[str, list[dict[str, Any]]] = {}
    for k in AP_METRICS:
        rows = []
        for b, bw in enumerate(bandwidths):
            mean = {m: float(np.mean(per_seed[m][k][:, b])) for m in (*heuristics, TEACHER, ORACLE)}
            best = max(heuristics, key=lambda h: mean[h]) if heuristics else None
            gap = paired_difference(reps[(ORACLE, k, b)], reps[(TEACHER, k, b)], per_seed[ORACLE][k][:, b],
                                    per_seed[TEACHER][k][:, b], trained=False, scenes=scenes)
            share = None
            if best is not None and mean[ORACLE] - mean[best] > 0:
                share = finite_or_none((mean[TEACHER] - mean[best]) / (mean[ORACLE] - mean[best]))
            rows.append({"bandwidth_khz": bw, "best_heuristic": best, "share": share,
                         "oracle_minus_teacher": gap.as_dict()})
        out[k] = rows
    return out
