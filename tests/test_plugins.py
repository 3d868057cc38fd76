"""Plug-ins with options in `schedcp eval`, the scheduler protocol check, and one observation for every path."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from _helpers import one_line_error
from envdata import random_scheduling_data
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.errors import SchedcpError
from schedcp_cli.scheduling.env import OBS_BOUND, EnvConfig, SchedulingEnv
from schedcp_cli.scheduling.policies import BUILTIN, load_policy, parse_method_options

runner = CliRunner()


def test_load_policy_passes_keyword_arguments_to_every_builtin():
    assert load_policy("proportional_fair", beta=0.25).beta == 0.25
    assert load_policy("random", seed=7).seed == 7
    assert load_policy("random", seed=7, options={"seed": 3}).seed == 3  # an explicit option wins
    assert load_policy("nearest", seed=7).name == "nearest"  # the eval seed only goes where it is taken
    for name in BUILTIN:
        with pytest.raises(SchedcpError, match=f"{name}.bogus: .* takes no such option"):
            load_policy(name, bogus=1)


def test_option_values_and_seed_substitution():
    opts = parse_method_options(["a.model=m_{seed}.zip", "a.k=3", "a.x=0.5", "a.flag=true", 'b.s="two words"',
                                 "b.when=2024-01-01", "c.seed={seed}"])
    assert opts == {"a": {"model": "m_{seed}.zip", "k": 3, "x": 0.5, "flag": True},
                    "b": {"s": "two words", "when": "2024-01-01"}, "c": {"seed": "{seed}"}}
    assert load_policy("random", seed=4, options=opts["c"]).seed == 4  # "{seed}" alone becomes the int
    for bad in ("nodot=1", "a.b", "a.=1", ".b=1"):
        with pytest.raises(SchedcpError, match="NAME.KEY=VALUE"):
            parse_method_options([bad])
    with pytest.raises(SchedcpError, match="given twice"):
        parse_method_options(["a.k=1", "a.k=2"])


def test_a_scheduler_in_the_current_folder_is_found_without_pythonpath(tmp_path, monkeypatch):
    import sys
    (tmp_path / "my_here_scheduler.py").write_text(
        "class Nearest:\n    name = 'mine'\n    def reset(self, env):\n        pass\n"
        "    def act(self, obs, info):\n        return info['distance_m'].argmin(axis=1)\n")
    (tmp_path / "my_here_pkg").mkdir()  # a plain folder: a namespace package, as `examples/` is
    (tmp_path / "my_here_pkg" / "inner.py").write_text((tmp_path / "my_here_scheduler.py").read_text())
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    for mod in ("my_here_scheduler", "my_here_pkg", "my_here_pkg.inner"):
        monkeypatch.delitem(sys.modules, mod, raising=False)
    assert load_policy("my_here_scheduler:Nearest").name == "mine"
    assert load_policy("my_here_pkg.inner:Nearest").name == "mine"
    assert sys.path[-1] == str(tmp_path)  # appended: an installed package of the same name keeps precedence
    with pytest.raises(SchedcpError, match="cannot import module 'not_here_at_all'"):
        load_policy("not_here_at_all:Nearest")


@pytest.mark.parametrize("cls,needle", [
    ("NoAct", "has no method act(obs, info)"),
    ("BadAct", "act must take (obs, info)"),
    ("Nameless", "name must be a non-empty string"),
    ("Failing", "Failing(model='x.zip') failed: FileNotFoundError: no such file: x.zip"),
])
def test_protocol_is_checked_at_load(cls, needle):
    with pytest.raises(SchedcpError) as exc:
        load_policy(f"plugin_recorder:{cls}", options={"model": "x.zip"} if cls == "Failing" else {})
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_plugin_options_seed_and_name_in_eval(tiny_pipeline, tmp_path):
    import plugin_recorder

    plugin_recorder.CALLS.clear()
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--seeds", "2", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny",
                            "--methods", "plugin_recorder:Recorder,shifted=plugin_recorder:Recorder,r9=random",
                            "--method-option", f"recorder.out={tmp_path}/obs_{{seed}}.npy",
                            "--method-option", "shifted.out=elsewhere", "--method-option", "shifted.offset=1",
                            "--method-option", "r9.seed=9", "--workers", "1", "--plugins-in-process"])  # read here
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert set(s["methods"]) == {"recorder", "shifted", "r9"}  # named by name / by the alias
    by_out = {c["out"]: c for c in plugin_recorder.CALLS}
    assert set(by_out) == {f"{tmp_path}/obs_0.npy", f"{tmp_path}/obs_1.npy", "elsewhere"}
    assert [c["seed"] for c in plugin_recorder.CALLS if c["out"] != "elsewhere"] == [0, 1]  # the eval seed
    assert [c["offset"] for c in plugin_recorder.CALLS if c["out"] == "elsewhere"] == [1, 1]
    assert "shifted" in r.output and "recorder" in r.output
    # a plug-in with a per-seed option or a seed argument is compared as a trained method; Random is not
    assert s["paired"]["kinds"] == {"recorder": "trained", "shifted": "trained", "r9": "fixed"}


def test_the_reference_bounds_every_evaluated_method_on_its_proxy(tiny_pipeline, monkeypatch, tmp_path):
    """The label-aware reference's candidates are the schedules of every method evaluated beside it (a plug-in
    included), so on its proxy it is at least each of them on every frame."""
    from schedcp_cli.scheduling import oracle
    from schedcp_cli.study import evaluate

    seen = []

    def spy(env, frames, cfg, candidates=(), vehicles=None):
        out = oracle.oracle_rollout(env, frames, cfg, candidates, vehicles)
        tables = oracle.oracle_tables(env, frames, cfg, vehicles)
        seen.append([bool(np.all(out.proxy >= tables.value(c.masks) - 1e-9)) for c in candidates])
        return out

    monkeypatch.setattr(evaluate, "oracle_rollout", spy)
    r = runner.invoke(app, ["eval", "--bandwidth", "100,300kHz", "--cache", str(tiny_pipeline), "--dataset",
                            "synthetic-tiny", "--methods", "round_robin,plugin_recorder:Recorder,oracle",
                            "--method-option", f"recorder.out={tmp_path}/x", "--workers", "1",
                            "--plugins-in-process"])  # the spy is in this process
    assert r.exit_code == 0, r.output
    assert len(seen) == 2 and all(len(c) == 3 and all(c) for c in seen)  # round robin, the plug-in, and Greedy
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert isinstance(s["reference_exceeded"], list)
    for cell in s["reference_exceeded"]:  # listed only where a method's mean AP is above the reference's
        assert cell["ap"] > cell["reference_ap"]


@pytest.mark.parametrize("args,needles", [
    (["--methods", "random,random"], ["random and random are both named 'random'", "NAME=module:Class"]),
    (["--methods", "plugin_recorder:Recorder,recorder=round_robin", "--method-option", "recorder.out=x"],
     ["both named 'recorder'"]),
    (["--methods", "random", "--method-option", "greedy.x=1"], ["no method named 'greedy'"]),
    (["--methods", "random", "--method-option", "random.x=1"], ["random.x", "it accepts: seed"]),
    (["--methods", "no_collab", "--method-option", "no_collab.x=1"], ["takes no options"]),
    (["--methods", "random", "--method-option", "random"], ["expected NAME.KEY=VALUE"]),
    (["--methods", "plugin_recorder:Nameless"], ["name must be a non-empty string"]),
    (["--methods", "plugin_recorder:Recorder"], ["Recorder needs the option(s) out", "--method-option recorder.out="]),
    (["--methods", "no_such_module:X"], ["cannot import module 'no_such_module'"]),
    # a plug-in's own name is held to what an alias is: never a built-in's, nothing a report would render
    (["--methods", "max_rate,plugin_recorder:Impostor"], ["plugin_recorder:Impostor: the class's name 'max_rate'",
                                                         "the name of a built-in method"]),
    (["--methods", "plugin_recorder:Injector"], ["the class's name", "not a valid name"]),
])
def test_plugin_bad_input_is_one_line(tiny_pipeline, args, needles):
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--cache", str(tiny_pipeline), "--dataset",
                            "synthetic-tiny", *args])
    one_line_error(r, *needles)


def test_one_observation_for_batched_gym_and_eval(tiny_pipeline):
    """The batched env, the Gymnasium adapter, the SB3 VecEnv and what a plug-in receives in `schedcp eval` give
    identical observations on the same frames and actions."""
    pytest.importorskip("gymnasium")
    import plugin_recorder

    from schedcp_cli.scheduling.data import open_split
    from schedcp_cli.scheduling.gym_env import SchedulingGymEnv

    plugin_recorder.CALLS.clear()
    r = runner.invoke(app, ["eval", "--bandwidth", "400kHz", "--cache", str(tiny_pipeline), "--dataset",
                            "synthetic-tiny", "--methods", "plugin_recorder:Recorder",
                            "--method-option", "recorder.out=-", "--plugins-in-process"])  # its record read here
    assert r.exit_code == 0, r.output
    (rec,) = plugin_recorder.CALLS
    seen = np.stack(rec["obs"], 1)  # (E, T, D): what the plug-in got in eval
    actions = np.stack(rec["actions"], 1)  # (E, T)
    root = tiny_pipeline
    data = open_split(root, "synthetic-tiny", "test", seed=0)
    cfg = EnvConfig(bandwidth_khz=400.0, seed=0)
    frames = np.arange(data.num_frames)
    assert seen.shape == (len(frames), cfg.slots, 4 * data.num_collaborators)
    env = SchedulingEnv(data, cfg)
    obs, _ = env.reset(frames)
    batched = [obs]
    for t in range(cfg.slots - 1):
        obs, *_ = env.step(actions[:, t])
        batched.append(obs)
    np.testing.assert_array_equal(np.stack(batched, 1), seen)
    gym_env = SchedulingGymEnv(data, cfg)
    for f in frames:
        o, _ = gym_env.reset(options={"frame": int(f)})
        single = [o]
        for t in range(cfg.slots - 1):
            o, *_ = gym_env.step(int(actions[f, t]))
            single.append(o)
        np.testing.assert_array_equal(np.stack(single), seen[f])
    pytest.importorskip("stable_baselines3")
    from schedcp_cli.rl.sb3 import SchedulingVecEnv

    venv = SchedulingVecEnv(data, len(frames), cfg)
    venv.set_options({"frames": frames})
    vec = [venv.reset()]
    for t in range(cfg.slots - 1):
        o, *_ = venv.step(actions[:, t])
        vec.append(o)
    np.testing.assert_array_equal(np.stack(vec, 1), seen)


def test_observation_is_clipped_alike_everywhere():
    pytest.importorskip("gymnasium")
    from schedcp_cli.scheduling.gym_env import SchedulingGymEnv, SchedulingVectorEnv

    data = random_scheduling_data(frames=3, n=2)
    data.shadowing_db[:] = -1e5  # an absurd link gain: (alpha_dB + 80) / 20 far past the bound
    cfg = EnvConfig(interval_ms=10.0)
    with np.errstate(all="ignore"):
        obs, _ = SchedulingEnv(data, cfg).reset(np.arange(3))
        g, _ = SchedulingGymEnv(data, cfg).reset(options={"frame": 1})
        v, _ = SchedulingVectorEnv(data, 3, cfg).reset(options={"frames": np.arange(3)})
    assert obs.dtype == np.float32 and np.abs(obs).max() == OBS_BOUND
    np.testing.assert_array_equal(g, obs[1])
    np.testing.assert_array_equal(v, obs)


def test_a_plugin_named_like_a_builtin_runs_under_an_alias(tiny_pipeline):
    """With an alias the plug-in reports under it, and the real Max Rate keeps its own name and results."""
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--cache", str(tiny_pipeline), "--dataset",
                            "synthetic-tiny", "--methods", "max_rate,mine=plugin_recorder:Impostor", "--workers", "1"])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert {"max_rate", "mine"} <= set(s["methods"])


def test_a_worker_that_dies_is_one_line_naming_it(tiny_pipeline):
    """A plug-in that ends its process under --workers 2 was a BrokenProcessPool traceback; nothing is written."""
    results = tiny_pipeline / "synthetic-tiny" / "results"
    before = sorted(p.name for p in results.iterdir()) if results.is_dir() else []
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--seeds", "2", "--workers", "2", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny", "--methods", "plugin_recorder:Exiter"])
    one_line_error(r, "eval worker", "ended abruptly", "plugin_recorder:Exiter", "evaluate it alone")
    after = sorted(p.name for p in results.iterdir()) if results.is_dir() else []
    assert after == before


def test_a_plugin_that_ends_its_process_with_one_worker_is_one_line_too(tiny_pipeline):
    """With one worker the plug-in ran in this process: os._exit ended the command (exit 3, nothing said)."""
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--workers", "1", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny", "--methods", "plugin_recorder:Exiter"])
    one_line_error(r, "eval worker 1 of 1", "ended abruptly", "plugin_recorder:Exiter")


@pytest.mark.parametrize("plugin", ["Threader", "Forker"])
def test_a_plugin_left_running_never_hangs_the_evaluation_or_holds_its_lock(tiny_pipeline, plugin, tmp_path):
    """A plug-in's never-ending non-daemon thread kept the command from exiting after its results were written; a
    forked child inherited the evaluation's lock ("another run is writing it" afterwards). Both run in a spawned
    worker now: the command ends, and the next evaluation of the same results starts at once, while the forked
    child (asleep for 120 s) still lives. Output goes to files: a pipe would stay open as long as that child does."""
    import subprocess
    import sys
    import time

    args = [sys.executable, "-m", "schedcp_cli.cli", "eval", "--bandwidth", "300kHz", "--workers", "1", "--cache",
            str(tiny_pipeline), "--dataset", "synthetic-tiny", "--methods", f"round_robin,plugin_recorder:{plugin}"]
    tests = str(Path(__file__).resolve().parent)
    env = {**os.environ, "PYTHONPATH": tests + os.pathsep + os.environ.get("PYTHONPATH", "")}

    def run(cmd: list[str], name: str) -> None:
        with open(tmp_path / f"{name}.out", "w") as out, open(tmp_path / f"{name}.err", "w") as err:
            code = subprocess.run(cmd, env=env, stdout=out, stderr=err, timeout=240).returncode
        assert code == 0, (tmp_path / f"{name}.err").read_text()[-2000:]

    t0 = time.monotonic()
    run(args, "first")
    run(args[:-1] + ["round_robin"], "again")
    assert time.monotonic() - t0 < 100  # both done before the forked child's 120 s: nothing waited for it


def test_the_readme_scheduler_runs_as_printed(tiny_pipeline, tmp_path, monkeypatch):
    """The README's "Your own scheduler": its file saved as printed in the folder `schedcp` runs from, and its
    command run as printed (on the tiny world's cache instead of the quick one), with no PYTHONPATH."""
    import re
    import shlex
    import sys

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Your own scheduler", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    command = re.search(r"```bash\n(schedcp eval .*?)\n```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 14, "the README's example is meant to be short"
    folder = tmp_path / "work"
    folder.mkdir()
    (folder / "my_scheduler.py").write_text(code)
    monkeypatch.chdir(folder)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(folder))])
    monkeypatch.delitem(sys.modules, "my_scheduler", raising=False)
    args = shlex.split(command)[1:]
    r = runner.invoke(app, [*args, "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert {"max_rate", "greedy", "strongest_unseen"} <= set(s["methods"])
    assert all(0.0 <= v <= 1.0 for v in s["methods"]["strongest_unseen"]["ap70"])
