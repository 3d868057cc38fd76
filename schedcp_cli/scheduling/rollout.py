"""Running a scheduler on the batched environment: one episode per frame, all at once, and the two reference bounds
(nothing received, everything received) read straight from the subset tables."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import SchedcpError
from .env import SchedulingEnv
from .rewards import label_free_utility


@dataclass
class RolloutResult:
    actions: np.ndarray  # (E, T)
    rates_mbps: np.ndarray  # (E, T)
    utility: np.ndarray  # (E,)
    masks: np.ndarray  # (E, C) final per-cell received sets
    loss_det: np.ndarray  # (E,)
    loss_cls: np.ndarray  # (E,)
    remaining: np.ndarray | None = None  # (E, T+1, N) sum R_j^t^2 per slot, when recorded
    rates_all: np.ndarray | None = None  # (E, T, N) every link's mean rate per slot (Mbps), when recorded
    csi_rates_all: np.ndarray | None = None  # (E, T, N) every link's rate at its CSI sample h^{t,0} (Mbps), when recorded


def _call(policy: Any, method: str, *args: Any) -> Any:
    """``policy.<method>(*args)``; whatever the scheduler raises, ``sys.exit`` included, as one line naming it."""
    try:
        return getattr(policy, method)(*args)
    except SchedcpError:
        raise
    except SystemExit as exc:
        raise SchedcpError(f"method '{getattr(policy, 'name', policy)}': {method}() called sys.exit({exc.code!r})",
                           hint="a scheduler returns actions; it does not end the evaluation") from None
    except Exception as exc:
        raise SchedcpError(f"method '{getattr(policy, 'name', policy)}': {method}() raised "
                           f"{type(exc).__name__}: {exc}") from None


def checked_actions(actions: Any, policy: Any, episodes: int, n: int) -> np.ndarray:
    """The actions a scheduler's ``act`` returned as (E,) int64, or a one-line error: an array of E integers in
    [0, n), n = ``env.num_actions`` (the N collaborators; with K > 1 subchannels, the assignments); integer-valued
    floats are accepted, 1.9 is refused, never truncated."""
    label = f"method '{getattr(policy, 'name', policy)}'"
    hint = f"act() must return {episodes} integers in [0, {n}), one per episode"
    try:
        a = np.asarray(actions)
    except Exception:
        raise SchedcpError(f"{label}: act() returned {type(actions).__name__}, not an array", hint=hint) from None
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise SchedcpError(f"{label}: act() returned {type(actions).__name__} of {a.dtype}, not integers", hint=hint)
    if a.shape != (episodes,):
        raise SchedcpError(f"{label}: act() returned shape {a.shape}, expected ({episodes},)", hint=hint)
    if np.issubdtype(a.dtype, np.floating):
        bad = ~np.isfinite(a) | (a != np.round(a))
        if bad.any():
            raise SchedcpError(f"{label}: act() returned the non-integer action {a[bad][0].item()!r}", hint=hint)
    if (a < 0).any() or (a >= n).any():
        raise SchedcpError(f"{label}: act() returned the action {a[(a < 0) | (a >= n)][0].item()!r}, outside [0, {n})",
                           hint=hint)
    return a.astype(np.int64)


def rollout(env: SchedulingEnv, policy: Any, frames: np.ndarray, record: bool = False) -> RolloutResult:
    """Run ``policy`` on one episode per frame (all at once) and collect what eval and the case study need. A
    scheduler whose ``reads_observation`` is False (the built-in heuristics: they read ``info`` only) gets ``obs``
    None, and the environment skips the eq. (state) statistics for it."""
    obs, info = env.reset(frames, observe=bool(getattr(policy, "reads_observation", True)))
    _call(policy, "reset", env)
    remaining: list[np.ndarray] = [env.remaining_priority_squared().sum(-1)] if record else []
    done = False
    while not done:
        a = checked_actions(_call(policy, "act", obs, info), policy, len(frames), env.num_actions)
        obs, _, done, info = env.step(a)
        if record:
            remaining.append(env.remaining_priority_squared().sum(-1))
    rates_all = env.channel.rate_bps.mean(-1).transpose(0, 2, 1) / 1e6 if record else None
    csi_all = env.channel.csi_rate_bps.transpose(0, 2, 1) / 1e6 if record else None
    return RolloutResult(env.actions.copy(), env.rates_mbps.copy(), env.utility.copy(), env.mask.copy(),
                         env.l_det.copy(), env.final_l_cls(), np.stack(remaining, 1) if record else None, rates_all,
                         csi_all)


def bound_result(env: SchedulingEnv, frames: np.ndarray, which: str) -> RolloutResult:
    """no_collab: nothing received; full_collab: every present collaborator's every cell (no channel limit)."""
    env.reset(frames)
    present = env.data.present[frames]
    if which == "full_collab":
        bits = (present * (1 << np.arange(env.n))[None]).sum(1)
        env.mask = np.broadcast_to(bits[:, None], env.mask.shape).astype(np.int64).copy()
    tau0 = env.tau_e.copy()
    env.tau_e = env._gather(env.data.tau_e)
    util = label_free_utility(env.tau_e, tau0, env.zeta, env.cfg.rewards.xi, env.mask != 0)
    e = len(frames)
    return RolloutResult(np.full((e, env.slots), -1), np.full((e, env.slots), np.nan), util, env.mask.copy(),
                         env._gather(env.data.l_det).sum(-1), env.final_l_cls())


def cells_delivered(masks: np.ndarray, n: int) -> np.ndarray:
    """Cells received per episode, over every collaborator (a cell from two collaborators counts twice): (E,)."""
    m = np.asarray(masks, np.int64)
    return np.asarray(sum(((m >> j) & 1).sum(-1) for j in range(n)))
