"""Paired comparisons of pooled AP (schedcp_cli.study.significance) on crafted detections: the weighted AP of a
resample, tied scores, the public entry point, groups, the probability of improvement and the adjustment."""

from __future__ import annotations

import numpy as np
import pytest

from schedcp_cli.perception.ap import average_precision_from_matches
from schedcp_cli.study.significance import (
    Interval,
    PooledMatches,
    ScenePool,
    compare_methods,
    compare_to_group,
    draw_resamples,
    holm_adjust,
    interval_from_replicates,
    paired_difference,
    probability_of_improvement,
    replicate_aps,
    scene_weighted_average_precision,
    weighted_average_precision_reference,
)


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
    dup = [m for m, k in zip(matches, w, strict=True) for _ in range(k)]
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
    fast = scene_weighted_average_precision(ScenePool.from_pool(pool, frame_scene, 10), scene_w)
    plain = weighted_average_precision_reference(pool, scene_w[:, frame_scene])
    assert np.allclose(fast, plain, atol=2e-6) and fast[0] == 0.0
    ones = scene_weighted_average_precision(ScenePool.from_pool(pool, frame_scene, 10), np.ones((1, 10)))
    assert ones[0] == pytest.approx(weighted_average_precision_reference(pool, np.ones(30)), abs=2e-6)


def test_the_envelope_by_accumulate_and_by_loop_are_equal(monkeypatch):
    """Up to ACCUMULATE_MAX_REPLICATES the envelope is numpy's maximum.accumulate, above it a loop over rows: the
    same replicates give the same AP to the last bit either way."""
    from schedcp_cli.study import significance as sig

    rng = np.random.default_rng(5)
    matches = random_frame_matches(40, rng, 0.6, fp_rate=4.0)
    pool = ScenePool.from_pool(PooledMatches.from_frame_matches(matches), np.repeat(np.arange(8), 5), 8)
    w = rng.integers(0, 3, (300, 8)).astype(float)
    by_accumulate = scene_weighted_average_precision(pool, w)
    monkeypatch.setattr(sig, "ACCUMULATE_MAX_REPLICATES", 100)
    by_loop = scene_weighted_average_precision(pool, w)
    assert np.array_equal(by_accumulate, by_loop)
    assert np.allclose(by_loop, weighted_average_precision_reference(
        PooledMatches.from_frame_matches(matches), w[:, np.repeat(np.arange(8), 5)]), atol=2e-6)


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
    res = draw_resamples(scene_of_frame, replicates=1000)
    ra, rb = replicate_aps(pools["a"], res), replicate_aps(pools["b"], res)
    iv = paired_difference(ra, rb, np.array(points["a"]), np.array(points["b"]), trained=False, scenes=res.scenes)
    return iv.as_dict()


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
    a = draw_resamples(scene_of_frame, replicates=50)
    b = draw_resamples(scene_of_frame, replicates=50)
    assert np.array_equal(a.frame_weights, b.frame_weights)
    # frames of one scene always share a weight, and each replicate draws as many scenes as there are
    assert np.all(a.frame_weights[:, 0] == a.frame_weights[:, 1])
    assert np.all(a.frame_weights[:, 2] == a.frame_weights[:, 4])
    per_scene = a.frame_weights[:, [0, 2, 5]]
    assert np.all(per_scene.sum(1) == 3)
    assert not np.array_equal(draw_resamples(scene_of_frame, replicates=50, seed=1).frame_weights, a.frame_weights)


def _tied_matches():
    """Frames whose detections tie in score within a frame and across frames (true and false positives alike)."""
    return [
        (np.array([0.9, 0.9, 0.5]), np.array([True, False, True]), 3),
        (np.array([0.9, 0.7, 0.5, 0.5]), np.array([False, True, False, True]), 4),
        (np.array([0.7, 0.7]), np.array([True, True]), 2),
        (np.array([0.5, 0.3]), np.array([False, True]), 3),
    ]


def _pooled_ap(matches):
    return average_precision_from_matches(np.concatenate([m[0] for m in matches]),
                                          np.concatenate([m[1] for m in matches]), sum(m[2] for m in matches))


def test_tied_scores_give_one_ap_whatever_their_order():
    matches = _tied_matches()
    ap = _pooled_ap(matches)
    # the same detections in other orders (frames reversed, boxes reversed within frames) give the same AP
    assert _pooled_ap(matches[::-1]) == ap
    assert _pooled_ap([(s[::-1], t[::-1], g) for s, t, g in matches]) == ap
    # a hand count, one point per distinct score (12 GT): 0.9: 1 TP of 3 detections (recall 1/12, precision 1/3);
    # 0.7: 4 of 6 (4/12, 2/3); 0.5: 6 of 10 (6/12, 0.6); 0.3: 7 of 11 (7/12, 7/11). The envelope lifts 0.9's point
    # to 2/3 and 0.5's to 7/11
    expect = (4 / 12) * (2 / 3) + (3 / 12) * (7 / 11)
    assert ap == pytest.approx(expect, abs=1e-12)


def test_weighted_ap_equals_duplicated_frames_with_tied_scores():
    matches = _tied_matches()
    pool = PooledMatches.from_frame_matches(matches)
    scene = np.arange(len(matches))
    for w in ([2, 1, 3, 1], [0, 2, 1, 4], [1, 1, 1, 1], [3, 0, 0, 2]):
        dup = [m for m, k in zip(matches, w, strict=True) for _ in range(k)]
        dup_shuffled = [m for k in range(max(w)) for m, c in zip(matches, w, strict=True) if c > k]  # the copies interleaved
        expect = _pooled_ap(dup)
        assert _pooled_ap(dup_shuffled) == pytest.approx(expect, abs=1e-12)
        wf = np.asarray(w, float)
        assert weighted_average_precision_reference(pool, wf) == pytest.approx(expect, abs=1e-12)
        fast = scene_weighted_average_precision(ScenePool.from_pool(pool, scene, len(matches)), wf[None])
        assert fast[0] == pytest.approx(expect, abs=2e-6)


def _seeded_methods(rng, seeds, frames, p_a, p_b):
    a = [random_frame_matches(frames, rng, p_a) for _ in range(seeds)]
    b = [random_frame_matches(frames, rng, p_b) for _ in range(seeds)]
    return a, b


def test_compare_methods_is_the_public_form_of_the_evaluation_comparison():
    rng = np.random.default_rng(7)
    a, b = _seeded_methods(rng, 3, 60, 0.85, 0.55)
    scenes = np.repeat(np.arange(20), 3)
    out = compare_methods(a, b, scenes, replicates=500)
    assert out["verdict"] == "better" and out["lo"] > 0 and out["probability_of_improvement"] is None
    points = [(_pooled_ap(x), _pooled_ap(y)) for x, y in zip(a, b, strict=True)]
    assert out["delta"] == pytest.approx(np.mean([x - y for x, y in points]), abs=1e-6)
    # the same numbers as assembling the pieces by hand with the same resamples
    res = draw_resamples(scenes, replicates=500, seed=0)
    ra = replicate_aps([PooledMatches.from_frame_matches(m) for m in a], res)
    rb = replicate_aps([PooledMatches.from_frame_matches(m) for m in b], res)
    iv = paired_difference(ra, rb, np.array([p[0] for p in points]), np.array([p[1] for p in points]),
                           trained=False, scenes=20)
    assert (out["lo"], out["hi"]) == pytest.approx((iv.lo, iv.hi), abs=1e-6)
    swapped = compare_methods(b, a, scenes, replicates=500)
    assert swapped["verdict"] == "worse" and swapped["delta"] == pytest.approx(-out["delta"], abs=1e-6)
    both = compare_methods(a, b, scenes, trained=(True, True), replicates=500)
    assert both["kind"] == "trained" and both["probability_of_improvement"] == 1.0
    assert both["hi"] - both["lo"] > 0
    with pytest.raises(ValueError, match="seed k of a is paired"):
        compare_methods(a, b[:2], scenes)
    with pytest.raises(ValueError, match="frames"):
        compare_methods(a, b, scenes[:-1])


def test_trained_interval_adds_the_between_seed_spread():
    """The same scene replicates, with the per-seed differences spread apart: a fixed-method interval ignores the
    spread, a trained one widens with it, with t quantiles of few degrees of freedom."""
    rng = np.random.default_rng(3)
    scene_part = rng.normal(0, 0.01, (400, 1))
    reps = scene_part + rng.normal(0, 0.002, (400, 5))  # five seeds that covary through the scenes
    tight = np.array([0.010, 0.011, 0.009, 0.010, 0.010])
    spread = np.array([0.05, -0.03, 0.04, -0.02, 0.01])  # the same mean, seeds far apart
    fixed = interval_from_replicates(reps, spread, trained=False, scenes=40)
    narrow = interval_from_replicates(reps, tight, trained=True, scenes=40)
    wide = interval_from_replicates(reps, spread, trained=True, scenes=40)
    assert fixed.hi - fixed.lo == pytest.approx(narrow.hi - narrow.lo, rel=0.1)
    assert wide.hi - wide.lo > 1.5 * (narrow.hi - narrow.lo)
    assert wide.df < narrow.df and wide.p > narrow.p
    one = interval_from_replicates(reps[:, :1], spread[:1], trained=True, scenes=40)
    assert one.seed_variance is False and one.kind == "trained"


def test_a_group_is_beaten_only_where_each_member_is():
    def iv(delta, se):
        from schedcp_cli.study.significance import t_interval

        lo, hi, p = t_interval(delta, se ** 2, 39)
        return Interval(delta, lo, hi, p, se, 39.0, "fixed", 5, True)

    above_all = compare_to_group({"x": iv(0.05, 0.01), "y": iv(0.04, 0.01)})
    assert above_all["verdict"] == "better" and above_all["vs"] == "y" and above_all["delta"] == 0.04
    one_close = compare_to_group({"x": iv(0.05, 0.01), "y": iv(0.01, 0.01)})
    assert one_close["verdict"] == "tie"
    # worse than one member needs that member's bound at the Bonferroni level: -0.021 +- 1.96*0.01 excludes 0 alone,
    # not at 1 - 0.05/2
    alone = iv(-0.021, 0.01)
    assert alone.verdict == "worse"
    assert compare_to_group({"x": alone, "y": iv(0.03, 0.01)})["verdict"] == "tie"
    assert compare_to_group({"x": iv(-0.05, 0.01), "y": iv(0.03, 0.01)})["verdict"] == "worse"
    assert above_all["lo"] <= above_all["delta"] <= above_all["hi"]


def test_probability_of_improvement_is_rliables():
    a = [0.81, 0.83, 0.80, 0.85, 0.82]
    b = [0.80, 0.84, 0.79, 0.79, 0.82]
    wins = sum((x > y) + 0.5 * (x == y) for x in a for y in b) / 25
    assert probability_of_improvement(a, b) == pytest.approx(wins)
    assert probability_of_improvement(a, a) == 0.5 and probability_of_improvement([], b) is None
    rliable = pytest.importorskip("rliable.metrics")
    assert probability_of_improvement(a, b) == pytest.approx(
        float(rliable.probability_of_improvement(np.array(a)[:, None], np.array(b)[:, None])))


def test_holm_adjustment_is_step_down():
    p = [0.01, 0.04, 0.03, 0.2]
    reject, adjusted = holm_adjust(p)
    # Holm by hand: sorted 0.01*4=0.04, 0.03*3=0.09, 0.04*2=0.08 -> running max 0.09, 0.2*1 -> 0.2
    assert adjusted == pytest.approx([0.04, 0.09, 0.09, 0.2])
    assert reject.tolist() == [True, False, False, False]
    assert holm_adjust([])[0].shape == (0,)


def test_compare_methods_reproduces_the_evaluation(tiny_pipeline):
    """`schedcp eval`'s paired row and `compare_methods` on the same matches give the same numbers."""
    from schedcp_cli.study.evaluate import EvalConfig, evaluate_methods

    cfg = EvalConfig(dataset="synthetic-tiny", bandwidths_khz=[100.0], methods=["round_robin", "greedy"], seeds=2,
                     workers=1)
    res = evaluate_methods(cfg, tiny_pipeline)
    row = res.summary["paired"]["methods"]["greedy"]["ap50"]["round_robin"][0]
    a = [[fm[0.5] for fm in res.frame_matches[("greedy", k, 0)]] for k in range(2)]
    b = [[fm[0.5] for fm in res.frame_matches[("round_robin", k, 0)]] for k in range(2)]
    out = compare_methods(a, b, res.scene_of_frame)
    for key in ("delta", "lo", "hi", "verdict", "p"):
        assert out[key] == row[key], key


# ---------------------------------------------------------------------------------------------------------------------
# one seed of a trained method, and the fixed family of claims


def test_one_seed_of_a_trained_method_is_untested():
    rng = np.random.default_rng(3)
    rep = rng.normal(0.05, 0.01, (200, 1))
    iv = interval_from_replicates(rep, np.array([0.05]), trained=True, scenes=40)
    assert iv.verdict == "untested" and iv.as_dict()["p"] is None and iv.lo > 0  # its one-run interval clears 0
    fixed = interval_from_replicates(rep, np.array([0.05]), trained=False, scenes=40)
    assert fixed.verdict == "better" and fixed.as_dict()["p"] < 0.05
    group = compare_to_group({"a": iv, "b": fixed})
    assert group["verdict"] == "untested" and group["p"] is None
    assert compare_to_group({"b": fixed})["verdict"] == "better"


def test_scene_part_is_corrected_for_the_bootstrap_shrinkage():
    """With S scenes the replicates' variance times S / (S - 1): at S = 5 the standard error is sqrt(1.25) times the
    replicates' standard deviation."""
    rng = np.random.default_rng(4)
    rep = rng.normal(0.0, 0.02, (500, 1))
    iv = interval_from_replicates(rep, np.array([0.01]), trained=False, scenes=5)
    assert iv.se == pytest.approx(float(rep[:, 0].std(ddof=1)) * np.sqrt(5 / 4), rel=1e-12)
    assert iv.df == 4


def test_seed_weighted_df_is_at_most_the_plain_rule_and_near_k_minus_1_where_seeds_dominate():
    from schedcp_cli.study.significance import seed_weighted_df

    plain = (1e-4 + 1e-4) ** 2 / (1e-8 / 39 + 1e-8 / 1)
    assert seed_weighted_df(1e-4, 1e-4, 39, 2) < plain
    assert seed_weighted_df(1e-6, 1e-3, 39, 2) == pytest.approx(1.0, abs=0.01)  # the seed part alone: K - 1
    assert seed_weighted_df(1e-3, 1e-9, 39, 2) == pytest.approx(39, rel=1e-3)  # the scene part alone: S - 1
    for k in (2, 3, 5):
        for ratio in (0.01, 0.3, 1.0, 3.0, 100.0):
            d = seed_weighted_df(1e-4, 1e-4 * ratio, 39, k)
            assert k - 1 - 1e-9 <= d <= 39 + k - 1 + 1e-9  # between the smaller part and the sum


def _claim_row(p: float, delta: float = 0.02, verdict: str = "better") -> dict:
    return {"bandwidth_khz": 200.0, "delta": delta, "lo": delta - 0.01, "hi": delta + 0.01, "p": p,
            "verdict": verdict, "kind": "trained", "seed_variance": p is not None}


def _evaluation(rows: dict[tuple[str, str], dict]) -> dict:
    methods: dict = {}
    for (m, vs), row in rows.items():
        methods.setdefault(m, {}).setdefault("ap70", {})[vs] = [row]
    return {"paired": {"methods": methods}}


@pytest.mark.slow
def test_the_claims_family_is_the_declared_list_whatever_was_run():
    """One claim measured with p = 0.001: Holm over the declared family (80) gives 0.08, a tie, however few claims
    were measured; a further evaluation adds measurements but never changes the family's size; a claim on one seed
    of a trained method is untested and enters with p = 1."""
    from schedcp_cli.study.claims import claims_table, declared_claims

    n = len(declared_claims())
    one = claims_table({200.0: _evaluation({("schedcp", "nearest"): _claim_row(0.001)})})
    row = next(c for c in one["claims"] if c["id"] == "fig7/schedcp>nearest/200kHz/ap70")
    assert one["declared"] == n and one["measured"] == 1 and len(one["family_ids"]) == n
    assert row["p_adjusted"] == pytest.approx(min(1.0, 0.001 * n), rel=1e-3) and row["outcome"] == "tie"
    assert one["tally"]["not measured"] == n - 1 and sum(one["tally"].values()) == n
    fig10 = {**_claim_row(0.3), "bandwidth_khz": 300.0}
    more = claims_table({200.0: _evaluation({("schedcp", "nearest"): _claim_row(0.001)}),
                         50.0: _evaluation({("schedcp_wl", "nearest"): fig10})})
    row2 = next(c for c in more["claims"] if c["id"] == "fig7/schedcp>nearest/200kHz/ap70")
    assert more["measured"] == 2 and more["declared"] == n and row2["p_adjusted"] == row["p_adjusted"]
    tiny = claims_table({200.0: _evaluation({("schedcp", "nearest"): _claim_row(1e-6),
                                             ("schedcp", "max_rate"): _claim_row(None, verdict="untested")})})
    held = next(c for c in tiny["claims"] if c["id"] == "fig7/schedcp>nearest/200kHz/ap70")
    untested = next(c for c in tiny["claims"] if c["id"] == "fig7/schedcp>max_rate/200kHz/ap70")
    assert held["outcome"] == "holds" and held["p_adjusted"] == pytest.approx(1e-6 * n, rel=1e-3)
    assert untested["measured"] and not untested["tested"] and untested["outcome"] == "untested (1 seed)"
    assert untested["p_adjusted"] == 1.0 and tiny["tally"]["untested (1 seed)"] == 1


def test_the_schedcp_plus_family_is_adjusted_on_its_own_and_no_worse_fails_only_when_worse():
    """The SchedCP+ family (8 claims: better than the best heuristic at 25 / 50 / 100 kHz, no worse at 200-600 kHz)
    is Holm-adjusted apart from the paper's 80; a tie holds a "no worse" claim, a significant loss reverses it."""
    from schedcp_cli.study.claims import claims_table, declared_claims, declared_plus_claims

    plus = declared_plus_claims()
    assert len(plus) == 8 and not {c.id for c in plus} & {c.id for c in declared_claims()}
    rows = {25.0: _claim_row(0.001), 50.0: _claim_row(0.2), 200.0: _claim_row(0.4, delta=-0.003, verdict="tie"),
            300.0: _claim_row(1e-5, delta=-0.03, verdict="worse")}
    ev = {"paired": {"methods": {"schedcp_plus": {"ap70": {"best_heuristic": [
        {**r, "bandwidth_khz": bw} for bw, r in rows.items()]}}}}}
    t = claims_table({200.0: ev})
    fam = t["schedcp_plus"]
    assert t["declared"] == len(declared_claims()) and t["measured"] == 0  # the paper's family is untouched
    by_id = {c["id"]: c for c in fam["claims"]}
    assert fam["declared"] == 8 and fam["measured"] == 4
    better25 = by_id["plus/schedcp_plus>best_heuristic/25kHz/ap70"]
    # Holm: the second smallest of 8 p-values (1e-5 is first) times 7
    assert better25["p_adjusted"] == pytest.approx(0.007, rel=1e-3) and better25["outcome"] == "holds"
    assert by_id["plus/schedcp_plus>best_heuristic/50kHz/ap70"]["outcome"] == "tie"
    assert by_id["plus/schedcp_plus>=best_heuristic/200kHz/ap70"]["outcome"] == "holds"  # a tie is no worse
    assert by_id["plus/schedcp_plus>=best_heuristic/300kHz/ap70"]["outcome"] == "reversed"
    assert by_id["plus/schedcp_plus>=best_heuristic/600kHz/ap70"]["outcome"] == "not measured"


def test_the_report_shows_the_schedcp_plus_family_with_its_own_adjustment():
    from schedcp_cli.study.claims import claims_table
    from schedcp_cli.study.report import Report, _plus_family_section

    ev = {"paired": {"methods": {"schedcp_plus": {"ap70": {"best_heuristic": [
        {**_claim_row(0.001), "bandwidth_khz": 25.0}]}}}}}
    r = Report([])
    _plus_family_section(r, claims_table({200.0: ev})["schedcp_plus"])
    text = " ".join(str(b) for b in r.blocks)
    assert "8 claims, 1 measured" in text and "holds 1" in text
    assert "SchedCP+ beats the best heuristic at 25 kHz (AP@0.7)" in text and "0.008" in text  # 0.001 x 8
    empty = Report([])
    _plus_family_section(empty, claims_table({})["schedcp_plus"])
    assert empty.blocks == []  # nothing measured: no section
