"""The oracle: a label-aware reference schedule per frame, an upper reference no deployable scheduler can reach.

It knows what no scheduler at the ego knows: the labels and the whole interval's channel in advance. For each test
frame and channel draw it searches the schedules a_1..a_T (one collaborator per slot) for the one that maximises a
per-frame proxy of AP computed from the labels on the exact subset tables:

    proxy(mask) = sum over labelled object cells of 1[tau_e >= zeta] (1[IoU >= 0.5] + 1[IoU >= 0.7]) / 2
                  - fp_weight * sum over other cells of 1[tau_e >= zeta]
                  + tie_weight * (sum_object tau_e - sum_other tau_e)

(object cells: the cells holding a positive anchor of a labelled vehicle; tau_e: the fused confidence at the
cell's received subset; IoU: of the box the cell's best positive anchor predicts at that subset with its vehicle;
zeta: the detector's score threshold). The counts follow what AP pools: vehicles found with a box good enough for
each IoU threshold, and false detections; the small continuous term breaks the many ties between schedules that flip
the same cells. ``proxy = "objects"`` drops the IoU factor.
``docs/scheduling.md`` gives the proxy's agreement with AP, measured on the training frames.

Search: the final received set depends on the schedule only through how many cells each collaborator delivered,
and a slot adds a few cells, so the search keeps per candidate the received-subset mask and updates the proxy on the
arriving cells only. Where N^T schedules are at most ``exact_limit`` (a 20 ms interval: 4 slots, 256 schedules) every
schedule is kept: the result is the exact optimum of the proxy. Otherwise a beam of ``beam_width`` candidates per
frame (distinct delivered-cell counts) survives each slot. The schedules of the heuristics evaluated beside it are
candidates too, so the oracle is never below any of them on its proxy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import SchedcpError

PROXIES = ("localised", "objects")


@dataclass
class OracleConfig:
    beam_width: int = 32  # candidates kept per frame after each slot
    exact_limit: int = 4096  # enumerate every schedule when N^T is at most this
    proxy: str = "localised"  # "localised": object cells count when detected with a box of IoU >= 0.5 / 0.7;
    #                          "objects": object cells count when detected at all
    fp_weight: float = 1.0  # weight of a detected cell that holds no labelled object
    tie_weight: float = 1e-3  # weight of the continuous confidence term (breaks ties between equal counts)


def validate_oracle(cfg: OracleConfig) -> None:
    if cfg.proxy not in PROXIES:
        raise SchedcpError(f"oracle proxy '{cfg.proxy}': expected one of {', '.join(PROXIES)}")
    if int(cfg.beam_width) < 1:
        raise SchedcpError(f"oracle beam width {cfg.beam_width}: must be at least 1")
    if int(cfg.exact_limit) < 0:
        raise SchedcpError(f"oracle exact limit {cfg.exact_limit}: must be 0 or more")
    for name in ("fp_weight", "tie_weight"):
        v = float(getattr(cfg, name))
        if not np.isfinite(v) or v < 0:
            raise SchedcpError(f"oracle {name} {v}: must be a finite number >= 0")


def cell_proxy_table(tau_e: np.ndarray, objects: np.ndarray, zeta: float, cfg: OracleConfig,
                     box_iou: np.ndarray | None = None) -> np.ndarray:
    """Per frame, received subset and cell, the cell's term of the proxy: (F, S, C) float64 from tau_e (F, S, C),
    the object cells (F, C) and, for the "localised" proxy, the IoU of each cell's best positive box (F, S, C)
    (:func:`schedcp_cli.scheduling_data.box_quality_tables`): a detected object cell counts 1/2 for a box of IoU >=
    0.5 and 1/2 more for IoU >= 0.7, as AP@0.5 and AP@0.7 would."""
    obj = np.asarray(objects, bool)[:, None, :]
    hit = (tau_e >= zeta).astype(np.float64)
    if cfg.proxy == "localised":
        if box_iou is None:
            raise SchedcpError("the localised oracle proxy needs the box IoU tables")
        gain = hit * 0.5 * ((box_iou >= 0.5).astype(np.float64) + (box_iou >= 0.7))
    else:
        gain = hit
    count = np.where(obj, gain, -cfg.fp_weight * hit)
    cont = np.where(obj, tau_e, -tau_e).astype(np.float64)
    return count + cfg.tie_weight * cont


def proxy_of_masks(values: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """The proxy of final received-subset masks (E, C) of frames (E,) (``values``: (E, S, C) rows of those
    frames): (E,)."""
    e, c = masks.shape
    return np.take_along_axis(values, masks.astype(np.int64)[:, None, :], axis=1)[:, 0, :].sum(-1)


def schedule_search(values: np.ndarray, order: np.ndarray, grids: np.ndarray, present: np.ndarray,
                    beam_width: int, exact_limit: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The best schedule per frame under the proxy.

    ``values`` (F, S, C): :func:`cell_proxy_table` rows; ``order`` (F, N, C): each collaborator's transmission
    order; ``grids`` (F, N, T): B_j^t per slot (the paired channel); ``present`` (F, N). Returns (actions (F, T),
    proxy (F,), exact) where exact says every schedule was enumerated. The arithmetic of delivered cells is that of
    :meth:`schedcp_cli.env.SchedulingEnv.step`, so replaying the actions gives the same final masks."""
    f, n, c = order.shape
    t_slots = grids.shape[-1]
    exact = n ** t_slots <= exact_limit
    width = n ** t_slots if exact else int(beam_width)
    chunk = max(1, int(4e7 // max(width * n * c, 1)))  # frames per pass: bounds the candidates' masks in memory
    acts = np.zeros((f, t_slots), np.int64)
    best = np.zeros(f)
    for lo in range(0, f, chunk):
        sl = slice(lo, lo + chunk)
        acts[sl], best[sl] = _search(values[sl], order[sl], grids[sl], present[sl], width, exact)
    return acts, best, exact


def _search(values: np.ndarray, order: np.ndarray, grids: np.ndarray, present: np.ndarray, width: int,
            exact: bool) -> tuple[np.ndarray, np.ndarray]:
    f, n, c = order.shape
    t_slots = grids.shape[-1]
    bits = (1 << np.arange(n)).astype(np.int64)
    fi = np.arange(f)
    none_present = ~present.any(1)
    allowed = present.copy()
    allowed[none_present, 0] = True  # a frame with nobody present keeps link 0, as the baselines do
    # the candidates: W per frame; `score` is -inf for the padding of rows with fewer real candidates
    sent = np.zeros((f, 1, n), np.int64)
    carry = np.zeros((f, 1, n))
    mask = np.zeros((f, 1, c), np.uint8 if n <= 8 else np.int64)
    score = values[:, 0, :].sum(-1)[:, None].astype(np.float64)
    actions = np.zeros((f, 1, 0), np.int64)
    for t in range(t_slots):
        w = sent.shape[1]
        # every candidate extended by every collaborator: (F, W, N), as SchedulingEnv.step computes it
        g = grids[:, None, :, t] + carry
        n_new = np.floor(g).astype(np.int64)
        new_sent = np.minimum(sent + n_new, c)
        k = int((new_sent - sent).max())
        delta = np.zeros((f, w, n))
        if k > 0:
            pos = sent[..., None] + np.arange(k)  # (F, W, N, K) ranks of the arriving cells
            ok = pos < new_sent[..., None]
            cells = np.take_along_axis(order[:, None, :, :], np.minimum(pos, c - 1), axis=3)
            old = np.take_along_axis(mask[:, :, None, :], cells, axis=3).astype(np.int64)
            new = old | bits[None, None, :, None]
            fidx = fi[:, None, None, None]
            delta = np.where(ok, values[fidx, new, cells] - values[fidx, old, cells], 0.0).sum(-1)
        cand = np.where(np.isfinite(score)[:, :, None] & allowed[:, None, :], score[:, :, None] + delta, -np.inf)
        flat = cand.reshape(f, w * n)
        # each child's delivered-cell counts and carried fractions: its parent's, with the chosen link's updated
        ar = np.arange(n)
        child_sent = np.repeat(sent[:, :, None, :], n, axis=2)
        child_sent[:, :, ar, ar] = new_sent
        child_carry = np.repeat(carry[:, :, None, :], n, axis=2)
        child_carry[:, :, ar, ar] = g - n_new
        child_sent, child_carry = child_sent.reshape(f, w * n, n), child_carry.reshape(f, w * n, n)
        if exact:
            pick = np.broadcast_to(np.arange(w * n), (f, w * n))
            pv = flat
        else:
            pick, pv = _top_distinct(flat, child_sent, c, min(width, w * n))
        parent, choice = pick // n, pick % n
        old_sent = np.take_along_axis(sent, parent[..., None], 1)
        sent = np.take_along_axis(child_sent, pick[..., None], 1)
        carry = np.take_along_axis(child_carry, pick[..., None], 1)
        mask = np.take_along_axis(mask, parent[..., None], 1)
        actions = np.concatenate([np.take_along_axis(actions, parent[..., None], 1), choice[..., None]], axis=2)
        score = np.array(pv, dtype=np.float64)
        # the arriving cells of each kept candidate join its mask (valid entries only: no clipped duplicates)
        lo = np.take_along_axis(old_sent, choice[..., None], 2)[..., 0]
        hi = np.take_along_axis(sent, choice[..., None], 2)[..., 0]
        kk = int((hi - lo).max())
        if kk > 0:
            pos = lo[..., None] + np.arange(kk)
            ok = (pos < hi[..., None]) & np.isfinite(score)[..., None]
            ff, ww, _ = np.nonzero(ok)
            jj = choice[ff, ww]
            cells = order[ff, jj, pos[ok]]
            mask[ff, ww, cells] |= bits[jj].astype(mask.dtype)
    best = np.argmax(score, axis=1)
    return actions[fi, best], score[fi, best]


def _top_distinct(flat: np.ndarray, keys: np.ndarray, cells: int, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the ``keep`` highest-scoring candidates whose delivered-cell counts (``keys`` (F, M, N)) differ (a
    duplicate count gives the same mask, hence the same score; ties: the lower index first). Returns (indices
    (F, keep), their scores with duplicates and padding at -inf)."""
    f, m = flat.shape
    n = keys.shape[-1]
    key = (keys * (cells + 1) ** np.arange(n, dtype=np.int64)).sum(-1)  # (F, M): one integer per count vector
    rows = np.broadcast_to(np.arange(f)[:, None], (f, m)).ravel()
    idx = np.broadcast_to(np.arange(m), (f, m)).ravel()
    o = np.lexsort((idx, -flat.ravel(), key.ravel(), rows))  # by row, then count vector, best first
    kr, rr = key.ravel()[o], rows[o]
    first = np.ones(len(o), bool)
    first[1:] = (kr[1:] != kr[:-1]) | (rr[1:] != rr[:-1])
    dedup = np.full(f * m, -np.inf)
    dedup[o[first]] = flat.ravel()[o[first]]
    dedup = dedup.reshape(f, m)
    pick = np.lexsort((np.broadcast_to(np.arange(m), (f, m)), -dedup), axis=1)[:, :keep]
    return pick, np.take_along_axis(dedup, pick, 1)


class FixedSchedule:
    """Replays given per-episode actions (E, T): how the oracle's schedules are run through the environment."""

    name = "oracle"

    def __init__(self, actions: np.ndarray):
        self.actions = np.asarray(actions, np.int64)

    def reset(self, env: Any) -> None:
        self.env = env

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return self.actions[:, info["t"]]


def oracle_rollout(env: Any, frames: np.ndarray, cfg: OracleConfig, candidates: list[Any] = ()) -> Any:
    """The oracle on the episodes of ``frames`` at the environment's paired channel: the search's schedule, or a
    candidate's (RolloutResults of heuristics run on the same env and frames) where that one scores higher on the
    proxy; replayed through the environment, so every metric is measured as for any scheduler. The result carries
    ``proxy`` (E,) and ``exact``."""
    from .evaluate import rollout

    validate_oracle(cfg)
    data = env.data
    if data.objects is None:
        raise SchedcpError("the oracle needs the labelled object cells of each frame",
                           hint="load the data with load_scheduling_data (features caches hold them)")
    frames = np.asarray(frames, np.int64)
    iou = None if data.box_iou is None else data.box_iou[frames]
    values = cell_proxy_table(data.tau_e[frames], data.objects[frames], env.zeta, cfg, iou)
    env.reset(frames)
    acts, score, exact = schedule_search(values, data.order[frames], env.channel.grids_per_slot,
                                         data.present[frames], cfg.beam_width, cfg.exact_limit)
    for res in candidates:
        other = proxy_of_masks(values, res.masks)
        better = other > score
        acts = np.where(better[:, None], res.actions, acts)
        score = np.where(better, other, score)
    out = rollout(env, FixedSchedule(acts), frames)
    out.proxy = proxy_of_masks(values, out.masks)
    out.exact = exact
    return out
