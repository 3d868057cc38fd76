"""The DDQN agent: schedule, replay memory, double-Q target, determinism, and that it learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from envdata import random_scheduling_data

from schedcp_cli.rl.ddqn import DDQNAgent, DDQNConfig, ReplayMemory, TrainConfig, epsilon_at, train_ddqn
from schedcp_cli.scheduling.channel import ChannelConfig
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv


def test_epsilon_schedule_is_the_papers():
    cfg = DDQNConfig()
    assert epsilon_at(0, cfg) == 1.0
    assert epsilon_at(8000, cfg) == pytest.approx(0.51)
    assert epsilon_at(16000, cfg) == pytest.approx(0.02)
    assert epsilon_at(25000, cfg) == pytest.approx(0.02)


def test_replay_memory_wraps_around():
    m = ReplayMemory(5, 2)
    for k in range(3):
        m.add(np.full((3, 2), k), np.full(3, k), np.full(3, k), np.full((3, 2), k), np.zeros(3))
    assert m.size == 5 and m.pos == 4
    assert sorted(m.a.tolist()) == [1, 1, 2, 2, 2]


def test_double_q_target_uses_online_argmax_and_target_value():
    agent = DDQNAgent(2, 3, DDQNConfig(hidden=(4,), gamma=0.5), seed=0)
    with torch.no_grad():
        for net, bias in ((agent.online, [0.0, 5.0, 1.0]), (agent.target, [7.0, 2.0, 9.0])):
            for p in net.parameters():
                p.zero_()
            net.net[-1].bias.copy_(torch.tensor(bias))
    y = agent.double_q_target(torch.tensor([1.0, 1.0]), torch.zeros(2, 2), torch.tensor([0.0, 1.0]))
    # online argmax is action 1; the target network values it at 2.0; the second transition is terminal
    assert y.tolist() == pytest.approx([1.0 + 0.5 * 2.0, 1.0])


@pytest.mark.parametrize("loss,clip,dueling", [("huber", 10.0, False), ("huber", 1e-3, False), ("mse", 10.0, False),
                                               ("huber", 10.0, True), ("huber", 1e-3, True), ("mse", 10.0, True)])
def test_fused_update_is_the_autograd_step(loss, clip, dueling):
    """The hand-fused forward / backward / clip / Adam equals the autograd reference step by step (clip 1e-3:
    the norm clip is active on every step; a fifth of the transitions are terminal), with a plain or a dueling
    head."""
    from schedcp_cli.rl.fused import FusedUpdate

    cfg = DDQNConfig(hidden=(20, 12, 8), loss=loss, grad_clip=clip, gamma=0.9, dueling=dueling)
    fused, reference = DDQNAgent(5, 3, cfg, seed=1), DDQNAgent(5, 3, cfg, seed=1)
    step = FusedUpdate(fused)
    rng = np.random.default_rng(0)
    for k in range(25):
        batch = (rng.normal(size=(16, 5)).astype(np.float32), rng.integers(0, 3, 16),
                 rng.normal(scale=3.0, size=16).astype(np.float32), rng.normal(size=(16, 5)).astype(np.float32),
                 (rng.random(16) < 0.2).astype(np.float32))
        assert step(batch) == pytest.approx(reference.update(batch), rel=1e-5, abs=1e-7)
        if k % 5 == 4:
            fused.sync_target()
            reference.sync_target()
    assert fused.updates == reference.updates == 25
    for a, b in zip(fused.online.parameters(), reference.online.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(fused.online.net[0].weight, DDQNAgent(5, 3, cfg, seed=1).online.net[0].weight)
    if dueling:  # both heads were trained
        fresh = DDQNAgent(5, 3, cfg, seed=1).online
        assert not torch.equal(fused.online.value.weight, fresh.value.weight)
        assert not torch.equal(fused.online.advantage.bias, fresh.advantage.bias)


def test_optimiser_state_of_per_layer_checkpoints_is_converted():
    """Checkpoints whose Adam state is per layer tensor resume with the same moments on the flat parameter."""
    cfg = DDQNConfig(hidden=(6, 4), lr=1e-2)
    agent = DDQNAgent(3, 2, cfg, seed=0)
    params = [p.detach().clone().requires_grad_(True) for p in agent.online.parameters()]
    old = torch.optim.Adam(params, lr=cfg.lr)
    for p in params:
        p.grad = torch.randn_like(p)
    old.step()
    sd = agent.state_dict()
    sd["opt"] = old.state_dict()
    resumed = DDQNAgent(3, 2, cfg, seed=0)
    resumed.load_state_dict(sd)
    st = resumed.opt.state_dict()["state"][0]
    assert torch.equal(st["exp_avg"], torch.cat([old.state[p]["exp_avg"].reshape(-1) for p in params]))
    assert torch.equal(st["exp_avg_sq"], torch.cat([old.state[p]["exp_avg_sq"].reshape(-1) for p in params]))
    assert float(st["step"]) == 1.0


def small_setup(seed=0):
    data = random_scheduling_data(frames=12, n=3, hw=(10, 10), seed=3)
    cfg = EnvConfig(channel=ChannelConfig(bits_per_cell=2048.0), interval_ms=50.0)
    return data, SchedulingEnv(data, cfg), SchedulingEnv(data, cfg)


def tiny_train_cfg(episodes=300):
    return TrainConfig(episodes=episodes, parallel_episodes=20, val_every=100,
                       ddqn=DDQNConfig(hidden=(32, 32, 16), eps_decay_episodes=200, warmup_transitions=100,
                                       batch_size=32))


def test_same_seed_same_weights_bit_identical():
    _, env, venv = small_setup()
    a1, s1 = train_ddqn(env, venv, np.arange(4), tiny_train_cfg(), seed=5)
    _, env, venv = small_setup()
    a2, s2 = train_ddqn(env, venv, np.arange(4), tiny_train_cfg(), seed=5)
    for p, q in zip(a1.online.state_dict().values(), a2.online.state_dict().values(), strict=True):
        assert torch.equal(p, q)
    assert s1.curve_returns == s2.curve_returns
    _, env, venv = small_setup()
    a3, _ = train_ddqn(env, venv, np.arange(4), tiny_train_cfg(), seed=6)
    assert not all(torch.equal(p, q) for p, q in zip(a1.online.state_dict().values(),
                                                     a3.online.state_dict().values(), strict=True))


def _flat(net):
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()]).clone()


def test_curve_every_val_every_episodes_and_target_sync_count(monkeypatch):
    """Validation every 100 episodes (and at 0). The target network, observed before every update (one per
    episode, from the first episode on), changes only right after an episode that is a multiple of ``target_every``
    (10), and then equals the online network: 29 copies seen between updates and the 30th at the end of a
    300-episode run, which ends with the two equal; a 295-episode run shows the same 29 copies and ends 5 updates
    after the last, with the two apart."""
    from schedcp_cli.rl.ddqn import DDQNAgent

    seen = []  # (target, online) parameters as each update starts
    real = DDQNAgent.update  # the default update (autograd)

    def observed(self, *args, **kwargs):
        seen.append((_flat(self.target), _flat(self.online)))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(DDQNAgent, "update", observed)

    def copies(agent):
        """The updates (1-based) before which the target had changed since the previous one."""
        changed = [u + 1 for u in range(1, len(seen)) if not torch.equal(seen[u][0], seen[u - 1][0])]
        for u in changed:
            assert torch.equal(seen[u - 1][0], seen[u - 1][1]), u  # the change is a copy of the online network
        return changed

    _, env, venv = small_setup()
    cfg = tiny_train_cfg(episodes=300)
    agent, st = train_ddqn(env, venv, np.arange(4), cfg)
    every = cfg.ddqn.target_every
    assert st.curve_episodes == [0, 100, 200, 300]
    assert st.episode == 300
    assert agent.updates == len(st.losses) == len(seen) == 300  # one update per episode, from the first
    assert copies(agent) == list(range(every + 1, 300, every)) and len(copies(agent)) == 29
    final_target = _flat(agent.target)
    assert not torch.equal(final_target, seen[-1][0])  # the 30th copy, after the last update
    assert torch.equal(final_target, _flat(agent.online))

    seen.clear()
    cfg = tiny_train_cfg(episodes=295)
    cfg.parallel_episodes = 5
    cfg.ddqn.warmup_transitions = 5 * env.slots  # the first block fills the warm-up: updates from episode 1 on
    _, env, venv = small_setup()
    agent, _ = train_ddqn(env, venv, np.arange(4), cfg)
    assert agent.updates == len(seen) == 295
    assert copies(agent) == list(range(every + 1, 295, every)) and len(copies(agent)) == 29
    assert torch.equal(_flat(agent.target), seen[290][0])  # no copy after episode 290: 5 updates since
    assert not torch.equal(_flat(agent.target), _flat(agent.online))


@pytest.mark.slow
def test_checkpoints_every_500_episodes_by_default():
    """A training with every setting at its default but the episode budget hands out a checkpoint every 500
    episodes (docs/cache.md) and one at its end: 1,100 episodes checkpoint at 500, 1,000 and 1,100."""
    at = []
    _, env, venv = small_setup()
    train_ddqn(env, venv, np.arange(4), TrainConfig(episodes=1100),
               on_checkpoint=lambda agent, st: at.append(st.episode))
    assert at == [500, 1000, 1100]


def test_best_validation_weights_are_kept_and_score_the_best_return():
    from schedcp_cli.rl.ddqn import greedy_return

    _, env, venv = small_setup()
    agent, st = train_ddqn(env, venv, np.arange(4), tiny_train_cfg(episodes=600))
    assert st.best_return == max(st.curve_returns)
    assert st.best_episode == st.curve_episodes[int(np.argmax(st.curve_returns))]
    best = DDQNAgent(env.obs_dim, env.n, agent.cfg)
    best.online.load_state_dict(st.best_online)
    assert greedy_return(best, venv, np.arange(4)) == pytest.approx(st.best_return, abs=1e-6)


class _Bandit:
    """A two-link problem where link 1 always pays 1 and link 0 pays 0; the state is noise."""

    def __init__(self):
        self.n, self.obs_dim, self.slots = 2, 3, 5
        self.num_actions = self.n
        self.data = type("D", (), {"num_frames": 4})()

    def reset(self, frames, episodes=None, stream=0):
        self.e, self.t = len(frames), 0
        self.rng = np.random.default_rng(len(frames))
        return self.rng.normal(size=(self.e, 3)).astype(np.float32), {"action_mask": np.ones((self.e, 2), bool)}

    def step(self, a):
        self.t += 1
        obs = self.rng.normal(size=(self.e, 3)).astype(np.float32)
        return obs, (np.asarray(a) == 1).astype(np.float32), self.t >= self.slots, {"action_mask": np.ones((self.e, 2), bool)}


def test_agent_learns_the_better_link():
    env = _Bandit()
    agent, st = train_ddqn(env, _Bandit(), np.arange(4), tiny_train_cfg(episodes=400))
    assert st.curve_returns[-1] == pytest.approx(5.0)


def crafted_one_informative_collaborator(frames=8, n=3, c=64, informative=2, seed=0):
    """Only collaborator ``informative`` sees the hidden objects: only its cells raise tau_e and lower L_det."""
    from schedcp_cli.scheduling.env import SchedulingData

    rng = np.random.default_rng(seed)
    s = 1 << n
    tau0 = np.full((frames, n + 1, c), 0.02, np.float32)
    hidden = rng.random((frames, c)) < 0.4
    tau0[:, 1 + informative][hidden] = 0.9
    order = np.argsort(-(tau0[:, 1:] ** 2 * (1 - tau0[:, :1])), axis=2, kind="stable")
    has = ((np.arange(s) >> informative) & 1).astype(bool)  # subsets that include the informative collaborator
    tau_e = np.where(has[None, :, None] & hidden[:, None, :], 0.85, 0.05).astype(np.float32)
    l_det = np.where(hidden[:, None, :], 1.0 - tau_e, 0.01).astype(np.float32) / c
    return SchedulingData(frame_ids=np.arange(frames), tau0=tau0, order=order, tau_e=tau_e, l_det=l_det,
                          l_cls=l_det, distance_m=np.full((frames, n), 20.0), relative_speed_mps=np.ones((frames, n)),
                          tx_height_m=np.full((frames, n), 1.5), present=np.ones((frames, n), bool),
                          shadowing_db=np.zeros((frames, n)), score_threshold=0.2, grid_shape=(8, 8))


@pytest.mark.parametrize("reward,term", [("label-free", "det"), ("label", "det"), ("label", "objects")])
def test_agent_learns_to_schedule_the_collaborator_that_sees_the_hidden_objects(reward, term):
    import dataclasses

    from schedcp_cli.scheduling.rewards import RewardConfig

    data = crafted_one_informative_collaborator()
    data = dataclasses.replace(data, objects=data.tau0[:, 3] > 0.5)  # the hidden objects' cells
    cfg = EnvConfig(reward=reward, interval_ms=50.0, channel=ChannelConfig(bits_per_cell=8192.0),
                    rewards=RewardConfig(label_term=term))
    env, venv = SchedulingEnv(data, cfg), SchedulingEnv(data, cfg)
    # a short discount: the 10-slot toy gives no sense of time in the state, and a long horizon is aliased
    tc = TrainConfig(episodes=600, parallel_episodes=20, val_every=100,
                     ddqn=DDQNConfig(hidden=(64, 64, 32), gamma=0.5, eps_decay_episodes=300, warmup_transitions=100,
                                     batch_size=32))
    agent, _ = train_ddqn(env, venv, np.arange(4), tc)
    obs, info = venv.reset(np.arange(8))
    picks = []
    done = False
    while not done:
        a = agent.act(obs, 0.0, np.random.default_rng(0), info["present"])
        picks.append(a)
        obs, _, done, info = venv.step(a)
    picks = np.stack(picks, 1)
    # until its cells run out, the informative collaborator is the one worth the slot
    assert (picks[:, :4] == 2).mean() >= 0.9


def test_nan_loss_stops_with_a_clear_error():
    from schedcp_cli.rl.ddqn import NaNLossError

    class NaNBandit(_Bandit):
        def step(self, a):
            obs, r, done, info = super().step(a)
            return obs, np.full_like(r, np.nan), done, info

    saved = []
    with pytest.raises(NaNLossError, match="last good checkpoint was kept"):
        train_ddqn(NaNBandit(), _Bandit(), np.arange(4), tiny_train_cfg(episodes=300),
                   on_checkpoint=lambda agent, st: saved.append(st.episode))
    assert saved == []  # nothing NaN was written as a checkpoint


def test_the_config_signature_keeps_the_layout_agents_were_signed_in():
    """Agents trained before the run's fields moved into ``env`` (and before the channel lost its unused bandwidth
    field) stay current: the default run signs to the hash the earlier layout gave it (80 validation frames), and a
    seed-3 label run to its own."""
    from schedcp_cli.io import sha256_json
    from schedcp_cli.rl.train_config import build_train_config, config_signature

    cfg = build_train_config("synthetic-tiny")
    assert sha256_json(config_signature(cfg)) == "8fb0bb35025317ede1ab090d213bfc33899d0866c60708953e564330099e4f04"
    other = build_train_config("synthetic-tiny", {"train": {"seed": 3, "reward": "label"}})
    assert sha256_json(config_signature(other)) == "16a1dcafe8772d1c226eeda7e96b2def4ec9aa8d532eb90096a93f2fe215d1b3"


def test_fields_signed_since_a_later_version_leave_older_signatures_alone():
    """A field declared with ``signed_since`` is left out of a signature while at its default (so artifacts written
    before it stay current) and signed once set; an unmarked field is always signed; the signature version is the
    highest mark."""
    import dataclasses

    from schedcp_cli.config import drop_unsigned_defaults, signature_version, signed_since
    from schedcp_cli.rl.ddqn import DDQNConfig
    from schedcp_cli.rl.train_config import SIGNED_SECTIONS

    @dataclasses.dataclass
    class Section:
        old: int = 1
        new: tuple[float, ...] = signed_since(4, ())
        newer: str = signed_since(5, "plain")

    assert drop_unsigned_defaults(dataclasses.asdict(Section()), Section) == {"old": 1}
    assert drop_unsigned_defaults(dataclasses.asdict(Section(new=(2.0,))), Section) == {"old": 1, "new": (2.0,)}
    assert drop_unsigned_defaults({"old": 1, "new": [], "newer": "x"}, Section) == {"old": 1, "newer": "x"}
    assert signature_version(Section) == 5 and signature_version(DDQNConfig) == 7  # demo_fraction, _margin, _weight
    assert signature_version(*(cls for _, cls in SIGNED_SECTIONS)) == 7  # TrainConfig.demo_episodes


@pytest.mark.slow
def test_averaged_weights_are_the_mean_of_the_online_weights_at_the_last_snapshots():
    """average_last = 3 snapshots every 100 episodes of a 300-episode run: the kept weights are the mean of the
    online weights after 100, 200 and 300 episodes (each the final weights of a run stopped there: a run's first
    episodes do not depend on its length), with their own validation return; the online weights stay the final."""
    import dataclasses

    from schedcp_cli.rl.ddqn import greedy_return

    finals = []
    for episodes in (100, 200, 300):
        _, env, venv = small_setup()
        agent, _ = train_ddqn(env, venv, np.arange(4), tiny_train_cfg(episodes), seed=2)
        finals.append(agent.online.state_dict())
    _, env, venv = small_setup()
    cfg = dataclasses.replace(tiny_train_cfg(300), average_last=3, average_every=100)
    agent, st = train_ddqn(env, venv, np.arange(4), cfg, seed=2)
    assert st.average_count == 3 and st.best_episode == 300
    for k, v in st.best_online.items():
        mean = (finals[0][k].double() + finals[1][k].double() + finals[2][k].double()) / 3
        assert torch.equal(v, mean.to(v.dtype))
        assert torch.equal(agent.online.state_dict()[k], finals[2][k])  # the online weights: the final ones
    kept = DDQNAgent(env.obs_dim, env.n, agent.cfg)
    kept.online.load_state_dict(st.best_online)
    assert greedy_return(kept, venv, np.arange(4)) == pytest.approx(st.best_return, abs=1e-6)


@pytest.mark.parametrize("fields, message", [
    ({"average_last": 1}, "at least 2 snapshots"),
    ({"average_last": 4, "average_every": 100, "episodes": 300}, "reach back before the run's first episode"),
    ({"average_last": 2, "average_every": 10}, "at least parallel_episodes"),
    ({"average_every": 0}, "average_every"),
])
def test_weight_average_settings_out_of_range_are_one_line_errors(fields, message):
    import dataclasses

    from schedcp_cli.errors import SchedcpError

    with pytest.raises(SchedcpError, match=message):  # checked where the config is built, by its own rule
        dataclasses.replace(tiny_train_cfg(), **fields)
    if len(fields) == 1:
        cfg = tiny_train_cfg()
        with pytest.raises(SchedcpError, match=message):  # and where a field is set
            setattr(cfg, *next(iter(fields.items())))
