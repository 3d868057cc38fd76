"""The channel model against hand-computed values (Table II, WINNER+ B1 LOS, eq. fast_fading)."""

from __future__ import annotations

import numpy as np
import pytest

from schedcp_cli.errors import SchedcpError
from schedcp_cli.scheduling.channel import (
    ChannelConfig,
    ar1_fading,
    breakpoint_distance_m,
    channel_rng,
    fading_correlation,
    mean_snr_db,
    simulate_interval,
    update_shadowing_db,
    validate_bandwidth,
    winner_b1_los_path_loss_db,
)


def test_path_loss_both_sides_of_the_breakpoint():
    # vehicles at 1.5 m: h' = 0.5 m, d'_BP = 4 * 0.5 * 0.5 * 5.9e9 / c = 19.68 m
    assert breakpoint_distance_m(1.5, 1.5, 5.9) == pytest.approx(19.68, abs=0.01)
    near = 22.7 * np.log10(10) + 41 + 20 * np.log10(5.9 / 5)
    far = 40 * np.log10(100) + 9.45 - 2 * 17.3 * np.log10(0.5) + 2.7 * np.log10(5.9 / 5)
    pl = winner_b1_los_path_loss_db(np.array([10.0, 100.0]), 1.5, 1.5)
    assert pl == pytest.approx([near, far], abs=1e-9)
    # below 3 m the 3 m value is used
    assert winner_b1_los_path_loss_db(np.array([1.0]), 1.5, 1.5)[0] == pytest.approx(
        winner_b1_los_path_loss_db(np.array([3.0]), 1.5, 1.5)[0])
    # effective heights: a raw-height formula would be 2 * 17.3 * log10(1.5/0.5) = 16.5 dB more optimistic
    raw = 40 * np.log10(100) + 9.45 - 2 * 17.3 * np.log10(1.5) + 2.7 * np.log10(5.9 / 5)
    assert pl[1] - raw == pytest.approx(16.51, abs=0.01)


def test_fading_correlation_values_from_the_design_notes():
    mu = fading_correlation(np.array([10 / 3.6, 25 / 3.6]), 5.9, 1e-3)
    assert mu == pytest.approx([0.971, 0.824], abs=1e-3)


def test_ar1_fading_is_unit_power_and_correlated():
    rng = np.random.default_rng(0)
    h = ar1_fading(np.full(20000, 0.9), 3, rng)
    assert np.mean(np.abs(h) ** 2) == pytest.approx(1.0, abs=0.03)
    corr = np.mean(h[:, 1] * np.conj(h[:, 0])).real
    assert corr == pytest.approx(0.9, abs=0.03)


def test_shadowing_update_keeps_variance_and_decorrelates():
    rng = np.random.default_rng(1)
    s0 = rng.normal(0, 3, 50000)
    s1 = update_shadowing_db(s0, np.full(50000, 10.0), 3.0, 10.0, rng)
    assert np.std(s1) == pytest.approx(3.0, abs=0.05)
    assert np.corrcoef(s0, s1)[0, 1] == pytest.approx(np.exp(-1), abs=0.02)


def test_sanity_rate_at_27_m_matches_the_paper_max_rate():
    cfg = ChannelConfig()
    e = 3000
    rngs = [channel_rng(0, i) for i in range(e)]
    ch = simulate_interval(cfg, np.full((e, 1), 27.0), np.full((e, 1), 3.0), 1.5, np.full((e, 1), 1.5),
                           np.zeros((e, 1)), 200.0, 8, rngs)
    assert ch.rate_bps.mean() / 1e6 == pytest.approx(4.05, abs=0.1)  # Table IV, Max Rate at 200 kHz
    # grids per slot: sum over sub-slots of C dt / D
    assert ch.grids_per_slot[0, 0, 0] == pytest.approx(ch.rate_bps[0, 0, 0].sum() * 1e-3 / cfg.bits_per_cell)


def test_same_key_same_channel():
    cfg = ChannelConfig()
    args = (cfg, np.array([[20.0, 40.0]]), np.array([[2.0, 5.0]]), 1.5, np.array([[1.5, 5.0]]), np.zeros((1, 2)),
            300.0, 4)
    a = simulate_interval(*args, [channel_rng(3, 17)])
    b = simulate_interval(*args, [channel_rng(3, 17)])
    c = simulate_interval(*args, [channel_rng(4, 17)])
    assert np.array_equal(a.rate_bps, b.rate_bps)
    assert not np.array_equal(a.rate_bps, c.rate_bps)


def test_snr_and_bandwidth_range():
    cfg = ChannelConfig()
    # 23 dBm + 6 dB antennas - 100 dB loss vs -174 + 10 log10(3e5) + 9
    assert mean_snr_db(cfg, np.array(100.0), 300.0) == pytest.approx(23 + 6 - 100 - (-174 + 54.771 + 9), abs=1e-3)
    validate_bandwidth(cfg, 300.0)
    with pytest.raises(SchedcpError, match="outside the channel model"):
        validate_bandwidth(cfg, 0.001)
