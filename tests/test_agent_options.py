"""Options beyond the paper for the DDQN agent (docs/deviations.md): n-step returns, a dueling head, a learning-rate
schedule, training over a mixture of bandwidths with the bandwidth in the state, the sent-share feature, validation
over several bandwidths, and the CLI / TOML path to all of them."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from envdata import random_scheduling_data
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.errors import SchedcpError
from schedcp_cli.rl.ddqn import (
    DDQNAgent,
    DDQNConfig,
    QNetwork,
    TrainConfig,
    greedy_return,
    learning_rate_at,
    n_step_transitions,
    train_ddqn,
    validation_return,
)
from schedcp_cli.scheduling.channel import ChannelConfig, episode_bandwidths_khz
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv, state_dim

runner = CliRunner()


def small_env(**env_options):
    data = random_scheduling_data(frames=12, n=3, hw=(10, 10), seed=3)
    cfg = EnvConfig(channel=ChannelConfig(bits_per_cell=2048.0), interval_ms=50.0, **env_options)
    return SchedulingEnv(data, cfg), SchedulingEnv(data, cfg)


def tiny_cfg(episodes=300, **ddqn):
    return TrainConfig(episodes=episodes, parallel_episodes=20, val_every=100,
                       ddqn=DDQNConfig(hidden=(32, 32, 16), eps_decay_episodes=200, warmup_transitions=100,
                                       batch_size=32, **ddqn))


def test_n_step_transitions_on_hand_numbers():
    """T = 3 slots, one episode, gamma 0.5, n = 2: R_0 = 1 + 0.5 * 2, R_1 = 2 + 0.5 * 4, R_2 = 4 (cut at the end);
    s' two slots on, done where t + 2 >= 3; n = 1 gives the one-step transitions."""
    states = np.arange(4, dtype=np.float32).reshape(4, 1, 1) * 10  # s_0..s_3 = 0, 10, 20, 30
    actions = np.array([[0], [1], [2]])
    rewards = np.array([[1.0], [2.0], [4.0]], np.float32)
    s, a, r, s2, d = n_step_transitions(states, actions, rewards, 0.5, 2)
    assert r.tolist() == [2.0, 4.0, 4.0]
    assert s[:, 0].tolist() == [0, 10, 20] and s2[:, 0].tolist() == [20, 30, 30]
    assert d.tolist() == [0.0, 1.0, 1.0] and a.tolist() == [0, 1, 2]
    s, a, r, s2, d = n_step_transitions(states, actions, rewards, 0.5, 1)
    assert r.tolist() == [1.0, 2.0, 4.0] and s2[:, 0].tolist() == [10, 20, 30] and d.tolist() == [0, 0, 1]
    # two episodes: slot-major rows, as the one-step path adds them
    two = n_step_transitions(np.repeat(states, 2, axis=1), np.repeat(actions, 2, 1), np.repeat(rewards, 2, 1), 0.5, 2)
    assert two[2].tolist() == [2.0, 2.0, 4.0, 4.0, 4.0, 4.0]


def test_n_step_target_bootstraps_with_gamma_to_the_n():
    cfg = DDQNConfig(hidden=(8,), gamma=0.9, n_step=3)
    assert cfg.bootstrap_discount == pytest.approx(0.729)
    agent = DDQNAgent(4, 3, cfg, seed=0)
    s2 = torch.randn(5, 4)
    with torch.no_grad():
        q_next = agent.target(s2).gather(1, agent.online(s2).argmax(1, keepdim=True)).squeeze(1)
    y = agent.double_q_target(torch.ones(5), s2, torch.tensor([0.0, 0, 0, 0, 1]))
    assert torch.allclose(y, 1.0 + 0.729 * q_next * torch.tensor([1.0, 1, 1, 1, 0]))


def test_n_step_training_fills_memory_with_n_step_returns():
    env, venv = small_env()
    _, st = train_ddqn(env, venv, np.arange(4), tiny_cfg(episodes=40, n_step=3), seed=1)
    assert st.memory.size == 40 * env.slots
    env1, venv1 = small_env()
    _, st1 = train_ddqn(env1, venv1, np.arange(4), tiny_cfg(episodes=40), seed=1)
    # the same first episodes (exploring at random, same generator): 3-step returns differ from 1-step rewards, and
    # the rows done = 1 are the last 3 slots of each interval instead of the last one
    assert st.memory.d[:st.memory.size].sum() == 3 * 40 and st1.memory.d[:st1.memory.size].sum() == 40
    assert not np.allclose(st.memory.r[:200], st1.memory.r[:200])


def test_dueling_head_is_value_plus_centred_advantage_and_trains():
    net = QNetwork(5, 3, (16, 8), dueling=True)
    x = torch.randn(7, 5)
    z = net.net(x)
    a = net.advantage(z)
    assert torch.allclose(net(x), net.value(z) + a - a.mean(1, keepdim=True))
    assert torch.allclose(net(x).mean(1, keepdim=True), net.value(z), atol=1e-6)
    env, venv = small_env()
    agent, st = train_ddqn(env, venv, np.arange(4), tiny_cfg(episodes=200, dueling=True), seed=0)  # fused default
    assert agent.updates == len(st.losses) > 0 and all(math.isfinite(v) for v in st.losses)
    assert agent.online.dueling and set(agent.online.state_dict()) >= {"value.weight", "advantage.weight"}


def test_learning_rate_schedules_run_from_lr_to_lr_end():
    for kind in ("linear", "cosine"):
        cfg = DDQNConfig(lr=1e-3, lr_end=1e-4, lr_schedule=kind)
        assert learning_rate_at(0, 1000, cfg) == pytest.approx(1e-3)
        assert learning_rate_at(1000, 1000, cfg) == pytest.approx(1e-4)
        assert learning_rate_at(500, 1000, cfg) == pytest.approx(5.5e-4)  # both halfway at the midpoint
    assert learning_rate_at(250, 1000, DDQNConfig(lr=1e-3, lr_end=1e-4, lr_schedule="linear")) == pytest.approx(7.75e-4)
    assert learning_rate_at(250, 1000, DDQNConfig(lr=1e-3, lr_end=1e-4, lr_schedule="cosine")) == pytest.approx(
        1e-4 + 9e-4 * 0.5 * (1 + math.cos(math.pi / 4)))
    env, venv = small_env()
    agent, _ = train_ddqn(env, venv, np.arange(4), tiny_cfg(episodes=300, lr_schedule="linear", lr_end=1e-5))
    assert agent.opt.param_groups[0]["lr"] == pytest.approx(1e-5)


def test_mixture_draws_each_episode_a_bandwidth_and_simulates_the_channel_at_it():
    bw = episode_bandwidths_khz((25.0, 600.0), 3, np.arange(2000))
    assert bw.min() >= 25.0 and bw.max() <= 600.0
    assert np.array_equal(bw, episode_bandwidths_khz((25.0, 600.0), 3, np.arange(2000)))  # keyed, reproducible
    assert not np.array_equal(bw, episode_bandwidths_khz((25.0, 600.0), 4, np.arange(2000)))
    # log-uniform: half of the draws below the geometric mean (about 122 kHz)
    assert abs(np.mean(bw < math.sqrt(25 * 600)) - 0.5) < 0.05
    mixed, _ = small_env(bandwidth_mix_khz=(25.0, 600.0), bandwidth_feature=True)
    frames, episodes = np.array([0, 1, 2, 3]), np.array([10, 11, 12, 13])
    obs, _ = mixed.reset(frames, episodes=episodes)
    drawn = episode_bandwidths_khz((25.0, 600.0), 0, episodes)
    assert np.allclose(mixed.bandwidths_khz, drawn)
    assert np.allclose(obs[:, -1], np.log2(drawn / 300.0))
    # each episode's channel is the fixed-bandwidth channel at its drawn bandwidth (the same fading and shadowing)
    for i in range(4):
        fixed, _ = small_env(bandwidth_khz=float(drawn[i]))
        fixed.reset(frames[i:i + 1], episodes=episodes[i:i + 1])
        assert np.allclose(fixed.channel.rate_bps[0], mixed.channel.rate_bps[i], rtol=1e-12)
        assert np.allclose(fixed.channel.grids_per_slot[0], mixed.channel.grids_per_slot[i], rtol=1e-12)
    # paired draws (evaluation, validation) run at bandwidth_khz, mixture or not
    obs, _ = mixed.reset(frames)
    assert np.all(mixed.bandwidths_khz == 300.0) and np.allclose(obs[:, -1], 0.0)


def test_progress_feature_is_each_collaborators_sent_share():
    env, _ = small_env(progress_feature=True, time_feature=True)
    assert env.obs_dim == state_dim(3, time_feature=True, progress_feature=True) == 4 * 3 + 1 + 3
    obs, _ = env.reset(np.arange(4))
    assert np.all(obs[:, -3:] == 0.0)
    for _ in range(3):
        obs, *_ = env.step(np.array([0, 1, 2, 0]))
    assert np.allclose(obs[:, -3:], env.sent / env.c) and obs[:, -3:].max() > 0
    assert np.allclose(obs[:, 12], 3 / env.slots)  # t / T before the progress shares


def test_validation_over_several_bandwidths_is_the_mean_of_their_returns():
    from schedcp_cli.rl.ddqn import greedy_returns_at_bandwidths
    from schedcp_cli.rl.validation import at_bandwidths, one_env_per_bandwidth

    env, venv = small_env(bandwidth_feature=True)
    agent = DDQNAgent(env.obs_dim, env.n, DDQNConfig(hidden=(8,)), seed=0)
    grid = at_bandwidths(venv, (50.0, 300.0, 25.0))
    envs = one_env_per_bandwidth(grid)
    assert [v.cfg.bandwidth_khz for v in envs] == [50.0, 300.0, 25.0] and at_bandwidths(venv, ()) is venv
    each = [greedy_return(agent, v, np.arange(4)) for v in envs]
    assert len(set(each)) == 3
    # the batch of every bandwidth is one environment per bandwidth, bit for bit
    assert greedy_returns_at_bandwidths(agent, grid, np.arange(4)) == each
    assert validation_return(agent, grid, np.arange(4)) == validation_return(agent, envs, np.arange(4))
    assert validation_return(agent, envs, np.arange(4)) == pytest.approx(np.mean(each))


def test_training_validated_in_one_batch_equals_one_environment_per_bandwidth():
    from schedcp_cli.rl.validation import at_bandwidths, one_env_per_bandwidth

    env, venv = small_env(bandwidth_feature=True, time_feature=True, bandwidth_mix_khz=(25.0, 600.0))
    grid = at_bandwidths(venv, (25.0, 100.0, 400.0))
    runs = [train_ddqn(env, val, np.arange(4), tiny_cfg(episodes=300), seed=2)
            for val in (grid, one_env_per_bandwidth(grid))]
    (a, sa), (b, sb) = runs
    assert sa.curve_returns == sb.curve_returns and len(sa.curve_returns) == 4
    assert sa.best_episode == sb.best_episode
    for x, y in zip(a.online.parameters(), b.online.parameters(), strict=True):
        assert torch.equal(x, y)


def test_a_batch_of_bandwidths_resets_each_episode_on_its_paired_draw():
    env, _ = small_env()
    frames = np.array([0, 1, 2, 0, 1])
    bws = np.array([50.0, 50.0, 300.0, 300.0, 25.0])
    env.reset(frames, bandwidths_khz=bws)
    for i, (f, bw) in enumerate(zip(frames, bws, strict=True)):
        alone = env.channel_for(np.array([f]), bw)
        assert np.array_equal(env.channel.grids_per_slot[i], alone.grids_per_slot[0])
        assert np.array_equal(env.channel.fading[i], alone.fading[0])
    assert env.bandwidths_khz.tolist() == bws.tolist()
    with pytest.raises(SchedcpError, match="2 bandwidths for 5 frames"):
        env.reset(frames, bandwidths_khz=bws[:2])


def test_validation_with_the_papers_weights_ignores_the_runs_own():
    from schedcp_cli.rl.validation import at_bandwidths
    from schedcp_cli.scheduling.rewards import RewardConfig

    env, paper = small_env()
    heavy = SchedulingEnv(paper.data, dataclasses.replace(paper.cfg, rewards=RewardConfig(lambda_u=3.0)))
    agent = DDQNAgent(env.obs_dim, env.n, DDQNConfig(hidden=(8,)), seed=0)
    frames = np.arange(4)
    assert greedy_return(agent, heavy, frames) != greedy_return(agent, paper, frames)
    assert greedy_return(agent, at_bandwidths(heavy, (), "paper"), frames) == greedy_return(agent, paper, frames)
    both = at_bandwidths(heavy, (50.0, 300.0), "paper")
    assert both.env.cfg.rewards == RewardConfig()


def test_options_off_by_default_leave_the_signature_and_layout_alone():
    from schedcp_cli.rl.train_config import build_train_config, config_signature, stored_config

    default = config_signature(build_train_config("synthetic-tiny"))
    for key in ("progress_feature", "bandwidth_feature", "bandwidth_mix_khz"):
        assert key not in default
    assert "n_step" not in default["train"]["ddqn"] and "val_bandwidths_khz" not in default["train"]
    plus = build_train_config("synthetic-tiny", {"train": {"bandwidth_mix_khz": [25.0, 600.0], "val_every": 200},
                                                 "ddqn": {"n_step": 3}})
    sig = config_signature(plus)
    assert sig["bandwidth_mix_khz"] == (25.0, 600.0) and sig["train"]["ddqn"]["n_step"] == 3
    assert stored_config(plus)["bandwidth_mix_khz"] == (25.0, 600.0)


def test_train_config_file_sets_the_run_and_reward_then_eval_reads_the_agent(tiny_pipeline, tmp_path):
    toml = tmp_path / "plus.toml"
    toml.write_text('[train]\nbandwidth_mix_khz = [25.0, 600.0]\nbandwidth_feature = true\nprogress_feature = true\n'
                    'val_bandwidths_khz = [50.0, 300.0]\nepisodes = 150\n\n[ddqn]\nn_step = 3\ndueling = true\n\n'
                    '[reward]\nlambda_u = 1.0\n')
    r = runner.invoke(app, ["train", "--config", str(toml), "--name", "plus", "--dataset", "synthetic-tiny",
                            "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    assert "25-600 kHz mixture" in r.output
    d = tiny_pipeline / "synthetic-tiny"
    cfg = json.loads((d / "agents" / "plus" / "seed_0" / "config.json").read_text())["config"]
    assert cfg["bandwidth_mix_khz"] == [25.0, 600.0] and cfg["bandwidth_feature"] and cfg["progress_feature"]
    assert cfg["rewards"]["lambda_u"] == 1.0 and cfg["train"]["ddqn"]["n_step"] == 3 and cfg["train"]["ddqn"]["dueling"]
    assert cfg["train"]["episodes"] == 150 and cfg["train"]["val_bandwidths_khz"] == [50.0, 300.0]
    # an option given on the command line overrides the file
    r = runner.invoke(app, ["train", "--config", str(toml), "--name", "plus_u3", "--lambda-u", "3", "--episodes",
                            "100", "--no-progress-feature", "--dataset", "synthetic-tiny", "--cache",
                            str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    cfg = json.loads((d / "agents" / "plus_u3" / "seed_0" / "config.json").read_text())["config"]
    assert cfg["rewards"]["lambda_u"] == 3.0 and cfg["progress_feature"] is False and cfg["train"]["episodes"] == 100
    # the agent reads its own state (bandwidth, sent shares) beside methods that read eq. (state) only
    r = runner.invoke(app, ["eval", "--bandwidth", "50,300kHz", "--methods", "plus,round_robin", "--dataset",
                            "synthetic-tiny", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    res = json.loads((d / "results" / "eval.json").read_text())["methods"]
    assert all(0.0 <= v <= 1.0 for v in res["plus"]["ap70"])


@pytest.mark.parametrize("text,needle", [
    ("[train]\nseed = 3\n", "[train]: unknown key 'seed'"),
    ("[train]\nbandwidth_mix_khz = [600.0, 25.0]\n", "low < high"),
    ("[train]\nbandwidth_mix_khz = [5.0, 600.0]\n", "outside the channel model's range"),
    ("[train]\nval_bandwidths_khz = [1e9]\n", "outside the channel model's range"),
    ("[ddqn]\nn_step = 0\n", "n_step"),
    ("[ddqn]\nlr_schedule = \"step\"\n", "lr_schedule"),
    ("[reward]\nlambda_q = 1.0\n", "lambda_q"),
])
def test_bad_agent_options_are_one_line_errors(tiny_pipeline, tmp_path, text, needle):
    toml = tmp_path / "bad.toml"
    toml.write_text(text)
    r = runner.invoke(app, ["train", "--config", str(toml), "--episodes", "10", "--dataset", "synthetic-tiny",
                            "--cache", str(tiny_pipeline)])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output


def test_dueling_agent_checkpoint_loads_for_evaluation(tmp_path):
    from schedcp_cli.rl.agents import load_agent_policy, save_agent
    from schedcp_cli.rl.train_config import build_train_config

    cfg = build_train_config("synthetic-tiny", {"train": {"episodes": 60, "parallel_episodes": 20},
                                                "ddqn": {"dueling": True, "hidden": [16, 8, 8], "warmup_transitions": 50,
                                                         "batch_size": 16}})
    env, venv = small_env()
    agent, st = train_ddqn(env, venv, np.arange(4), cfg.train, seed=0)
    out = tmp_path / "agents" / "duel" / "seed_0"
    out.mkdir(parents=True)
    save_agent(out, cfg, "sig", "features.h5", env.obs_dim, env.n, agent, st, "val", 4)
    policy = load_agent_policy(out.parent, 0, weights="final")
    assert policy.agent.online.dueling
    obs = np.random.default_rng(0).normal(size=(5, env.obs_dim)).astype(np.float32)
    assert np.allclose(policy.agent.q_values(obs), agent.q_values(obs))
    assert dataclasses.asdict(policy.agent.cfg)["dueling"] is True


def test_a_weight_averaged_run_stopped_between_snapshots_resumes_to_the_same_average(tiny_pipeline, tmp_path):
    """[train] average_last = 3, average_every = 20 over 120 episodes: SIGTERM after episode 80 (two snapshots
    still to come after it, one already taken at 80); the resumed run keeps the same averaged weights and validation
    return as an uninterrupted run, bit for bit; resuming with another episode budget is refused in one line."""
    import os
    import signal

    from _helpers import one_line_error

    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.rl.agents import run_train
    from schedcp_cli.rl.train_config import build_train_config

    sections = {"train": {"reward": "label-free", "episodes": 120, "parallel_episodes": 10, "val_every": 20,
                          "checkpoint_every": 40, "average_last": 3, "average_every": 20},
                "ddqn": {"hidden": [16, 16, 8], "warmup_transitions": 100, "batch_size": 16,
                         "eps_decay_episodes": 60}}
    whole = run_train(build_train_config("synthetic-tiny", sections, name="whole"), tiny_pipeline)
    cut_cfg = build_train_config("synthetic-tiny", sections, name="cut")

    def stop_after_80(state, metrics):
        if state.episode == 80:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(SchedcpError, match="stopped by SIGTERM at episode 90"):
        run_train(cut_cfg, tiny_pipeline, on_progress=stop_after_80)
    cut = run_train(cut_cfg, tiny_pipeline, resume=True)
    a, b = (torch.load(r.agent_dir / "checkpoint.pt", weights_only=True) for r in (whole, cut))
    assert a["state"]["best_episode"] == b["state"]["best_episode"] == 120
    assert a["state"]["best_return"] == b["state"]["best_return"]
    kept = json.loads((whole.agent_dir / "curve.json").read_text())["kept"]  # what eval schedules with, said
    assert kept == {"weights": "the mean of the last 3 snapshots, every 20 episodes", "episode": 120,
                    "val_return": a["state"]["best_return"]}
    for k in a["best_online"]:
        assert torch.equal(a["best_online"][k], b["best_online"][k])
    # another episode budget: the snapshots belong to 120 episodes
    toml = tmp_path / "t.toml"
    toml.write_text("[train]\nparallel_episodes = 10\nval_every = 20\ncheckpoint_every = 40\naverage_last = 3\n"
                    "average_every = 20\n[ddqn]\nhidden = [16, 16, 8]\nwarmup_transitions = 100\nbatch_size = 16\n"
                    "eps_decay_episodes = 60\n")
    r = runner.invoke(app, ["train", "--config", str(toml), "--episodes", "160", "--name", "cut", "--resume",
                            "--dataset", "synthetic-tiny", "--cache", str(tiny_pipeline)])
    one_line_error(r, "weight average", "--episodes 120")
