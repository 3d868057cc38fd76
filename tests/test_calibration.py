"""The error rates of the paired verdicts, measured by simulation (schedcp_cli.study.calibration).

Simulated test sets (3 frames a scene, 3 vehicles a frame unless a scenario says otherwise) go through the same
replicates and intervals as ``schedcp eval``. Under no true difference a verdict other than "tie" is false: at the
95 % level the project's rule must give 3-7 % over 1,000 sets (a true 5 % lies outside with probability below
0.5 %) for fixed and trained pairs at 2, 3 and 5 seeds, 5, 10 and 40 scenes and unequal scene sizes. Two scenarios
show that the simulation can tell a wrong rule: where scenes dominate, a t-test over the per-seed differences that
ignores scenes is far outside; where two seeds of a widely spread agent meet, the plain Welch-Satterthwaite rule
and the bootstrap over seeds and scenes together are. Under a known difference the share of "better" is the power,
and "worse" must not occur; a group comparison must have power too (a rule that never rejects fails).
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from schedcp_cli.study.calibration import SimulatedMethod, SimulatedTestSet, calibration_rates

SMALL = SimulatedTestSet(frames_per_scene=3, gt_per_frame=3, false_positives=0.5)
AGENT = SimulatedMethod(seed_sd=0.02)  # training seeds spread AP by about 0.02, as the study's agents do
SETS = 1000


def _null(trained: bool, seeds: int, scenes: int, **kw) -> dict:
    cfg = replace(SMALL, seeds=seeds, scenes=scenes, methods=(AGENT, AGENT) if trained else SMALL.methods, **kw)
    return calibration_rates(cfg, SETS, trained=trained, replicates=200, seed=100 * seeds + scenes)


@pytest.mark.slow
@pytest.mark.parametrize("seeds,scenes", [(2, 40), (3, 10), (5, 5), (5, 40)])
def test_fixed_pairs_false_verdicts_are_nominal(seeds, scenes):
    r = _null(False, seeds, scenes)
    assert 0.03 <= r["false_or_power"] <= 0.07, r
    assert abs(r["rates"]["better"] - r["rates"]["worse"]) < 0.03, r  # neither direction favoured


@pytest.mark.slow
@pytest.mark.parametrize("seeds,scenes", [(2, 5), (2, 40), (3, 10), (5, 10), (5, 40)])
def test_trained_pairs_false_verdicts_are_nominal(seeds, scenes):
    """Two seeds with few scenes are conservative (the seed variance's one degree of freedom; docs/scheduling.md
    gives 2.5-3.2 %): never liberal there, and at least 2 %."""
    r = _null(True, seeds, scenes)
    low = 0.02 if seeds == 2 and scenes <= 10 else 0.03
    assert low <= r["false_or_power"] <= 0.07, r
    assert abs(r["rates"]["better"] - r["rates"]["worse"]) < 0.03, r


@pytest.mark.parametrize("trained", [False, True], ids=["fixed", "trained"])
def test_unequal_scene_sizes_false_verdicts_are_nominal(trained):
    """Scenes of 1 to 30 frames (drawn per set), 10 of them, 3 seeds."""
    r = _null(trained, 3, 10, scene_frames=(1, 30))
    assert 0.03 <= r["false_or_power"] <= 0.07, r


def test_one_seed_of_a_trained_method_is_never_a_verdict():
    """One training run says nothing of training variation: every comparison is "untested", none better or worse,
    even where the methods differ."""
    cfg = replace(SMALL, seeds=1, scenes=20, methods=(SimulatedMethod(0.1, 0.02), AGENT))
    r = calibration_rates(cfg, 100, trained=True, replicates=200, seed=7)
    assert r["rates"]["untested"] == 1.0 and r["false_or_power"] == 0.0, r


@pytest.mark.slow
def test_where_scenes_dominate_the_per_seed_t_test_fails_and_the_project_rule_does_not():
    """Each method's own strength varies by scene (spread 0.1, 5 frames a scene), the same in every seed: the K
    per-seed differences share it, so their spread misses it."""
    cfg = replace(SMALL, seeds=5, scenes=20, frames_per_scene=5, method_scene_sd=0.1, response_sd=0.1)
    r = calibration_rates(cfg, SETS, trained=False, replicates=200, seed=21, rules=("project", "naive_seed_t"))
    assert 0.03 <= r["by_rule"]["project"]["false_or_power"] <= 0.07, r
    assert r["by_rule"]["naive_seed_t"]["false_or_power"] > 0.15, r


@pytest.mark.slow
def test_two_seeds_of_a_spread_agent_fail_the_plain_df_and_the_joint_bootstrap_not_the_project_rule():
    """Two seeds of agents whose training spreads AP by about 0.05, scenes that matter too: the plain
    Welch-Satterthwaite df (the rule before) and the bootstrap over seeds and scenes together (the first rule)
    are liberal; the seed-weighted df is not."""
    wide = SimulatedMethod(seed_sd=0.05)
    cfg = replace(SMALL, seeds=2, scenes=40, frames_per_scene=5, method_scene_sd=0.1, methods=(wide, wide))
    r = calibration_rates(cfg, SETS, trained=True, replicates=200, seed=22,
                          rules=("project", "previous", "double_bootstrap"))
    assert 0.03 <= r["by_rule"]["project"]["false_or_power"] <= 0.07, r
    assert r["by_rule"]["previous"]["false_or_power"] > 0.09, r
    assert r["by_rule"]["double_bootstrap"]["false_or_power"] > 0.09, r


@pytest.mark.parametrize("trained,shift", [(False, 0.05), (True, 0.08)], ids=["fixed", "trained"])
def test_a_known_difference_is_found_in_its_direction(trained, shift):
    """A shift of the detection probability (about +0.04 / +0.06 AP); the trained method's five seeds carry their
    own spread, so it needs the larger one for the same power."""
    a = SimulatedMethod(shift, 0.02 if trained else 0.0)
    b = AGENT if trained else SimulatedMethod()
    r = calibration_rates(replace(SMALL, methods=(a, b)), 300, trained=trained, replicates=200, seed=12)
    assert r["mean_delta"] > 0.03, r
    assert r["rates"]["better"] > 0.5 and r["rates"]["worse"] == 0.0, r


@pytest.mark.slow
def test_against_the_best_of_identical_methods_one_seed():
    """Four identical methods, one seed: "better" or "worse" than the best of the other three is false; choosing the
    best by its test mean must not inflate it (the member-wise rule with its Bonferroni upper bound)."""
    cfg = replace(SMALL, seeds=1, methods=(SimulatedMethod(),) * 4)
    r = calibration_rates(cfg, 400, trained=False, replicates=200, seed=13, group=True)
    assert r["false_or_power"] <= 0.05, r


def test_against_a_group_a_known_lead_is_found():
    """The group rule must reject too: a method ahead of three identical others by about 0.11 AP (one seed) is
    "better than the best of them" in most sets, never "worse" (a rule that never rejects fails here)."""
    cfg = replace(SMALL, seeds=1, methods=(SimulatedMethod(0.14),) + (SimulatedMethod(),) * 3)
    r = calibration_rates(cfg, 200, trained=False, replicates=200, seed=14, group=True)
    assert r["mean_delta"] > 0.08 and r["rates"]["better"] > 0.8 and r["rates"]["worse"] == 0.0, r


@pytest.mark.parametrize("seeds", [2, 3, 5])
def test_the_df_rule_is_never_liberal_for_any_mix_of_scene_and_seed_variance(seeds):
    """The normal model of the two variance parts (the scene part with S - 1 df, the seed part with K - 1), every
    share of the seed part from 0 to 1: the seed-weighted df stays within 2-7 %; the plain Welch-Satterthwaite df,
    the rule before, reaches 10 % and more at two seeds where the seed part dominates."""
    from schedcp_cli.study.calibration import df_rule_rates

    for scenes in (5, 40):
        r = df_rule_rates(seeds, scenes, draws=100_000, seed=31)
        assert all(0.02 <= v <= 0.07 for v in r["seed_weighted"]), (scenes, r)
        if seeds == 2:
            assert max(r["plain"]) > 0.09, (scenes, r)
