"""Stale inputs are never taken as current: agents and checkpoints of other features, caches replaced while a stage
ran, the report's staleness marks, names eval would confuse.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls, and `schedcp`
as a real subprocess where a test kills, limits or races it."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from _helpers import one_line_error
from robust import DS, cli, features_file, ok


def test_an_agent_trained_on_other_features_is_refused(cache):
    from schedcp_cli.rl.agents import agent_status
    from schedcp_cli.rl.train_config import TrainStageConfig

    d = cache / DS / "agents" / "a" / "seed_0"
    for name in ("checkpoint.pt", "resume.pt"):
        p = torch.load(d / name, weights_only=True)
        p["features_file"] = "features-000000000000.h5"  # as if `schedcp pretrain` had run since
        torch.save(p, d / name)
    r = cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS)
    one_line_error(r, "trained on the features cache features-000000000000.h5", features_file(cache).name,
                   "retrain")
    tcfg = TrainStageConfig(dataset=DS, name="a")
    tcfg.train.episodes = 100
    assert agent_status(tcfg, cache) == "stale"  # the demo and sweeps retrain it
    r = cli(cache, "train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS)
    one_line_error(r, "trained on the features cache")


@pytest.mark.parametrize("name, needle", [("max_rate", "the name of a built-in method"),
                                          ("oracle", "the name of a built-in method"),
                                          ("teacher", "the name of a built-in method"),
                                          ("a,b", "may not hold ',' or '='")])
def test_an_agent_cannot_take_a_name_that_eval_would_confuse(cache, name, needle):
    one_line_error(cli(cache, "train", "--episodes", "10", "--name", name, "--dataset", DS), "--name", needle)
    assert not (cache / DS / "agents" / name).exists()


def test_an_agent_folder_named_like_a_builtin_never_replaces_it(cache):
    args = ["eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS]
    ok(cli(cache, *args))
    clean = json.loads((cache / DS / "results" / "eval.json").read_text())["methods"]["max_rate"]
    shutil.copytree(cache / DS / "agents" / "a", cache / DS / "agents" / "max_rate")  # made by hand
    ok(cli(cache, *args))
    again = json.loads((cache / DS / "results" / "eval.json").read_text())["methods"]["max_rate"]
    assert again == clean


@pytest.mark.parametrize("args", [["train", "--episodes", "10", "--name", "b"],
                                  ["case-study", "--frame", "0", "--methods", "round_robin"],
                                  ["eval", "--bandwidth", "300kHz", "--methods", "round_robin"],
                                  ["bench", "env", "--frames", "2", "--steps", "2", "--repeats", "1"]])
def test_every_reader_refuses_features_of_another_frames_cache(cache, args):
    ok(cli(cache, "preprocess", "--preset", "tiny", "--seed", "7", "--force"))  # a new world; the old features stay
    one_line_error(cli(cache, *args, "--dataset", DS), "features were built from another frames cache")


def test_an_evaluation_never_writes_results_of_caches_replaced_while_it_ran(cache, monkeypatch):
    import schedcp_cli.study.evaluate as ev

    out = cache / DS / "results" / "eval.json"
    before = out.read_bytes()
    real = ev.evaluate_seed_groups

    def evaluate_then_replace(*a, **kw):  # a `preprocess --force` lands while the evaluation computes
        result = real(*a, **kw)
        ok(cli(cache, "preprocess", "--preset", "tiny", "--seed", "7", "--force"))
        return result

    monkeypatch.setattr(ev, "evaluate_seed_groups", evaluate_then_replace)
    r = cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS)
    one_line_error(r, "frames.h5", "changed while the evaluation ran", "nothing was written")
    assert out.read_bytes() == before


@pytest.mark.parametrize("stage, module, target, args", [
    ("the case study", "schedcp_cli.study.case_study", "replay_case_study",
     ["case-study", "--methods", "round_robin"]),
    ("the observations", "schedcp_cli.study.observations", "observation_statistics", ["observations"]),
])
def test_case_study_and_observations_never_write_results_of_caches_replaced_while_they_ran(cache, monkeypatch, stage,
                                                                                          module, target, args):
    """As eval: a `pretrain` landing while the stage computes (here: its detector and features replaced) is a
    one-line error, and the earlier result stays."""
    import importlib

    mod = importlib.import_module(module)
    real = getattr(mod, target)
    res = cache / DS / "results"
    before = {p.name: p.read_bytes() for p in res.glob("*.json")}

    def compute_then_replace(*a, **kw):
        out = real(*a, **kw)
        ok(cli(cache, "pretrain", "--preset", "tiny", "--seed", "5"))
        return out

    monkeypatch.setattr(mod, target, compute_then_replace)
    r = cli(cache, *args, "--dataset", DS)
    one_line_error(r, f"changed while {stage} ran", "nothing was written")
    after = {p.name: p.read_bytes() for p in res.glob("*.json")}
    assert {k: v for k, v in after.items() if k != "pretrain.json"} == \
        {k: v for k, v in before.items() if k != "pretrain.json"}


def test_a_frames_cache_beside_an_older_summary_is_never_up_to_date(tmp_path):
    """preprocess killed between its two writes: the new frames.h5 is in place, preprocess.json is the earlier
    run's. The next run must rebuild (or at least not report the old summary as this cache's)."""
    root = tmp_path / "cache"
    ok(cli(root, "preprocess", "--preset", "tiny"))
    summary = root / DS / "results" / "preprocess.json"
    old = summary.read_bytes()
    cfg = tmp_path / "b.toml"
    cfg.write_text("[preprocess]\nmin_points_visible = 3\n")
    ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    summary.write_bytes(old)  # as if killed before the summary of the second run was written
    r = ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    assert "up to date, reused" not in r.output
    assert summary.read_bytes() != old
    r = ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    assert "up to date, reused" in r.output  # and a complete pair is reused


def test_the_report_never_shows_the_ap_of_a_detector_that_is_gone(cache):
    """pretrain stopped after replacing the detector and before writing its record: the record's AP is another
    detector's, and the report says so instead of showing it."""
    rec = cache / DS / "results" / "pretrain.json"
    d = json.loads(rec.read_text())
    d["detector"]["sha256"] = "0" * 64
    rec.write_text(json.dumps(d))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/pretrain.json` describes another detector" in md
    assert "| reception | AP@0.5 | AP@0.7 |" not in md


def test_a_checkpoint_that_does_not_match_its_features_is_one_line(cache):
    ckpt = cache / DS / "agents" / "a" / "seed_0" / "checkpoint.pt"
    payload = torch.load(ckpt, weights_only=True)
    payload["config"]["time_feature"] = not payload["config"]["time_feature"]
    torch.save(payload, ckpt)
    one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS), str(ckpt),
                   "observations, but its config (time_feature=True")


def test_the_report_shows_no_figure_of_another_evaluation_beside_its_tables(cache):
    """eval stopped after drawing its figures and before writing eval.json: the figures are another run's. The
    report names them instead of showing them beside the older tables."""
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    fig = cache / DS / "figures"
    shutil.copy(fig / "losses_vs_bandwidth.png", fig / "ap_vs_bandwidth.png")  # not what eval.json's run drew
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "figure not shown: ap_vs_bandwidth.png was drawn by another run" in md
    assert "figures/losses_vs_bandwidth.png" in md  # the figures of this run are shown


def test_the_report_never_shows_an_evaluation_of_features_that_are_gone(cache):
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    rec = cache / DS / "results" / "eval.json"
    d = json.loads(rec.read_text())
    d["features_path"] = "features-000000000000.h5"  # as if pretrain had run since
    rec.write_text(json.dumps(d))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert md.count("**Stale:** `results/eval.json` was computed on `features-000000000000.h5`") == 2
    assert "Fig. 7: AP@0.5 and AP@0.7 vs bandwidth" not in md


def test_the_report_marks_an_evaluation_stale_when_an_input_changed_since(cache):
    """eval.json records what it was computed from (frames, detector, each agent's weights per seed); the report
    compares with the cache as it is: an agent trained again, or a world preprocessed again, makes it stale (the
    features cache's name alone caught neither)."""
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    inputs = json.loads((cache / DS / "results" / "eval.json").read_text())["inputs"]
    assert set(inputs["agents"]) == {"a"} and set(inputs["agents"]["a"]) == {"0"}
    ok(cli(cache, "report", "--dataset", DS))
    assert "**Stale:**" not in (cache / DS / "report.md").read_text()
    ok(cli(cache, "train", "--episodes", "120", "--name", "a", "--dataset", DS))  # another config: trained anew
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/eval.json` evaluated agent `a` seed 0, which has been trained again since" in md
    assert "Fig. 7: AP@0.5 and AP@0.7 vs bandwidth" not in md
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    ok(cli(cache, "preprocess", "--preset", "tiny", "--seed", "9"))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/eval.json` was computed on another frames cache" in md


def test_the_report_shows_no_case_study_figure_of_another_run(cache):
    fig = cache / DS / "figures"
    shutil.copy(fig / "case_study_scene.png", fig / "case_study_detections.png")
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "figure not shown: case_study_detections.png was drawn by another run" in md
    assert "figures/case_study_scene.png" in md


def test_the_report_marks_table_i_and_the_case_study_stale_when_an_input_changed_since(cache):
    """Table I and the case study record what they were computed from, as eval does, and the report compares: an
    agent the case study replayed trained again makes the case study stale (Table I reads no agent: still shown);
    another detector makes Table I stale. Both showed as current before."""
    ok(cli(cache, "observations", "--dataset", DS))
    res = cache / DS / "results"
    case = json.loads((res / "case_study.json").read_text())
    assert set(case["inputs"]) == {"detector_sha256", "agents"}  # the occlusion scene: caches of its own
    assert set(case["inputs"]["agents"]) == {"a"}
    obs = json.loads((res / "observations.json").read_text())
    assert set(obs["inputs"]) == {"frames_input_hash", "features", "detector_sha256"}
    ok(cli(cache, "report", "--dataset", DS))
    assert "**Stale:**" not in (cache / DS / "report.md").read_text()
    ok(cli(cache, "train", "--episodes", "120", "--name", "a", "--dataset", DS))  # another config: trained anew
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert ("**Stale:** `results/case_study.json` evaluated agent `a` seed 0, which has been trained again since; "
            "not shown. Rerun `schedcp case-study`.") in md
    assert "**Stale:** `results/observations.json`" not in md
    obs["inputs"]["detector_sha256"] = "0" * 64  # as if written with another detector
    (res / "observations.json").write_text(json.dumps(obs))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/observations.json` was computed with another detector" in md


def test_the_report_shows_no_training_curve_of_an_agent_trained_on_features_that_are_gone(cache):
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "Fig. 6: validation return of a" in md and "**Stale:** agent `a`" not in md
    cfg = cache / DS / "agents" / "a" / "seed_0" / "config.json"
    rec = json.loads(cfg.read_text())
    rec["features_file"] = "features-000000000000.h5"  # as if `schedcp pretrain` had run since it was trained
    cfg.write_text(json.dumps(rec))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** agent `a` seed 0 was trained on `features-000000000000.h5`" in md
    assert "Fig. 6: validation return of a" not in md
