"""The label-free reference (``teacher``): the label-aware reference's search with full collaboration's detections in
place of the labels, evaluated beside the schedulers with its share of the label-aware reference's headroom."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app

runner = CliRunner()


@pytest.fixture
def features(tiny_pipeline):
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.features import FeaturesCache

    f = FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features())
    yield f
    f.close()


def test_teacher_tables_are_the_labelled_ones_with_full_collaborations_detections_as_labels(features, monkeypatch):
    from schedcp_cli.perception.anchors import assign_targets
    from schedcp_cli.perception.config import detector_config_from_dict
    from schedcp_cli.perception.decode import decode_detections
    from schedcp_cli.scheduling.data import teacher_box_tables, vehicle_box_tables

    rows = np.arange(min(6, len(features.index)))
    labelled = vehicle_box_tables(features, rows)
    s = 1 << features.num_collaborators
    # the tiny preset's briefly trained detector is unsure: a threshold below its top full-collaboration scores
    # gives it vehicles to find
    top = max(float(np.asarray(features.tables(int(r), ("cls",))["cls"]).reshape(s, -1)[s - 1].max()) for r in rows)
    low = 1.0 / (1.0 + np.exp(-(top - 1.0)))
    monkeypatch.setattr(features, "detector_config", {**features.detector_config, "score_threshold": low})
    cfg = detector_config_from_dict(features.detector_config)

    def detections(r):
        t = features.tables(r, ("cls", "reg", "dir"))
        return decode_detections(*(np.asarray(t[k], np.float32).reshape(s, -1)[s - 1] for k in ("cls", "reg", "dir")),
                                 features.anchors, cfg).boxes

    def no_labels(*_):
        raise AssertionError("the label-free reference read a label")

    with monkeypatch.context() as m:  # the teacher reads no label
        m.setattr(features, "targets", no_labels)
        m.setattr(features, "gt", no_labels)
        teacher = teacher_box_tables(features, rows)
    with monkeypatch.context() as m:  # the labelled tables of "labels" that are full collaboration's detections
        m.setattr(features, "targets", lambda r: assign_targets(features.anchors, detections(r), None, cfg))
        m.setattr(features, "gt", lambda r: (detections(r), np.zeros(len(detections(r)), bool)))
        as_labels = vehicle_box_tables(features, rows)
    for a, b in zip(teacher, as_labels, strict=True):
        assert np.array_equal(a, b)
    assert (teacher[0] >= 0).any()  # the detector finds vehicles, and they are not exactly the labelled ones' cells
    assert not np.array_equal(teacher[0], labelled[0])


def test_eval_with_both_references_reports_the_label_free_share(tiny_pipeline):
    r = runner.invoke(app, ["eval", "--bandwidth", "50,300kHz", "--seeds", "2", "--methods",
                            "round_robin,greedy,max_rate,teacher,oracle", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert {"teacher", "oracle"} <= set(s["methods"])
    t = s["teacher"]
    assert [row["bandwidth_khz"] for row in t["headroom"]["ap70"]] == [50.0, 300.0]
    for k in ("ap50", "ap70"):
        ms = s["methods"]
        for b, row in enumerate(t["share_of_headroom"][k]):
            best = row["best_heuristic"]
            assert best in ("round_robin", "greedy", "max_rate")
            assert ms[best][k][b] == max(ms[h][k][b] for h in ("round_robin", "greedy", "max_rate"))
            gap = ms["oracle"][k][b] - ms[best][k][b]
            if row["share"] is not None:  # the share of the means (rounded in eval.json)
                assert row["share"] == pytest.approx((ms["teacher"][k][b] - ms[best][k][b]) / gap, abs=1e-4)
            else:
                assert gap <= 1e-6
            d = row["oracle_minus_teacher"]
            assert d["delta"] == pytest.approx(ms["oracle"][k][b] - ms["teacher"][k][b], abs=2e-6)
            assert d["lo"] <= d["delta"] <= d["hi"]


def test_the_label_free_reference_alone_needs_no_label_aware_one(tiny_pipeline):
    from schedcp_cli.study.evaluate import EvalConfig, evaluate_methods

    s = evaluate_methods(EvalConfig(dataset="synthetic-tiny", bandwidths_khz=[50.0], seeds=1,
                                    methods=["greedy", "teacher"]), tiny_pipeline).summary
    assert "teacher" in s["methods"] and "oracle" not in s and s["teacher"]["share_of_headroom"] == {}


def test_case_study_refuses_the_references(tiny_pipeline):
    r = runner.invoke(app, ["case-study", "--methods", "teacher", "--dataset", "synthetic-tiny", "--cache",
                            str(tiny_pipeline)])
    one_line_error(r, "--methods teacher", "`schedcp eval` only")
