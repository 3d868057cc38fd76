"""The error rates of the paired verdicts, measured by simulation (schedcp_cli.study.calibration).

Simulated test sets of 40 scenes (3 frames each, 3 vehicles per frame) and 5 seeds go through the same replicates and
intervals as ``schedcp eval``. Under no true difference, a verdict other than "tie" is false: at the 95 % level the
rate must lie within 3-7 % for a method fixed given the channel draw and for a trained one (with an agent-like spread
over training seeds). 1,000 sets per rate: a true 5 % lies outside 3-7 % with probability below 0.5 %; the interval
this project had before (scenes and seeds resampled together) gave 0.5 % on heuristics and 9.3 % on trained methods,
both outside. Under a known difference the share of "better" is the power, and "worse" must not occur.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from schedcp_cli.study.calibration import SimulatedMethod, SimulatedTestSet, calibration_rates

SMALL = SimulatedTestSet(frames_per_scene=3, gt_per_frame=3, false_positives=0.5)
AGENT = SimulatedMethod(seed_sd=0.02)  # training seeds spread AP by about 0.02, as the study's agents do


@pytest.mark.parametrize("trained", [False, True], ids=["fixed", "trained"])
def test_false_verdicts_under_no_difference_are_nominal(trained):
    cfg = replace(SMALL, methods=(AGENT, AGENT)) if trained else SMALL
    r = calibration_rates(cfg, 1000, trained=trained, replicates=200, seed=11)
    assert 0.03 <= r["false_or_power"] <= 0.07, r
    # and split evenly between the two directions (neither side is favoured)
    assert abs(r["rates"]["better"] - r["rates"]["worse"]) < 0.03, r


@pytest.mark.parametrize("trained,shift", [(False, 0.05), (True, 0.08)], ids=["fixed", "trained"])
def test_a_known_difference_is_found_in_its_direction(trained, shift):
    """A shift of the detection probability (about +0.04 / +0.06 AP); the trained method's five seeds carry their
    own spread, so it needs the larger one for the same power."""
    a = SimulatedMethod(shift, 0.02 if trained else 0.0)
    b = AGENT if trained else SimulatedMethod()
    r = calibration_rates(replace(SMALL, methods=(a, b)), 300, trained=trained, replicates=200, seed=12)
    assert r["mean_delta"] > 0.03, r
    assert r["rates"]["better"] > 0.5 and r["rates"]["worse"] == 0.0, r


def test_against_the_best_of_identical_methods_one_seed():
    """Four identical methods, one seed: "better" or "worse" than the best of the other three is false; choosing the
    best by its test mean must not inflate it (the member-wise rule with its Bonferroni upper bound)."""
    cfg = replace(SMALL, seeds=1, methods=(SimulatedMethod(),) * 4)
    r = calibration_rates(cfg, 400, trained=False, replicates=200, seed=13, group=True)
    assert r["false_or_power"] <= 0.05, r
