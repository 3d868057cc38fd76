"""`schedcp train` on the tiny pipeline, through Typer's CliRunner: training then evaluating an agent, resume, the
options that land in its config, one-line errors, and agent files that are a function of the config and seed."""

from __future__ import annotations

import json

import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app

runner = CliRunner()


def test_train_then_eval(tiny_pipeline):
    root = tiny_pipeline  # this test's own copy (conftest): the agent trained here is seen by no other test
    r = runner.invoke(app, ["train", "--reward", "label", "--episodes", "300", "--cache", str(root),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    adir = root / "synthetic-tiny" / "agents" / "schedcp_wl"
    curve = json.loads((adir / "seed_0" / "curve.json").read_text())
    assert curve["episodes"] == [0, 100, 200, 300] and len(curve["val_return"]) == 4
    # it learned: a later checkpoint beats the untrained network (episode 0) on the validation frames, and that is
    # the one kept for eval (a training whose updates do nothing, or point the wrong way, keeps episode 0)
    assert curve["kept"]["episode"] > 0 and curve["kept"]["val_return"] > curve["val_return"][0]
    assert curve["kept"]["val_return"] == max(curve["val_return"])
    assert (adir / "seed_0" / "checkpoint.pt").is_file() and (adir / "figures" / "return_curve.png").is_file()
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "schedcp_wl,max_rate",
                            "--cache", str(root), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    s = json.loads((root / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert s["methods"]["schedcp_wl"]["ap50"][0] is not None
    # one seed of a trained method: its comparisons are untested (no p-value)
    assert s["paired"]["kinds"]["schedcp_wl"] == "trained"
    row = s["paired"]["methods"]["schedcp_wl"]["ap50"]["max_rate"][0]
    assert row["verdict"] == "untested" and row["p"] is None and row["seed_variance"] is False
    assert s["paired"]["methods"]["schedcp_wl"]["ap50"]["best_heuristic"][0]["verdict"] == "untested"
    assert row["lo"] <= row["delta"] <= row["hi"]  # the one run's interval, kept for reading
    assert "untested" in r.output
    claims = json.loads((root / "synthetic-tiny" / "results" / "claims.json").read_text())
    on_agent = [c for c in claims["claims"] if c["method"] == "schedcp_wl" and c["measured"]]
    assert on_agent and all(c["outcome"] == "untested (1 seed)" and c["p_adjusted"] == 1.0 for c in on_agent)
    assert claims["tally"]["holds"] == claims["tally"]["reversed"] == 0
    r = runner.invoke(app, ["report", "--cache", str(root), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    md = (root / "synthetic-tiny" / "report.md").read_text()
    assert "untested (1 seed)" in md and "covers that one training run only" in md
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
    (["--reward", "oracle"], ["--reward = 'oracle': expected label-free or label"]),
    (["--bandwidth", "0.001kHz"], ["outside the channel model"]),
])
def test_train_bad_input(tiny_pipeline, args, needles):
    r = runner.invoke(app, ["train", *args, "--episodes", "10", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    one_line_error(r, *needles)


def test_train_before_pretrain(tmp_path):
    r = runner.invoke(app, ["train", "--cache", str(tmp_path)])
    one_line_error(r, "schedcp preprocess")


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
    for args, needle in ((["--reward", "label", "--label-term", "boxes"], "--label-term = 'boxes': expected det or objects"),
                         (["--label-term", "objects"], "--label-term")):
        r = runner.invoke(app, ["train", *args, "--episodes", "10", "--dataset", "synthetic-tiny",
                                "--cache", str(tiny_pipeline)])
        one_line_error(r, needle)


def test_the_same_training_writes_the_same_agent_bytes_with_or_without_tensorboard(tiny_pipeline, tmp_path):
    """An agent's files are a function of its config and seed: a rerun writes checkpoint.pt, resume.pt and
    config.json byte for byte (no temporary file name or timing inside), also when it writes TensorBoard events
    beside them; the events hold the validation curve of curve.json, the loss, epsilon and episodes/s."""
    import shutil

    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    adir = tiny_pipeline / "synthetic-tiny" / "agents" / "twin" / "seed_0"
    files = ("checkpoint.pt", "resume.pt", "config.json", "curve.json")
    runs = []
    for extra in ([], ["--tensorboard", str(tmp_path / "tb")]):
        shutil.rmtree(adir.parent, ignore_errors=True)
        r = runner.invoke(app, ["train", "--episodes", "100", "--name", "twin", "--dataset", "synthetic-tiny",
                                "--cache", str(tiny_pipeline), *extra])
        assert r.exit_code == 0, r.output
        runs.append({f: (adir / f).read_bytes() for f in files})
    for f in files:
        assert runs[0][f] == runs[1][f], f
    events = EventAccumulator(str(tmp_path / "tb" / "twin" / "seed_0"))
    events.Reload()
    assert {"val/return", "train/loss", "train/epsilon", "time/episodes_per_s"} <= set(events.Tags()["scalars"])
    curve = json.loads(runs[1]["curve.json"])
    val = events.Scalars("val/return")
    assert [e.step for e in val] == curve["episodes"]
    assert [e.value for e in val] == pytest.approx(curve["val_return"], rel=1e-6)  # float32 in the events
    eps = [e.value for e in events.Scalars("train/epsilon")]
    assert eps == sorted(eps, reverse=True) and eps[0] < 1.0  # decaying, logged after each block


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


def test_an_agent_that_stopped_early_is_evaluated_and_said_so(tiny_pipeline):
    """A training killed at episode 300 of 3,000 left a checkpoint that eval used as if finished, silently. Its
    checkpoint says how far it got (here: the stored plan raised to 3,000, as a killed run's would read): eval
    warns, eval.json lists it, and the report says so."""
    import torch

    root = tiny_pipeline
    r = runner.invoke(app, ["train", "--reward", "label", "--episodes", "300", "--cache", str(root),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    ckpt = root / "synthetic-tiny" / "agents" / "schedcp_wl" / "seed_0" / "checkpoint.pt"
    payload = torch.load(ckpt, weights_only=True)
    payload["config"]["train"]["episodes"] = 3000
    torch.save(payload, ckpt)
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "schedcp_wl,max_rate",
                            "--cache", str(root), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "agent schedcp_wl seed 0 stopped at episode 300 of 3,000" in text
    s = json.loads((root / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert s["unfinished_agents"] == [{"method": "schedcp_wl", "seed": 0, "episodes": 300,
                                       "planned_episodes": 3000}]
    r = runner.invoke(app, ["report", "--cache", str(root), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    assert "**Unfinished training:** SchedCP-wl seed 0 stopped at episode 300 of 3,000" in \
        (root / "synthetic-tiny" / "report.md").read_text()
