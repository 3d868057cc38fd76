"""Stable-Baselines3 on the batched environment: the VecEnv contract as SB3 uses it, and the example end to end
(train a few thousand steps, save, then one `schedcp eval` with the model plugged in by import path)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from _helpers import one_line_error

pytest.importorskip("stable_baselines3")

from envdata import random_scheduling_data  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.vec_env import VecCheckNan, VecMonitor  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from schedcp_cli.cli import app  # noqa: E402
from schedcp_cli.rl.sb3 import SB3Scheduler, SchedulingVecEnv, dqn_settings  # noqa: E402
from schedcp_cli.scheduling.env import EnvConfig  # noqa: E402
from schedcp_cli.scheduling.gym_env import SchedulingGymEnv  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def small_settings(steps_per_episode: int, envs: int, episodes: int) -> dict:
    kw = dqn_settings(episodes, steps_per_episode, envs)
    kw.update(learning_starts=200, buffer_size=20_000)
    kw["policy_kwargs"]["net_arch"] = [32, 32]
    return kw


@pytest.mark.filterwarnings("error")  # a checker that only warns has not passed
def test_sb3_checks_the_single_env():
    check_env(SchedulingGymEnv(random_scheduling_data(frames=4, n=3), EnvConfig(interval_ms=25.0)))


def test_vec_env_follows_sb3s_contract_in_dqn_training():
    """A real DQN run of 3,000 transitions: every stored transition is consistent (with t/T in the state, s' of a
    terminal step is the interval's last state, t/T = 1, never the next episode's first), episodes are counted
    by SB3's monitor, rewards match the single env replayed on the same frame and actions."""
    data = random_scheduling_data(frames=5, n=3)
    cfg = EnvConfig(interval_ms=50.0, time_feature=True)  # T = 10 slots
    envs, slots = 6, cfg.slots
    venv = VecCheckNan(VecMonitor(SchedulingVecEnv(data, envs, cfg, seed=1)), raise_exception=True)
    model = DQN("MlpPolicy", venv, seed=0, device="cpu", **small_settings(slots, envs, 50))
    model.learn(total_timesteps=3000)
    assert model.num_timesteps >= 3000 and model.num_timesteps % (envs * slots) == 0  # whole rollouts of E
    episodes = model.num_timesteps // slots
    assert model._n_updates > 0 and model._n_updates == model._n_updates // envs * envs  # envs updates a rollout
    ep = list(model.ep_info_buffer)
    assert len(ep) == min(episodes, 100) and all(e["l"] == slots for e in ep)
    buf = model.replay_buffer
    n = buf.pos if not buf.full else buf.buffer_size
    obs, nxt = buf.observations[:n], buf.next_observations[:n]
    done = buf.dones[:n].astype(bool)
    assert done.sum() == episodes and not buf.timeouts[:n].any()
    t_obs, t_nxt = obs[..., -1], nxt[..., -1]
    assert np.all(t_nxt[done] == 1.0)  # terminal_observation stored as s'
    np.testing.assert_allclose(t_nxt[~done], t_obs[~done] + 1.0 / slots, atol=1e-6)
    assert np.all(t_obs < 1.0)
    np.testing.assert_array_equal(nxt[:-1][~done[:-1]], obs[1:][~done[:-1]])  # s' is the next step's s
    # one episode against the environment replayed alone on the same frame and channel key (episode, stream)
    inner = venv.unwrapped
    venv.reset()
    frame = inner.reset_infos[2]["frame"]
    episode, stream = inner.source.next_episode - envs + 2, inner.source.stream
    from schedcp_cli.scheduling.env import SchedulingEnv

    alone = SchedulingEnv(data, cfg)
    alone.reset(np.array([frame]), episodes=np.array([episode]), stream=stream)
    rewards = []
    for k in range(slots):
        a = np.full(envs, k % 3)
        o, r, d, infos = inner.step(a)
        s1, r1, term, _ = alone.step(np.array([k % 3]))
        rewards.append((r[2], r1[0]))
    assert d.all() and term and "terminal_observation" in infos[2]
    np.testing.assert_array_equal(infos[2]["terminal_observation"], s1[0])
    assert all(abs(a - b) < 1e-6 for a, b in rewards)


def test_vec_env_seeding():
    data = random_scheduling_data(frames=7, n=2)

    def frames_after(seed):
        v = SchedulingVecEnv(data, 4, EnvConfig(interval_ms=10.0))
        v.seed(seed)
        v.reset()
        return [i["frame"] for i in v.reset_infos]

    assert frames_after(3) == frames_after(3)
    assert frames_after(3) != frames_after(4) or frames_after(3) != frames_after(5)


@pytest.mark.parametrize("algo", ["dqn", "qrdqn"])
def test_scheduler_plugin_matches_the_model(tmp_path, algo):
    data = random_scheduling_data(frames=4, n=3)
    cfg = EnvConfig(interval_ms=20.0)
    kwargs = small_settings(cfg.slots, 4, 20)
    if algo == "qrdqn":
        Algo = pytest.importorskip("sb3_contrib").QRDQN
        kwargs["policy_kwargs"]["n_quantiles"] = 7
    else:
        Algo = DQN
    model = Algo("MlpPolicy", SchedulingVecEnv(data, 4, cfg), seed=0, device="cpu", **kwargs)
    model.learn(400)
    model.save(tmp_path / "m.zip")
    pol = SB3Scheduler(str(tmp_path / "m.zip"))
    assert (pol.algo, pol.n_quantiles) == (algo, 7 if algo == "qrdqn" else 1)
    from schedcp_cli.scheduling.env import SchedulingEnv

    env = SchedulingEnv(data, cfg)
    obs, info = env.reset(np.arange(4))
    pol.reset(env)
    np.testing.assert_array_equal(pol.act(obs, info), model.predict(obs, deterministic=True)[0])
    with pytest.raises(Exception, match="the environment has 13 observations"):
        SB3Scheduler(str(tmp_path / "m.zip"), time_feature=True).reset(SchedulingEnv(data, EnvConfig(
            interval_ms=20.0, time_feature=True)))


def test_example_trains_saves_and_schedcp_eval_compares(tiny_pipeline, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    sys.modules.pop("sb3_dqn", None)
    import sb3_dqn

    root = tiny_pipeline
    paths = [sb3_dqn.train_one(root, "synthetic-tiny", "dqn", k, episodes=100, envs=20, reward="label-free")
             for k in (0, 1)]
    info = json.loads(paths[0].with_suffix(".json").read_text())
    assert info["episodes"] == 100 and info["gradient_steps"] > 0
    # validated as schedcp train does (episodes 0, 100), the best network kept in the generic format
    assert [e for e, _ in info["validation"]["curve"]] == [0, 100]
    assert info["validation"]["best_return"] == max(r for _, r in info["validation"]["curve"])
    assert paths[0].with_suffix(".best.qnet.pt").is_file()
    cmd = sb3_dqn.eval_command(root, "synthetic-tiny", "dqn", 2, "max_rate,schedcp", "300kHz")
    r = CliRunner().invoke(app, cmd[3:])  # the same command line, in this process
    assert r.exit_code == 0, r.output
    s = json.loads((root / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert "sb3_dqn" in s["methods"] and s["seeds"] == 2
    assert s["methods"]["sb3_dqn"]["ap50"][0] is not None and s["methods"]["sb3_dqn"]["rate_mbps"][0] > 0
    r = CliRunner().invoke(app, [*cmd[3:-1], "sb3_dqn.model=/nowhere/m_{seed}.pt"])
    one_line_error(r, "/nowhere/m_0.pt: no such Q-network file")


def test_one_q_network_plugin_for_any_library(tmp_path):
    """An SB3 model exported with q_network_layers / save_q_network acts through QNetworkScheduler exactly as
    through SB3Scheduler; a hand-written nn.Sequential too; bad files and layouts are one-line errors."""
    import torch

    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.rl.plugins import QNetworkScheduler, q_network_layers, save_q_network
    from schedcp_cli.scheduling.env import SchedulingEnv

    data = random_scheduling_data(frames=4, n=3)
    cfg = EnvConfig(interval_ms=20.0)
    model = DQN("MlpPolicy", SchedulingVecEnv(data, 4, cfg), seed=0, device="cpu", **small_settings(cfg.slots, 4, 20))
    model.learn(400)
    model.save(tmp_path / "m.zip")
    save_q_network(tmp_path / "m.qnet.pt", q_network_layers(model.policy.q_net), collaborators=3)
    env = SchedulingEnv(data, cfg)
    obs, info = env.reset(np.arange(4))
    via_sb3, generic = SB3Scheduler(str(tmp_path / "m.zip")), QNetworkScheduler(str(tmp_path / "m.qnet.pt"))
    for pol in (via_sb3, generic):
        pol.reset(env)
    np.testing.assert_array_equal(generic.q_values(obs), via_sb3.q_values(obs))
    np.testing.assert_array_equal(generic.act(obs, info), model.predict(obs, deterministic=True)[0])
    # a plain torch module, trained anywhere: absent collaborators are never chosen
    net = torch.nn.Sequential(torch.nn.Linear(12, 8), torch.nn.ReLU(), torch.nn.Linear(8, 3))
    with torch.no_grad():
        net[2].bias.copy_(torch.tensor([0.0, 0.0, 100.0]))  # prefers collaborator 2
    save_q_network(tmp_path / "h.pt", q_network_layers(net), collaborators=3)
    hand = QNetworkScheduler(str(tmp_path / "h.pt"))
    hand.reset(env)
    present = info["present"].copy()
    present[0, 2] = False
    acts = hand.act(obs, {**info, "present": present, "action_mask": present})
    assert acts[0] != 2 and all(a == 2 for a in acts[1:] if present[1:, 2].all())
    with pytest.raises(SchedcpError, match="Conv1d is not a Linear or ReLU layer"):
        q_network_layers(torch.nn.Sequential(torch.nn.Conv1d(1, 1, 1)))
    with pytest.raises(SchedcpError, match="observation of 2 collaborators has 8"):
        save_q_network(tmp_path / "x.pt", q_network_layers(net), collaborators=2)
    with torch.no_grad():
        net[0].weight[0, 0] = float("nan")
    save_q_network(tmp_path / "nan.pt", q_network_layers(net), collaborators=3)
    with pytest.raises(SchedcpError, match="not finite"):
        QNetworkScheduler(str(tmp_path / "nan.pt"))
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(SchedcpError, match="not a readable Q-network file"):
        QNetworkScheduler(str(tmp_path / "junk.pt"))
    # the layout comes from the file: in an environment whose own state has t/T, the plug-in still reads its own
    timed = SchedulingEnv(data, EnvConfig(interval_ms=20.0, time_feature=True))
    obs_t, info_t = timed.reset(np.arange(4))
    generic.reset(timed)
    np.testing.assert_array_equal(generic.act(obs_t, info_t), model.predict(obs, deterministic=True)[0])
    with pytest.raises(SchedcpError, match="the environment has 8 observations and 2 actions"):
        generic.reset(SchedulingEnv(random_scheduling_data(frames=2, n=2), cfg))


@pytest.mark.parametrize("algo", ["dqn", "qrdqn"])
def test_the_target_is_copied_every_ten_updates_not_during_collection(algo):
    """``schedcp train`` copies its target after every 10th update. SB3 copies in ``_on_step`` (collection, by env
    steps): on the batched env that is once per burst of E updates. target_every_updates: after each single update
    the target equals the online network exactly when the update count is a multiple of 10, and collection steps
    never copy."""
    import torch

    from schedcp_cli.rl.sb3 import target_every_updates

    if algo == "qrdqn":
        sb3_contrib = pytest.importorskip("sb3_contrib")
        base, nets = sb3_contrib.QRDQN, ("quantile_net", "quantile_net_target")
    else:
        base, nets = DQN, ("q_net", "q_net_target")
    data = random_scheduling_data(frames=5, n=3)
    cfg = EnvConfig(interval_ms=20.0)  # T = 4 slots
    kw = small_settings(cfg.slots, 4, 30)
    if algo == "qrdqn":
        kw["policy_kwargs"]["n_quantiles"] = 5
    model = target_every_updates(base, 10)("MlpPolicy", SchedulingVecEnv(data, 4, cfg), seed=0, device="cpu", **kw)
    model.learn(total_timesteps=80 * cfg.slots)  # fills the buffer past learning_starts; some bursts of 4 updates

    def same() -> bool:
        online, target = (getattr(model, n) for n in nets)
        return all(torch.equal(a, b) for a, b in zip(online.parameters(), target.parameters(), strict=True))

    seen = []
    for _ in range(25):
        model.train(gradient_steps=1, batch_size=16)
        seen.append((model._n_updates, same()))
    assert all(eq == (n % 10 == 0) for n, eq in seen), seen
    assert sum(eq for _, eq in seen) >= 2
    while model._n_updates % 10 == 0:
        model.train(gradient_steps=1, batch_size=16)
    for _ in range(50):  # collection steps: SB3's own copy is off
        model._on_step()
    assert not same()
