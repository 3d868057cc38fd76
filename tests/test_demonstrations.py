"""Learning from the label-free reference's schedules: demonstrations searched once per episode, DQfD's large-margin
loss on them, pre-training, and a run that resumes to the same weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from envdata import random_scheduling_data

from schedcp_cli.errors import SchedcpError
from schedcp_cli.rl.ddqn import (
    DDQNAgent,
    DDQNConfig,
    TrainConfig,
    TrainingInterrupted,
    large_margin_loss,
    train_ddqn,
)
from schedcp_cli.rl.demonstrations import demonstrations, reference_schedules
from schedcp_cli.rl.replay import ReplayMemory
from schedcp_cli.scheduling.channel import ChannelConfig
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv
from schedcp_cli.scheduling.episodes import TRAIN_STREAM
from schedcp_cli.scheduling.oracle import OracleConfig, proxy_tables


def _problem(frames=8, seed=2, **env):
    """Random subset tables with teacher tables: vehicles of 1-3 cells on a background."""
    data = random_scheduling_data(frames=frames, n=3, hw=(8, 8), seed=seed)
    rng = np.random.default_rng(seed)
    veh = np.full((frames, data.num_cells), -2)
    for i in range(frames):
        for o, st in enumerate(np.sort(rng.choice(data.num_cells - 3, 4, replace=False))):
            veh[i, st:st + int(rng.integers(1, 4))] = o
    data.teacher_vehicle_of_cell = veh
    data.teacher_box_iou = rng.uniform(0.3, 1.0, data.tau_e.shape).astype(np.float32)
    cfg = EnvConfig(interval_ms=50.0, channel=ChannelConfig(bits_per_cell=512.0), **env)
    return data, SchedulingEnv(data, cfg)


def test_the_large_margin_loss_is_dqfds():
    """J_E = max_a [Q(s, a) + m 1(a != a_E)] - Q(s, a_E): zero where the demonstrated action leads by the margin,
    else the shortfall."""
    q = torch.tensor([[3.0, 1.0, 2.0], [0.0, 0.5, 0.2], [1.0, 1.0, 1.0]])
    a = torch.tensor([0, 0, 2])
    # row 0 leads by 1 >= 0.8: 0; row 1: 0.5 + 0.8 - 0 = 1.3; row 2: 1 + 0.8 - 1 = 0.8
    assert float(large_margin_loss(q, a, 0.8)) == pytest.approx((0.0 + 1.3 + 0.8) / 3)


def test_demonstrations_are_the_references_schedules_replayed_on_fresh_draws_of_their_own():
    """The schedule of each demonstration episode reaches the search's proxy value when replayed (the proxy of the
    final received sets on the teacher tables), beats random schedules of the same episodes on it, sits on channels
    none of the run's training episodes draws, and is the same for the same seed."""
    data, env = _problem()
    tables = proxy_tables(data.tau_e, data.teacher_vehicle_of_cell, env.zeta, OracleConfig(), data.teacher_box_iou)
    mem = ReplayMemory(40 * env.slots, env.obs_dim)
    values = demonstrations(env, 40, 16, 7, 0.95, 1, mem)
    assert mem.size == 40 * env.slots and values.shape == (40,)
    again = ReplayMemory(40 * env.slots, env.obs_dim)
    assert np.array_equal(demonstrations(env, 40, 16, 7, 0.95, 1, again), values)
    assert all(np.array_equal(getattr(mem, k), getattr(again, k)) for k in ("s", "a", "r", "s2", "d"))
    other = ReplayMemory(40 * env.slots, env.obs_dim)
    assert not np.array_equal(demonstrations(env, 40, 16, 8, 0.95, 1, other), values)  # another seed

    # one block replayed by hand: the search's value is reached, and random schedules stay at or below it
    from schedcp_cli.rl.demonstrations import DEMO_SEED_KEY, DEMO_STREAM
    from schedcp_cli.scheduling.episodes import EpisodeSource

    batch = EpisodeSource(data.num_frames, DEMO_STREAM, np.random.default_rng([7, DEMO_SEED_KEY])).draw(16)
    env.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
    acts, value = reference_schedules(env)
    assert np.array_equal(value, values[:16])
    for t in range(env.slots):
        env.step(acts[:, t])
    assert np.allclose(tables.take(batch.frames).value(env.mask), value)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
        for _t in range(env.slots):
            env.step(rng.integers(0, env.n, len(batch.frames)))
        assert (tables.take(batch.frames).value(env.mask) <= value + 1e-9).all()
    # the stored actions are the schedules' (slot-major, as every transition in the memory)
    assert np.array_equal(mem.a[:16 * env.slots], acts.T.reshape(-1))
    # the channels are the demonstration stream's, not the training stream's of the same episode indices
    demo = env.fresh_channel(batch.frames, batch.episodes, DEMO_STREAM).grids_per_slot
    train = env.fresh_channel(batch.frames, batch.episodes, TRAIN_STREAM).grids_per_slot
    assert not np.allclose(demo, train)


def _cfg(**train):
    ddqn = DDQNConfig(hidden=(32, 32, 16), eps_decay_episodes=100, warmup_transitions=100, batch_size=32,
                      **train.pop("ddqn", {}))
    return TrainConfig(**{"episodes": 120, "parallel_episodes": 20, "val_every": 40, "checkpoint_every": 40,
                          "demo_episodes": 60, "ddqn": ddqn, **train})


def _agreement(agent, mem):
    """The share of demonstration states where the greedy action is the demonstrated one."""
    return float((agent.greedy_actions(mem.s[:mem.size]) == mem.a[:mem.size]).mean())


def test_pretraining_on_demonstrations_imitates_the_reference():
    """DQfD's pre-training alone (no episode learnt from yet) makes the greedy policy pick the reference's action on
    most demonstration states; without the margin loss (weight 0) the TD loss alone does not imitate as well."""
    data, env = _problem(frames=12, seed=3)
    mem = ReplayMemory(60 * env.slots, env.obs_dim)
    demonstrations(env, 60, 20, 0, 0.95, 1, mem)
    chance = float(np.bincount(mem.a[:mem.size]).max() / mem.size)  # always the most demonstrated link
    fresh = DDQNAgent(env.obs_dim, env.n, _cfg().ddqn, seed=0)
    agreements = {}
    for weight in (1.0, 0.0):
        cfg = _cfg(episodes=20, demo_pretrain_updates=400, ddqn={"eps_start": 0.0, "eps_end": 0.0, "lr": 1e-3,
                                                                  "demo_weight": weight})
        cfg.ddqn.warmup_transitions = 10 ** 6  # no update from the agent's own episodes: pre-training alone
        agent, st = train_ddqn(env, SchedulingEnv(data, env.cfg), np.arange(4), cfg, seed=0)
        assert len(st.losses) == 400
        agreements[weight] = _agreement(agent, mem)
    assert agreements[1.0] >= 0.8 and agreements[1.0] > chance + 0.1
    assert agreements[1.0] > agreements[0.0] + 0.1
    assert _agreement(fresh, mem) < agreements[1.0] - 0.2


def test_a_run_with_demonstrations_is_reproducible_and_resumes_to_the_same_weights():
    """The same seed gives the same weights; stopped after a checkpoint and continued from it (the demonstrations
    built again, pre-training not repeated), the run ends bit for bit where the uninterrupted one does; without
    demonstrations the run differs."""
    data, env = _problem(frames=12, seed=3)

    def run(cfg, stop_at=None, agent=None, state=None):
        saved = {}
        stop = (lambda: "SIGTERM" if saved.get("episode") == stop_at else None) if stop_at else None

        def keep(agent, st):
            saved.update(agent=agent, state=st, episode=st.episode)

        try:
            return train_ddqn(SchedulingEnv(data, env.cfg), SchedulingEnv(data, env.cfg), np.arange(4), cfg, seed=1,
                              agent=agent, state=state, on_checkpoint=keep, should_stop=stop)
        except TrainingInterrupted:
            return saved["agent"], saved["state"]

    cfg = _cfg(demo_pretrain_updates=30)
    whole, st = run(cfg)
    again, _ = run(_cfg(demo_pretrain_updates=30))
    cut_agent, cut_state = run(_cfg(demo_pretrain_updates=30), stop_at=40)
    assert cut_state.episode == 40
    resumed, st2 = run(_cfg(demo_pretrain_updates=30), agent=cut_agent, state=cut_state)
    assert st2.episode == 120 and st2.curve_returns == st.curve_returns and len(st2.losses) == len(st.losses)
    plain, _ = run(_cfg(demo_episodes=0))
    for k, v in whole.online.state_dict().items():
        assert torch.equal(v, again.online.state_dict()[k])
        assert torch.equal(v, resumed.online.state_dict()[k])
    assert not all(torch.equal(v, plain.online.state_dict()[k]) for k, v in whole.online.state_dict().items())


@pytest.mark.parametrize("fields, message", [
    ({"demo_episodes": 0, "demo_pretrain_updates": 10}, "pre-training needs demonstrations"),
    ({"ddqn": {"fused": True}}, "autograd update only"),
    ({"ddqn": {"demo_fraction": 0.0}}, "at least one row of each memory"),
    ({"ddqn": {"demo_fraction": 1.0}}, "at least one row of each memory"),
])
def test_demonstration_settings_out_of_range_are_one_line_errors(fields, message):
    with pytest.raises(SchedcpError, match=message):
        _cfg(**fields)


def test_demonstrations_refuse_subchannels():
    _, env = _problem(subchannels=2)
    with pytest.raises(SchedcpError, match="one link per slot"):
        demonstrations(env, 4, 4, 0, 0.95, 1, ReplayMemory(4 * env.slots, env.obs_dim))


def test_demonstrations_over_a_bandwidth_range_of_their_own():
    """demo_bandwidth_mix_khz draws each demonstration's bandwidth over its range (the run's mixture elsewhere): the
    episodes' channels are those of fresh draws at those bandwidths, and a range outside the model is refused."""
    from schedcp_cli.rl.demonstrations import DEMO_STREAM
    from schedcp_cli.scheduling.channel import episode_bandwidths_khz

    _, env = _problem(bandwidth_mix_khz=(25.0, 600.0))
    seen = []
    original = env.reset

    def spy(*args, **kwargs):
        out = original(*args, **kwargs)
        seen.append(env.bandwidths_khz.copy())
        return out

    env.reset = spy
    demonstrations(env, 30, 30, 0, 0.95, 1, ReplayMemory(30 * env.slots, env.obs_dim), bandwidth_mix_khz=(25.0, 100.0))
    assert np.array_equal(seen[0], episode_bandwidths_khz((25.0, 100.0), env.cfg.seed, np.arange(30), DEMO_STREAM))
    assert 25.0 <= seen[0].min() and seen[0].max() <= 100.0
    demonstrations(env, 30, 30, 0, 0.95, 1, ReplayMemory(30 * env.slots, env.obs_dim))
    assert seen[1].max() > 100.0  # the run's own mixture
    for bad, message in (((100.0, 25.0),  "low < high"), ((25.0, 1e9), "bandwidth")):
        with pytest.raises(SchedcpError, match=message):
            _cfg(demo_bandwidth_mix_khz=bad)


def test_schedcp_train_with_demonstrations_from_a_config_file(tiny_pipeline, tmp_path):
    """The CLI path: the run reads the teacher tables, builds its demonstrations, stores their settings with the
    agent (a run without them keeps its old signature), and the agent is evaluated like any other."""
    import json

    from typer.testing import CliRunner

    from schedcp_cli.cli import app

    runner = CliRunner()
    cfg = tmp_path / "demo.toml"
    cfg.write_text("[train]\nepisodes = 60\nval_every = 20\nval_frames = 4\ndemo_episodes = 20\n"
                   "demo_pretrain_updates = 10\n[ddqn]\nwarmup_transitions = 50\nbatch_size = 16\n")
    r = runner.invoke(app, ["train", "--config", str(cfg), "--name", "demo", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    stored = json.loads((tiny_pipeline / "synthetic-tiny" / "agents" / "demo" / "seed_0" / "config.json").read_text())
    assert stored["config"]["train"]["demo_episodes"] == 20
    assert stored["config"]["train"]["demo_pretrain_updates"] == 10
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "greedy,demo", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    assert "demo" in json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())["methods"]
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\ndemo_episodes = 20\n[ddqn]\nfused = true\n")
    from _helpers import one_line_error

    one_line_error(runner.invoke(app, ["train", "--config", str(bad), "--cache", str(tiny_pipeline), "--dataset",
                                       "synthetic-tiny"]), "demo_episodes", "fused = false")
