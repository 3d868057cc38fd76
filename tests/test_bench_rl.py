"""`schedcp bench rl`: every library's DQN on its own single-env path and on the batched path, at the same settings
(one gradient step per finished episode past the warm-up), side by side in one run, with `schedcp train` beside."""

from __future__ import annotations

import json

import pytest
from _helpers import one_line_error

pytest.importorskip("stable_baselines3")
pytest.importorskip("torchrl")
pytest.importorskip("tianshou")

from typer.testing import CliRunner  # noqa: E402

from schedcp_cli.cli import app  # noqa: E402


def test_bench_rl_times_each_library_on_both_paths(tiny_pipeline):
    args = ["bench", "rl", "--episodes", "60", "--envs", "20", "--dataset", "synthetic-tiny",
            "--cache", str(tiny_pipeline)]
    r = CliRunner().invoke(app, [*args, "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res == json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "bench_rl.json").read_text())
    assert set(res["libraries"]) == {"sb3", "torchrl", "tianshou"}
    for lib, summary in res["libraries"].items():
        single, batched = res["runs"][f"{lib}_single"][0], res["runs"][f"{lib}_batched"][0]
        assert single["episodes"] == batched["episodes"] == 60, lib
        assert (single["num_envs"], batched["num_envs"]) == (1, 20), lib
        assert single["validation"] is None or single["validation"]["curve"] == [], lib  # a timed run validates nothing
        # one gradient step per finished episode once the 1,000 warm-up transitions are in: the single path skips
        # its first 24 or 25 episodes (libraries differ on whether the 25th, the 1,000th transition, trains), the
        # batched path its first rollout of 20 episodes (800 transitions)
        assert 60 - 25 <= single["gradient_steps"] <= 60 - 24, (lib, single["gradient_steps"])
        assert batched["gradient_steps"] == 60 - 20, (lib, batched["gradient_steps"])
        assert summary["ratio_batched_to_single"] == pytest.approx(
            batched["episodes_per_s"] / single["episodes_per_s"])
    assert res["schedcp_train_episodes_per_s"] > 0 and res["runs"]["schedcp_train"][0]["episodes"] == 60


def test_bench_rl_refuses_unknown_libraries_and_algorithms(tiny_pipeline):
    base = ["bench", "rl", "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline)]
    r = CliRunner().invoke(app, [*base, "--libraries", "sb3,rllib"])
    one_line_error(r, "--libraries sb3,rllib: expected a comma-separated list of sb3, torchrl, tianshou")
    r = CliRunner().invoke(app, [*base, "--algo", "ppo", "--libraries", "sb3"])
    one_line_error(r, "--algo ppo: expected dqn or qrdqn")
