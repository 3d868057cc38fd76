"""`schedcp eval` on the tiny pipeline, through Typer's CliRunner: its records, figures and paired comparisons,
its options and one-line errors, plug-in methods, and workers that give what one process gives."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app

runner = CliRunner()


def test_eval_writes_json_csv_and_figures(tiny_pipeline):
    r = runner.invoke(app, ["eval", "--bandwidth", "200,600kHz", "--seeds", "2", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    ddir = tiny_pipeline / "synthetic-tiny"
    s = json.loads((ddir / "results" / "eval.json").read_text())
    assert s["bandwidths_khz"] == [200.0, 600.0] and s["interval_ms"] == 200 and s["seeds"] == 2
    assert s["frames"] == 3
    for m in ("nearest", "round_robin", "max_rate", "random", "proportional_fair", "greedy", "no_collab",
              "full_collab"):
        entry = s["methods"][m]
        for k in ("ap50", "ap70", "rate_mbps", "loss_det", "loss_cls", "utility", "objects_detected"):
            assert len(entry[k]) == 2
    # object cells above the threshold: a count per frame (the tiny detector may find none)
    assert all(v is not None and v >= 0 for e in s["methods"].values() for v in e["objects_detected"])
    # the bounds do not depend on the bandwidth; every scheduler sees a real rate
    assert s["methods"]["no_collab"]["ap50"][0] == s["methods"]["no_collab"]["ap50"][1]
    assert all(v > 0 for v in s["methods"]["max_rate"]["rate_mbps"])
    # Max Rate picks the best link at every slot's start: its average rate is the highest of the schedulers
    assert s["methods"]["max_rate"]["rate_mbps"][0] >= s["methods"]["round_robin"]["rate_mbps"][0]
    assert (ddir / "results" / "eval.csv").read_text().startswith("method,bandwidth_khz,metric")
    for fig in ("ap_vs_bandwidth.png", "rate_vs_bandwidth.png", "losses_vs_bandwidth.png",
                "utility_vs_bandwidth.png"):
        assert (ddir / "figures" / fig).stat().st_size > 1000
    # paired comparisons: every method at every bandwidth against the best paper baseline and the best heuristic
    p = s["paired"]
    assert p["references"]["best_paper_baseline"] == ["nearest", "round_robin", "max_rate"]
    assert p["bootstrap"]["resamples"] == ["scenes"] and p["bootstrap"]["seeds"] == 2
    assert p["kinds"]["greedy"] == "fixed" and p["kinds"]["random"] == "fixed"
    for m in ("greedy", "full_collab", "no_collab"):
        for metric in ("ap50", "ap70"):
            for ref in ("best_paper_baseline", "best_heuristic", "nearest", "greedy"):
                if ref == m:
                    assert ref not in p["methods"][m][metric]  # no method against itself
                    continue
                rows = p["methods"][m][metric][ref]
                assert [r["bandwidth_khz"] for r in rows] == [200.0, 600.0]
                for b, r in enumerate(rows):
                    members = [x for x in p["references"].get(ref, [ref]) if x != m]
                    best = max(members, key=lambda x: np.mean(s["methods"][x][metric][b]))
                    assert r["vs"] == best and r["role"] == "exploratory"
                    assert r["lo"] <= r["delta"] <= r["hi"]
                    if r["kind"] == "trained" and s["seeds"] == 1:
                        assert r["verdict"] == "untested" and r["p"] is None  # one training run: no verdict
                    else:
                        assert r["verdict"] in ("better", "tie", "worse")
                        assert (r["verdict"] == "tie") == (r["lo"] <= 0 <= r["hi"])
        assert len(s["methods"][m]["ap50_interval"]) == 2
    # greedy is in the heuristic group: it is compared with the others only
    assert "greedy" not in p["methods"]["greedy"]["ap50"]["best_heuristic"][0]["members"]
    # the claims table: written beside eval.json, every declared claim listed, none measured without agents
    claims = json.loads((ddir / "results" / "claims.json").read_text())
    assert claims["declared"] == len(claims["claims"]) > 50 and claims["measured"] == 0
    assert all(c["outcome"] == "not measured" for c in claims["claims"])


def test_eval_interval_option(tiny_pipeline):
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--interval", "50ms", "--methods", "max_rate",
                            "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval_50ms.json").read_text())
    assert s["interval_ms"] == 50


def test_eval_on_validation_frames_leaves_the_test_results_alone(tiny_pipeline):
    res = tiny_pipeline / "synthetic-tiny" / "results"
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--interval", "50ms", "--methods", "max_rate",
                            "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    before = (res / "eval_50ms.json").read_bytes()
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--interval", "50ms", "--methods", "max_rate,nearest",
                            "--split", "val", "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    val = json.loads((res / "eval_val_50ms.json").read_text())
    assert val["split"] == "val" and "nearest" in val["methods"]
    assert (res / "eval_50ms.json").read_bytes() == before
    assert (tiny_pipeline / "synthetic-tiny" / "figures" / "ap_vs_bandwidth_val_50ms.png").exists()


@pytest.mark.parametrize("args,needles", [
    (["--bandwidth", "600-200kHz"], ["reversed"]),
    (["--bandwidth", "abcHz"], ["--bandwidth"]),
    (["--bandwidth", "0kHz"], ["positive"]),
    (["--methods", "fastest"], ["unknown method 'fastest'"]),
    (["--methods", "schedcp_wl"], ["schedcp train --reward label"]),
    (["--interval", "12ms"], ["not a positive multiple of the 5 ms slot"]),
    (["--interval", "0.0000000001ms"], ["not a positive multiple of the 5 ms slot"]),  # 0 slots, not 1
])
def test_eval_bad_input(tiny_pipeline, args, needles):
    r = runner.invoke(app, ["eval", *args, "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    one_line_error(r, *needles)


def test_eval_without_features(tmp_path):
    r = runner.invoke(app, ["eval", "--cache", str(tmp_path)])
    one_line_error(r, "schedcp preprocess")


def test_custom_policy_by_import_path(tiny_pipeline, monkeypatch):
    import sys
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "examples"))
    sys.modules.pop("custom_scheduler", None)
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "custom_scheduler:BestSnrOfUnseen",
                            "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert "best_snr_of_unseen" in s["methods"]  # named by the plug-in's name attribute, not its import path


def test_eval_refuses_features_of_another_detector(tiny_pipeline, tmp_path):
    import shutil

    src = tiny_pipeline / "synthetic-tiny"
    dst = tmp_path / "synthetic-tiny"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("raw", "agents", "figures"))
    det = dst / "detector" / "detector.pt"
    det.write_bytes(det.read_bytes() + b"\0")  # another detector file than the one the features came from
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--cache", str(tmp_path),
                            "--dataset", "synthetic-tiny"])
    one_line_error(r, "another detector", "schedcp pretrain")


@pytest.mark.parametrize("seeds,bandwidths,workers", [(5, 8, 2), (3, 2, 2), (1, 8, 2), (4, 3, 4), (2, 1, 4),
                                                       (7, 5, 3), (1, 1, 1)])
def test_evaluation_cells_cover_every_cell_once_and_balance_the_workers(seeds, bandwidths, workers):
    from schedcp_cli.study.evaluate import evaluation_cells

    parts = evaluation_cells(seeds, bandwidths, workers)
    every = [c for p in parts for c in p]
    assert sorted(every) == [(s, b) for s in range(seeds) for b in range(bandwidths)]  # each cell exactly once
    sizes = [len(p) for p in parts]
    assert len(parts) == min(workers, seeds * bandwidths) and max(sizes) - min(sizes) <= 1
    # a process loads a seed's data for each seed it has a cell of: whole seeds stay whole where they can
    loads = sum(len({s for s, _ in p}) for p in parts)
    assert loads <= seeds + min(workers, seeds * bandwidths) - 1


def test_eval_in_worker_processes_equals_one_after_another(tiny_pipeline):
    from schedcp_cli.study.evaluate import EvalConfig, evaluate_methods

    kw = dict(dataset="synthetic-tiny", bandwidths_khz=[50.0, 300.0], seeds=3,
              methods=["round_robin", "greedy", "random", "oracle"])
    one = evaluate_methods(EvalConfig(workers=1, **kw), tiny_pipeline).summary
    two = evaluate_methods(EvalConfig(workers=2, **kw), tiny_pipeline).summary
    for s in (one, two):
        s.pop("elapsed_s")
        s.pop("paired_s")
        s.pop("decodes")
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)
