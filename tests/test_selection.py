"""The selection split's measured power (study/selection.py): its error rates on a simulated world whose truth is
known, the t-approximation beside it, and ``schedcp selection-size`` on the tiny pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.study.selection import drawn_split, normal_power, resampled_power, scenes_for_power
from schedcp_cli.study.significance import compare_methods


def simulated_pair(rng: np.random.Generator, scenes: int, frames_per_scene: int, shift: float, gt: int = 4):
    """Per-frame matches of two methods on the same frames: a shared scene and frame difficulty, each method's own
    strength per scene (what makes a difference vary by scene) and per frame; method A's detection probability is
    ``shift`` higher. Returns (a, b, scene of each frame)."""
    scene_of_frame = np.repeat(np.arange(scenes), frames_per_scene)
    f = len(scene_of_frame)
    shared = rng.normal(0, 0.1, scenes)[scene_of_frame] + rng.normal(0, 0.05, f)
    out = []
    for m in (shift, 0.0):
        p = np.clip(0.7 + m + shared + rng.normal(0, 0.04, scenes)[scene_of_frame] + rng.normal(0, 0.05, f),
                    0.02, 0.98)
        frames = []
        for i in range(f):
            found = int((rng.random(gt) < p[i]).sum())
            n_fp = int(rng.poisson(1.0))
            scores = np.concatenate([rng.uniform(0.3, 1.0, found), rng.uniform(0.05, 0.8, n_fp)])
            frames.append((scores, np.r_[np.ones(found, bool), np.zeros(n_fp, bool)], gt))
        out.append(frames)
    return out[0], out[1], scene_of_frame


def test_drawn_split_counts_a_scene_drawn_twice_as_two_clusters():
    scene_of_frame = np.array([7, 7, 9, 9, 9, 4])
    idx, labels = drawn_split(scene_of_frame, 50, np.random.default_rng(0))
    assert labels.max() == 49 and len(np.unique(labels)) == 50
    for lab in range(50):  # each drawn cluster is one whole scene of the pool
        assert len(set(scene_of_frame[idx[labels == lab]])) == 1
        assert (labels == lab).sum() == (scene_of_frame == scene_of_frame[idx[labels == lab]][0]).sum()


@pytest.mark.slow
def test_measured_power_matches_the_power_of_fresh_splits():
    """The truth: fresh splits of 20 scenes from a world where A is better (its AP difference known from those
    splits); the share whose fixed-pair interval lies above zero is the power. The measurement: one pool of 40
    scenes per try, no true difference in its generator, shifted by that difference. The measured power agrees with
    the truth on average, and its false verdicts under no difference stay near the 5 % level."""
    rng = np.random.default_rng(11)
    scenes, shift = 20, 0.08
    fresh = []
    for i in range(120):
        a, b, sof = simulated_pair(rng, scenes, 5, shift)
        r = compare_methods([a], [b], sof, replicates=200, seed=i)
        fresh.append((r["delta"], r["lo"] > 0))
    true_delta, true_power = np.mean([d for d, _ in fresh]), np.mean([w for _, w in fresh])
    assert 0.3 < true_power < 0.9  # a regime where an error in the measurement would show
    measured, false = [], []
    for k in range(4):
        a, b, sof = simulated_pair(rng, 40, 5, 0.0)
        r = resampled_power(a, b, sof, delta=float(true_delta), scenes=scenes, draws=120, replicates=200, seed=k)
        measured.append(r["power"])
        false.append(r["false_verdicts"])
    assert abs(np.mean(measured) - true_power) < 0.15, (measured, true_power)
    assert np.mean(false) < 0.1, false
    # and with no difference to find, "power" is the rate of false "better" verdicts: small
    a, b, sof = simulated_pair(rng, 40, 5, 0.0)
    assert resampled_power(a, b, sof, delta=0.0, scenes=scenes, draws=120, replicates=200)["power"] < 0.08


def test_normal_power_and_the_scenes_it_needs():
    assert normal_power(0.01, 0.0, 40) == pytest.approx(0.025, abs=0.002)  # one tail of the 95 % interval
    assert normal_power(0.01, 0.03, 40) > 0.99
    assert normal_power(0.01, 0.01, 40) == pytest.approx(0.5, abs=0.03)  # delta at the half-width: about half
    need = scenes_for_power(0.01, 40, 0.005)
    assert normal_power(0.01 * np.sqrt(40 / need), 0.005, need) >= 0.8
    assert normal_power(0.01 * np.sqrt(40 / (need - 1)), 0.005, need - 1) < 0.8
    # the half-width must shrink to about 0.005 x 1.96 / (1.96 + 0.84) = 0.0035: (0.01 / 0.0035)^2 = 8.2x the scenes
    assert 300 < need < 360


def test_selection_size_cli_on_the_tiny_pipeline(tiny_pipeline):
    """Two heuristics on the tiny world's one selection scene: the command runs, writes its JSON and prints it."""
    r = CliRunner().invoke(app, ["selection-size", "--dataset", "synthetic-tiny", "--pair", "greedy:random",
                                 "--bandwidth", "100kHz", "--scenes", "2,4", "--draws", "10", "--replicates", "50",
                                 "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    out = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "selection_size.json").read_text())
    assert out["split"] == "select" and out["split_frames"] == 3 and out["split_scenes"] == 1
    (c,) = out["comparisons"]
    assert (c["a"], c["b"], c["bandwidth_khz"]) == ("greedy", "random", 100.0)
    assert [s["scenes"] for s in c["by_size"]] == [2, 4]
    assert all(0.0 <= s["power"] <= 1.0 and s["draws"] == 10 for s in c["by_size"])
    assert "needed" in r.output


@pytest.mark.parametrize("args, message", [
    (["--pair", "greedy"], "--pair 'greedy'"),
    (["--pair", "greedy:greedy"], "--pair 'greedy:greedy'"),
    ([], "--pair: give at least one pair"),
    (["--pair", "greedy:random", "--scenes", "1"], "--scenes"),
    (["--pair", "greedy:random", "--split", "holdout"], "--split = 'holdout'"),
    (["--pair", "greedy:random", "--delta", "0"], "--delta"),
])
def test_selection_size_bad_options_are_one_line_errors(tiny_pipeline, args, message):
    r = CliRunner().invoke(app, ["selection-size", "--dataset", "synthetic-tiny", *args, "--cache", str(tiny_pipeline)])
    one_line_error(r, message)
