"""K subchannels per slot (scheduling/subchannels.py): the assignment space, the power split, the environment's K > 1
step checked against a recomputation from the tables, the heuristics' K > 1 rules, and train / eval / case study /
bench through the CLI on the tiny pipeline."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from _helpers import one_line_error
from envdata import random_scheduling_data
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.errors import SchedcpError
from schedcp_cli.scheduling.channel import ChannelConfig
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv
from schedcp_cli.scheduling.policies import BUILTIN, load_policy
from schedcp_cli.scheduling.rewards import label_free_utility
from schedcp_cli.scheduling.rollout import rollout
from schedcp_cli.scheduling.subchannels import (
    allocate_best,
    allocate_greedy,
    assignment_index,
    assignment_mask,
    assignment_table,
    num_assignments,
    parse_subchannels,
    share_rates_bps,
)

runner = CliRunner()


# ---------------------------------------------------------------------------------------------------------------------
# the assignment space and the power split
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n,k", [(4, 1), (4, 2), (5, 4), (3, 3)])
def test_assignments_are_every_multiset_once(n, k):
    table = assignment_table(n, k)
    assert table.shape == (math.comb(n + k - 1, k), n) == (num_assignments(n, k), n)
    assert (table.sum(1) == k).all() and (table >= 0).all()
    assert len({tuple(r) for r in table}) == len(table)
    np.testing.assert_array_equal(assignment_index(table, k), np.arange(len(table)))
    if k == 1:
        np.testing.assert_array_equal(table, np.eye(n, dtype=np.int64))  # K = 1: assignment j is collaborator j
    present = np.array([[True] * n, [True] * (n - 1) + [False]])
    mask = assignment_mask(present, k)
    assert mask[0].all()
    np.testing.assert_array_equal(mask[1], table[:, -1] == 0)


def test_power_spread_over_the_subchannels_taken():
    """C(m) = (m W/K) log2(1 + P g / (N0 m W/K)): at m = K the whole-band rate; increasing and concave in m; two links
    of equal strength sharing the band carry at least what one carries alone."""
    cfg = ChannelConfig()
    rng = np.random.default_rng(0)
    loss = rng.uniform(70, 110, (3, 2))
    fading = (rng.standard_normal((3, 2, 6)) + 1j * rng.standard_normal((3, 2, 6))) / np.sqrt(2)
    k, bw = 4, 200.0
    rates = share_rates_bps(cfg, loss, fading, bw, k)  # (3, 2, 6, K)
    from schedcp_cli.scheduling.channel import mean_snr_db, shannon_rate_bps

    full = shannon_rate_bps(10 ** (mean_snr_db(cfg, loss, bw) / 10)[..., None] * np.abs(fading) ** 2, bw)
    np.testing.assert_allclose(rates[..., -1], full, rtol=1e-12)
    one = rates[..., 0]
    np.testing.assert_allclose(one, shannon_rate_bps(10 ** (mean_snr_db(cfg, loss, bw / k) / 10)[..., None]
                                                     * np.abs(fading) ** 2, bw / k), rtol=1e-12)
    d = np.diff(np.concatenate([np.zeros(rates.shape[:-1] + (1,)), rates], -1), axis=-1)
    assert (d > 0).all() and (np.diff(d, axis=-1) <= 1e-9 * rates[..., -1:]).all()
    # concave with C(0) = 0, so subadditive: two equal links on half the band each carry at least one on all of it
    # (both transmit their power); with unequal links the stronger may be better alone
    assert (2 * rates[..., 1] >= rates[..., -1] * (1 - 1e-12)).all()


def test_greedy_allocation_is_the_best_assignment_for_concave_scores():
    rng = np.random.default_rng(3)
    n, k = 4, 3
    inc = np.sort(rng.random((50, n, k)), axis=-1)[..., ::-1]  # decreasing increments: concave
    value = np.concatenate([np.zeros((50, n, 1)), np.cumsum(inc, -1)], -1)
    present = rng.random((50, n)) < 0.8
    present[:, 0] = True
    counts = allocate_greedy(value, present, k)
    table = assignment_table(n, k)
    ok = assignment_mask(present, k)
    totals = np.take_along_axis(value[:, None, :, :], table[None, :, :, None], 3)[..., 0].sum(-1)  # (50, A)
    best = np.where(ok, totals, -np.inf).max(1)
    got = np.take_along_axis(value, counts[:, :, None], 2)[..., 0].sum(-1)
    np.testing.assert_allclose(got, best, rtol=1e-12)
    assert ((counts == 0) | present).all()


def _brute_force_best(value, present, k):
    """The best total over every assignment, one (E,) loop over itertools' multisets (the plain definition)."""
    import itertools

    e, n = present.shape
    best = np.full(e, -np.inf)
    for members in itertools.combinations_with_replacement(range(n), k):
        m = np.bincount(np.array(members), minlength=n)
        ok = present[:, m > 0].all(1)
        total = value[:, np.arange(n), m].sum(-1)
        best = np.where(ok & (total > best), total, best)
    return best


@pytest.mark.parametrize("n,k", [(4, 2), (4, 4), (3, 5), (7, 3)])
def test_best_allocation_is_the_best_assignment_for_any_score(n, k):
    """Non-concave scores (a floor, steps and a cap, as Greedy's lookahead has): enumeration finds the brute-force
    best in every episode, where one subchannel at a time misses it in some."""
    rng = np.random.default_rng(n * 10 + k)
    e = 300
    steps = np.floor(rng.random((e, n, k)) * 3) * rng.random((e, n, 1))  # jumps that may come late: not concave
    value = np.concatenate([np.zeros((e, n, 1)), np.minimum(np.cumsum(steps, -1), 2.5)], -1)
    present = rng.random((e, n)) < 0.8
    present[:, 0] = True
    counts = allocate_best(value, present, k)
    assert (counts.sum(1) == k).all() and ((counts == 0) | present).all()
    got = np.take_along_axis(value, counts[:, :, None], 2)[..., 0].sum(-1)
    np.testing.assert_allclose(got, _brute_force_best(value, present, k), rtol=1e-12)
    greedy = np.take_along_axis(value, allocate_greedy(value, present, k)[:, :, None], 2)[..., 0].sum(-1)
    assert (greedy < got - 1e-12).any() and (greedy <= got + 1e-12).all()


def test_best_allocation_falls_back_to_greedy_beyond_its_size():
    rng = np.random.default_rng(9)
    value = np.concatenate([np.zeros((20, 5, 1)), np.cumsum(rng.random((20, 5, 4)), -1)], -1)
    present = np.ones((20, 5), bool)
    np.testing.assert_array_equal(allocate_best(value, present, 4, max_assignments=10),
                                  allocate_greedy(value, present, 4))
    nobody = np.zeros((20, 5), bool)
    np.testing.assert_array_equal(allocate_best(value, nobody, 4), allocate_greedy(value, nobody, 4))


def test_parse_subchannels_errors():
    assert parse_subchannels("4,1, 2") == [1, 2, 4]
    for bad, msg in (("0", "must be >= 1"), ("1,x", "not a whole number"), ("2,2", "twice"), ("", "no value"),
                     ("17", "must be <= 16")):
        with pytest.raises(SchedcpError, match=msg):
            parse_subchannels(bad)


# ---------------------------------------------------------------------------------------------------------------------
# the environment at K > 1
# ---------------------------------------------------------------------------------------------------------------------
def _random_assignments(env, rng):
    m = env.action_mask()
    return np.array([rng.choice(np.flatnonzero(r)) for r in m])


@pytest.mark.parametrize("k,reward", [(2, "label-free"), (3, "label-free"), (2, "label")])
def test_k_step_equals_a_recomputation_from_the_tables(k, reward):
    """Random assignments: the received sets are each collaborator's first sent[j] cells; tau_e, L_det and the
    eq. (state) statistics are the tables' at those sets; each slot's utility is eq. (reward2) over the distinct
    cells that arrived (a cell two links deliver in one slot counted once); the slot's rate the scheduled links'."""
    d = random_scheduling_data(frames=6, n=4, hw=(8, 8), seed=1)
    d.present[2, 1] = False
    env = SchedulingEnv(d, EnvConfig(bandwidth_khz=400.0, subchannels=k, interval_ms=60.0, reward=reward))
    rng = np.random.default_rng(0)
    frames = np.arange(6)
    env.reset(frames)
    done = False
    shared = 0
    while not done:
        a = _random_assignments(env, rng)
        counts = env.counts_of(a)
        assert not (counts[2, 1] > 0)  # the absent collaborator is never open
        mask_before, tau_before, util_before = env.mask.copy(), env.tau_e.copy(), env.utility.copy()
        t = env.t
        _, slot_reward, done, _ = env.step(a)
        # the distinct cells that arrived this slot, from the sent counts before and after
        arrived = env.mask != mask_before
        for i in range(6):
            per_link = [set(d.order[i, j, :env.sent[i, j]]) - set(np.flatnonzero(mask_before[i] >> j & 1))
                        for j in range(env.n)]
            shared += len(set.intersection(*[s for s in per_link if s])) if sum(bool(s) for s in per_link) > 1 else 0
        tau_after = np.take_along_axis(d.tau_e[frames], env.mask[:, None, :], 1)[:, 0]
        np.testing.assert_array_equal(env.tau_e, tau_after)
        l_before = np.take_along_axis(d.l_det[frames], mask_before[:, None, :], 1)[:, 0].sum(-1, dtype=np.float64)
        l_after = np.take_along_axis(d.l_det[frames], env.mask[:, None, :], 1)[:, 0].sum(-1, dtype=np.float64)
        util = label_free_utility(tau_after, tau_before, env.zeta, env.cfg.rewards.xi, arrived)
        np.testing.assert_allclose(env.utility - util_before, util, rtol=1e-9, atol=1e-12)
        slot_rate = env.channel.share_rate_bps[:, :, t].mean(2)  # (E, N, K): each link's mean rate with m subchannels
        rate = np.where(counts > 0, np.take_along_axis(slot_rate, np.maximum(counts - 1, 0)[:, :, None], 2)[..., 0],
                        0.0).sum(1) / 1e6
        rw = env.cfg.rewards
        want = (rw.lambda_rate_free * rate + rw.lambda_u * util if env.cfg.reward == "label-free"
                else rw.lambda_rate_label * rate + rw.lambda_det * (l_before - l_after))  # eqs. (reward2), (reward)
        np.testing.assert_allclose(slot_reward, want, rtol=1e-5, atol=1e-5)
        assert counts.sum(1).tolist() == [k] * 6
    ref = np.zeros((6, env.c), np.int64)
    for i in range(6):
        for j in range(env.n):
            ref[i, d.order[i, j, :env.sent[i, j]]] |= 1 << j
    np.testing.assert_array_equal(env.mask, ref)
    np.testing.assert_allclose(env.l_det, np.take_along_axis(d.l_det[frames], ref[:, None, :], 1)[:, 0].sum(-1),
                               rtol=1e-6)
    r2 = env.remaining_priority_squared()
    np.testing.assert_allclose(env._r2_sum, r2.sum(-1), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(env._r2_max, r2.max(-1))
    assert shared > 0  # the run did deliver some cells from two links in one slot


def test_all_subchannels_to_one_link_is_the_k1_schedule():
    """Every subchannel to collaborator j is the paper's slot of link j: the same cells, losses and utility."""
    d = random_scheduling_data(frames=5, n=3, hw=(8, 8), seed=2)
    one = SchedulingEnv(d, EnvConfig(bandwidth_khz=150.0))
    four = SchedulingEnv(d, EnvConfig(bandwidth_khz=150.0, subchannels=4))
    frames = np.arange(5)
    one.reset(frames)
    four.reset(frames)
    for t in range(one.slots):
        j = np.full(5, t % 3)
        one.step(j)
        counts = np.zeros((5, 3), np.int64)
        counts[np.arange(5), j] = 4
        four.step(four.action_of(counts))
    np.testing.assert_array_equal(one.sent, four.sent)
    np.testing.assert_array_equal(one.mask, four.mask)
    np.testing.assert_allclose(one.utility, four.utility, rtol=1e-12)
    np.testing.assert_allclose(one.rates_mbps, four.rates_mbps, rtol=1e-12)


def test_k1_environment_is_unchanged_by_the_subchannel_code():
    """subchannels = 1 takes the paper's path: actions are collaborators, the mask is "present", no share tables."""
    d = random_scheduling_data(frames=3, n=3)
    env = SchedulingEnv(d, EnvConfig())
    _, info = env.reset(np.arange(3))
    assert env.num_actions == 3 and env.channel.share_grids is None
    np.testing.assert_array_equal(info["action_mask"], info["present"])
    with pytest.raises(SchedcpError, match="must be <= 16"):
        SchedulingEnv(d, EnvConfig(subchannels=17))


# ---------------------------------------------------------------------------------------------------------------------
# heuristics at K > 1
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_every_heuristic_assigns_k_subchannels_to_present_collaborators(name):
    d = random_scheduling_data(frames=6, n=4, seed=4)
    d.present[1, 2] = d.present[3, 0] = False
    env = SchedulingEnv(d, EnvConfig(bandwidth_khz=100.0, subchannels=3))
    res = rollout(env, load_policy(name, seed=0), np.arange(6))
    counts = env.assignments[res.actions]  # (E, T, N)
    assert (counts.sum(-1) == 3).all()
    assert not counts[1, :, 2].any() and not counts[3, :, 0].any()


def test_max_rate_takes_the_assignment_of_largest_sum_rate_and_round_robin_k_at_a_time():
    d = random_scheduling_data(frames=8, n=4, seed=5)
    env = SchedulingEnv(d, EnvConfig(bandwidth_khz=100.0, subchannels=2))
    _, info = env.reset(np.arange(8))
    a = load_policy("max_rate").act(None, info)
    share = info["share_rate_now_bps"]  # (E, N, K)
    table = env.assignments
    totals = np.stack([np.where(table[x] > 0, np.take_along_axis(share, np.maximum(table[x] - 1, 0)[None, :, None],
                                                                2)[..., 0], 0).sum(1) for x in range(len(table))], 1)
    np.testing.assert_allclose(totals[np.arange(8), a], totals.max(1), rtol=1e-12)
    rr = load_policy("round_robin")
    rr.reset(env)
    seen = []
    for _ in range(2):
        seen.append(env.counts_of(rr.act(None, info))[0])
        _, _, _, info = env.step(rr.act(None, info))
    np.testing.assert_array_equal(seen[0], [1, 1, 0, 0])
    np.testing.assert_array_equal(seen[1], [0, 0, 1, 1])


def test_greedy_at_k_spends_subchannels_where_its_lookahead_gains_most():
    """Greedy's K > 1 rule: no single move of one subchannel from one collaborator to another raises the sum of the
    lookahead scores it maximises (a local optimum of a separable score, checked by brute force)."""
    d = random_scheduling_data(frames=6, n=4, seed=6)
    env = SchedulingEnv(d, EnvConfig(bandwidth_khz=80.0, subchannels=3))
    _, info = env.reset(np.arange(6))
    pol = load_policy("greedy")
    pol.reset(env)
    for _ in range(3):
        _, _, _, info = env.step(pol.act(None, info))
    r = info["remaining_priority"]()
    from schedcp_cli.scheduling.channel import lookahead_cells

    def score(counts):
        total = 0.0
        for j in range(env.n):
            if counts[j]:
                b = lookahead_cells(info["share_grids_now"][i, j, counts[j] - 1], info["carry"][i, j],
                                    info["sent"][i, j], env.c)
                cells = d.order[i, j, info["sent"][i, j]:info["sent"][i, j] + b]
                total += r[i, j, cells].sum()
        return total

    counts = env.counts_of(pol.act(None, info))
    for i in range(6):
        best = score(counts[i])
        for src, dst in itertools.permutations(range(env.n), 2):
            if counts[i, src]:
                moved = counts[i].copy()
                moved[src] -= 1
                moved[dst] += 1
                assert score(moved) <= best + 1e-9


# ---------------------------------------------------------------------------------------------------------------------
# the verdict rule of the gains: false verdicts and power, by simulation
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_holm_verdicts_of_a_gain_family_hold_their_error_rates(monkeypatch):
    """The family rule (study/subchannel_study._holm on t-test p-values): with no true gain anywhere, the chance of
    any false verdict in a family of 24 stays at or under 5 %; with a gain of 4 standard errors in every row, most
    rows say better."""
    import gc

    from scipy.stats import norm

    from schedcp_cli.study.subchannel_study import _holm

    # statsmodels' multipletests calls gc.collect() on every call (slow in a process holding torch); it changes no
    # number, so the simulation skips it
    monkeypatch.setattr(gc, "collect", lambda *args: 0)
    rng = np.random.default_rng(0)

    def family(shift):
        z = rng.standard_normal(24) + shift
        return [{"delta": float(v), "p": float(2 * norm.sf(abs(v)))} for v in z]

    false_any = 0
    runs = 2000  # a per-row 5 % rule (no adjustment) would give about 70 % families with a false verdict
    for _ in range(runs):
        rows = family(0.0)
        _holm(rows)
        false_any += any(r["verdict"] != "tie" for r in rows)
    assert false_any / runs <= 0.05 + 3 * np.sqrt(0.05 * 0.95 / runs)
    power = []
    for _ in range(200):
        rows = family(4.0)
        _holm(rows)
        power.append(np.mean([r["verdict"] == "better" for r in rows]))
    assert np.mean(power) > 0.8


# ---------------------------------------------------------------------------------------------------------------------
# the stages through the CLI
# ---------------------------------------------------------------------------------------------------------------------
def _cli(*args):
    return runner.invoke(app, list(args))


def test_train_eval_case_study_and_bench_at_k(tiny_pipeline):
    """train --subchannels 2 names its agent schedcp_k2 and stores K; eval --subchannels 1,2 evaluates each K (the
    agent at its own K only) and writes the gains with Holm-adjusted verdicts, a figure and K = 1's eval.json as
    before; an agent evaluated at another K is a one-line error; the reference, the case study and bench env run at
    K > 1."""
    root = str(tiny_pipeline)
    ds = ("--dataset", "synthetic-tiny", "--cache", root)
    r = _cli("train", "--reward", "label-free", "--episodes", "200", "--subchannels", "2", *ds)
    assert r.exit_code == 0, r.output
    seed_dir = tiny_pipeline / "synthetic-tiny" / "agents" / "schedcp_k2" / "seed_0"
    stored = json.loads((seed_dir / "config.json").read_text())["config"]
    assert stored["subchannels"] == 2
    r = _cli("train", "--reward", "label-free", "--episodes", "200", *ds)
    assert r.exit_code == 0, r.output
    assert "subchannels" not in json.loads((tiny_pipeline / "synthetic-tiny" / "agents" / "schedcp" / "seed_0"
                                            / "config.json").read_text())["config"]  # as before the option existed
    r = _cli("eval", "--bandwidth", "50,300kHz", "--subchannels", "1,2", "--methods",
             "max_rate,greedy,round_robin,schedcp,schedcp_k2,no_collab", *ds)
    assert r.exit_code == 0, r.output
    res = tiny_pipeline / "synthetic-tiny" / "results"
    k1, k2 = json.loads((res / "eval.json").read_text()), json.loads((res / "eval_k2.json").read_text())
    assert "subchannels" not in k1 and k2["subchannels"] == 2
    assert "schedcp" in k1["methods"] and "schedcp_k2" not in k1["methods"]
    assert "schedcp_k2" in k2["methods"] and "schedcp" not in k2["methods"]
    summary = json.loads((res / "subchannels.json").read_text())
    assert summary["subchannels"] == [1, 2]
    rows = [g for g in summary["gains"] if g["method"] == "schedcp_k2"]
    assert {g["vs"] for g in rows} == {"schedcp at K=1"} and len(rows) == 4  # 2 bandwidths x 2 AP metrics
    for g in summary["gains"]:
        if g["kind"] == "trained":  # one seed of an agent: no verdict, in the family with p = 1
            assert g["verdict"] == "untested" and g["p"] is None and g["p_adjusted"] == 1.0
            continue
        assert g["verdict"] in ("better", "worse", "tie") and g["p_adjusted"] >= g["p"] - 1e-12
        assert (g["verdict"] == "tie") == (g["p_adjusted"] >= 0.05 or g["delta"] == 0)
    gm = next(g for g in summary["gains"] if g["method"] == "max_rate" and g["metric"] == "ap70")
    b = summary["bandwidths_khz"].index(gm["bandwidth_khz"])
    assert gm["delta"] == pytest.approx(k2["methods"]["max_rate"]["ap70"][b] - k1["methods"]["max_rate"]["ap70"][b],
                                        abs=2e-6)
    assert (tiny_pipeline / "synthetic-tiny" / "figures" / "subchannels.png").is_file()
    assert (tiny_pipeline / "synthetic-tiny" / "figures" / "ap_vs_bandwidth_k2.png").is_file()
    r = _cli("report", *ds)
    assert r.exit_code == 0, r.output
    report = (tiny_pipeline / "synthetic-tiny" / "report.md").read_text()
    assert "K subchannels" in report and "gain over K = 1" in report and "subchannels.png" in report
    r = _cli("eval", "--bandwidth", "300kHz", "--methods", "schedcp_k2", *ds)
    one_line_error(r, "trained with 2 subchannel(s) per slot, evaluated with 1")
    r = _cli("eval", "--bandwidth", "50kHz", "--subchannels", "2", "--methods", "greedy,oracle", *ds)
    assert r.exit_code == 0, r.output  # the label-aware reference searches assignments at K > 1
    k2 = json.loads((res / "eval_k2.json").read_text())
    assert set(k2["methods"]) == {"greedy", "oracle"} and k2["oracle"]["exact"] is False
    r = _cli("case-study", "--subchannels", "2", "--frame", "0", *ds)
    assert r.exit_code == 0, r.output
    case = json.loads((res / "case_study_k2.json").read_text())
    assert case["config"]["subchannels"] == 2 and "schedcp_k2" in case["methods"]
    counts = np.array(case["methods"]["schedcp_k2"]["subchannel_counts"])
    assert (counts.sum(1) == 2).all() and not (res / "case_study.json").exists()
    r = _cli("bench", "env", "--subchannels", "1,4", "--repeats", "1", "--batch", "16", "--frames", "2", "--steps", "4",
             "--json", *ds)
    assert r.exit_code == 0, r.output
    bench = json.loads(r.output.strip().splitlines()[-1])
    assert bench["subchannels"]["4"]["table_steps_per_s"] > 0


def test_config_files_set_subchannels_and_bad_values_are_one_line_errors():
    """[train] subchannels = K in a config file (train, sweep, tune) sets K and the default agent name; a K out of
    range is refused before anything runs."""
    from schedcp_cli.rl.train_config import build_train_config, config_signature

    cfg = build_train_config("synthetic-quick", {"train": {"subchannels": 4}})
    assert cfg.env.subchannels == 4 and cfg.agent_name == "schedcp_k4"
    assert config_signature(cfg)["subchannels"] == 4
    assert "subchannels" not in config_signature(build_train_config("synthetic-quick", {}))  # K = 1 agents unchanged
    with pytest.raises(SchedcpError, match=r"\[train\]\.subchannels = 0: must be >= 1"):  # refused as it is built
        build_train_config("synthetic-quick", {"train": {"subchannels": 0}}, where="run.toml [{section}]")
    r = _cli("train", "--subchannels", "17", "--episodes", "10", "--cache", "/nonexistent-cache-root")
    one_line_error(r, "--subchannels")
