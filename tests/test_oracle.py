"""The oracle's search: exact by enumeration on small intervals, consistent with the environment, never below the
heuristics on its own proxy."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from envdata import random_scheduling_data

from schedcp_cli.scheduling.channel import ChannelConfig
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv
from schedcp_cli.scheduling.oracle import FixedSchedule, OracleConfig, proxy_tables, schedule_search
from schedcp_cli.scheduling.policies import load_policy
from schedcp_cli.scheduling.rollout import rollout


def _problem(slots: int, frames: int = 5, bits: float = 1024.0, seed: int = 0):
    data = random_scheduling_data(frames=frames, n=3, hw=(8, 8), seed=seed)
    rng = np.random.default_rng(seed)
    # vehicles of 1-4 neighbouring cells on about a fifth of the grid
    veh = np.full((frames, data.num_cells), -1)
    for i in range(frames):
        starts = np.sort(rng.choice(data.num_cells - 4, 4, replace=False))
        for o, st in enumerate(starts):
            veh[i, st:st + int(rng.integers(1, 5))] = o
    data.vehicle_of_cell = veh
    data.box_iou = rng.uniform(0.3, 1.0, data.tau_e.shape).astype(np.float32)  # box quality per subset and cell
    env = SchedulingEnv(data, EnvConfig(interval_ms=5.0 * slots, channel=ChannelConfig(bits_per_cell=bits)))
    fr = np.arange(frames)
    env.reset(fr)
    tables = proxy_tables(data.tau_e, veh, env.zeta, OracleConfig(), data.box_iou)
    return data, env, fr, tables


def test_exact_search_equals_brute_force_on_three_slots():
    data, env, fr, tables = _problem(slots=3)
    acts, best, exact = schedule_search(tables, data.order, env.rank, env.channel.grids_per_slot, data.present[fr],
                                        beam_width=2, exact_limit=10_000)
    assert exact
    brute = np.full(len(fr), -np.inf)
    for sched in itertools.product(range(env.n), repeat=3):
        res = rollout(env, FixedSchedule(np.tile(sched, (len(fr), 1))), fr)
        brute = np.maximum(brute, tables.value(res.masks))
    assert np.allclose(best, brute)
    # the schedule it returns, replayed through the environment, reaches the proxy it reports
    res = rollout(env, FixedSchedule(acts), fr)
    assert np.allclose(tables.value(res.masks), best)


def _check_reference_over_its_candidates(data, env, fr, tables, best, width):
    """The reference on its proxy: at least every heuristic's schedule and its own search's; with K > 1
    subchannels also at least the one-link-per-slot search, whose schedules are schedules at K too."""
    from schedcp_cli.scheduling.oracle import oracle_rollout

    heuristics = [rollout(env, load_policy(m), fr) for m in ("greedy", "round_robin", "max_rate")]
    oracle = oracle_rollout(env, fr, OracleConfig(beam_width=width, exact_limit=0), heuristics)
    for h in heuristics:
        assert np.all(oracle.proxy >= tables.value(h.masks) - 1e-12)
    assert np.all(oracle.proxy >= best - 1e-12)
    if env.subchannels > 1:
        one = SchedulingEnv(data, EnvConfig(interval_ms=env.cfg.interval_ms, channel=env.cfg.channel))
        one.reset(fr)
        _, single, _ = schedule_search(tables, data.order, one.rank, one.channel.grids_per_slot, data.present[fr],
                                       beam_width=width, exact_limit=0)
        assert np.all(oracle.proxy >= single - 1e-12)


@pytest.mark.parametrize("width", [1, 4, 16])
def test_beam_is_consistent_and_never_below_the_heuristics_on_its_proxy(width):
    data, env, fr, tables = _problem(slots=12, frames=6, bits=512.0, seed=3)
    acts, best, exact = schedule_search(tables, data.order, env.rank, env.channel.grids_per_slot, data.present[fr],
                                        beam_width=width, exact_limit=0)
    assert not exact
    res = rollout(env, FixedSchedule(acts), fr)
    assert np.allclose(tables.value(res.masks), best)  # the reported proxy is the replayed one
    _check_reference_over_its_candidates(data, env, fr, tables, best, width)


def test_no_beam_beats_the_exact_optimum():
    data, env, fr, tables = _problem(slots=4, frames=8, bits=512.0, seed=5)
    args = (tables, data.order, env.rank, env.channel.grids_per_slot, data.present[fr])
    exact = schedule_search(*args, beam_width=1, exact_limit=10_000)
    assert exact[2]
    for w in (1, 3, 9):
        beam = schedule_search(*args, beam_width=w, exact_limit=0)
        assert np.all(beam[1] <= exact[1] + 1e-12)


def _problem_k(slots: int, k: int, frames: int = 5, bits: float = 1024.0, seed: int = 0):
    data, _, fr, tables = _problem(slots, frames, bits, seed)
    env = SchedulingEnv(data, EnvConfig(interval_ms=5.0 * slots, subchannels=k,
                                        channel=ChannelConfig(bits_per_cell=bits)))
    env.reset(fr)
    return data, env, fr, tables


def test_assignment_search_at_k2_equals_brute_force_and_replays_to_its_proxy():
    """K = 2 subchannels, 2 slots: the 6^2 assignment sequences enumerated (exact) give the brute-force optimum of
    the proxy over every sequence replayed through the environment, and the returned sequence replays to it."""
    from schedcp_cli.scheduling.oracle import assignment_search

    data, env, fr, tables = _problem_k(slots=2, k=2, bits=256.0)
    acts, best, exact = assignment_search(tables, data.order, env.rank, env.channel.share_grids, data.present[fr],
                                          env.assignments, beam_width=2, exact_limit=10_000)
    assert exact and env.num_actions == 6
    brute = np.full(len(fr), -np.inf)
    for sched in itertools.product(range(env.num_actions), repeat=2):
        res = rollout(env, FixedSchedule(np.tile(sched, (len(fr), 1))), fr)
        brute = np.maximum(brute, tables.value(res.masks))
    np.testing.assert_allclose(best, brute, rtol=1e-12)
    res = rollout(env, FixedSchedule(acts), fr)
    np.testing.assert_allclose(tables.value(res.masks), best, rtol=1e-12)


@pytest.mark.parametrize("width", [1, 8])
def test_assignment_beam_replays_to_its_proxy_and_is_never_below_the_heuristics(width):
    from schedcp_cli.scheduling.oracle import assignment_search

    data, env, fr, tables = _problem_k(slots=10, k=3, frames=6, bits=512.0, seed=3)
    data.present[2, 1] = False
    env.reset(fr)
    acts, best, exact = assignment_search(tables, data.order, env.rank, env.channel.share_grids, data.present[fr],
                                          env.assignments, beam_width=width, exact_limit=0)
    assert not exact
    res = rollout(env, FixedSchedule(acts), fr)
    np.testing.assert_allclose(tables.value(res.masks), best, rtol=1e-12)
    assert not env.counts_of(acts[2])[:, 1].any()  # never a subchannel to the absent collaborator
    _check_reference_over_its_candidates(data, env, fr, tables, best, width)


def test_the_reference_searches_the_vehicles_it_is_given_and_reads_no_labels():
    """The label-free reference is the same search on other vehicles (full collaboration's detections): given
    ``vehicles`` it never reads the labelled ones, its proxy is theirs, and it is at least every candidate on it."""
    from schedcp_cli.scheduling.oracle import oracle_rollout

    data, env, fr, labelled = _problem(slots=10, frames=6, bits=512.0, seed=4)
    rng = np.random.default_rng(9)
    other = np.roll(data.vehicle_of_cell, 7, axis=1)  # other vehicles on other cells
    other_iou = rng.uniform(0.3, 1.0, data.tau_e.shape).astype(np.float32)
    theirs = proxy_tables(data.tau_e, other, env.zeta, OracleConfig(), other_iou)
    heuristics = [rollout(env, load_policy(m), fr) for m in ("greedy", "round_robin", "max_rate")]
    cfg = OracleConfig(beam_width=4, exact_limit=0)
    with_labels = oracle_rollout(env, fr, cfg, heuristics)
    data.vehicle_of_cell = data.box_iou = None  # the labels are gone: only the vehicles given are read
    res = oracle_rollout(env, fr, cfg, heuristics, vehicles=(other, other_iou))
    assert np.allclose(res.proxy, theirs.value(res.masks))
    for h in heuristics:
        assert np.all(res.proxy >= theirs.value(h.masks) - 1e-12)
    # another objective, another schedule
    assert np.allclose(with_labels.proxy, labelled.value(with_labels.masks))
    assert not np.array_equal(res.actions, with_labels.actions)
