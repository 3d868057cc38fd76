"""The batched scheduling environment (paper Section III-B, C), driven by the exact per-cell subset tables.

One episode is one sensor interval (200 ms = 40 slots of 5 ms, each of 5 sub-slots of 1 ms). At every slot the ego
picks one collaborator; that link delivers B_j^t grids (eq. for B_j^t, fractional bits carried over) in the
collaborator's fixed priority order TOPK(tau_j^t^2 (1 - tau_e^0)) (eq. Mask), so a collaborator's transmission state
is just ``sent[j]``, the number of its cells delivered so far. Which collaborators' cells have arrived at each cell is a
bitmask over collaborators: the ego's confidence tau_e^t and the per-cell losses are a gather from the tables
(``tables[frame, subset, cell]``), exactly what running fusion + heads on the received features would give.

State, eq. (state): per collaborator sum(R_j^t^2), max(R_j^t^2), alpha_j, |h_j^{t,0}|^2 with
R_j^t = tau_j^t^2 (1 - tau_e^t) (normalisation in :func:`observation`). Rewards: eq. (reward2) label-free and
eq. (reward) label-dependent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from pydantic import Field, model_validator

from ..config import MAX_INTERVAL_MS, MAX_SEED, signed_since
from ..errors import SchedcpError
from ..settings import Bool, Int, Positive, Str, one_of, settings
from .channel import (
    ChannelConfig,
    ChannelRealisation,
    channel_rng,
    delivered_cells,
    draw_shadowing_db,
    episode_bandwidths_khz,
    episode_channel_rng,
    lookahead_cells,
    simulate_interval,
    validate_bandwidth,
    validate_bandwidth_range,
)
from .proxy import OracleConfig, ProxyTables, proxy_tables
from .rewards import (
    REWARD_KINDS,
    REWARDS,
    RewardConfig,
    SlotOutcome,
    bind_reward,
    label_free_utility,
    object_flips,
)
from .subchannels import (
    MAX_SUBCHANNELS,
    assignment_index,
    assignment_mask,
    assignment_table,
    check_assignment_count,
    num_assignments,
    share_rates_bps,
)


@settings
class EnvConfig:
    """The scheduling problem: interval, slots, bandwidth, channel and rewards. Rules across fields: the interval a
    whole number of the channel's slots, the bandwidths within the channel model's range (``_the_problem``)."""

    interval_ms: Positive = 200.0
    bandwidth_khz: Positive = 300.0
    # a kind of rewards.REWARDS: "label-free" (eq. (reward2)) | "label" (eq. (reward))
    reward: Annotated[Str, one_of(lambda: REWARDS)] = "label-free"
    seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0  # channel seed; channel draws are keyed by (seed, frame)
    time_feature: Bool = False  # append t / T to the state (not in the paper's eq. (state))
    # append log1p of each link's next-slot gain (Greedy's; not in the paper)
    lookahead_feature: Bool = signed_since(2, False)
    # append the share of its cells each collaborator has sent (not in the paper)
    progress_feature: Bool = signed_since(3, False)
    bandwidth_feature: Bool = signed_since(3, False)  # append log2(W / 300 kHz), the episode's bandwidth (not in the paper)
    # training over a mixture of bandwidths (not in the paper): () trains at bandwidth_khz; (lo, hi) draws each
    # training episode's bandwidth log-uniformly over [lo, hi] kHz (channel.episode_bandwidths_khz); evaluation and
    # validation always run at bandwidth_khz
    bandwidth_mix_khz: Annotated[tuple[Positive, ...], Field(max_length=2)] = signed_since(3, ())
    # K subchannels of W / K per slot, each to one collaborator (scheduling/subchannels.py; not in the paper): 1 is
    # the paper's rule, one link over the whole band per slot
    subchannels: Annotated[Int, Field(ge=1, le=MAX_SUBCHANNELS)] = signed_since(4, 1)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)

    @property
    def slots(self) -> int:
        return max(1, int(round(self.interval_ms / self.channel.slot_ms)))

    @model_validator(mode="after")
    def _the_problem(self) -> EnvConfig:
        validate_interval(self.channel, self.interval_ms)
        validate_bandwidth(self.channel, self.bandwidth_khz)
        validate_bandwidth_range(self.channel, self.bandwidth_mix_khz, "bandwidth_mix_khz")
        return self


@dataclass
class SchedulingData:
    """Everything the environment needs for a set of frames, in memory (C = H*W cells, S = 2^N subsets).

    Built by :func:`schedcp_cli.scheduling.data.load_scheduling_data` from the features cache, or by hand.
    """

    frame_ids: np.ndarray  # (F,) frame indices in frames.h5
    tau0: np.ndarray  # (F, N+1, C) float32: tau_j^0 for the ego (0) and each collaborator
    order: np.ndarray  # (F, N, C) int: collaborator j's cells in transmission (priority) order
    tau_e: np.ndarray  # (F, S, C) float32: ego confidence after fusing the collaborators of subset s at each cell
    l_det: np.ndarray  # (F, S, C) float32: per-cell detection loss (weighted sum of cls, loc, dir)
    l_cls: np.ndarray  # (F, S, C) float32
    distance_m: np.ndarray  # (F, N) collaborator-ego distance
    relative_speed_mps: np.ndarray  # (F, N) |v_j - v_e|
    tx_height_m: np.ndarray  # (F, N) antenna height of each collaborator
    present: np.ndarray  # (F, N) bool: the collaborator exists in this frame
    shadowing_db: np.ndarray  # (F, N) large-scale shadowing of each link (correlated along a scene)
    score_threshold: float = 0.2
    grid_shape: tuple[int, int] = (40, 40)
    objects: np.ndarray | None = None  # (F, C) bool: cells holding a positive anchor of a labelled object
    is_rsu: np.ndarray | None = None  # (N,) bool: collaborator j is a roadside unit (None: none is)
    box_iou: np.ndarray | None = None  # (F, S, C): IoU of each cell's best positive box (the oracle's proxy only)
    vehicle_of_cell: np.ndarray | None = None  # (F, C): the labelled vehicle of each cell, -1 for none (the oracle)
    # the same two tables with full collaboration's detections as the vehicles (data.teacher_box_tables): the
    # label-free reward's "teacher" term reads them (they hold no label)
    teacher_vehicle_of_cell: np.ndarray | None = None
    teacher_box_iou: np.ndarray | None = None
    # derived from the arrays above once, then shared by every environment built on this data (e.g. one per
    # bandwidth in evaluation): see :meth:`rank` and :meth:`initial_statistics`
    _derived: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def teacher_tables(self, zeta: float) -> ProxyTables:
        """The label-free reference's proxy tables of every frame (:func:`~schedcp_cli.scheduling.proxy.proxy_tables`
        on the teacher tables, the reference's default proxy), built once."""
        key = f"teacher@{float(zeta)!r}"
        if key not in self._derived:
            if self.teacher_vehicle_of_cell is None:
                raise SchedcpError("no label-free reference tables in this data",
                                   hint="load the data with load_scheduling_data(..., teacher=True)")
            self._derived[key] = proxy_tables(self.tau_e, self.teacher_vehicle_of_cell, zeta, OracleConfig(),
                                              self.teacher_box_iou)
        return self._derived[key]

    @property
    def num_frames(self) -> int:
        return int(self.tau0.shape[0])

    @property
    def num_collaborators(self) -> int:
        return int(self.order.shape[1])

    @property
    def num_cells(self) -> int:
        return int(self.tau0.shape[2])

    @property
    def rsu_mask(self) -> np.ndarray:
        """(N,) bool: which collaborators are roadside units."""
        return np.zeros(self.num_collaborators, bool) if self.is_rsu is None else np.asarray(self.is_rsu, bool)

    def rank(self) -> np.ndarray:
        """(F, N, C): position of each cell in collaborator j's transmission order (computed once; read only)."""
        if "rank" not in self._derived:
            f, n, c = self.order.shape
            rank = np.empty_like(self.order)
            idx = np.arange(c)
            for i in range(f):
                for j in range(n):
                    rank[i, j, self.order[i, j]] = idx
            self._derived["rank"] = rank
        return self._derived["rank"]

    def initial_statistics(self) -> dict[str, np.ndarray]:
        """Per frame, before any transmission: tau_j^4, its suffix maxima along each collaborator's transmission
        order (since (1 - tau_e)^2 <= 1, the suffix maximum past a position bounds every R_j^t^2 there, which lets
        the exact max stop scanning early), and sum / max / argmax of R_j^0^2 (computed once; read only)."""
        if "initial" not in self._derived:
            tau_j4 = self.tau0[:, 1:, :].astype(np.float32) ** 4
            t4o = np.take_along_axis(tau_j4, self.order, axis=2)
            suffix = np.maximum.accumulate(t4o[:, :, ::-1], axis=2)[:, :, ::-1]
            r2 = tau_j4 * ((1.0 - self.tau_e[:, 0, :]) ** 2)[:, None, :]  # nothing sent: every cell is unsent
            arg = r2.argmax(-1)
            self._derived["initial"] = {"tau_j4": tau_j4, "t4_suffix_max": np.ascontiguousarray(suffix),
                                        "r2_sum": r2.sum(-1, dtype=np.float64), "r2_argmax": arg,
                                        "r2_max": np.take_along_axis(r2, arg[..., None], -1)[..., 0]}
        return self._derived["initial"]


CHANNEL_CACHE_ELEMENTS = 4_000_000  # sub-slot samples of all frames (complex fading + rates: about 100 MB)
CHANNEL_FIELDS = ("large_scale_loss_db", "fading", "rate_bps", "csi_rate_bps", "grids_per_slot", "mu")
SHARE_FIELDS = ("share_rate_bps", "share_csi_rate_bps", "share_grids")  # with K > 1 subchannels only
OBS_BOUND = 1e3  # every observation is clipped to +-OBS_BOUND (a fading null gives -inf dB)


STATE_OPTIONS = ("time_feature", "lookahead_feature", "progress_feature", "bandwidth_feature")
BANDWIDTH_FEATURE_REFERENCE_KHZ = 300.0  # the bandwidth feature is log2(W / this)


def state_options_of(source: Any) -> dict[str, bool]:
    """The state options (:data:`STATE_OPTIONS`) of an :class:`EnvConfig` or of a stored config dict (absent: off)."""
    get = source.get if isinstance(source, dict) else (lambda k, d: getattr(source, k, d))
    return {k: bool(get(k, False)) for k in STATE_OPTIONS}


def state_dim(num_collaborators: int, time_feature: bool = False, lookahead_feature: bool = False,
              progress_feature: bool = False, bandwidth_feature: bool = False) -> int:
    """4N (eq. (state)), then, each if asked: N lookahead gains, t / T, N sent shares, the bandwidth."""
    n = num_collaborators
    return (4 * n + (n if lookahead_feature else 0) + (1 if time_feature else 0) + (n if progress_feature else 0)
            + (1 if bandwidth_feature else 0))


class SchedulingEnv:
    """E episodes at once on frames of a :class:`SchedulingData`; numpy, no Python loop over episodes per step."""

    def __init__(self, data: SchedulingData, cfg: EnvConfig | None = None):
        self.data = data
        self.cfg = cfg or EnvConfig()
        self.n = data.num_collaborators
        self.c = data.num_cells
        self.slots = self.cfg.slots
        self._rank = data.rank()
        self._bits = (1 << np.arange(self.n)).astype(np.int64)
        zeta = self.cfg.rewards.zeta
        self.zeta = data.score_threshold if zeta is None else zeta
        self.obs_dim = state_dim(self.n, **state_options_of(self.cfg))
        self.subchannels = self.cfg.subchannels  # in [1, MAX_SUBCHANNELS] by EnvConfig's own bounds
        check_assignment_count(self.n, self.subchannels)
        self.assignments = assignment_table(self.n, self.subchannels)  # (A, N) subchannel counts per action
        self.num_actions = num_assignments(self.n, self.subchannels)  # A (= N at K = 1)
        self._channel_tables: dict[tuple, dict[str, np.ndarray]] = {}
        rw = self.cfg.rewards
        self.reward_fn = bind_reward(self.cfg.reward, rw)  # the kind and its weights, checked once
        if "label_term" in REWARD_KINDS[self.cfg.reward].weights and rw.label_term == "objects" and data.objects is None:
            raise SchedcpError("the label term 'objects' needs the object cells of each frame",
                               hint="load the data with load_scheduling_data (features caches hold them)")
        self.teacher = reads_teacher_tables(self.cfg)
        if self.teacher and data.teacher_vehicle_of_cell is None:
            raise SchedcpError("the label-free term 'teacher' needs the label-free reference's tables of each frame",
                               hint="load the data with load_scheduling_data(..., teacher=True)")

    # ----------------------------------------------------------------------------------------------------------------
    def channel_for(self, frames: np.ndarray, bandwidth_khz: float | None = None) -> ChannelRealisation:
        """The paired channel of each episode's frame, keyed by (seed, frame id): the same for every method
        (evaluation, validation, the case study).

        A frame's draw never changes, so the draws are memoised per (seed, bandwidth, slots) while the table stays
        under ``CHANNEL_CACHE_ELEMENTS`` samples: an evaluation resets on the same frames once per method."""
        d = self.data
        bw = self.cfg.bandwidth_khz if bandwidth_khz is None else bandwidth_khz
        frames = np.asarray(frames, dtype=np.int64)
        sub = self.cfg.channel.subslots_per_slot + 1
        if d.num_frames * self.n * self.slots * sub * self.subchannels > CHANNEL_CACHE_ELEMENTS:
            return self._simulate_channel(frames, bw)
        key = (int(self.cfg.seed), float(bw), int(self.slots), repr(self.cfg.channel))
        table = self._channel_tables.get(key)
        if table is None:
            table = self._channel_tables[key] = {"done": np.zeros(d.num_frames, bool)}
        todo = np.unique(frames[~table["done"][frames]])
        if len(todo):
            ch = self._simulate_channel(todo, bw)
            for name in self._channel_fields():
                values = getattr(ch, name)
                if name not in table:
                    table[name] = np.zeros((d.num_frames,) + values.shape[1:], values.dtype)
                table[name][todo] = values
            table["done"][todo] = True
        return ChannelRealisation(**{name: table[name][frames] for name in self._channel_fields()})

    def paired_channel_at(self, frames: np.ndarray, bandwidths_khz: np.ndarray) -> ChannelRealisation:
        """:meth:`channel_for` with a bandwidth per episode: each episode's paired draw at its own bandwidth (the same
        draw as an environment at that bandwidth gives its frame), so several bandwidths step as one batch."""
        frames = np.asarray(frames, dtype=np.int64)
        bws = np.asarray(bandwidths_khz, np.float64)
        out: dict[str, np.ndarray] = {}
        for bw in dict.fromkeys(bws.tolist()):  # each distinct bandwidth once, in order of appearance
            sel = np.flatnonzero(bws == bw)
            part = self.channel_for(frames[sel], bw)
            for name in self._channel_fields():
                values = getattr(part, name)
                if name not in out:
                    out[name] = np.zeros((len(frames),) + values.shape[1:], values.dtype)
                out[name][sel] = values
        return ChannelRealisation(**out)

    def _channel_fields(self) -> tuple[str, ...]:
        return CHANNEL_FIELDS + (SHARE_FIELDS if self.subchannels > 1 else ())

    def _simulate_channel(self, frames: np.ndarray, bw: float) -> ChannelRealisation:
        d = self.data
        rngs = [channel_rng(self.cfg.seed, int(d.frame_ids[f])) for f in frames]
        return self._simulate(frames, bw, rngs, d.shadowing_db[frames])

    def fresh_channel(self, frames: np.ndarray, episodes: np.ndarray, stream: int = 0,
                      bandwidths_khz: float | np.ndarray | None = None) -> ChannelRealisation:
        """A fresh channel per training episode (Algorithm 1): new shadowing and small-scale fading for episode
        ``episodes[e]`` of ``stream`` on frame ``frames[e]``, keyed by (seed, episode index, stream), so a run is
        reproducible, and two seeds or two streams see different channels on the same frame. Never memoised.
        ``bandwidths_khz``: the episodes' bandwidths (default :meth:`episode_bandwidths`)."""
        if bandwidths_khz is None:
            bandwidths_khz = self.episode_bandwidths(episodes, stream)
        rngs = [episode_channel_rng(self.cfg.seed, int(k), stream) for k in episodes]
        shadowing = draw_shadowing_db(self.cfg.channel, rngs, self.n)
        return self._simulate(frames, bandwidths_khz, rngs, shadowing)

    def episode_bandwidths(self, episodes: np.ndarray, stream: int = 0) -> float | np.ndarray:
        """The bandwidth of each training episode: ``bandwidth_khz``, or (E,) draws over ``bandwidth_mix_khz``."""
        if not self.cfg.bandwidth_mix_khz:
            return self.cfg.bandwidth_khz
        return episode_bandwidths_khz(self.cfg.bandwidth_mix_khz, self.cfg.seed, episodes, stream)

    def _simulate(self, frames: np.ndarray, bw: float | np.ndarray, rngs: list[np.random.Generator], shadowing_db: np.ndarray
                  ) -> ChannelRealisation:
        d = self.data
        ch = simulate_interval(self.cfg.channel, d.distance_m[frames], d.relative_speed_mps[frames],
                               self.cfg.channel.vehicle_antenna_m, d.tx_height_m[frames], shadowing_db,
                               bw, self.slots, rngs)
        absent = ~d.present[frames]
        ch.rate_bps[absent] = 0.0
        ch.csi_rate_bps[absent] = 0.0
        ch.grids_per_slot[absent] = 0.0
        if self.subchannels > 1:
            k, cfg = self.subchannels, self.cfg.channel
            share = share_rates_bps(cfg, ch.large_scale_loss_db, ch.fading, bw, k)  # (E, N, T, Ts + 1, K)
            share[absent] = 0.0
            ch.share_rate_bps = np.ascontiguousarray(share[:, :, :, 1:])
            ch.share_csi_rate_bps = np.ascontiguousarray(share[:, :, :, 0])
            ch.share_grids = ch.share_rate_bps.sum(3) * cfg.subslot_s / cfg.bits_per_cell
        return ch

    def reset(self, frames: np.ndarray | list[int], episodes: np.ndarray | list[int] | None = None,
              stream: int = 0, bandwidths_khz: np.ndarray | None = None, observe: bool = True
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start one episode per entry of ``frames`` (indices into the data). Returns (obs (E, obs_dim), info).

        ``observe=False`` (a scheduler that reads ``info`` only, e.g. the built-in heuristics in evaluation): the
        eq. (state) statistics are not kept, so these episodes have no observation (``obs`` is None, and
        :meth:`observation` is an error); everything else (deliveries, rewards, ``info``) is the same.

        ``episodes`` (training, from an :class:`~schedcp_cli.scheduling.episodes.EpisodeSource`): each episode's
        index in ``stream``; its channel is then a fresh draw keyed by (seed, episode, stream). Without it
        (evaluation, validation) each frame gets its paired draw keyed by (seed, frame), at ``bandwidth_khz`` or at
        each episode's entry of ``bandwidths_khz`` (E,) (validation at several bandwidths in one batch); with
        ``episodes``, ``bandwidths_khz`` replaces the episodes' own bandwidths (demonstrations over a range of their
        own)."""
        self.frames = np.asarray(frames, dtype=np.int64)
        self._action_mask: np.ndarray | None = None
        self.observed = bool(observe)
        e = len(self.frames)
        self.e = e
        self.t = 0
        if episodes is None and bandwidths_khz is not None:
            per_episode = np.asarray(bandwidths_khz, np.float64)
            if per_episode.shape != self.frames.shape:
                raise SchedcpError(f"reset: {per_episode.size} bandwidths for {e} frames")
            self.channel = self.paired_channel_at(self.frames, per_episode)
            self.bandwidths_khz = per_episode.copy()
        elif episodes is None:
            self.channel = self.channel_for(self.frames)
            self.bandwidths_khz = np.full(e, float(self.cfg.bandwidth_khz))
        else:
            episodes = np.asarray(episodes, dtype=np.int64)
            if episodes.shape != self.frames.shape:
                raise SchedcpError(f"reset: {len(episodes)} episode indices for {e} frames")
            bws = self.episode_bandwidths(episodes, stream) if bandwidths_khz is None else np.asarray(
                bandwidths_khz, np.float64)
            if np.ndim(bws) and np.shape(bws) != self.frames.shape:
                raise SchedcpError(f"reset: {np.size(bws)} bandwidths for {e} frames")
            self.channel = self.fresh_channel(self.frames, episodes, stream, bws)
            self.bandwidths_khz = np.broadcast_to(np.asarray(bws, np.float64), (e,)).copy()
        self.sent = np.zeros((e, self.n), np.int64)
        self.carry = np.zeros((e, self.n))
        self.mask = np.zeros((e, self.c), np.int64)
        self.rank = self._rank[self.frames]  # (E, N, C)
        self.order = self.data.order[self.frames]  # (E, N, C)
        self.tau0 = self.data.tau0[self.frames]  # (E, N+1, C)
        self._objects = None if self.data.objects is None else self.data.objects[self.frames]
        self._frame_base = self.frames * (self.data.tau_e.shape[1] * self.c)
        self._flat_base = self._frame_base[:, None] + np.arange(self.c)[None, :]
        self.tau_e, self.l_map = self.fused_outputs()
        self.tau_e0 = self.tau_e.copy()
        self.l_det = self.l_map.sum(-1, dtype=np.float64)
        self.l_det0 = self.l_det.copy()
        # eq. (state) statistics at the interval's start, per frame (computed once), then kept up to date
        # incrementally: only the cells that arrive change them
        init = self.data.initial_statistics()
        self._tau_j4 = init["tau_j4"][self.frames]  # for R_j^t^2 = tau_j^4 (1 - tau_e)^2
        self._t4_suffix_max = init["t4_suffix_max"][self.frames]
        self._r2_sum = init["r2_sum"][self.frames]
        self._r2_argmax = init["r2_argmax"][self.frames]
        self._r2_max = init["r2_max"][self.frames]
        if self.teacher:
            self._teacher = self.data.teacher_tables(self.zeta).running(self.mask, rows=self.frames)
            self._teacher_value = self._teacher.value(self.mask)
        self.served_bits = np.zeros((e, self.n))
        self.actions = np.zeros((e, self.slots), np.int64)
        self.rates_mbps = np.zeros((e, self.slots))
        self.utility = np.zeros(e)
        return self._observation_if_kept(), self.info()

    def _observation_if_kept(self) -> Any:
        """:meth:`observation`, or None for episodes reset with ``observe=False``."""
        return self.observation() if self.observed else None

    def fused_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """tau_e^t and the per-cell L_det of every episode at the current received sets: (E, C) each (a gather)."""
        return self._gather(self.data.tau_e), self._gather(self.data.l_det)

    def cell_outputs(self, ep: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """tau_e^t and per-cell L_det at the given (episode, cell) pairs only, at the current received sets."""
        flat = self._frame_base[ep] + self.mask[ep, cells] * self.c + cells
        return np.take(self.data.tau_e.reshape(-1), flat), np.take(self.data.l_det.reshape(-1), flat)

    def _gather(self, table: np.ndarray) -> np.ndarray:
        """table[frame_e, mask_e[c], c] for every episode e and cell c: (E, C)."""
        return np.take(table.reshape(-1), self._flat_base + self.mask * self.c)

    def remaining_priority(self) -> np.ndarray:
        """R_j^t = tau_j^t^2 (1 - tau_e^t), tau_j^t = tau_j^0 on the cells j has not sent yet: (E, N, C)."""
        tau_j = remaining_confidence(self.tau0[:, 1:, :], self.rank, self.sent)
        return tau_j ** 2 * (1.0 - self.tau_e[:, None, :])

    def remaining_priority_squared(self) -> np.ndarray:
        """R_j^t^2 (E, N, C) in float32, from tau_j^0^4 precomputed per episode."""
        unsent = self.rank >= self.sent[:, :, None]
        return np.where(unsent, self._tau_j4 * ((1.0 - self.tau_e) ** 2)[:, None, :], np.float32(0.0))

    def observation(self, time_feature: bool | None = None, lookahead_feature: bool | None = None,
                    progress_feature: bool | None = None, bandwidth_feature: bool | None = None) -> np.ndarray:
        """Eq. (state), normalised: log1p(sum R^2), max R^2, (alpha_dB + 80) / 20, |h^{t,0}|^2 in dB / 10; then the
        optional features (``None``: as configured; an agent trained with other options asks for its own); clipped to
        +-OBS_BOUND by :func:`clip_observation`, the one observation of every path."""
        time_feature = self.cfg.time_feature if time_feature is None else time_feature
        lookahead_feature = self.cfg.lookahead_feature if lookahead_feature is None else lookahead_feature
        progress_feature = self.cfg.progress_feature if progress_feature is None else progress_feature
        bandwidth_feature = self.cfg.bandwidth_feature if bandwidth_feature is None else bandwidth_feature
        if not self.observed:
            raise SchedcpError("these episodes were reset with observe=False: the eq. (state) statistics are not kept",
                               hint="reset(frames) (observe=True, the default) to read observations")
        t = min(self.t, self.slots - 1)
        alpha = (self.channel.alpha_db + 80.0) / 20.0
        h = self.channel.csi_power_db(t) / 10.0
        present = self.data.present[self.frames]
        alpha = np.where(present, alpha, -3.0)
        h = np.where(present, h, -3.0)
        parts = [np.log1p(self._r2_sum), self._r2_max, alpha, h]
        if lookahead_feature:
            parts.append(np.where(present, np.log1p(self.next_slot_gain()), -3.0))
        if time_feature:
            parts.append(np.full((self.e, 1), self.t / self.slots))
        if progress_feature:
            parts.append(np.where(present, self.sent / self.c, -3.0))
        if bandwidth_feature:
            parts.append(np.log2(self.bandwidths_khz / BANDWIDTH_FEATURE_REFERENCE_KHZ)[:, None])
        return clip_observation(np.concatenate(parts, axis=1))

    def next_slot_gain(self) -> np.ndarray:
        """Greedy's one-step lookahead per link: sum of R_j^t = tau_j^2 (1 - tau_e^t) over the next B^_j unsent cells
        of j's order, B^_j = max(floor(B_j^t at h^{t,0} + carried bits), 1) (what the ego knows at the slot's start): (E, N)."""
        b_hat = lookahead_cells(self.grids_now(), self.carry, self.sent, self.c)
        k = int(b_hat.max()) if b_hat.size else 0
        if k <= 0:
            return np.zeros((self.e, self.n))
        pos = self.sent[:, :, None] + np.arange(k)[None, None, :]  # (E, N, K) ranks
        valid = pos < (self.sent + b_hat)[:, :, None]
        cells = np.take_along_axis(self.order, np.minimum(pos, self.c - 1), axis=2)
        tau_j = np.take_along_axis(self.tau0[:, 1:, :], cells, axis=2)
        tau_e = np.take_along_axis(self.tau_e, cells.reshape(self.e, -1), axis=1).reshape(cells.shape)
        return (np.where(valid, tau_j ** 2 * (1.0 - tau_e), 0.0)).sum(-1, dtype=np.float64)

    def grids_now(self) -> np.ndarray:
        """Cells each link would deliver this slot at its CSI rate (from h^{t,0}), fractional: (E, N)."""
        t = min(self.t, self.slots - 1)
        ch = self.cfg.channel
        return self.channel.csi_rate_bps[:, :, t] * ch.slot_ms * 1e-3 / ch.bits_per_cell

    def info(self) -> dict[str, Any]:
        """What a baseline may use (all known at the ego at the slot's start)."""
        t = min(self.t, self.slots - 1)
        return {
            "t": self.t,
            "distance_m": self.data.distance_m[self.frames],
            "rate_now_bps": self.channel.csi_rate_bps[:, :, t],  # from h^{t,0}: the CSI sample before the slot
            "is_rsu": np.broadcast_to(self.data.rsu_mask, (self.e, self.n)),
            "grids_now": self.grids_now(),
            "served_bits": self.served_bits,
            "present": self.data.present[self.frames],
            "remaining_priority": self.remaining_priority,  # callable: (E, N, C), computed on demand
            "sent": self.sent,
            "carry": self.carry,
            "rank": self.rank,
            "order": self.order,
            "tau0": self.tau0,
            "tau_e": self.tau_e,
            "action_mask": self.action_mask(),  # (E, A): the actions open in each episode (K = 1: "present")
            "subchannels": self.subchannels,
            **(self._share_info(t) if self.subchannels > 1 else {}),
        }

    def _share_info(self, t: int) -> dict[str, np.ndarray]:
        """K > 1: each link's CSI rate and cells with m = 1..K subchannels this slot: (E, N, K) each."""
        assert self.channel.share_csi_rate_bps is not None
        return {"share_rate_now_bps": self.channel.share_csi_rate_bps[:, :, t], "share_grids_now": self.share_grids_now()}

    def action_mask(self, frames: np.ndarray | None = None) -> np.ndarray:
        """(E, A) bool: the assignments whose every subchannel goes to a collaborator present in the episode's frame
        (at K = 1 the present collaborators themselves); ``frames``: of those frames instead of the current ones.
        The current episodes' mask is computed once per reset and read only."""
        if frames is None:
            if self._action_mask is None:
                self._action_mask = assignment_mask(self.data.present[self.frames], self.subchannels)
                self._action_mask.setflags(write=False)
            return self._action_mask
        return assignment_mask(self.data.present[np.asarray(frames)], self.subchannels)

    def share_grids_now(self) -> np.ndarray:
        """K > 1: cells each link would deliver this slot with m = 1..K subchannels at its CSI rate: (E, N, K)."""
        t = min(self.t, self.slots - 1)
        ch = self.cfg.channel
        assert self.channel.share_csi_rate_bps is not None
        return self.channel.share_csi_rate_bps[:, :, t] * ch.slot_ms * 1e-3 / ch.bits_per_cell

    def counts_of(self, actions: np.ndarray) -> np.ndarray:
        """(E, N) the subchannels each collaborator takes under each episode's action (an assignment index)."""
        return self.assignments[np.asarray(actions, np.int64)]

    def action_of(self, counts: np.ndarray) -> np.ndarray:
        """(E,) the assignment index of subchannel counts (E, N) (each row summing to K)."""
        return assignment_index(counts, self.subchannels)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any]]:
        """Schedule link ``actions[e]`` in every episode for one slot (with K > 1 subchannels: assignment
        ``actions[e]``, :mod:`~schedcp_cli.scheduling.subchannels`). Returns (obs, reward (E,), done, info)."""
        a = np.asarray(actions, dtype=np.int64)
        if self.subchannels > 1:
            return self._step_subchannels(a)
        e = np.arange(self.e)
        t = self.t
        self._object_flips = np.zeros(self.e)
        sent_before = self.sent.copy()
        before = sent_before[e, a]
        self.sent[e, a], self.carry[e, a] = delivered_cells(self.channel.grids_per_slot[e, a, t], self.carry[e, a],
                                                            before, self.c)
        util, dl = self._deliver(a, before, self.sent[e, a], sent_before)
        l_prev = self.l_det
        self.l_det = self.l_det + dl
        rate_mbps = self.channel.rate_bps[e, a, t].mean(-1) / 1e6
        self.served_bits[e, a] += self.channel.rate_bps[e, a, t].sum(-1) * self.cfg.channel.subslot_s
        self.utility += util
        reward = self.reward_fn(SlotOutcome(rate_mbps=rate_mbps, utility=util, l_det_before=l_prev,
                                            l_det_after=self.l_det, object_flips=self._object_flips,
                                            teacher_gain=self._teacher_gain()))
        self.actions[:, t] = a
        self.rates_mbps[:, t] = rate_mbps
        self.t += 1
        done = self.t >= self.slots
        return self._observation_if_kept(), reward.astype(np.float32), done, self.info()

    def _teacher_gain(self) -> np.ndarray | None:
        """The change of the label-free reference's proxy over the slot just delivered (free term "teacher"), else
        None."""
        if not self.teacher:
            return None
        before = self._teacher_value
        self._teacher_value = self._teacher.value(self.mask)
        return self._teacher_value - before

    def _step_subchannels(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any]]:
        """:meth:`step` with K > 1 subchannels: every collaborator j with m_j > 0 subchannels delivers
        floor(B_j^t(m_j) + its carried fraction) cells of its order at its own rate C_j(m_j) (eq. (7) per link), all in
        the same slot; the slot's rate C_r^t is the sum of the scheduled links' mean rates."""
        e = np.arange(self.e)
        t = self.t
        self._object_flips = np.zeros(self.e)
        counts = self.counts_of(a)  # (E, N)
        on = counts > 0
        mi = np.maximum(counts - 1, 0)[:, :, None]
        ch = self.channel
        assert ch.share_grids is not None and ch.share_rate_bps is not None
        grids = np.where(on, np.take_along_axis(ch.share_grids[:, :, t], mi, 2)[..., 0], 0.0)
        sent_before = self.sent.copy()
        new_sent, new_carry = delivered_cells(grids, self.carry, sent_before, self.c)
        self.sent = np.where(on, new_sent, sent_before)
        self.carry = np.where(on, new_carry, self.carry)
        util, dl = self._deliver_links(sent_before, self.sent)
        l_prev = self.l_det
        self.l_det = self.l_det + dl
        sub_rates = np.take_along_axis(ch.share_rate_bps[:, :, t], mi[:, :, None, :], 3)[..., 0]  # (E, N, Ts)
        sub_rates = np.where(on[:, :, None], sub_rates, 0.0)
        rate_mbps = sub_rates.mean(-1).sum(-1) / 1e6
        self.served_bits += sub_rates.sum(-1) * self.cfg.channel.subslot_s
        self.utility += util
        reward = self.reward_fn(SlotOutcome(rate_mbps=rate_mbps, utility=util, l_det_before=l_prev,
                                            l_det_after=self.l_det, object_flips=self._object_flips,
                                            teacher_gain=self._teacher_gain()))
        self.actions[e, t] = a
        self.rates_mbps[:, t] = rate_mbps
        self.t += 1
        done = self.t >= self.slots
        return self._observation_if_kept(), reward.astype(np.float32), done, self.info()

    def _deliver_links(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K > 1: the cells ranked [lo[e, j], hi[e, j]) of every collaborator j arrive in episode e in one slot. A
        cell two collaborators deliver in the same slot gets both (its received set is regenerated once, and counts
        once in the utility, the flips and Delta L_det). Returns (utility (E,), Delta L_det (E,))."""
        k = int((hi - lo).max()) if self.e else 0
        if k == 0:
            return np.zeros(self.e), np.zeros(self.e)
        n, c = self.n, self.c
        e_all = np.arange(self.e)
        pos = lo[:, :, None] + np.arange(k)[None, None, :]  # (E, N, K) ranks
        valid = (pos < hi[:, :, None]).reshape(self.e, n * k)
        cells = np.take_along_axis(self.order, np.minimum(pos, c - 1), 2).reshape(self.e, n * k)
        link = np.broadcast_to(np.arange(n)[None, :, None], (self.e, n, k)).reshape(self.e, n * k)
        ep = np.broadcast_to(e_all[:, None], cells.shape)
        tau_old = self.tau_e[ep, cells]
        l_old = self.l_map[ep, cells]
        before = self.mask[ep, cells]
        for j in range(n):  # a collaborator's cells are distinct, so one plain assignment per collaborator
            vj = valid[:, j * k:(j + 1) * k]
            ev, cv = ep[:, j * k:(j + 1) * k][vj], cells[:, j * k:(j + 1) * k][vj]
            self.mask[ev, cv] |= self._bits[j]
            if self.teacher:
                self._teacher.arrive(ev, cv, self.mask)
        # one entry per distinct arrived cell: the one of the lowest collaborator among those that delivered it
        new = self.mask[ep, cells] & ~before
        first = valid & ((new & -new) == self._bits[link])
        tau_new, l_new = self.cell_outputs(ep, cells)
        tau_new = np.where(first, tau_new, tau_old)
        l_new = np.where(first, l_new, l_old)
        self.tau_e[ep[first], cells[first]] = tau_new[first]
        self.l_map[ep[first], cells[first]] = l_new[first]
        util = label_free_utility(tau_new, tau_old, self.zeta, self.cfg.rewards.xi, first)
        dl = (l_new.astype(np.float64) - l_old).sum(-1)
        if self._objects is not None:
            self._object_flips = object_flips(tau_new, tau_old, self.zeta, first & self._objects[ep, cells])
        if self.observed:
            self._update_state_statistics(cells, first, tau_old, tau_new, lo)
        return util, dl

    def _deliver(self, a: np.ndarray, lo: np.ndarray, hi: np.ndarray, sent_before: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Cells ranked [lo, hi) of collaborator a[e] arrive in episode e (:meth:`receive_cells`, eq. (conf_p));
        then the slot's utility, Delta L_det and object-cell flips at those cells, and the eq. (state) statistics
        (:meth:`_update_state_statistics`). Returns (utility (E,), Delta L_det (E,))."""
        k = int((hi - lo).max()) if self.e else 0
        if k == 0:
            return np.zeros(self.e), np.zeros(self.e)
        cells, valid, tau_old, tau_new, l_old, l_new = self.receive_cells(a, lo, hi, k)
        ep = np.broadcast_to(np.arange(self.e)[:, None], cells.shape)
        util = label_free_utility(tau_new, tau_old, self.zeta, self.cfg.rewards.xi, valid)
        dl = (l_new.astype(np.float64) - l_old).sum(-1)
        if self._objects is not None:
            self._object_flips = object_flips(tau_new, tau_old, self.zeta, valid & self._objects[ep, cells])
        if self.observed:
            self._update_state_statistics(cells, valid, tau_old, tau_new, sent_before)
        return util, dl

    def receive_cells(self, a: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
        """eq. (conf_p): the cells ranked [lo, hi) of collaborator a[e]'s order arrive in episode e, so
        tau_j^t = tau_j^{t-1} (1 - M_j^{t-1}) there (they leave j's unsent set, which ``sent`` already counts) and
        the ego's tau_e^t and per-cell L_det are regenerated at those cells from their new received subsets.
        ``k`` = max(hi - lo). Returns (cells (E, K), valid (E, K), tau_e before, after, L_det before, after)."""
        e_all = np.arange(self.e)
        pos = lo[:, None] + np.arange(k)[None, :]  # (E, K) ranks
        valid = pos < hi[:, None]
        cells = self.order[e_all[:, None], a[:, None], np.minimum(pos, self.c - 1)]  # (E, K)
        ep = np.broadcast_to(e_all[:, None], cells.shape)
        tau_old = self.tau_e[ep, cells]
        l_old = self.l_map[ep, cells]
        ev, cv = ep[valid], cells[valid]
        self.mask[ev, cv] |= self._bits[a][ev]
        if self.teacher:
            self._teacher.arrive(ev, cv, self.mask)
        tau_new, l_new = self.cell_outputs(ep, cells)
        tau_new = np.where(valid, tau_new, tau_old)
        l_new = np.where(valid, l_new, l_old)
        self.tau_e[ev, cv] = tau_new[valid]
        self.l_map[ev, cv] = l_new[valid]
        return cells, valid, tau_old, tau_new, l_old, l_new

    def _update_state_statistics(self, cells: np.ndarray, valid: np.ndarray, tau_old: np.ndarray,
                                 tau_new: np.ndarray, sent_before: np.ndarray) -> None:
        """sum and max of R_j^t^2 = tau_j^4 (1 - tau_e)^2 over j's unsent cells (eq. (state)), updated at the cells
        that arrived only: their old terms out, their new ones in; the max exact (rescanned only where the current
        argmax cell changed)."""
        k = cells.shape[1]
        # R_j^t^2 = tau_j^4 (1 - tau_e)^2 on j's unsent cells, at the arrived cells, before and after
        c3 = np.broadcast_to(cells[:, None, :], (self.e, self.n, k))
        t4 = np.take_along_axis(self._tau_j4, c3, axis=2)
        rk = np.take_along_axis(self.rank, c3, axis=2)
        v3 = valid[:, None, :]
        v_old = np.where(v3 & (rk >= sent_before[:, :, None]), t4 * ((1.0 - tau_old) ** 2)[:, None, :], 0.0)
        v_new = np.where(v3 & (rk >= self.sent[:, :, None]), t4 * ((1.0 - tau_new) ** 2)[:, None, :], 0.0)
        self._r2_sum += (v_new.astype(np.float64) - v_old).sum(-1)
        np.maximum(self._r2_sum, 0.0, out=self._r2_sum)
        # the max: exact; recomputed in full only where the current argmax cell changed
        hit = ((c3 == self._r2_argmax[:, :, None]) & v3).any(-1)
        grow = v_new.max(-1)
        better = ~hit & (grow > self._r2_max)
        if better.any():
            self._r2_max = np.where(better, grow, self._r2_max)
            self._r2_argmax = np.where(better, np.take_along_axis(c3, v_new.argmax(-1)[..., None], 2)[..., 0],
                                       self._r2_argmax)
        if hit.any():
            he, hj = np.nonzero(hit)
            self._rescan_max(he, hj, self.RESCAN_BLOCK if self.subchannels == 1 else self.RESCAN_BLOCK_SUBCHANNELS)

    RESCAN_BLOCK = 64  # cells of a collaborator's order scanned per pass by :meth:`_rescan_max`
    # with K > 1 subchannels every scheduled link sends fewer cells, and its next maximum lies nearer: a shorter first
    # pass (the result is the same whatever the blocks)
    RESCAN_BLOCK_SUBCHANNELS = 16

    def _rescan_max(self, he: np.ndarray, hj: np.ndarray, block: int | None = None) -> None:
        """Exact max of R_j^t^2 over j's unsent cells for the (episode, collaborator) pairs given: scan the unsent
        suffix of j's order a block at a time, stopping once the suffix bound tau^4 cannot beat the best found. The
        block doubles with every pass (the few pairs left after the first passes are scanned in few, longer passes);
        the first cell of the maximum in order wins, whatever the blocks."""
        block = block or self.RESCAN_BLOCK
        start = self.sent[he, hj]
        best = np.full(len(he), -1.0, np.float32)
        arg = np.zeros(len(he), np.int64)
        todo = np.arange(len(he))
        pos = start.copy()
        while len(todo):
            e_, j_ = he[todo], hj[todo]
            k = pos[todo][:, None] + np.arange(block)[None, :]
            ok = k < self.c
            kc = np.minimum(k, self.c - 1)
            cells = self.order[e_[:, None], j_[:, None], kc]
            val = np.where(ok, self._tau_j4[e_[:, None], j_[:, None], cells]
                           * (1.0 - self.tau_e[e_[:, None], cells]) ** 2, np.float32(-1.0))
            i = val.argmax(-1)
            v = val[np.arange(len(todo)), i]
            better = v > best[todo]
            best[todo] = np.where(better, v, best[todo])
            arg[todo] = np.where(better, cells[np.arange(len(todo)), i], arg[todo])
            pos[todo] += block
            block *= 2
            nxt = pos[todo]
            more = nxt < self.c
            bound = np.where(more, self._t4_suffix_max[e_, j_, np.minimum(nxt, self.c - 1)], -1.0)
            todo = todo[more & (bound > best[todo])]
        empty = start >= self.c  # nothing left to send: the max over no cells is 0
        self._r2_max[he, hj] = np.where(empty, 0.0, np.maximum(best, 0.0))
        self._r2_argmax[he, hj] = np.where(empty, 0, arg)

    # ----------------------------------------------------------------------------------------------------------------
    def objects_detected(self) -> np.ndarray:
        """Labelled object cells whose ego confidence tau_e^t is at or above the detection threshold, per episode
        (NaN without object cells): the count the "objects" label term rewards changes of."""
        if self._objects is None:
            return np.full(self.e, np.nan)
        return ((self.tau_e >= self.zeta) & self._objects).sum(-1).astype(np.float64)

    def final_l_cls(self) -> np.ndarray:
        return self._gather(self.data.l_cls).sum(-1)


def remaining_confidence(tau0: np.ndarray, rank: np.ndarray, sent: np.ndarray) -> np.ndarray:
    """eq. (conf_p) after t slots: tau_j^t = tau_j^0 on the cells j has not sent yet, 0 on those it has (its first
    ``sent[e, j]`` cells in transmission order). ``tau0``, ``rank``: (E, N, C); ``sent``: (E, N)."""
    return tau0 * (rank >= sent[:, :, None])


def clip_observation(obs: np.ndarray) -> np.ndarray:
    """The one observation every path sees (batched env, Gymnasium adapters, evaluation, SB3): float32 in
    [-OBS_BOUND, OBS_BOUND]."""
    return np.clip(obs, -OBS_BOUND, OBS_BOUND).astype(np.float32)


def reads_teacher_tables(cfg: EnvConfig) -> bool:
    """Whether an environment of ``cfg`` rewards with the label-free reference's proxy (the label-free reward's
    "teacher" term): its data must hold the teacher tables (``load_scheduling_data(..., teacher=True)``)."""
    return "free_term" in REWARD_KINDS[cfg.reward].weights and "teacher" in str(cfg.rewards.free_term).split("+")


def validate_interval(channel: ChannelConfig, interval_ms: float) -> None:
    """The sensor interval must be a positive whole number of scheduling slots, at most ``MAX_INTERVAL_MS`` (checked
    before anything is allocated for it)."""
    import math

    slot = channel.slot_ms
    if isinstance(interval_ms, bool) or not isinstance(interval_ms, (int, float)) or not math.isfinite(interval_ms):
        raise SchedcpError(f"--interval {interval_ms!r}: expected a duration, e.g. 200ms")
    if interval_ms > MAX_INTERVAL_MS:
        raise SchedcpError(f"--interval {interval_ms:g}ms: at most {MAX_INTERVAL_MS:g} ms "
                           f"({MAX_INTERVAL_MS / slot:g} slots of {slot:g} ms)")
    slots = interval_ms / slot
    if interval_ms <= 0 or round(slots) < 1 or abs(slots - round(slots)) > 1e-9:  # 1e-10 ms is 0 slots, not 1
        raise SchedcpError(f"--interval {interval_ms:g}ms is not a positive multiple of the {slot:g} ms slot")
