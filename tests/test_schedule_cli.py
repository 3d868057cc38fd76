"""`schedcp train`, `schedcp eval` and `schedcp bench` on the tiny pipeline, and table == direct on real features."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from schedcp_cli.cli import app

runner = CliRunner()


def one_line_error(r, *needles):
    assert r.exit_code != 0, r.output
    assert "Traceback" not in r.output
    text = " ".join(r.output.split())
    assert text.count("error:") == 1, r.output
    for n in needles:
        assert n in text, (n, r.output)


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
                    assert r["lo"] <= r["delta"] <= r["hi"] and r["verdict"] in ("better", "tie", "worse")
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


def test_train_then_eval(tiny_pipeline):
    root = tiny_pipeline  # this test's own copy (conftest): the agent trained here is seen by no other test
    r = runner.invoke(app, ["train", "--reward", "label", "--episodes", "300", "--cache", str(root),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    adir = root / "synthetic-tiny" / "agents" / "schedcp_wl"
    curve = json.loads((adir / "seed_0" / "curve.json").read_text())
    assert curve["episodes"] == [0, 100, 200, 300] and len(curve["val_return"]) == 4
    assert (adir / "seed_0" / "checkpoint.pt").is_file() and (adir / "figures" / "return_curve.png").is_file()
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "schedcp_wl,max_rate",
                            "--cache", str(root), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    s = json.loads((root / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert s["methods"]["schedcp_wl"]["ap50"][0] is not None
    # channel seed 1 would need agent seed 1, which was not trained: a one-line error, no substitution
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "schedcp_wl,max_rate", "--seeds", "2",
                            "--cache", str(root), "--dataset", "synthetic-tiny"])
    one_line_error(r, "agent 'schedcp_wl' has no seed 1", "trained seeds: 0")
    # --resume with another config is refused and keeps the checkpoint
    before = (adir / "seed_0" / "checkpoint.pt").read_bytes()
    r = runner.invoke(app, ["train", "--reward", "label", "--episodes", "400", "--bandwidth", "400kHz", "--resume",
                            "--cache", str(root), "--dataset", "synthetic-tiny"])
    one_line_error(r, "another config")
    assert (adir / "seed_0" / "checkpoint.pt").read_bytes() == before
    # --resume with the same config continues to the new budget
    r = runner.invoke(app, ["train", "--reward", "label", "--episodes", "400", "--resume",
                            "--cache", str(root), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    curve = json.loads((adir / "seed_0" / "curve.json").read_text())
    assert curve["episodes"][-1] == 400


@pytest.mark.parametrize("args,needles", [
    (["--reward", "oracle"], ["--reward 'oracle'"]),
    (["--bandwidth", "0.001kHz"], ["outside the channel model"]),
])
def test_train_bad_input(tiny_pipeline, args, needles):
    r = runner.invoke(app, ["train", *args, "--episodes", "10", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    one_line_error(r, *needles)


def test_train_before_pretrain(tmp_path):
    r = runner.invoke(app, ["train", "--cache", str(tmp_path)])
    one_line_error(r, "schedcp preprocess")


def test_table_env_equals_direct_mode(tiny_pipeline):
    from schedcp_cli.data.frames import FramesCache
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.checkpoint import load_detector
    from schedcp_cli.perception.features import FeaturesCache
    from schedcp_cli.scheduling.channel import ChannelConfig
    from schedcp_cli.scheduling.data import load_scheduling_data
    from schedcp_cli.scheduling.direct import DirectSchedulingEnv
    from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv

    ddir = tiny_pipeline / "synthetic-tiny"
    frames = FramesCache(ddir / "frames.h5")
    with FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features()) as fc:
        data = load_scheduling_data(fc, frames, "train", ChannelConfig(bits_per_cell=256.0))
        rows = {int(f): r for r, f in enumerate(fc.index)}
        model = load_detector(ddir / "detector" / "detector.pt").model
        cfg = EnvConfig(interval_ms=40.0, channel=ChannelConfig(bits_per_cell=256.0))
        table, direct = SchedulingEnv(data, cfg), DirectSchedulingEnv(data, cfg, model, fc, rows)
        frames_ = np.arange(data.num_frames)
        o1, _ = table.reset(frames_)
        o2, _ = direct.reset(frames_)
        rng = np.random.default_rng(0)
        worst = 0.0
        for _ in range(table.slots):
            a = rng.integers(0, table.n, len(frames_))
            o1, r1, _, _ = table.step(a)
            o2, r2, _, _ = direct.step(a)
            worst = max(worst, float(np.abs(table.tau_e - direct.tau_e).max()), float(np.abs(o1 - o2).max()),
                        float(np.abs(table.l_det - direct.l_det).max()), float(np.abs(r1 - r2).max()))
        assert (table.mask != 0).mean() > 0.05  # a real share of cells was received
        assert worst <= 1e-5


def test_bench_env_and_train_print_json(tiny_pipeline):
    r = runner.invoke(app, ["bench", "env", "--frames", "2", "--steps", "3", "--repeats", "1", "--batch", "8",
                            "--json", "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["table_steps_per_s"] > 0 and res["direct_steps_per_s"] > 0
    assert res["ratio"] == pytest.approx(res["table_steps_per_s"] / res["direct_steps_per_s"])
    assert res["max_abs_difference"] <= 1e-5
    r = runner.invoke(app, ["bench", "train", "--episodes", "200", "--json", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["episodes"] == 200 and res["episodes_per_s"] > 0
    # every (update, threads) variant timed side by side in one run
    assert [(x["update"], x["torch_threads"]) for x in res["runs"]] == [
        ("autograd", 1), ("autograd", 0), ("fused", 1), ("fused", 0)]
    assert res["ratios_to_first"][0] == 1.0 and all(x > 0 for x in res["ratios_to_first"])
    r = runner.invoke(app, ["bench", "train", "--episodes", "50", "--update", "fused,sgd", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    one_line_error(r, "--update fused,sgd")
    r = runner.invoke(app, ["bench", "disk", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 2 and "No such command 'disk'" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["bench", "env", "--repeats", "0", "--cache", str(tiny_pipeline), "--dataset",
                            "synthetic-tiny"])
    one_line_error(r, "--repeats, --frames, --steps and --batch must be at least 1")
    r = runner.invoke(app, ["bench", "--help"])  # one command per benchmark, each with its own options
    assert r.exit_code == 0 and all(w in r.output for w in ("env", "train", "sweep", "rl", "decode", "pretrain"))


def test_bench_decode_times_both_paths_on_the_same_masks(tiny_pipeline):
    r = runner.invoke(app, ["bench", "decode", "--frames", "4", "--repeats", "1", "--json", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["identical"] is True and res["lookups"] == 3 * 3 * res["frames"] and res["frames"] >= 1
    assert res["per_frame_s"] > 0 and res["batched_s"] > 0
    assert res["ratio"] == pytest.approx(res["per_frame_s"] / res["batched_s"])
    assert (tiny_pipeline / "synthetic-tiny" / "results" / "bench_decode.json").is_file()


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


def train_and_read_config(root, name, *args):
    """Train agent ``name`` on the tiny world with ``args`` (100 label episodes); its saved config."""
    r = runner.invoke(app, ["train", "--reward", "label", "--episodes", "100", *args, "--name", name,
                            "--dataset", "synthetic-tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    path = root / "synthetic-tiny" / "agents" / name / "seed_0" / "config.json"
    return json.loads(path.read_text())["config"]


def test_train_reward_weight_options_land_in_the_config(tiny_pipeline):
    cfg = train_and_read_config(tiny_pipeline, "wl_heavy", "--lambda-det", "200", "--lambda-rate", "0.01")
    assert cfg["rewards"]["lambda_det"] == 200.0 and cfg["rewards"]["lambda_rate_label"] == 0.01
    r = runner.invoke(app, ["train", "--reward", "label-free", "--lambda-det", "200", "--dataset", "synthetic-tiny",
                            "--cache", str(tiny_pipeline)])
    one_line_error(r, "--lambda-det")


def test_train_with_extra_state_features_then_eval(tiny_pipeline):
    r = runner.invoke(app, ["train", "--episodes", "200", "--lookahead-feature", "--time-feature", "--name", "la",
                            "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    d = tiny_pipeline / "synthetic-tiny"
    cfg = json.loads((d / "agents" / "la" / "seed_0" / "config.json").read_text())["config"]
    assert cfg["lookahead_feature"] is True and cfg["time_feature"] is True
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "la,round_robin", "--dataset",
                            "synthetic-tiny", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    res = json.loads((d / "results" / "eval.json").read_text())["methods"]
    assert 0.0 <= res["la"]["ap50"][0] <= 1.0 and res["la"]["rate_mbps"][0] > 0


def test_train_objects_label_term_lands_in_the_config(tiny_pipeline):
    cfg = train_and_read_config(tiny_pipeline, "wl_obj", "--label-term", "objects", "--lambda-obj", "3")
    assert cfg["rewards"]["label_term"] == "objects" and cfg["rewards"]["lambda_obj"] == 3.0
    for args, needle in ((["--reward", "label", "--label-term", "boxes"], "--label-term 'boxes'"),
                         (["--label-term", "objects"], "--label-term")):
        r = runner.invoke(app, ["train", *args, "--episodes", "10", "--dataset", "synthetic-tiny",
                                "--cache", str(tiny_pipeline)])
        one_line_error(r, needle)


def test_frame_matcher_equals_a_fresh_decode_for_every_mask(tiny_pipeline):
    """Memoised matches (keyed by the cells where the detector fires and their subsets) equal a fresh decode and
    match of every received-set pattern, including patterns that differ only where nothing fires."""
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.ap import match_frame_thresholds
    from schedcp_cli.perception.features import FeaturesCache
    from schedcp_cli.study.detections import FrameMatcher, decode_final

    with FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features()) as f:
        rows = {int(fid): r for r, fid in enumerate(f.index)}
        matcher = FrameMatcher(f, rows)
        rng = np.random.default_rng(0)
        s = 1 << f.num_collaborators
        c = int(f.h5["features/tau0"].shape[-1]) ** 2
        for fid in list(rows)[:3]:
            base = rng.integers(0, s, c)
            variants = [base, rng.integers(0, s, c), np.zeros(c, np.int64), np.full(c, s - 1)]
            # cells where no anchor fires at any subset: changing their subsets cannot change the detections
            cls = f.tables(rows[fid], ("cls",))["cls"].reshape(s, c, -1)
            never = np.flatnonzero((cls < matcher.logit_threshold).all(axis=(0, 2)))
            again = base.copy()
            pick = rng.choice(never, min(50, len(never)), replace=False)
            again[pick] = (again[pick] + 1) % s
            assert not np.array_equal(again, base)
            for mask in [*variants, again, base]:
                got = matcher.matches(fid, mask)
                out = decode_final(f, rows, np.array([fid]), mask[None])
                d = out.detections[0]
                want = match_frame_thresholds(d.boxes, d.scores, out.gts[0], (0.5, 0.7), out.ignores[0])
                for t in (0.5, 0.7):
                    assert np.array_equal(got[t][0], want[t][0]) and np.array_equal(got[t][1], want[t][1])
                    assert got[t][2] == want[t][2]
        assert matcher.decodes <= matcher.lookups - 2 * 3  # `again` and the repeated base came from the memo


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


def test_the_same_training_writes_the_same_agent_bytes(tiny_pipeline):
    """An agent's files are a function of its config and seed: a rerun writes checkpoint.pt, resume.pt and
    config.json byte for byte (no temporary file name or timing inside)."""
    import shutil

    adir = tiny_pipeline / "synthetic-tiny" / "agents" / "twin" / "seed_0"
    files = ("checkpoint.pt", "resume.pt", "config.json", "curve.json")
    runs = []
    for _ in range(2):
        shutil.rmtree(adir.parent, ignore_errors=True)
        r = runner.invoke(app, ["train", "--episodes", "100", "--name", "twin", "--dataset", "synthetic-tiny",
                                "--cache", str(tiny_pipeline)])
        assert r.exit_code == 0, r.output
        runs.append({f: (adir / f).read_bytes() for f in files})
    for f in files:
        assert runs[0][f] == runs[1][f], f


def test_seeds_in_worker_processes_write_the_same_agents(tiny_pipeline):
    """train --seeds 2 --workers 2 (two spawned processes) writes each seed's files byte for byte as --workers 1."""
    import shutil

    base = tiny_pipeline / "synthetic-tiny" / "agents" / "pair"
    files = ("checkpoint.pt", "resume.pt", "config.json", "curve.json")
    runs = []
    for workers in ("1", "2"):
        shutil.rmtree(base, ignore_errors=True)
        r = runner.invoke(app, ["train", "--episodes", "200", "--seeds", "2", "--workers", workers, "--name", "pair",
                                "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline)])
        assert r.exit_code == 0, r.output
        assert "│    1 │" in r.output  # both seeds in the table
        runs.append({(s, f): (base / f"seed_{s}" / f).read_bytes() for s in (0, 1) for f in files})
    shutil.rmtree(base, ignore_errors=True)
    assert runs[0] == runs[1]
    assert runs[0][(0, "checkpoint.pt")] != runs[0][(1, "checkpoint.pt")]  # two seeds, two agents
