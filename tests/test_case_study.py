"""`schedcp case-study` on the tiny pipeline: the occlusion scene through the real reader, paired channel draws,
per-slot series that are consistent with the decisions, and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.study.case_study import CaseStudyConfig, hidden_vehicles, replay_case_study, schedule_reading


@pytest.fixture(scope="module")
def case_root(tiny_pipeline_pristine, tmp_path_factory):
    """This module's copy of the tiny pipeline, where `case-study` runs once (``case_result``)."""
    from _helpers import copy_pipeline

    return copy_pipeline(tiny_pipeline_pristine, tmp_path_factory.mktemp("case") / "cache")


@pytest.fixture(scope="module")
def case_result(case_root):
    r = CliRunner().invoke(app, ["case-study", "--dataset", "synthetic-tiny", "--cache", str(case_root)])
    assert r.exit_code == 0, r.output
    path = case_root / "synthetic-tiny" / "results" / "case_study.json"
    return json.loads(path.read_text()), r.output


def test_case_study_outputs(case_result, case_root):
    s, output = case_result
    assert s["config"]["slots"] == 40 and s["config"]["bandwidth_khz"] == 200.0  # Table V
    assert s["agents"] == ["ego", "CAV1", "CAV2", "CAV3", "RSU"]
    assert np.asarray(s["rates_mbps"]).shape == (40, 4)
    # the six vehicles of the hand-built scene are the ones hidden from the ego (none of the agents' own boxes)
    assert sorted(h["name"] for h in s["hidden"]) == [f"hidden {k}" for k in range(1, 7)]
    assert all(h["points_by_agent"]["ego"] < 5 for h in s["hidden"])
    for m in ("nearest", "round_robin", "max_rate", "greedy", "no_collab", "full_collab"):
        assert m in s["methods"]
    figs = case_root / "synthetic-tiny" / "figures"
    for name in ("case_study_scene.png", "case_study_slots.png", "case_study_detections.png"):
        assert (figs / name).stat().st_size > 10_000
    assert "█" in output  # the terminal grid marks the scheduled collaborator


def test_decisions_match_the_recorded_channel(case_result):
    s, _ = case_result
    csi = np.asarray(s["csi_rates_mbps"])
    mr = s["methods"]["max_rate"]
    assert mr["actions"] == csi.argmax(1).tolist()  # Max Rate picks the best link at each slot's CSI sample
    rr = s["methods"]["round_robin"]["actions"]
    assert rr[:8] == [0, 1, 2, 3, 0, 1, 2, 3]
    # every method starts from the same remaining confidence; cells arrive only from scheduled collaborators
    starts = [e["remaining_confidence"][0] for e in s["methods"].values() if "actions" in e]
    assert all(np.allclose(x, starts[0]) for x in starts)
    for m, e in s["methods"].items():
        if "actions" not in e:
            continue
        assert np.asarray(e["remaining_confidence"]).shape == (41, 4)
        for j, name in enumerate(s["agents"][1:]):
            if j not in e["actions"]:
                assert e["cells_received"][name] == 0, (m, name)
    assert s["methods"]["full_collab"]["cells_received"]["CAV1"] >= s["methods"]["nearest"]["cells_received"]["CAV1"]


def test_rerun_reuses_the_scanned_scene(case_result, case_root):
    cdir = case_root / "synthetic-tiny" / "case_study"
    feats = sorted(cdir.glob("features-*.h5"))
    assert len(feats) == 1
    before = (feats[0].stat().st_mtime_ns, (cdir / "frames.h5").stat().st_mtime_ns)
    res = replay_case_study(CaseStudyConfig(dataset="synthetic-tiny", methods=["round_robin"]), case_root)
    assert list(res.summary["methods"]) == ["round_robin", "no_collab", "full_collab"]
    assert (feats[0].stat().st_mtime_ns, (cdir / "frames.h5").stat().st_mtime_ns) == before


def test_replay_of_a_dataset_frame(tiny_pipeline):
    res = replay_case_study(CaseStudyConfig(dataset="synthetic-tiny", frame=0, methods=["nearest", "max_rate"]),
                         tiny_pipeline)
    assert res.summary["frame"] == 0 and "frame 0 of synthetic-tiny" in res.summary["source"]
    assert len(res.summary["methods"]["nearest"]["actions"]) == 40


def test_hidden_vehicles_and_reading():
    nump = np.array([[0, 30, 0], [50, 10, 0], [2, 0, 8], [0, 0, 3], [0, 40, 0]])
    owner = np.array([-1, -1, -1, -1, 2])  # the last box is a collaborator's own vehicle
    assert hidden_vehicles(nump, np.zeros(5, bool), owner, 5).tolist() == [0, 2]
    rates = np.array([[1.0, 5.0], [1.0, 5.0], [1.0, 5.0]])
    remaining = np.array([[10.0, 1.0], [0.5, 1.0], [0.5, 0.0], [0.5, 0.0]])
    r = schedule_reading(np.array([0, 1, 1]), rates, remaining, np.array([True, True]))
    assert r["agrees_with_max_rate"] == pytest.approx(2 / 3, abs=1e-4)
    assert r["high_semantics_slots"] == 2  # totals 11, 1.5 >= 1.1; then 0.5 < 1.1
    assert r["agrees_with_richest_while_high"] == 1.0  # slot 0: CAV with 10; slot 1: 1.0 > 0.5
    assert r["agrees_with_max_rate_while_low"] == 1.0


@pytest.mark.parametrize("args,needle", [
    (["--frame", "9999"], "--frame 9999"),
    (["--bandwidth", "5kHz"], "bandwidth"),
    (["--keyframe", "7"], "--keyframe = 7: must be <= 2"),
    (["--bandwidth", "200,300kHz"], "one bandwidth"),
    (["--methods", "schedcp_wl"], "schedcp_wl"),
    (["--methods", "oracle"], "--methods oracle: the label-aware reference"),
    (["--methods", "greedy,teacher"], "--methods teacher: the label-free reference"),
])
def test_bad_input(tiny_pipeline, args, needle):
    r = CliRunner().invoke(app, ["case-study", "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline), *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output


def test_decision_phases_rank_links_and_semantics():
    from schedcp_cli.study.case_study import decision_phases

    rates = np.array([[5.0, 1.0, 3.0]] * 4)
    remaining = np.array([[1.0, 9.0, 4.0], [1.0, 9.0, 4.0], [0.5, 8.0, 4.0], [0.5, 2.0, 4.0], [0.5, 2.0, 4.0]])
    ph = decision_phases(np.array([0, 0, 1, 2]), rates, remaining, np.ones(3, bool), ["A", "B", "C"])
    assert ph == [
        {"from_slot": 1, "to_slot": 2, "collaborator": "A", "rate_rank": 1, "remaining_rank": 3},
        {"from_slot": 3, "to_slot": 3, "collaborator": "B", "rate_rank": 3, "remaining_rank": 1},
        {"from_slot": 4, "to_slot": 4, "collaborator": "C", "rate_rank": 2, "remaining_rank": 1},
    ]
