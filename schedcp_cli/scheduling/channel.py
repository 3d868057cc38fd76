"""The V2X channel: path loss, shadowing, fast fading, rates and grids per slot (paper Section II-A, Table II).

- Path loss: WINNER+ B1 Manhattan LOS, as 3GPP TR 36.885 uses it for V2V, with the breakpoint form on effective
  antenna heights h' = h - 1 m.
- Shadowing: log-normal, sigma 3 dB, decorrelation distance 10 m (AR(1) in the distance moved).
- Large-scale fading alpha_j (path loss + shadowing) is constant over one sensor interval.
- Small-scale fading, eq. (fast_fading): h <- mu_j h + e per sub-slot, mu_j = J0(2 pi v_j fc dt / c), e ~ CN(0, 1-mu^2).
- Rate per sub-slot C = W log2(1 + P g / (N0 W)); grids per slot B_j^t = sum_{ts=1..Ts} C dt / D (eq. for B_j^t).
- Sub-slot convention (docs/scheduling.md): each slot t holds the CSI sample h^{t,0}, known at the ego when it decides,
  then the Ts data sub-slots h^{t,1..Ts} that carry the transmission; h^{t+1,0} = mu h^{t,Ts} + e, as in the paper's
  state transition. The chain therefore has T (Ts + 1) samples per interval.

Evaluation and validation draws come from generators keyed by (seed, frame): every method sees the same channel
realisation. Training draws a fresh realisation per episode, keyed by (seed, episode index).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import Field
from scipy.special import j0

from ..errors import SchedcpError
from ..settings import Int, NonNegative, Positive, Real, settings

SPEED_OF_LIGHT = 299_792_458.0
AboveOneMetre = Annotated[Real, Field(gt=1)]  # an antenna height: the path loss reads h - 1 m


@settings
class ChannelConfig:
    """Table II of the paper, with units in the names. The bandwidth is the problem's, not the channel's: it is set
    where it varies (``EnvConfig.bandwidth_khz`` for training, ``EvalConfig.bandwidths_khz`` for evaluation)."""

    carrier_ghz: Positive = 5.9
    tx_power_dbm: Real = 23.0
    antenna_gain_dbi: Real = 3.0  # at each end
    noise_figure_db: Real = 9.0
    noise_psd_dbm_hz: Real = -174.0
    shadowing_std_db: NonNegative = 3.0
    shadowing_decorrelation_m: Positive = 10.0
    vehicle_antenna_m: AboveOneMetre = 1.5  # TR 36.885 vehicle antenna height
    rsu_antenna_m: AboveOneMetre = 5.0  # roadside unit antenna height
    slot_ms: Positive = 5.0
    subslots_per_slot: Annotated[Int, Field(ge=1, le=1000)] = 5  # 1 ms sub-slots
    # D: bits per BEV cell, the paper's DiscoNet feature (256 ch x float32); docs/scheduling.md. At least one bit
    # (fewer would deliver more cells per slot than a frame holds, in astronomical counts)
    bits_per_cell: Annotated[Real, Field(ge=1, le=1e9)] = 8192.0
    min_distance_m: Positive = 3.0  # the path-loss model's lower limit
    min_bandwidth_khz: Positive = 10.0  # outside this range the model is not meant to be used
    max_bandwidth_khz: Positive = 20_000.0

    @property
    def subslot_s(self) -> float:
        return self.slot_ms * 1e-3 / self.subslots_per_slot


def validate_bandwidth(cfg: ChannelConfig, bandwidth_khz: float) -> None:
    if not (cfg.min_bandwidth_khz <= bandwidth_khz <= cfg.max_bandwidth_khz):
        raise SchedcpError(
            f"--bandwidth {bandwidth_khz:g} kHz is outside the channel model's range "
            f"{cfg.min_bandwidth_khz:g}-{cfg.max_bandwidth_khz:g} kHz")


def validate_bandwidth_range(cfg: ChannelConfig, bandwidths_khz: tuple[float, ...], key: str) -> None:
    """A mixture's range of bandwidths: empty (none), or [low, high] kHz with low < high, both within the channel
    model's range."""
    if not bandwidths_khz:
        return
    if len(bandwidths_khz) != 2 or not bandwidths_khz[0] < bandwidths_khz[1]:
        raise SchedcpError(f"{key} = {list(bandwidths_khz)}: expected [low, high] in kHz with low < high, or [] for "
                           "none")
    for x in bandwidths_khz:
        validate_bandwidth(cfg, x)


def breakpoint_distance_m(h_bs_m: np.ndarray | float, h_ut_m: np.ndarray | float, carrier_ghz: float) -> np.ndarray:
    """d'_BP = 4 h'_BS h'_UT fc / c with effective heights h' = h - 1 m and fc in Hz."""
    return 4.0 * (np.asarray(h_bs_m) - 1.0) * (np.asarray(h_ut_m) - 1.0) * carrier_ghz * 1e9 / SPEED_OF_LIGHT


def winner_b1_los_path_loss_db(d_m: np.ndarray, h_bs_m: np.ndarray | float, h_ut_m: np.ndarray | float,
                               carrier_ghz: float = 5.9, min_distance_m: float = 3.0) -> np.ndarray:
    """WINNER+ B1 LOS path loss (dB), the TR 36.885 V2V form: 22.7 log d + 41 + 20 log(fc/5) before the breakpoint,
    40 log d + 9.45 - 17.3 log h'_BS - 17.3 log h'_UT + 2.7 log(fc/5) after it (effective heights, fc in GHz)."""
    d = np.maximum(np.asarray(d_m, dtype=np.float64), min_distance_m)
    h_bs = np.broadcast_to(np.asarray(h_bs_m, dtype=np.float64), d.shape)
    h_ut = np.broadcast_to(np.asarray(h_ut_m, dtype=np.float64), d.shape)
    d_bp = breakpoint_distance_m(h_bs, h_ut, carrier_ghz)
    near = 22.7 * np.log10(d) + 41.0 + 20.0 * np.log10(carrier_ghz / 5.0)
    far = (40.0 * np.log10(d) + 9.45 - 17.3 * np.log10(h_bs - 1.0) - 17.3 * np.log10(h_ut - 1.0)
           + 2.7 * np.log10(carrier_ghz / 5.0))
    return np.where(d < d_bp, near, far)


def update_shadowing_db(previous_db: np.ndarray, moved_m: np.ndarray, std_db: float, decorrelation_m: float,
                        rng: np.random.Generator) -> np.ndarray:
    """S' = exp(-dd/d_c) S + sqrt(1 - exp(-2 dd/d_c)) N(0, sigma^2), dd the distance moved."""
    rho = np.exp(-np.asarray(moved_m) / decorrelation_m)
    return rho * previous_db + np.sqrt(1.0 - rho ** 2) * rng.normal(0.0, std_db, size=np.shape(previous_db))


def fading_correlation(relative_speed_mps: np.ndarray, carrier_ghz: float, dt_s: float) -> np.ndarray:
    """mu_j = J0(2 pi v_j fc dt / c): the correlation of small-scale fading between adjacent sub-slots."""
    return j0(2.0 * np.pi * np.asarray(relative_speed_mps) * carrier_ghz * 1e9 * dt_s / SPEED_OF_LIGHT)


def draw_fading_noise(rng: np.random.Generator, shape: tuple[int, ...], steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit CN(0, 1) innovations (shape + (steps,)) and initial states (shape) from one generator, in that order."""
    full = shape + (steps,)
    innov = (rng.standard_normal(full) + 1j * rng.standard_normal(full)) / np.sqrt(2.0)
    h0 = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2.0)
    return innov, h0


def ar1_recursion(mu: np.ndarray, innov: np.ndarray, h0: np.ndarray) -> np.ndarray:
    """h_k = mu h_{k-1} + sqrt(1 - mu^2) w_k, eq. (fast_fading), over the last axis of ``innov``."""
    mu = np.asarray(mu, dtype=np.float64)
    scale = np.sqrt(np.maximum(1.0 - mu ** 2, 0.0))
    h = np.empty(innov.shape, dtype=np.complex128)
    prev = h0
    for k in range(innov.shape[-1]):
        prev = mu * prev + scale * innov[..., k]
        h[..., k] = prev
    return h


def ar1_fading(mu: np.ndarray, steps: int, rng: np.random.Generator, h0: np.ndarray | None = None) -> np.ndarray:
    """Complex small-scale fading of eq. (fast_fading) for ``steps`` sub-slots: shape mu.shape + (steps,)."""
    mu = np.asarray(mu, dtype=np.float64)
    innov, h_init = draw_fading_noise(rng, mu.shape, steps)
    return ar1_recursion(mu, innov, h_init if h0 is None else h0)


def noise_power_dbm(cfg: ChannelConfig, bandwidth_khz: float | np.ndarray) -> float | np.ndarray:
    return cfg.noise_psd_dbm_hz + 10.0 * np.log10(bandwidth_khz * 1e3) + cfg.noise_figure_db


def mean_snr_db(cfg: ChannelConfig, large_scale_loss_db: np.ndarray, bandwidth_khz: float | np.ndarray) -> np.ndarray:
    """P alpha / (N0 W) in dB, alpha including both antenna gains."""
    rx = cfg.tx_power_dbm + 2.0 * cfg.antenna_gain_dbi - np.asarray(large_scale_loss_db)
    return rx - noise_power_dbm(cfg, bandwidth_khz)


def shannon_rate_bps(snr_linear: np.ndarray, bandwidth_khz: float | np.ndarray) -> np.ndarray:
    """C = W log2(1 + SNR)."""
    return bandwidth_khz * 1e3 * np.log2(1.0 + snr_linear)


@dataclass
class ChannelRealisation:
    """One sensor interval of every link: arrays over (E episodes, N links, ...)."""

    large_scale_loss_db: np.ndarray  # (E, N) path loss + shadowing, constant over the interval (alpha_j in dB)
    fading: np.ndarray  # (E, N, T, Ts + 1) complex h^{t,ts}: ts = 0 the CSI sample, 1..Ts the data sub-slots
    rate_bps: np.ndarray  # (E, N, T, Ts) instantaneous rate of each data sub-slot (from h^{t,1..Ts})
    csi_rate_bps: np.ndarray  # (E, N, T) the rate at h^{t,0}: what the ego knows when it decides slot t
    grids_per_slot: np.ndarray  # (E, N, T) B_j^t = sum_{ts=1..Ts} C dt / D (fractional)
    mu: np.ndarray  # (E, N)
    # with K > 1 subchannels (scheduling/subchannels.py), per link and slot with m = 1..K of them (last axis):
    share_rate_bps: np.ndarray | None = None  # (E, N, T, Ts, K) the rate of each data sub-slot
    share_csi_rate_bps: np.ndarray | None = None  # (E, N, T, K) the rate at the CSI sample h^{t,0}
    share_grids: np.ndarray | None = None  # (E, N, T, K) B_j^t(m) = sum_{ts=1..Ts} C_j(m) dt / D

    @property
    def alpha_db(self) -> np.ndarray:
        """Large-scale gain alpha_j in dB (negative loss, antenna gains excluded)."""
        return -self.large_scale_loss_db

    def csi_power_db(self, slot: int) -> np.ndarray:
        """|h_j^{t,0}|^2 in dB, the CSI sample before slot ``t``'s transmission (eq. (state)): (E, N)."""
        return 10.0 * np.log10(np.abs(self.fading[:, :, slot, 0]) ** 2 + 1e-12)


def delivered_cells(grids: np.ndarray, carry: np.ndarray, sent: np.ndarray, total: int | np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Cells a scheduled link delivers in its slot, eq. (7): floor(B_j^t + the fraction carried from its earlier
    slots), the new fraction carried on, never past its ``total`` cells. Returns (cells sent after the slot, carry)."""
    g = grids + carry
    n_new = np.floor(g).astype(np.int64)
    return np.minimum(sent + n_new, total), g - n_new


def lookahead_cells(grids_now: np.ndarray, carry: np.ndarray, sent: np.ndarray, total: int | np.ndarray
                    ) -> np.ndarray:
    """B^_j, the cells link j would deliver if scheduled now, as the ego knows it at the slot's start: eq. (7) at the
    CSI rate, floor(B_j^t at h^{t,0} + carried fraction), at least 1 (a link too slow to finish a cell this slot is
    judged by the cell it is working on), at most its unsent cells: int64, shape of ``sent``."""
    return np.minimum(np.maximum(np.floor(grids_now + carry), 1).astype(np.int64), total - sent)


def channel_rng(seed: int, frame: int, stream: int = 0) -> np.random.Generator:
    """The generator of one frame's channel in evaluation and validation: the same for every method (paired
    comparisons)."""
    return np.random.default_rng([int(seed), int(frame), int(stream), 0x5C])


def episode_channel_rng(seed: int, episode: int, stream: int = 0) -> np.random.Generator:
    """The generator of one training episode's channel (shadowing, then fading): a fresh realisation per episode,
    as Algorithm 1 draws it, reproducible from (seed, episode index, stream) and never equal to an evaluation draw.
    Stream 0 is ``schedcp train``'s (:mod:`schedcp_cli.scheduling.episodes`)."""
    key = [int(seed), int(episode), 0x5C, 0xE9] + ([int(stream)] if stream else [])
    return np.random.default_rng(key)


def episode_bandwidths_khz(bandwidth_range_khz: tuple[float, ...], seed: int, episodes: np.ndarray,
                           stream: int = 0) -> np.ndarray:
    """Training over a mixture of bandwidths (not in the paper): episode i's bandwidth drawn log-uniformly over
    [lo, hi] kHz, from a generator keyed by (seed, episode index, stream) of its own (the channel's draws unchanged)."""
    lo, hi = (float(x) for x in bandwidth_range_khz)
    u = np.array([np.random.default_rng([int(seed), int(k), 0xBA, 0x4D] + ([int(stream)] if stream else [])).random()
                  for k in np.asarray(episodes)])
    return np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))


def draw_shadowing_db(cfg: ChannelConfig, rngs: list[np.random.Generator], links: int) -> np.ndarray:
    """Independent log-normal shadowing of ``links`` links per generator, N(0, sigma^2) in dB: (E, N)."""
    return np.stack([rng.normal(0.0, cfg.shadowing_std_db, links) for rng in rngs]) if rngs else np.zeros((0, links))


def simulate_interval(cfg: ChannelConfig, distances_m: np.ndarray, relative_speed_mps: np.ndarray,
                      rx_height_m: float | np.ndarray, tx_height_m: np.ndarray, shadowing_db: np.ndarray,
                      bandwidth_khz: float | np.ndarray, slots: int, rngs: list[np.random.Generator]
                      ) -> ChannelRealisation:
    """Channel of E episodes x N links over ``slots`` scheduling slots of ``cfg.subslots_per_slot`` sub-slots.

    ``distances_m``, ``relative_speed_mps``, ``tx_height_m``, ``shadowing_db``: (E, N). One generator per episode.
    ``bandwidth_khz``: one bandwidth, or one per episode (E,) (training over a mixture of bandwidths).
    """
    distances_m = np.asarray(distances_m, dtype=np.float64)
    e, n = distances_m.shape
    ts = cfg.subslots_per_slot
    h_bs = np.maximum(np.asarray(tx_height_m, dtype=np.float64), np.asarray(rx_height_m, dtype=np.float64))
    h_ut = np.minimum(np.asarray(tx_height_m, dtype=np.float64), np.asarray(rx_height_m, dtype=np.float64))
    pl = winner_b1_los_path_loss_db(distances_m, h_bs, h_ut, cfg.carrier_ghz, cfg.min_distance_m)
    loss = pl + shadowing_db
    mu = fading_correlation(relative_speed_mps, cfg.carrier_ghz, cfg.subslot_s)
    steps = slots * (ts + 1)  # per slot: the CSI sample h^{t,0}, then Ts data sub-slots
    noise = [draw_fading_noise(rngs[i], (n,), steps) for i in range(e)]
    if e:
        fading = ar1_recursion(mu, np.stack([w for w, _ in noise]), np.stack([h for _, h in noise]))
    else:
        fading = np.zeros((0, n, steps), np.complex128)
    fading = fading.reshape(e, n, slots, ts + 1)
    if np.ndim(bandwidth_khz) == 0:
        bw_links, bw_samples = bandwidth_khz, bandwidth_khz
    else:  # one bandwidth per episode, broadcast over links (and slots, sub-slots)
        bw = np.asarray(bandwidth_khz, dtype=np.float64).reshape(e)
        bw_links, bw_samples = bw[:, None], bw[:, None, None, None]
    snr = 10.0 ** (mean_snr_db(cfg, loss, bw_links) / 10.0)
    rate_all = shannon_rate_bps(snr[..., None, None] * np.abs(fading) ** 2, bw_samples)
    rate = np.ascontiguousarray(rate_all[..., 1:])
    csi_rate = np.ascontiguousarray(rate_all[..., 0])
    grids = rate.sum(-1) * cfg.subslot_s / cfg.bits_per_cell
    return ChannelRealisation(loss, fading, rate, csi_rate, grids, mu)
