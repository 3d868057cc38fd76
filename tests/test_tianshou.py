"""Tianshou on the batched environment: its `Collector` steps `SchedulingTianshouEnv` (E episodes per numpy step)
and stores what a DQN needs, a training step runs on it, and `examples/tianshou_dqn.py` trains a few hundred
episodes, keeps its best validation network and comes back through `schedcp eval` by the Q-network plug-in."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("tianshou")

from envdata import random_scheduling_data  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from schedcp_cli.cli import app  # noqa: E402
from schedcp_cli.errors import SchedcpError  # noqa: E402
from schedcp_cli.rl.tianshou import SchedulingTianshouEnv  # noqa: E402
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_collector_stores_whole_intervals_with_fresh_channels():
    from tianshou.algorithm import DQN
    from tianshou.algorithm.algorithm_base import policy_within_training_step
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.utils.net.common import Net

    data = random_scheduling_data(frames=5, n=3)
    cfg = EnvConfig(interval_ms=20.0)  # T = 4 slots
    env = SchedulingTianshouEnv(data, 4, cfg, seed=3)
    net = Net(state_shape=env.observation_space[0].shape, action_shape=3, hidden_sizes=[16, 16])
    policy = DiscreteQLearningPolicy(model=net, action_space=env.action_space[0], eps_training=1.0)
    algo = DQN(policy=policy, optim=AdamOptimizerFactory(lr=1e-3), gamma=0.95, target_update_freq=5, is_double=True)
    buf = VectorReplayBuffer(1000, len(env))
    collector = Collector(algo, env, buf, exploration_noise=True)
    collector.reset()
    stats = collector.collect(n_step=3 * 4 * 4)
    assert stats.n_collected_episodes == 12 and len(buf) == 48
    # per stored episode: done at its fourth step only, and the rewards are the environment's own on its channel
    idx = np.sort(buf.sample_indices(0))  # every stored transition, each episode's in order
    b = buf[idx]
    assert len(idx) == 48 and b.done.sum() == 12
    by_env = {}
    for i in range(len(idx)):
        by_env.setdefault(int(b.info["env_id"][i]), []).append(i)
    first = by_env[0][:4]
    assert b.done[first].tolist() == [False, False, False, True]
    np.testing.assert_array_equal(b.obs_next[first[:3]], b.obs[first[1:]])  # s' is the next step's s
    # the channel of episode 0 of the stream, replayed alone, gives the same rewards for the same actions
    alone = SchedulingEnv(data, cfg)
    alone.reset(np.array([int(b.info["frame"][first[0]])]), episodes=np.array([0]), stream=env.source.stream)
    for i in first:
        _, r, _, _ = alone.step(np.array([int(b.act[i])]))
        assert float(r[0]) == pytest.approx(float(b.rew[i]), abs=1e-6)
    with policy_within_training_step(policy):
        loss = algo.update(buffer=buf, sample_size=16).loss
    assert np.isfinite(loss)
    with pytest.raises(SchedcpError, match="start and end together"):
        env.reset(env_id=[0, 1])


def test_example_trains_validates_and_schedcp_eval_compares(tiny_pipeline, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    sys.modules.pop("tianshou_dqn", None)
    import tianshou_dqn

    paths = [tianshou_dqn.train_one(tiny_pipeline, "synthetic-tiny", k, episodes=200, envs=20, reward="label-free")
             for k in (0, 1)]
    info = json.loads(paths[0].with_suffix(".json").read_text())
    assert info["episodes"] == 200 and [e for e, _ in info["validation"]["curve"]] == [0, 100, 200]
    # the first rollout explores at epsilon 1 (Tianshou explores only inside a training step): every collaborator
    # about equally often, not the greedy action of an untrained network
    acts = np.asarray(info["first_rollout_actions"], float)
    assert acts.sum() == 20 * 40 and (acts / acts.sum()).min() > 0.15, acts
    cmd = tianshou_dqn.eval_command(tiny_pipeline, "synthetic-tiny", 2, "max_rate", "300kHz")
    r = CliRunner().invoke(app, cmd[3:])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert s["methods"]["tianshou_dqn"]["ap50"][0] is not None and s["paired"]["kinds"]["tianshou_dqn"] == "trained"


def test_the_update_clips_the_gradient_norm_as_schedcp_train_does():
    """Observations 10,000 times the environment's make a gradient far above ``schedcp train``'s clip of 10: every
    optimiser step of clipped_dqn sees a norm of at most 10, Tianshou's plain DQN the raw norm."""
    import torch
    from tianshou.algorithm import DQN
    from tianshou.algorithm.algorithm_base import policy_within_training_step
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.utils.net.common import Net

    from schedcp_cli.rl.ddqn import DDQNConfig
    from schedcp_cli.rl.tianshou import clipped_dqn

    def norms_seen(make_algo) -> list[float]:
        torch.manual_seed(0)
        env = SchedulingTianshouEnv(random_scheduling_data(frames=5, n=3), 4, EnvConfig(interval_ms=20.0), seed=3)
        net = Net(state_shape=env.observation_space[0].shape, action_shape=3, hidden_sizes=[16, 16])
        policy = DiscreteQLearningPolicy(model=net, action_space=env.action_space[0], eps_training=1.0)
        algo = make_algo(policy)
        buf = VectorReplayBuffer(1000, len(env))
        Collector(algo, env, buf, exploration_noise=True).collect(n_step=48, reset_before_collect=True)
        buf.obs[:] = buf.obs * 1e4  # (the Huber loss bounds the output's gradient: inflate the inputs instead)
        buf.obs_next[:] = buf.obs_next * 1e4
        seen: list[float] = []
        optim = algo.optim._optim
        step = optim.step

        def recording_step(*args, **kwargs):
            grads = [p.grad.norm() for p in net.parameters() if p.grad is not None]
            seen.append(float(torch.linalg.vector_norm(torch.stack(grads))))
            return step(*args, **kwargs)

        optim.step = recording_step
        with policy_within_training_step(policy):
            for _ in range(3):
                algo.update(buffer=buf, sample_size=16)
        env.close()
        return seen

    clip = DDQNConfig().grad_clip
    clipped = norms_seen(clipped_dqn)
    plain = norms_seen(lambda policy: DQN(policy=policy, optim=AdamOptimizerFactory(lr=5e-4), gamma=0.95,
                                          target_update_freq=10, is_double=True, huber_loss_delta=1.0))
    assert len(clipped) == 3 and all(n <= clip * (1 + 1e-5) for n in clipped)
    assert min(plain) > 10 * clip
