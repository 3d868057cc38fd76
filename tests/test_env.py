"""The batched scheduling environment and the baselines on structured random tables."""

from __future__ import annotations

import numpy as np
import pytest
from envdata import random_scheduling_data

from schedcp_cli.errors import SchedcpError
from schedcp_cli.scheduling.channel import ChannelConfig
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv
from schedcp_cli.scheduling.policies import BUILTIN, load_policy
from schedcp_cli.scheduling.rewards import label_free_utility


def make_env(reward="label-free", bits=2048.0, **kw):
    data = random_scheduling_data(**kw)
    cfg = EnvConfig(reward=reward, channel=ChannelConfig(bits_per_cell=bits), interval_ms=50.0)
    return data, SchedulingEnv(data, cfg)


def test_mask_matches_sent_counts_and_carry():
    data, env = make_env()
    frames = np.array([0, 1, 2, 3, 3])
    env.reset(frames)
    rng = np.random.default_rng(0)
    total = np.zeros((len(frames), env.n))
    done = False
    while not done:
        a = rng.integers(0, env.n, len(frames))
        total[np.arange(len(frames)), a] += env.channel.grids_per_slot[np.arange(len(frames)), a, env.t]
        _, _, done, _ = env.step(a)
    # sent = floor(cumulative grids), fractional bits carried over
    assert np.array_equal(env.sent, np.minimum(np.floor(total + 1e-9).astype(int), env.c))
    # the per-cell subset mask is exactly "rank < sent" per collaborator
    for e, f in enumerate(frames):
        expect = np.zeros(env.c, int)
        for j in range(env.n):
            got = np.zeros(env.c, bool)
            got[data.order[f, j, : env.sent[e, j]]] = True
            expect |= got.astype(int) << j
        assert np.array_equal(env.mask[e], expect)
        assert np.allclose(env.tau_e[e], data.tau_e[f, expect, np.arange(env.c)])


def test_label_free_reward_is_eq_reward2():
    data, env = make_env(bits=512.0)
    env.reset(np.array([0, 1]))
    tau_prev = env.tau_e.copy()
    a = np.array([0, 2])
    rate = env.channel.rate_bps[np.arange(2), a, 0].mean(-1) / 1e6
    _, r, _, _ = env.step(a)
    changed = env.mask != 0
    zeta, xi = data.score_threshold, 0.05
    flip = ((env.tau_e - zeta) * (tau_prev - zeta) < 0)
    gap = np.maximum((env.tau_e - tau_prev) ** 2 - xi, 0)
    util = (np.maximum(flip, gap) * changed).sum(1)
    assert r == pytest.approx(0.04 * rate + 0.3 * util, rel=1e-5)
    assert util.sum() > 0  # the test exercises both terms


def test_label_reward_is_eq_reward():
    data, env = make_env(reward="label", bits=512.0)
    env.reset(np.array([4]))
    l0 = data.l_det[4, 0].sum()
    rate = env.channel.rate_bps[0, 1, 0].mean() / 1e6
    _, r, _, _ = env.step(np.array([1]))
    l1 = data.l_det[4, env.mask[0], np.arange(env.c)].sum()
    assert r[0] == pytest.approx(0.02 * rate + 8 * (l0 - l1), rel=1e-5)
    assert l1 < l0


def test_observation_is_eq_state():
    data, env = make_env()
    obs, _ = env.reset(np.array([2]))
    assert obs.shape == (1, 4 * env.n)
    r = data.tau0[2, 1:] ** 2 * (1 - data.tau_e[2, 0])[None]
    assert obs[0, : env.n] == pytest.approx(np.log1p((r ** 2).sum(-1)), rel=1e-5)
    assert obs[0, env.n: 2 * env.n] == pytest.approx((r ** 2).max(-1), rel=1e-5)


def test_evaluation_draws_are_identical_across_methods_and_environments():
    """Two methods on two separately built environments (no shared memo) see the same channel, which is the draw
    keyed by (seed, frame id); whatever a method schedules does not change the channel."""
    from schedcp_cli.scheduling.channel import channel_rng, simulate_interval

    data, env_a = make_env()
    env_b = SchedulingEnv(data, env_a.cfg)
    frames = np.array([0, 1, 2])
    seen = {}
    for name, env in (("round_robin", env_a), ("max_rate", env_b)):
        pol = load_policy(name)
        obs, info = env.reset(frames)
        pol.reset(env)
        csi = [info["rate_now_bps"].copy()]
        done = False
        while not done:
            obs, _, done, info = env.step(pol.act(obs, info))
            csi.append(info["rate_now_bps"].copy())
        seen[name] = (np.stack(csi), env.channel.rate_bps.copy())
    assert not np.array_equal(env_a.actions, env_b.actions)  # the two methods did schedule differently
    assert np.array_equal(seen["round_robin"][0], seen["max_rate"][0])
    assert np.array_equal(seen["round_robin"][1], seen["max_rate"][1])
    cfg = env_a.cfg
    direct = simulate_interval(cfg.channel, data.distance_m[frames], data.relative_speed_mps[frames],
                               cfg.channel.vehicle_antenna_m, data.tx_height_m[frames], data.shadowing_db[frames],
                               cfg.bandwidth_khz, env_a.slots, [channel_rng(cfg.seed, int(data.frame_ids[f]))
                                                                for f in frames])
    assert np.array_equal(direct.rate_bps, seen["max_rate"][1])


def test_training_channel_is_fresh_per_episode_and_reproducible():
    data, env = make_env()
    env.reset(np.array([3, 3]), episodes=np.array([0, 1]))
    a = env.channel
    assert not np.allclose(a.rate_bps[0], a.rate_bps[1])  # one frame, two episodes: two channels
    assert not np.allclose(a.large_scale_loss_db[0], a.large_scale_loss_db[1])  # shadowing drawn afresh too
    again = SchedulingEnv(data, env.cfg)
    again.reset(np.array([3]), episodes=np.array([1]))
    assert np.array_equal(again.channel.rate_bps[0], a.rate_bps[1])  # keyed by (seed, episode)
    other = SchedulingEnv(data, EnvConfig(**{**env.cfg.__dict__, "seed": 1}))
    other.reset(np.array([3]), episodes=np.array([1]))
    assert not np.allclose(other.channel.rate_bps[0], a.rate_bps[1])  # another seed, another channel
    env.reset(np.array([3]))
    paired = env.channel.rate_bps[0].copy()
    assert not np.allclose(paired, a.rate_bps[0]) and not np.allclose(paired, a.rate_bps[1])


def test_csi_is_the_sample_before_the_slot():
    """The state and Max Rate see h^{t,0}: the Markov step before slot t's data sub-slots, h^{t,0} = mu h^{t-1,Ts} + e
    (eq. (fast_fading)); the data sub-slots of the slot come after it."""
    _, env = make_env()
    obs, info = env.reset(np.array([0]))
    ch = env.channel
    ts = env.cfg.channel.subslots_per_slot
    assert ch.fading.shape == (1, env.n, env.slots, ts + 1) and ch.rate_bps.shape == (1, env.n, env.slots, ts)
    snr = info["rate_now_bps"]
    h0 = ch.fading[:, :, 0, 0]
    # the CSI rate is the Shannon rate at h^{0,0}, not at the first data sub-slot h^{0,1}
    first_data = ch.rate_bps[:, :, 0, 0]
    ratio = (2 ** (snr / (env.cfg.bandwidth_khz * 1e3)) - 1) / np.abs(h0) ** 2
    ratio_data = (2 ** (first_data / (env.cfg.bandwidth_khz * 1e3)) - 1) / np.abs(ch.fading[:, :, 0, 1]) ** 2
    assert np.allclose(ratio, ratio_data)  # both are the same mean SNR times their own |h|^2
    assert not np.allclose(snr, first_data)
    assert np.allclose(obs[0, 3 * env.n:4 * env.n], 10 * np.log10(np.abs(h0[0]) ** 2) / 10, atol=1e-5)


def test_nearest_is_the_nearest_cav_never_the_rsu():
    data, env = make_env(frames=4)
    data.is_rsu = np.array([False, False, False, True])
    data.distance_m[:] = [20.0, 30.0, 25.0, 5.0]  # the RSU is the closest collaborator
    data.present[2] = [False, False, False, True]  # frame 2: only the RSU is there
    data.present[3] = [False, True, True, True]
    obs, info = env.reset(np.arange(4))
    for name, expect in (("nearest", [0, 0, 3, 2]), ("nearest_any", [3, 3, 3, 3])):
        pol = load_policy(name)
        pol.reset(env)
        assert pol.act(obs, info).tolist() == expect


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_every_baseline_runs_and_picks_valid_links(name):
    data, env = make_env()
    data.present[1, 2] = False
    pol = load_policy(name)
    obs, info = env.reset(np.array([0, 1, 2]))
    pol.reset(env)
    done = False
    while not done:
        a = pol.act(obs, info)
        assert a.shape == (3,) and ((0 <= a) & (a < env.n)).all()
        assert a[1] != 2
        obs, _, done, info = env.step(a)


def test_baseline_semantics():
    data, env = make_env()
    obs, info = env.reset(np.array([0, 1, 2, 3]))
    assert np.array_equal(load_policy("nearest").act(obs, info), np.argmin(data.distance_m[:4], 1))
    assert np.array_equal(load_policy("max_rate").act(obs, info), np.argmax(info["rate_now_bps"], 1))
    rr = load_policy("round_robin")
    rr.reset(env)
    seq = []
    for _ in range(env.n + 1):
        a = rr.act(obs, info)
        seq.append(int(a[0]))
        obs, _, _, info = env.step(a)
    assert seq == [0, 1, 2, 3, 0]


def test_greedy_beats_random_on_utility():
    """Greedy picks the link whose next cells carry the most remaining priority, the label-free utility's proxy: it
    collects more utility than Random, and Random more than the opposite rule (the link with the least), so the
    comparison can tell a good rule from a bad one."""
    from schedcp_cli.scheduling.policies import BasePolicy

    class LeastGain(BasePolicy):
        name = "least_gain"

        def act(self, obs, info):  # Greedy's gain, the present link with the least of it
            b_hat = np.maximum(np.floor(info["grids_now"] + info["carry"]), 1).astype(np.int64)
            rank, sent = info["rank"], info["sent"]
            nxt = (rank >= sent[:, :, None]) & (rank < (sent + b_hat)[:, :, None])
            gain = (info["remaining_priority"]() * nxt).sum(-1)
            return np.argmin(np.where(info["present"], gain, np.inf), axis=1)

    _, env = make_env(frames=8, bits=1024.0)
    frames = np.arange(8)
    totals = {}
    for name, pol in (("greedy", load_policy("greedy")), ("random", load_policy("random", seed=0)),
                      ("least_gain", LeastGain())):
        obs, info = env.reset(frames)
        pol.reset(env)
        done = False
        while not done:
            obs, _, done, info = env.step(pol.act(obs, info))
        totals[name] = float(env.utility.sum())
    assert totals["greedy"] > totals["random"] > totals["least_gain"], totals


def test_unknown_method():
    with pytest.raises(SchedcpError, match="unknown method"):
        load_policy("fastest")
    with pytest.raises(SchedcpError, match="cannot import"):
        load_policy("no_such_module_xyz:Policy")


def test_utility_helper():
    u = label_free_utility(np.array([[0.3, 0.1, 0.5]]), np.array([[0.1, 0.1, 0.1]]), 0.2, 0.05,
                           np.array([[True, True, False]]))
    assert u[0] == pytest.approx(1.0)  # the first cell flips; the second does not change; the third was not sent


def test_hand_worked_two_collaborator_frame():
    """Two collaborators, four cells, a fixed channel: the schedule, the masks and both rewards by hand."""
    from schedcp_cli.scheduling.env import SchedulingData

    tau0 = np.array([[[0.1, 0.1, 0.1, 0.1], [0.9, 0.8, 0.3, 0.0], [0.0, 0.2, 0.6, 0.9]]], np.float32)
    order = np.array([[[0, 1, 2, 3], [3, 2, 1, 0]]])
    # tau_e per subset (0: none, 1: collaborator 0, 2: collaborator 1, 3: both), per cell
    tau_e = np.array([[[0.1, 0.1, 0.1, 0.1],
                       [0.7, 0.6, 0.25, 0.1],
                       [0.1, 0.15, 0.5, 0.8],
                       [0.7, 0.6, 0.55, 0.8]]], np.float32)
    l_det = (1.0 - tau_e) * 0.1
    data = SchedulingData(frame_ids=np.array([0]), tau0=tau0, order=order, tau_e=tau_e, l_det=l_det,
                          l_cls=l_det, distance_m=np.array([[10.0, 20.0]]), relative_speed_mps=np.zeros((1, 2)),
                          tx_height_m=np.full((1, 2), 1.5), present=np.ones((1, 2), bool),
                          shadowing_db=np.zeros((1, 2)), score_threshold=0.5, grid_shape=(2, 2))
    for reward in ("label-free", "label"):
        env = SchedulingEnv(data, EnvConfig(interval_ms=15.0, reward=reward))
        env.reset(np.array([0]))
        env.channel.grids_per_slot[:] = np.array([1.5, 2.0])[None, :, None]
        env.channel.rate_bps[:] = np.array([4e6, 2e6])[None, :, None, None]
        rewards = [float(env.step(np.array([a]))[1][0]) for a in (0, 0, 1)]
        # slot 0: link 0 sends 1 cell (cell 0), 0.5 carried; slot 1: 1.5 + 0.5 = 2 cells (1, 2); slot 2: link 1
        # sends its first two cells (3, 2)
        assert env.sent.tolist() == [[3, 2]]
        assert env.mask.tolist() == [[1, 1, 3, 2]]
        assert env.tau_e[0].tolist() == pytest.approx([0.7, 0.6, 0.55, 0.8])
        if reward == "label-free":
            # cell 0: 0.1 -> 0.7 flips (T = 1); cell 1: 0.1 -> 0.6 flips; cell 2: 0.1 -> 0.25, gap 0.0225 < xi,
            # no flip; then cell 2: 0.25 -> 0.55 flips; cell 3: 0.1 -> 0.8 flips
            expect = [0.04 * 4 + 0.3 * 1, 0.04 * 4 + 0.3 * 1, 0.04 * 2 + 0.3 * 2]
        else:
            # L_det drops by 0.1 * (tau gains): slot 0: 0.06; slot 1: 0.05 + 0.015; slot 2: 0.03 + 0.07
            expect = [0.02 * 4 + 8 * 0.06, 0.02 * 4 + 8 * 0.065, 0.02 * 2 + 8 * 0.10]
        assert rewards == pytest.approx(expect, abs=1e-5)


def test_batched_equals_one_at_a_time():
    data, env = make_env(frames=5)
    frames = np.array([4, 0, 2])
    rng = np.random.default_rng(3)
    acts = rng.integers(0, env.n, size=(env.slots, 3))
    obs_b, _ = env.reset(frames)
    traj_b = [obs_b]
    rew_b = []
    for a in acts:
        o, r, _, _ = env.step(a)
        traj_b.append(o)
        rew_b.append(r)
    for i, f in enumerate(frames):
        single = SchedulingEnv(data, env.cfg)
        o, _ = single.reset(np.array([f]))
        assert np.allclose(o[0], traj_b[0][i])
        for k, a in enumerate(acts):
            o, r, _, _ = single.step(a[i:i + 1])
            assert np.allclose(o[0], traj_b[k + 1][i]) and r[0] == pytest.approx(rew_b[k][i])


@pytest.mark.parametrize("hw,bits,block", [((8, 8), 512.0, 64), ((40, 40), 1024.0, 64), ((40, 40), 1024.0, 3)])
def test_incremental_state_equals_full_recompute(hw, bits, block, monkeypatch):
    monkeypatch.setattr(SchedulingEnv, "RESCAN_BLOCK", block)  # 3: the max rescans take many passes
    data, env = make_env(frames=6, bits=bits, hw=hw)
    env.reset(np.arange(6))
    rng = np.random.default_rng(11)
    done = False
    while not done:
        _, _, done, _ = env.step(rng.integers(0, env.n, 6))
        r2 = env.remaining_priority_squared()
        assert np.allclose(env._r2_sum, r2.sum(-1), rtol=1e-5, atol=1e-9)
        assert np.array_equal(env._r2_max, r2.max(-1))
        # the argmax is a cell of that value (the first in j's order among equal ones is kept, however it is found)
        at = np.take_along_axis(r2, env._r2_argmax[..., None], 2)[..., 0]
        assert np.array_equal(np.where(env._r2_max > 0, at, 0.0), np.where(env._r2_max > 0, env._r2_max, 0.0))
        full_tau, full_l = env.fused_outputs()
        assert np.array_equal(env.tau_e, full_tau)
        assert np.allclose(env.l_det, full_l.sum(-1), rtol=1e-5)


def test_greedy_and_proportional_fair_on_crafted_states():
    from schedcp_cli.scheduling.policies import Greedy, ProportionalFair

    e, n, c = 1, 2, 4
    rank = np.array([[[0, 1, 2, 3], [0, 1, 2, 3]]])
    remaining = np.zeros((e, n, c))
    remaining[0, 1, :2] = 0.5  # collaborator 1's next cells carry the priority mass
    remaining[0, 0, :2] = 0.1
    info = {"remaining_priority": lambda: remaining, "sent": np.zeros((e, n), int), "rank": rank,
            "grids_now": np.array([[3.0, 1.2]]), "carry": np.zeros((e, n)), "rate_now_bps": np.array([[6e6, 2e6]]),
            "present": np.ones((e, n), bool), "t": 0}
    # greedy: link 0 would deliver 3 cells worth 0.2; link 1 only 1 cell but worth 0.5
    assert Greedy().act(None, info)[0] == 1
    # proportional fair: at equal rates, after serving link 0 for a few slots it turns to link 1
    pf = ProportionalFair()
    pf.reset(None)
    info["rate_now_bps"] = np.array([[4e6, 4e6]])
    picks = []
    for t in range(4):
        info["t"] = t
        picks.append(int(pf.act(None, info)[0]))
    assert picks[0] == 0 and picks[1] == 1 and set(picks) == {0, 1}


def test_memoised_channel_equals_a_fresh_draw_in_any_order():
    data, env = make_env(frames=5)
    first = env.channel_for(np.array([3, 1, 3]))
    again = env.channel_for(np.array([1, 4, 3, 0]))  # partly memoised, partly new
    fresh = SchedulingEnv(data, env.cfg)._simulate_channel(np.array([1, 4, 3, 0]), env.cfg.bandwidth_khz)
    for name in ("large_scale_loss_db", "fading", "rate_bps", "grids_per_slot", "mu"):
        assert np.array_equal(getattr(again, name), getattr(fresh, name))
        assert np.array_equal(getattr(first, name)[0], getattr(first, name)[2])
    other_bw = env.channel_for(np.array([1]), bandwidth_khz=2 * env.cfg.bandwidth_khz)
    assert not np.array_equal(other_bw.rate_bps[0], again.rate_bps[0])
    again.rate_bps[:] = -1.0  # what a caller does to its copy does not reach the memo
    assert np.array_equal(env.channel_for(np.array([1])).rate_bps[0], fresh.rate_bps[0])


def test_lookahead_feature_is_greedys_gain_and_greedy_picks_its_maximum():
    """The lookahead feature is Greedy's one-step gain, written out here from the paper's quantities: the remaining
    priority R_j^t of the next B^_j cells of j's order, B^_j = max(floor(B_j^t at h^{t,0} + carried fraction), 1)
    (at most the cells left); and Greedy's choice, in every slot of every episode, is a link of maximal gain (its
    rate tie-break only ever chooses among equal gains)."""
    from schedcp_cli.scheduling.policies import Greedy

    data, _ = make_env(frames=6, bits=1024.0, hw=(20, 20))
    env = SchedulingEnv(data, EnvConfig(channel=ChannelConfig(bits_per_cell=1024.0), interval_ms=50.0,
                                        lookahead_feature=True, time_feature=True))
    assert env.obs_dim == 4 * env.n + env.n + 1
    obs, info = env.reset(np.arange(6))
    rng = np.random.default_rng(5)
    greedy, done, checked, c = Greedy(), False, 0, env.c
    while not done:
        r = info["remaining_priority"]()  # (E, N, C)
        b_hat = np.minimum(np.maximum(np.floor(info["grids_now"] + info["carry"]), 1), c - info["sent"])
        nxt = (info["rank"] >= info["sent"][:, :, None]) & (info["rank"] < (info["sent"] + b_hat)[:, :, None])
        gain = (r * nxt).sum(-1)
        assert np.allclose(env.next_slot_gain(), gain, rtol=1e-5, atol=1e-7)
        assert np.allclose(obs[:, 4 * env.n:5 * env.n], np.where(info["present"], np.log1p(gain), -3.0), atol=1e-6)
        assert np.allclose(obs[:, -1], env.t / env.slots)
        choice = greedy.act(obs, info)
        best = np.where(info["present"], gain, -np.inf).max(axis=1)
        assert info["present"][np.arange(6), choice].all()
        np.testing.assert_allclose(gain[np.arange(6), choice], best, rtol=1e-9, atol=1e-12)
        checked += int((np.sort(np.where(info["present"], gain, -np.inf), axis=1)[:, -2] < best).sum())
        obs, _, done, info = env.step(rng.integers(0, env.n, 6))
    assert checked >= 0.5 * 6 * env.slots  # most slots have one best link, so the check has teeth


def test_objects_label_term_sums_to_the_change_in_detected_object_cells():
    import dataclasses

    from schedcp_cli.scheduling.rewards import RewardConfig

    data, _ = make_env(frames=5, hw=(12, 12))
    rng = np.random.default_rng(2)
    data = dataclasses.replace(data, objects=rng.random((5, data.num_cells)) < 0.3)
    rw = RewardConfig(label_term="objects", lambda_obj=2.5, lambda_rate_label=0.0)
    env = SchedulingEnv(data, EnvConfig(reward="label", rewards=rw, interval_ms=50.0,
                                        channel=ChannelConfig(bits_per_cell=1024.0)))
    env.reset(np.arange(5))
    z = env.zeta
    before = ((env.tau_e >= z) & data.objects).sum(1)
    total, done = np.zeros(5), False
    while not done:
        _, r, done, _ = env.step(rng.integers(0, env.n, 5))
        total += r
    after = ((env.tau_e >= z) & data.objects).sum(1)
    assert np.array_equal(env.objects_detected(), after)
    assert np.allclose(total, 2.5 * (after - before))
    assert (after != before).any()  # the check is not vacuous


def test_objects_label_term_needs_object_cells_and_a_known_term():
    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.scheduling.rewards import RewardConfig

    data, _ = make_env(frames=2)
    with pytest.raises(SchedcpError, match="object cells"):
        SchedulingEnv(data, EnvConfig(reward="label", rewards=RewardConfig(label_term="objects")))
    with pytest.raises(SchedcpError, match="RewardConfig.label_term = 'boxes': expected det or objects"):
        SchedulingEnv(data, EnvConfig(reward="label", rewards=RewardConfig(label_term="boxes")))


def test_an_unknown_reward_kind_is_an_error_not_label_free():
    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.scheduling.rewards import REWARDS

    data, _ = make_env(frames=2)
    with pytest.raises(SchedcpError, match="EnvConfig.reward = 'lable': expected label-free or label"):
        SchedulingEnv(data, EnvConfig(reward="lable"))
    assert set(REWARDS) == {"label-free", "label"}


PAPER_WEIGHTS = {"lambda_rate_free": 0.04, "lambda_u": 0.3, "lambda_rate_label": 0.02, "lambda_det": 8.0,
                 "lambda_obj": 4.0, "xi": 0.05}  # Section IV-A (lambda_obj: ours, the "objects" label term)


def _slot_terms(tau_prev, tau_now, arrived, objects, l_prev, l_now, zeta, xi=PAPER_WEIGHTS["xi"]):
    """The terms of eqs. (reward2) and (reward) for one slot, written out in numpy: (E, C) arrays over the cells.
    Utility: sum over the cells that arrived (Xi^t) of max[T, G], T = 1[(tau^t - zeta)(tau^{t-1} - zeta) < 0],
    G = ReLU((tau^t - tau^{t-1})^2 - xi); Delta L_det = L_det^{t-1} - L_det^t (sums over all cells); object flips:
    sum over the object cells that arrived of 1[tau^t >= zeta] - 1[tau^{t-1} >= zeta]."""
    crossed = ((tau_now - zeta) * (tau_prev - zeta) < 0).astype(float)
    gap = np.maximum((tau_now.astype(float) - tau_prev) ** 2 - xi, 0.0)
    utility = (np.maximum(crossed, gap) * arrived).sum(-1)
    gain = l_prev.sum(-1, dtype=float) - l_now.sum(-1, dtype=float)
    flips = (((tau_now >= zeta).astype(float) - (tau_prev >= zeta)) * (arrived & objects)).sum(-1)
    return utility, gain, flips


def _paper_reward(kind, term, rate_mbps, utility, gain, flips):
    w = PAPER_WEIGHTS
    if kind == "label-free":  # eq. (reward2)
        return w["lambda_rate_free"] * rate_mbps + w["lambda_u"] * utility
    if term == "det":  # eq. (reward)
        return w["lambda_rate_label"] * rate_mbps + w["lambda_det"] * gain
    return w["lambda_rate_label"] * rate_mbps + w["lambda_obj"] * flips


REWARD_CASES = [("label-free", "det"), ("label", "det"), ("label", "objects")]


def _hand_made_data():
    """One frame, two collaborators, four cells; every subset's ego confidence and per-cell L_det by hand (zeta 0.5).
    Subsets (bit j: collaborator j): 0 = none, 1 = {0}, 2 = {1}, 3 = {0, 1}."""
    from schedcp_cli.scheduling.env import SchedulingData

    tau_e = np.array([[0.40, 0.35, 0.10, 0.20],    # nothing received: the ego's own
                      [0.60, 0.30, 0.55, 0.45],    # {0}
                      [0.45, 0.55, 0.42, 0.75],    # {1}
                      [0.95, 0.65, 0.05, 0.48]],   # {0, 1}
                     np.float32)[None]
    l_det = np.array([[0.9, 0.8, 0.3, 0.6],        # sum 2.6
                      [0.5, 0.8, 0.2, 0.6],        # 2.1
                      [0.7, 0.6, 0.3, 0.2],        # 1.8
                      [0.4, 0.3, 0.25, 0.1]],      # 1.05
                     np.float32)[None]
    tau0 = np.stack([tau_e[0, 0], tau_e[0, 1], tau_e[0, 2]])[None]
    order = np.array([[[0, 1, 2, 3], [3, 2, 1, 0]]])
    objects = np.array([[True, False, True, False]])  # labelled objects at cells 0 and 2
    return SchedulingData(frame_ids=np.array([0]), tau0=tau0, order=order, tau_e=tau_e, l_det=l_det, l_cls=l_det,
                          distance_m=np.array([[10.0, 12.0]]), relative_speed_mps=np.array([[1.0, 2.0]]),
                          tx_height_m=np.array([[1.5, 1.5]]), present=np.ones((1, 2), bool),
                          shadowing_db=np.zeros((1, 2)), score_threshold=0.5, grid_shape=(2, 2), objects=objects)


# per episode (schedule), per slot: utility, Delta L_det and object flips, worked by hand from the tables above
# (zeta 0.5, xi 0.05). Episode A schedules 0, 1, 0; episode B 1, 0, 1. A scheduled link sends all its cells in its
# first slot (8 bits a cell), so its second slot sends nothing.
#   A1, none -> {0}: c0 .40->.60 crosses (1); c1 .35->.30 gap .0025-.05 < 0 (0); c2 .10->.55 crosses (1);
#       c3 .20->.45 gap .0625-.05 = .0125: utility 2.0125; L_det 2.6 -> 2.1: 0.5; objects c0 +1, c2 +1: 2
#   A2, {0} -> {0,1}: c0 .60->.95 gap .1225-.05 = .0725 (no crossing); c1 .30->.65 crosses; c2 .55->.05 crosses;
#       c3 .45->.48 gap < 0: utility 2.0725; L_det 2.1 -> 1.05: 1.05; objects c0 stays, c2 -1: -1
#   B1, none -> {1}: c0 .40->.45 (0); c1 .35->.55 crosses; c2 .10->.42 gap .1024-.05 = .0524; c3 .20->.75 crosses:
#       utility 2.0524; L_det 2.6 -> 1.8: 0.8; objects: no change, 0
#   B2, {1} -> {0,1}: c0 .45->.95 crosses; c1 .55->.65 (0); c2 .42->.05 gap .1369-.05 = .0869; c3 .75->.48 crosses:
#       utility 2.0869; L_det 1.8 -> 1.05: 0.75; objects c0 +1: 1
HAND_SCHEDULE = np.array([[0, 1, 0], [1, 0, 1]])
HAND_TERMS = {"utility": [[2.0125, 2.0725, 0.0], [2.0524, 2.0869, 0.0]],
              "gain": [[0.5, 1.05, 0.0], [0.8, 0.75, 0.0]],
              "flips": [[2.0, -1.0, 0.0], [0.0, 1.0, 0.0]]}


def test_each_reward_is_its_equation():
    """The environment pays, slot by slot, eq. (reward2) / eq. (reward) with the paper's weights, on a hand-made
    frame whose utility, Delta L_det and object flips are worked out above; the only input taken from the run is
    its channel (the scheduled link's rate over the slot's data sub-slots)."""
    import dataclasses

    data = _hand_made_data()
    subsets = np.array([[1, 3, 3], [2, 3, 3]])  # the received set after each slot
    for kind, term in REWARD_CASES:
        cfg = EnvConfig(reward=kind, interval_ms=15.0, channel=ChannelConfig(bits_per_cell=8.0))
        cfg.rewards = dataclasses.replace(cfg.rewards, label_term=term)
        env = SchedulingEnv(data, cfg)
        assert env.slots == 3
        env.reset(np.array([0, 0]))
        prev = np.zeros(2, int)
        for t in range(3):
            a = HAND_SCHEDULE[:, t]
            rate = env.channel.rate_bps[np.arange(2), a, t].mean(-1) / 1e6
            _, r, done, info = env.step(a)
            assert (info["sent"][np.arange(2), a] == 4).all()  # the whole of the link's cells, at once
            now = subsets[:, t]
            arrived = np.zeros((2, 4), bool) if t == 2 else np.ones((2, 4), bool)
            utility, gain, flips = _slot_terms(data.tau_e[0, prev], data.tau_e[0, now], arrived,
                                               np.repeat(data.objects, 2, 0), data.l_det[0, prev], data.l_det[0, now],
                                               zeta=0.5)
            for name, got in (("utility", utility), ("gain", gain), ("flips", flips)):  # the arithmetic above
                assert got == pytest.approx([HAND_TERMS[name][0][t], HAND_TERMS[name][1][t]], abs=1e-6), (name, t)
            want = _paper_reward(kind, term, rate, utility, gain, flips)
            assert r == pytest.approx(want, rel=1e-6, abs=1e-5), (kind, term, t)
            assert (rate > 0).all()
            prev = now
        assert done


def test_each_reward_is_its_equation_over_partial_deliveries():
    """The same equations over a whole interval of random tables where links deliver a few cells a slot: which
    cells arrived is worked out here from the links' cumulative cells (eq. (7): floor of the grids so far) and
    their priority orders, the confidences and losses looked up in the tables; none of it from the environment's
    state."""
    import dataclasses

    data, _ = make_env(frames=4, hw=(12, 12))
    rng = np.random.default_rng(5)
    data = dataclasses.replace(data, objects=rng.random((4, data.num_cells)) < 0.3)
    frames = np.arange(4)
    cells = np.arange(data.num_cells)
    rank = np.argsort(data.order, axis=2)  # rank[f, j, c]: the position of cell c in j's order

    def received(sent):  # the subset received at every cell: bit j where j has sent the cell
        return ((rank[frames] < sent[:, :, None]) * (1 << np.arange(data.num_collaborators))[None, :, None]).sum(1)

    for kind, term in REWARD_CASES:
        cfg = EnvConfig(reward=kind, interval_ms=50.0, channel=ChannelConfig(bits_per_cell=1024.0))
        cfg.rewards = dataclasses.replace(cfg.rewards, label_term=term)
        env = SchedulingEnv(data, cfg)
        env.reset(frames)
        grids = np.zeros((4, env.n))
        sent = np.zeros((4, env.n), int)
        partial = 0
        for t in range(env.slots):
            a = rng.integers(0, env.n, 4)
            e = np.arange(4)
            rate = env.channel.rate_bps[e, a, t].mean(-1) / 1e6
            before = received(sent)
            grids[e, a] += env.channel.grids_per_slot[e, a, t]
            sent_before = sent[e, a].copy()
            sent = np.minimum(np.floor(grids + 1e-9).astype(int), data.num_cells)
            partial += int(((sent[e, a] > sent_before) & (sent[e, a] < data.num_cells)).sum())
            now = received(sent)
            arrived = (rank[frames, a] >= sent_before[:, None]) & (rank[frames, a] < sent[e, a][:, None])
            utility, gain, flips = _slot_terms(data.tau_e[frames[:, None], before, cells],
                                               data.tau_e[frames[:, None], now, cells], arrived, data.objects[frames],
                                               data.l_det[frames[:, None], before, cells],
                                               data.l_det[frames[:, None], now, cells], zeta=data.score_threshold)
            _, r, _, _ = env.step(a)
            want = _paper_reward(kind, term, rate, utility, gain, flips)
            assert r == pytest.approx(want.astype(np.float32), rel=1e-5, abs=1e-5), (kind, term, t)
        assert partial > 10  # links did deliver part of their cells, slot after slot


def test_reward_equations_on_numbers_worked_by_hand():
    """eq. (reward2) and eq. (reward) on a slot whose terms are worked out by hand (the paper's weights), so that the
    expectation does not come from the code under test. Cells (zeta 0.5, xi 0.05):
    0: 0.4 -> 0.6 crosses zeta (T = 1), gap 0.04 - 0.05 < 0: max = 1;
    1: 0.35 -> 0.3 no crossing, gap 0.0025 - 0.05 < 0: 0;
    2: 0.1 -> 0.45 no crossing, gap 0.1225 - 0.05 = 0.0725: 0.0725;
    3: 0.2 -> 0.9 would count 1, but it was not sent this slot."""
    from schedcp_cli.scheduling.rewards import (
        RewardConfig,
        SlotOutcome,
        label_free_reward,
        label_free_utility,
        label_reward,
        object_flips,
    )

    prev = np.array([[0.4, 0.35, 0.1, 0.2]])
    now = np.array([[0.6, 0.3, 0.45, 0.9]])
    sent = np.array([[1.0, 1.0, 1.0, 0.0]])
    util = label_free_utility(now, prev, 0.5, 0.05, sent)
    assert util == pytest.approx([1.0725], abs=1e-12)
    # object cells 0 and 3: cell 0 became detected (+1); cell 3 would too, but it was not sent
    assert object_flips(now, prev, 0.5, np.array([[1.0, 0.0, 0.0, 0.0]])) == pytest.approx([1.0])
    assert object_flips(prev, now, 0.5, np.array([[1.0, 0.0, 0.0, 0.0]])) == pytest.approx([-1.0])
    rw = RewardConfig()  # lambda_{r,nl} 0.04, lambda_u 0.3, lambda_{r,l} 0.02, lambda_det 8, lambda_obj 4
    s = SlotOutcome(rate_mbps=np.array([2.5]), utility=util, l_det_before=np.array([3.0]),
                    l_det_after=np.array([2.75]), object_flips=np.array([1.0]))
    assert label_free_reward(rw, s) == pytest.approx([0.04 * 2.5 + 0.3 * 1.0725])  # 0.42175
    assert label_reward(rw, s) == pytest.approx([0.02 * 2.5 + 8.0 * 0.25])  # 2.05
    obj = RewardConfig(label_term="objects")
    assert label_reward(obj, s) == pytest.approx([0.02 * 2.5 + 4.0 * 1.0])  # 4.05


def test_reward_kinds_table_is_what_every_stage_reads():
    """One table of reward kinds: the default agents and episodes, the methods evaluation knows as learned, the
    demo's agents and the train options' weights all come from REWARD_KINDS (a new kind is one entry there)."""
    from schedcp_cli.rl.train_config import build_train_config
    from schedcp_cli.scheduling.rewards import REWARD_KINDS, RewardConfig, default_agents, reward_kind_of_agent

    for reward, agent, episodes in (("label-free", "schedcp", 30_000), ("label", "schedcp_wl", 20_000)):  # Table III
        cfg = build_train_config("synthetic-tiny", {"train": {"reward": reward}})
        assert (cfg.agent_name, cfg.train.episodes) == (agent, episodes)
    assert default_agents() == ("schedcp", "schedcp_wl")
    assert [reward_kind_of_agent(a) for a in default_agents()] == ["label-free", "label"]
    assert reward_kind_of_agent("my_agent") is None
    fields = set(RewardConfig.__dataclass_fields__)
    for kind in REWARD_KINDS.values():
        assert kind.rate_weight in kind.weights and set(kind.weights) <= fields, kind.name
    assert not REWARD_KINDS["label-free"].labels and REWARD_KINDS["label"].labels


class _Observing:
    """A built-in heuristic as a plug-in that did not say it reads info only (reads_observation left True)."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name
        self.seen: list[bool] = []

    def reset(self, env):
        self.inner.reset(env)

    def act(self, obs, info):
        self.seen.append(obs is not None)
        return self.inner.act(obs, info)


@pytest.mark.parametrize("subchannels", [1, 2])
@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_heuristics_without_the_state_statistics_give_the_same_rollout(name, subchannels):
    """Evaluation steps the built-in heuristics (reads_observation = False) without keeping the eq. (state)
    statistics: every output of the rollout is the same as with them, and a plug-in that does not opt out gets its
    observation."""
    from schedcp_cli.scheduling.rollout import rollout

    data = random_scheduling_data(frames=6, n=3, hw=(8, 8), seed=5)
    env = SchedulingEnv(data, EnvConfig(interval_ms=60.0, channel=ChannelConfig(bits_per_cell=256.0),
                                        subchannels=subchannels))
    frames = np.arange(6)
    assert load_policy(name).reads_observation is False
    fast = rollout(env, load_policy(name, seed=3), frames, record=True)
    assert not env.observed
    with pytest.raises(SchedcpError, match="observe=False"):
        env.observation()
    plain = _Observing(load_policy(name, seed=3))
    full = rollout(env, plain, frames, record=True)
    assert env.observed and all(plain.seen) and len(plain.seen) == env.slots
    for field in ("actions", "rates_mbps", "utility", "masks", "loss_det", "loss_cls", "remaining"):
        assert np.array_equal(getattr(fast, field), getattr(full, field)), field
