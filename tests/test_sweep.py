"""`schedcp sweep` / `schedcp tune` on Ray (a tiny local cluster), trial skipping on rerun, Ray-free fallbacks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.paths import DatasetDir
from schedcp_cli.scale.sweep import SweepConfig, load_sweep_toml, plan_trials, run_sweep

SWEEP = """
[sweep]
name = "{name}"
dataset = "synthetic-tiny"

[sweep.grid]
"train.seed" = [0, 1]
"eval.interval_ms" = [50, 200]

[train]
reward = "label-free"
episodes = 200

[eval]
bandwidths_khz = [200, 300]
"""


def _toml(tmp_path: Path, name: str, text: str = SWEEP) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(text.format(name=name))
    return p


def test_plan_groups_eval_variants_under_one_training(tmp_path):
    cfg = load_sweep_toml(_toml(tmp_path, "plan"))
    trials = plan_trials(cfg)
    assert len(trials) == 2 and all(len(t.evals) == 2 for t in trials)
    assert len({t.agent for t in trials}) == 2 and all(t.agent.startswith("sweep-plan-seed-") for t in trials)
    again = plan_trials(load_sweep_toml(_toml(tmp_path, "plan")))
    assert [t.name for t in again] == [t.name for t in trials]  # names derive from the config, stably


@pytest.mark.parametrize("text,needle", [
    ('[sweep]\nname = "x"\n[sweep.grid]\n"train.nope" = [1]\n', "unknown field 'nope'"),
    ('[sweep]\nname = "x"\n[sweep.grid]\n"foo.seed" = [1]\n', "unknown section 'foo'"),
    ('[sweep]\nname = "x"\n[sweep.grid]\n"train.seed" = 3\n', "non-empty list"),
    ('[sweep]\nname = "x"\n', "[sweep.grid] is empty"),
    ('[sweep]\nname = "a b"\n[sweep.grid]\n"train.seed" = [1]\n', "[sweep].name = 'a b': not a valid name"),
    ("sweep = 3\n", "[sweep]: expected a table, got int"),  # a traceback before
    ('train = 5\n[sweep]\n[sweep.grid]\n"train.seed" = [0]\n', "[train]: expected a table, got int"),
    ('[sweep]\ngrid = 3\n', "[sweep.grid]: expected a table, got int"),
])
def test_bad_sweep_configs_are_one_line(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    one_line_error(CliRunner().invoke(app, ["sweep", "--config", str(p), "--sequential", "--cache", str(tmp_path)]),
                   needle)


@pytest.mark.parametrize("text, needle", [
    ('[tune]\nepisodes = 1000\ngrace_episodes = 5000\n', "grace_episodes = 5000: ASHA's grace period must be within"),
    ('[tune]\n[tune.space]\n"ddqn.lr" = {uniform = ["a", "b"]}\n', "'ddqn.lr' uniform needs [low, high] of numbers"),
    ('[tune]\n[tune.space]\n"ddqn.lr" = {loguniform = [0, 1]}\n', "'ddqn.lr' loguniform needs 0 < low"),
    ('[tune]\n[tune.space]\n"ddqn.lr" = {uniform = [0, inf]}\n', "of finite numbers"),
    ('[tune]\n[tune.space]\n"ddqn.batch_size" = {randint = [16.5, 64]}\n', "randint needs [low, high] of integers"),
    ('[tune]\nspace = 5\n', "[tune].space = 5: expected a table"),
])
def test_bad_tune_configs_are_one_line_before_any_work(tmp_path, text, needle):
    """Checked as the config is built: before the cache is even looked at (no frames here), and with no Ray."""
    p = tmp_path / "bad.toml"
    p.write_text(text)
    one_line_error(CliRunner().invoke(app, ["tune", "--config", str(p), "--cache", str(tmp_path)]), needle)


def test_without_ray_the_commands_say_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    p = _toml(tmp_path, "noray")
    for args in (["sweep", "--config", str(p)], ["tune"]):
        r = CliRunner().invoke(app, [*args, "--cache", str(tmp_path)])
        one_line_error(r, 'pip install -e ".[ray]"')


@pytest.mark.slow
def test_the_rest_of_the_cli_does_not_import_ray():
    code = ("import sys; from typer.testing import CliRunner; from schedcp_cli.cli import app; "
            "CliRunner().invoke(app, ['info', '--cache', '/nonexistent']); print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_sequential_sweep_merges_seeds_and_skips_finished_trials(tiny_pipeline, tmp_path):
    cfg = load_sweep_toml(_toml(tmp_path, "seq"))
    s = run_sweep(cfg, tiny_pipeline, backend="sequential")
    assert len(s["ran"]) == 2 and s["skipped"] == []
    assert s["group_by"] == ["eval.interval_ms"]
    assert len(s["groups"]) == 4 and all(g["n"] == 2 for g in s["groups"])  # 2 intervals x 2 bandwidths
    ddir = tiny_pipeline / "synthetic-tiny"
    assert (ddir / "results" / "sweep_seq.csv").read_text().count("\n") == 5
    assert (ddir / "figures" / "sweep_seq.png").stat().st_size > 0
    # a trial whose result is gone (killed before it finished) is the only one that runs again
    victim = plan_trials(cfg)[1]
    (ddir / "sweeps" / "seq" / "trials" / f"{victim.name}.json").unlink()
    s = run_sweep(cfg, tiny_pipeline, backend="sequential")
    assert s["ran"] == [victim.name] and len(s["skipped"]) == 1
    # after the detector and its features are rebuilt, every trial's result is stale: both run again
    r = CliRunner().invoke(app, ["pretrain", "--preset", "tiny", "--seed", "1", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    s = run_sweep(cfg, tiny_pipeline, backend="sequential")
    assert len(s["ran"]) == 2 and s["skipped"] == []
    res = json.loads((ddir / "sweeps" / "seq" / "trials" / f"{victim.name}.json").read_text())
    assert res["inputs"]["features"] == DatasetDir(tiny_pipeline, "synthetic-tiny").features().name


def test_ray_sweep_matches_sequential_and_resumes(tiny_pipeline, tmp_path):
    pytest.importorskip("ray")
    seq = run_sweep(load_sweep_toml(_toml(tmp_path, "cmp-seq")), tiny_pipeline, backend="sequential")
    r = CliRunner().invoke(app, ["sweep", "--config", str(_toml(tmp_path, "cmp-ray")), "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    ddir = tiny_pipeline / "synthetic-tiny"
    ray_sum = json.loads((ddir / "results" / "sweep_cmp-ray.json").read_text())
    assert len(ray_sum["ran"]) == 2

    def per_seed(name):
        out = {}
        for f in (ddir / "sweeps" / name / "trials").glob("*.json"):
            d = json.loads(f.read_text())
            out[d["train_point"]["train.seed"]] = (d["weights_sha256"], [e["metrics"] for e in d["evals"]])
        return out

    assert per_seed("cmp-ray") == per_seed("cmp-seq")  # Ray workers train and evaluate exactly as in-process
    pids = {json.loads(f.read_text())["pid"] for f in (ddir / "sweeps" / "cmp-ray" / "trials").glob("*.json")}
    import os

    assert os.getpid() not in pids  # the trials really ran on Ray workers
    r = CliRunner().invoke(app, ["sweep", "--config", str(_toml(tmp_path, "cmp-ray")), "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0 and json.loads((ddir / "results" / "sweep_cmp-ray.json").read_text())["ran"] == []
    assert [g["ap50"] for g in seq["groups"]] == [g["ap50"] for g in ray_sum["groups"]]


def test_tune_writes_a_config_train_accepts(tiny_pipeline, tmp_path):
    pytest.importorskip("ray")
    p = tmp_path / "tune.toml"
    p.write_text('[tune]\nname = "t"\ndataset = "synthetic-tiny"\nepisodes = 300\nnum_samples = 2\n'
                 'grace_episodes = 100\n[tune.space]\n"ddqn.lr" = {loguniform = [1e-4, 1e-3]}\n'
                 '"ddqn.batch_size" = {choice = [32, 64]}\n')
    r = CliRunner().invoke(app, ["tune", "--config", str(p), "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    ddir = tiny_pipeline / "synthetic-tiny"
    s = json.loads((ddir / "results" / "tune_t.json").read_text())
    assert len(s["trials"]) == 2 and all("error" not in t for t in s["trials"])
    assert max(t["episodes"] for t in s["trials"]) == 300
    # each trial names the agent it trained; those that ran to the end are scored further with `schedcp eval --split
    # val` (a trial ASHA stops before its first checkpoint leaves none)
    assert all(t["agent"].startswith("tune-t-") for t in s["trials"])
    for t in s["trials"]:
        if not t["stopped_early"]:
            assert (ddir / "agents" / t["agent"] / "seed_0" / "checkpoint.pt").is_file()
    # the decision: the finished trials on the selection split (the tiny world's one select scene), AP@0.7 at
    # 25-100 kHz; the winner is the one of highest mean AP there
    dec = s["decision"]
    finished = [t for t in s["trials"] if not t["stopped_early"]]
    if len(finished) >= 2:
        assert dec["split"] == "select" and dec["frames"] == 3 and dec["bandwidths_khz"] == [25.0, 50.0, 100.0]
        assert set(dec["candidates"]) == {t["agent"] for t in finished}
        assert dec["ap70"][s["best"]["agent"]] == max(dec["ap70"].values())
    else:
        assert dec["by"] == "validation return"
    toml = ddir / "results" / "tune_t.toml"
    assert f"# decided by {dec['by']} on the {dec['split']} split" in toml.read_text()
    assert f"lr = {s['best']['params']['ddqn.lr']!r}" in toml.read_text()
    r = CliRunner().invoke(app, ["train", "--config", str(toml), "--episodes", "200", "--name", "tuned",
                                 "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    cfg = json.loads((ddir / "agents" / "tuned" / "seed_0" / "config.json").read_text())["config"]
    assert cfg["train"]["ddqn"]["lr"] == pytest.approx(s["best"]["params"]["ddqn.lr"])
    assert cfg["train"]["ddqn"]["batch_size"] == s["best"]["params"]["ddqn.batch_size"]


def test_sweep_config_object_roundtrip():
    cfg = SweepConfig(name="x", grid={"train.seed": [0]}, base={"train": {"episodes": 100}})
    assert plan_trials(cfg)[0].sections["train"] == {"episodes": 100, "seed": 0}


def test_a_grid_over_list_values_names_its_agents_as_agents_may_be_named(tmp_path):
    """A grid over a list-valued key (the network's layers, a bandwidth mixture) once named its trials with commas,
    which no agent name may hold: every such sweep stopped at its first trial. Each trial's agent name is now a
    valid method name, distinct per point."""
    from schedcp_cli.scheduling.policies import validate_method_name

    p = tmp_path / "lists.toml"
    p.write_text('[sweep]\nname = "lists"\n[sweep.grid]\n"ddqn.hidden" = [[64, 32, 16], [128, 64, 32]]\n'
                 '"train.bandwidth_mix_khz" = [[25.0, 600.0]]\n')
    trials = plan_trials(load_sweep_toml(p))
    assert len({t.agent for t in trials}) == 2
    for t in trials:
        assert validate_method_name(t.agent, "--name") == t.agent
        assert "hidden-64+32+16" in t.agent or "hidden-128+64+32" in t.agent


def test_shipped_examples_parse():
    root = Path(__file__).resolve().parents[1] / "examples"
    sizes = {p.name: len(plan_trials(load_sweep_toml(p))) for p in sorted(root.glob("sweep_*.toml"))}
    assert sizes == {"sweep_interval.toml": 3, "sweep_lambda.toml": 18, "sweep_seeds.toml": 10,
                     "sweep_train_bandwidth.toml": 15, "sweep_variants.toml": 10}
    from schedcp_cli.rl.train_config import build_train_config

    variants = {t.sections["train"]["reward"]: build_train_config("synthetic-quick", t.sections, name="x")
                for t in plan_trials(load_sweep_toml(root / "sweep_variants.toml"))}
    assert variants["label"].env.rewards.label_term == "objects" and variants["label"].train.episodes == 20_000
    assert variants["label-free"].env.rewards.lambda_u == 1.0 and variants["label-free"].env.time_feature
    from schedcp_cli.scale.tune import load_tune_toml

    assert load_tune_toml(root / "tune_ddqn.toml").num_samples == 16
    plus = load_tune_toml(root / "tune_schedcp_plus.toml")
    assert plus.space["train.val_reward_weights"] == {"choice": ["paper"]} and plus.reward == "label-free"
    from schedcp_cli.config import load_toml

    avg = load_toml(root / "schedcp_avg.toml", sections=("train",))["train"]
    avg_cfg = build_train_config("synthetic-quick", {"train": {"reward": "label-free", **avg}}, name="x").train
    assert (avg_cfg.average_last, avg_cfg.average_every, avg_cfg.average_from) == (10, 1000, 21_000)


def test_tune_config_checks_and_best_config_roundtrip(tmp_path):
    import tomllib

    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.scale.tune import TuneConfig, best_config_toml, train_config_for

    # every rule checked where the config is built
    with pytest.raises(SchedcpError, match="unknown key 'ddqn.nope'"):
        TuneConfig(space={"ddqn.nope": {"uniform": [0, 1]}})
    with pytest.raises(SchedcpError, match="low < high"):
        TuneConfig(space={"ddqn.lr": {"uniform": [1e-3, 1e-4]}})
    with pytest.raises(SchedcpError, match="scheduler"):
        TuneConfig(scheduler="bohb")
    params = {"ddqn.lr": 3.2e-4, "ddqn.batch_size": 128.0, "train.val_every": 200}
    doc = tomllib.loads(best_config_toml(TuneConfig(), params, 21.5))
    assert doc == {"train": {"val_every": 200}, "ddqn": {"lr": 3.2e-4, "batch_size": 128}, "reward": {}}
    assert isinstance(doc["ddqn"]["batch_size"], int)
    tcfg = train_config_for(TuneConfig(episodes=500, grace_episodes=100), params, "x")
    assert tcfg.train.ddqn.batch_size == 128 and isinstance(tcfg.train.ddqn.batch_size, int)
    assert tcfg.train.val_every == 200 and tcfg.train.episodes == 500
    # the run's keys (state options, the bandwidth mixture) and reward weights are searchable too; not the seed
    plus = {"train.bandwidth_mix_khz": [25.0, 600.0], "train.bandwidth_feature": True, "reward.lambda_u": 1,
            "ddqn.n_step": 3.0}
    TuneConfig(space={k: {"choice": [v]} for k, v in plus.items()})
    with pytest.raises(SchedcpError, match="different scales"):
        TuneConfig(space={"reward.lambda_u": {"choice": [0.3, 1.0]}})
    TuneConfig(space={"reward.lambda_u": {"choice": [0.3, 1.0]}, "train.val_reward_weights": {"choice": ["paper"]}})
    with pytest.raises(SchedcpError, match="unknown key 'train.seed'"):
        TuneConfig(space={"train.seed": {"choice": [0, 1]}})
    tcfg = train_config_for(TuneConfig(episodes=500, grace_episodes=100), plus, "x")
    assert tcfg.env.bandwidth_mix_khz == (25.0, 600.0) and tcfg.env.bandwidth_feature
    assert tcfg.env.rewards.lambda_u == 1.0 and tcfg.train.ddqn.n_step == 3
    doc = tomllib.loads(best_config_toml(TuneConfig(), plus, 21.5))
    assert doc["train"] == {"bandwidth_mix_khz": [25.0, 600.0], "bandwidth_feature": True}
    assert doc["reward"] == {"lambda_u": 1.0} and doc["ddqn"] == {"n_step": 3}


def test_train_bandwidth_example_runs_on_the_tiny_preset(tiny_pipeline, tmp_path):
    """examples/sweep_train_bandwidth.toml as shipped, on the tiny world with short trainings and two seeds."""
    import tomllib

    src = Path(__file__).resolve().parents[1] / "examples" / "sweep_train_bandwidth.toml"
    doc = tomllib.loads(src.read_text())
    text = src.read_text().replace('dataset = "synthetic-quick"', 'dataset = "synthetic-tiny"')
    text = text.replace('"train.seed" = [0, 1, 2, 3, 4]', '"train.seed" = [0, 1]')
    text = text.replace('reward = "label-free"', 'reward = "label-free"\nepisodes = 100')
    cfg_path = tmp_path / "tb.toml"
    cfg_path.write_text(text)
    r = CliRunner().invoke(app, ["sweep", "--config", str(cfg_path), "--sequential", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    merged = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "sweep_train_bandwidth.json").read_text())
    trained = sorted({g["train.bandwidth_khz"] for g in merged["groups"]})
    assert trained == doc["sweep"]["grid"]["train.bandwidth_khz"]
    tested = sorted({g["bandwidth_khz"] for g in merged["groups"]})
    assert tested == doc["eval"]["bandwidths_khz"]
    assert all(g["n"] == 2 for g in merged["groups"])  # both seeds of every training bandwidth


def test_a_dead_ray_address_is_one_line_within_seconds(tiny_pipeline, tmp_path):
    import socket
    import time

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    r = CliRunner().invoke(app, ["sweep", "--config", str(_toml(tmp_path, "dead")), "--address", f"127.0.0.1:{port}",
                                 "--cache", str(tiny_pipeline)])
    one_line_error(r, f"--address 127.0.0.1:{port}: no Ray head answers there")
    assert time.perf_counter() - t0 < 60  # Ray alone would retry the dead head for many minutes


def test_without_an_address_ray_starts_its_own_local_instance(monkeypatch):
    """A bare ``ray.init()`` joins whatever cluster this machine started last; ``schedcp`` asks for a new local one."""
    ray = pytest.importorskip("ray")
    from schedcp_cli.scale.sweep import ray_session

    seen = {}
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: seen.update(kw))
    monkeypatch.setattr(ray, "shutdown", lambda: None)
    with ray_session(None):
        pass
    assert seen["address"] == "local"


@pytest.mark.slow
def test_a_local_ray_leaves_nothing_in_the_temporary_or_home_folder(tmp_path, monkeypatch):
    """Ray's session folder and its authentication token live in a folder of the run's own, removed afterwards
    (Ray 2.61 wrote ~/.ray/auth_token and left its session folder in the system's temporary folder)."""
    pytest.importorskip("ray")
    import shutil
    import tempfile

    from schedcp_cli.scale.sweep import ray_session

    home = tmp_path / "home"
    home.mkdir()
    tmp = Path(tempfile.mkdtemp(prefix="t", dir="/tmp"))  # short, as Ray's socket paths need
    try:
        monkeypatch.setenv("HOME", str(home))
        monkeypatch.setenv("TMPDIR", str(tmp))
        monkeypatch.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
        monkeypatch.setattr(tempfile, "tempdir", None)  # the module caches the folder it found first
        with ray_session(None) as ray:
            assert ray.cluster_resources().get("CPU", 0) >= 1
            assert [p.name.startswith("schedcp-ray-") for p in tmp.iterdir()] == [True]
        assert list(tmp.iterdir()) == [] and list(home.iterdir()) == []
        assert "RAY_AUTH_TOKEN_PATH" not in os.environ
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.slow
def test_a_failing_ray_trial_is_one_line_without_rays_traceback(tiny_pipeline, tmp_path):
    """A trial that fails inside Ray (a Q-network too large for the machine, refused as it is built) printed Ray's
    50-line traceback before the one-line message; now only the line, naming the trial's own error."""
    from _helpers import SCHEDCP, env

    p = tmp_path / "fails.toml"
    p.write_text('[sweep]\nname = "fails"\ndataset = "synthetic-tiny"\n[sweep.grid]\n'
                 '"ddqn.hidden" = [[65536, 65536, 65536]]\n[train]\nepisodes = 100\n[eval]\nbandwidths_khz = [300]\n')
    r = subprocess.run([*SCHEDCP, "sweep", "--config", str(p), "--cache", str(tiny_pipeline)], capture_output=True,
                       text=True, env=env(), timeout=300)
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert "Traceback" not in out and "Trial task failed" not in out, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert lines[0].startswith("error: 1 of 1 sweep trial(s) failed; first: a Q-network of"), out
    assert "schedcp_cli.errors" not in out and len(lines) <= 3, out  # the line and its hint
