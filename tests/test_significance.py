"""The paired bootstrap over scenes and seeds (schedcp_cli.study.significance) on crafted detections."""

from __future__ import annotations

import numpy as np
import pytest

from schedcp_cli.perception.ap import average_precision_from_matches
from schedcp_cli.study.significance import (PooledMatches, ScenePrefixCounts, draw_resamples, paired_difference,
                                      replicate_aps, scene_weighted_average_precision,
                                      weighted_average_precision_reference)


def random_frame_matches(frames: int, rng: np.random.Generator, p_detect: float, fp_rate: float = 2.0):
    """Per frame (scores, is_tp, num_gt): each GT found with probability p_detect at a score drawn high, false
    positives drawn lower on average."""
    out = []
    for _ in range(frames):
        g = int(rng.integers(5, 25))
        found = rng.random(g) < p_detect
        tp_scores = rng.uniform(0.3, 1.0, int(found.sum()))
        fp_scores = rng.uniform(0.2, 0.7, int(rng.poisson(fp_rate)))
        scores = np.concatenate([tp_scores, fp_scores])
        tp = np.concatenate([np.ones(len(tp_scores), bool), np.zeros(len(fp_scores), bool)])
        order = np.argsort(-scores, kind="stable")
        out.append((scores[order], tp[order], g))
    return out


def test_weighted_ap_equals_the_pooled_ap_of_duplicated_frames():
    rng = np.random.default_rng(0)
    matches = random_frame_matches(12, rng, 0.7)
    pool = PooledMatches.from_frame_matches(matches)
    plain = average_precision_from_matches(np.concatenate([m[0] for m in matches]),
                                           np.concatenate([m[1] for m in matches]), sum(m[2] for m in matches))
    assert weighted_average_precision_reference(pool, np.ones(12)) == pytest.approx(plain, abs=1e-12)
    w = rng.integers(0, 4, 12)
    dup = [m for m, k in zip(matches, w) for _ in range(k)]
    expect = average_precision_from_matches(np.concatenate([m[0] for m in dup]), np.concatenate([m[1] for m in dup]),
                                            sum(m[2] for m in dup))
    assert weighted_average_precision_reference(pool, w.astype(float)) == pytest.approx(expect, abs=1e-12)


def test_scene_weighted_form_equals_the_plain_form():
    rng = np.random.default_rng(4)
    matches = random_frame_matches(30, rng, 0.6, fp_rate=5.0)
    pool = PooledMatches.from_frame_matches(matches)
    frame_scene = np.repeat(np.arange(10), 3)
    scene_w = rng.integers(0, 3, (50, 10)).astype(float)
    scene_w[0] = 0.0  # a replicate that draws nothing: AP 0
    fast = scene_weighted_average_precision(ScenePrefixCounts.from_pool(pool, frame_scene, 10), scene_w)
    plain = weighted_average_precision_reference(pool, scene_w[:, frame_scene])
    assert np.allclose(fast, plain, atol=2e-6) and fast[0] == 0.0
    ones = scene_weighted_average_precision(ScenePrefixCounts.from_pool(pool, frame_scene, 10), np.ones((1, 10)))
    assert ones[0] == pytest.approx(weighted_average_precision_reference(pool, np.ones(30)), abs=2e-6)


def _two_methods(p_a: float, p_b: float, scenes: int = 40, per_scene: int = 5, seeds: int = 3, bootstrap: bool = True):
    """Per seed, the matches of two methods on the same frames; each scene has its own difficulty (correlated
    frames), the method difference is p_a - p_b in detection probability."""
    rng = np.random.default_rng(1)
    scene_of_frame = np.repeat(np.arange(scenes), per_scene)
    pools = {"a": [], "b": []}
    points = {"a": [], "b": []}
    for k in range(seeds):
        for name, p in (("a", p_a), ("b", p_b)):
            ms = []
            for s in range(scenes):
                hard = np.random.default_rng([k, s]).uniform(-0.2, 0.2)  # the same scene difficulty for both
                ms += random_frame_matches(per_scene, rng, float(np.clip(p + hard, 0.05, 0.95)))
            pools[name].append(PooledMatches.from_frame_matches(ms))
            points[name].append(average_precision_from_matches(np.concatenate([m[0] for m in ms]),
                                                               np.concatenate([m[1] for m in ms]),
                                                               sum(m[2] for m in ms)))
    if not bootstrap:
        return {"delta": float(np.mean(np.array(points["a"]) - np.array(points["b"])))}
    res = draw_resamples(scene_of_frame, seeds, replicates=1000)
    ra, rb = replicate_aps(pools["a"], res), replicate_aps(pools["b"], res)
    return paired_difference(ra, rb, np.array(points["a"]), np.array(points["b"]), res)


def test_a_known_difference_is_recovered_with_its_sign_and_covered():
    better = _two_methods(0.8, 0.6)
    assert better["verdict"] == "better" and better["lo"] > 0
    assert better["lo"] <= better["delta"] <= better["hi"]
    # the population difference, estimated on 25x as many scenes of the same generator, lies inside the interval
    population = _two_methods(0.8, 0.6, scenes=1000, seeds=1, bootstrap=False)["delta"]
    assert better["lo"] <= population <= better["hi"]
    worse = _two_methods(0.6, 0.8)
    assert worse["verdict"] == "worse" and worse["hi"] < 0


def test_no_difference_is_a_tie():
    tie = _two_methods(0.7, 0.7)
    assert tie["verdict"] == "tie" and tie["lo"] < 0 < tie["hi"]


def test_resamples_are_reproducible_and_resample_whole_scenes():
    scene_of_frame = np.repeat([7, 3, 9], [2, 3, 1])
    a = draw_resamples(scene_of_frame, 4, replicates=50)
    b = draw_resamples(scene_of_frame, 4, replicates=50)
    assert np.array_equal(a.frame_weights, b.frame_weights) and np.array_equal(a.seed_draws, b.seed_draws)
    # frames of one scene always share a weight, and each replicate draws as many scenes as there are
    assert np.all(a.frame_weights[:, 0] == a.frame_weights[:, 1])
    assert np.all(a.frame_weights[:, 2] == a.frame_weights[:, 4])
    per_scene = a.frame_weights[:, [0, 2, 5]]
    assert np.all(per_scene.sum(1) == 3)
    assert a.seed_draws.min() >= 0 and a.seed_draws.max() < 4
