"""The label-aware reference (``oracle``): a schedule per frame that no deployable scheduler can compute.

It knows what no scheduler at the ego knows: the labels and the whole interval's channel in advance. For each test
frame and channel draw it searches the schedules a_1..a_T (one collaborator per slot) for the one that maximises a
per-frame proxy of AP computed from the labels on the exact subset tables. Per labelled vehicle o and received set:

    q_o = 1[tau_e(c*) >= zeta] tau_e(c*) (1[IoU(c*) >= 0.5] + 1[IoU(c*) >= 0.7]) / 2,
    c* = argmax over o's cells of tau_e

(o's cells: those holding one of its positive anchors; tau_e: the fused confidence at the cell's received subset;
IoU: of the box the cell's best positive anchor predicts there, with o's box), which is what AP@0.5 and AP@0.7 count
for o: the detection the detector keeps for it (its highest-scoring cell), whether its box is good enough, and its
score (a confident true positive ranks above more false ones in the pooled AP). Then

    proxy(mask) = sum_o q_o - fp_weight * sum over background cells of 1[tau_e >= zeta] tau_e
                  + tie_weight * (sum over vehicle cells of tau_e - sum over background cells of tau_e)

(background: cells whose anchors are all negatives) charges the false detections and breaks the ties between
schedules with the same counts. ``proxy = "localised"`` drops the score factors, ``"detected"`` the IoU factor too.
The default weights were chosen on the training frames; ``docs/scheduling.md`` gives the proxy's agreement
with AP, measured on the training frames.

Search: the final received set depends on the schedule only through how many cells each collaborator delivered,
and a slot adds a few cells, so a candidate keeps its received-subset mask and per-vehicle terms and its proxy is
updated on the arriving cells only. Where N^T schedules are at most ``exact_limit`` (a 20 ms interval: 4 slots, 256
schedules) every schedule is kept: the result is the exact optimum of the proxy. Otherwise a beam of ``beam_width``
candidates per frame (distinct delivered-cell counts) survives each slot. The schedules of every method evaluated
beside it (heuristics, agents, plug-ins) are candidates too, so it is never below any of them on its proxy; it is no
bound on AP (``schedcp eval`` lists any cell where a method's AP exceeds it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import SchedcpError
from .channel import delivered_cells
from .proxy import (  # noqa: F401  (the proxy's names, where the reference's readers find them)
    MAX_BEAM_WIDTH,
    PROXIES,
    OracleConfig,
    ProxyTables,
    RunningProxy,
    proxy_tables,
)
from .subchannels import assignment_mask

if TYPE_CHECKING:
    from .rollout import RolloutResult

def schedule_search(tables: ProxyTables, order: np.ndarray, rank: np.ndarray, grids: np.ndarray,
                    present: np.ndarray, beam_width: int, exact_limit: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The best schedule per frame under the proxy.

    ``order`` / ``rank`` (F, N, C): each collaborator's transmission order and each cell's position in it; ``grids``
    (F, N, T): B_j^t per slot (the paired channel); ``present`` (F, N). Returns (actions (F, T), proxy (F,), exact)
    where exact says every schedule was enumerated. The delivered-cell arithmetic is that of
    :meth:`schedcp_cli.scheduling.env.SchedulingEnv.step`, so replaying the actions gives the same final masks."""
    f, n, c = order.shape
    t_slots = grids.shape[-1]
    exact = n ** t_slots <= exact_limit
    width = n ** t_slots if exact else int(beam_width)
    chunk = max(1, int(2e7 // max(width * n * c, 1)))  # frames per pass: bounds the candidates' masks in memory
    acts = np.zeros((f, t_slots), np.int64)
    best = np.zeros(f)
    for lo in range(0, f, chunk):
        sl = slice(lo, lo + chunk)
        acts[sl], best[sl] = _search(tables.rows(sl), order[sl], rank[sl], grids[sl], present[sl], width, exact)
    return acts, best, exact


def _search(tb: ProxyTables, order: np.ndarray, rank: np.ndarray, grids: np.ndarray, present: np.ndarray,
            width: int, exact: bool) -> tuple[np.ndarray, np.ndarray]:
    f, n, c = order.shape
    t_slots = grids.shape[-1]
    bits = (1 << np.arange(n)).astype(np.int64)
    fi = np.arange(f)
    allowed = present.copy()
    allowed[~present.any(1), 0] = True  # a frame with nobody present keeps link 0, as the baselines do
    o_max = tb.vehicle_cells.shape[1]
    vsafe, vvalid, veh_of, vrank = tb.vehicle_index(rank)
    # the candidates: W per frame; `score` is -inf for the padding of rows with fewer real candidates
    sent, carry, mask = _first_candidate(f, n, c)
    terms = tb.vehicle_terms(mask)  # (F, 1, O)
    score = (tb.cell_values[:, 0, :].sum(-1) + terms.sum(-1)[:, 0])[:, None]
    actions = np.zeros((f, 1, 0), np.int64)
    ar = np.arange(n)
    for t in range(t_slots):
        w = sent.shape[1]
        # every candidate extended by every collaborator, (F, W, N), as SchedulingEnv.step computes it
        new_sent, new_carry = delivered_cells(grids[:, None, :, t], carry, sent, c)
        k = int((new_sent - sent).max())
        delta = np.zeros(f * w * n)
        upd_cand = upd_veh = upd_q = np.zeros(0, np.int64)
        if k > 0:
            delta, upd_cand, upd_veh, upd_q = _arrival_deltas(tb, order, bits, veh_of, vsafe, vvalid, vrank, mask,
                                                              terms, sent, new_sent, k, o_max)
        cand = np.where(np.isfinite(score)[:, :, None] & allowed[:, None, :],
                        score[:, :, None] + delta.reshape(f, w, n), -np.inf)
        flat = cand.reshape(f, w * n)
        # each child's delivered-cell counts and carried fractions: its parent's, with the chosen link's updated
        child_sent = np.repeat(sent[:, :, None, :], n, axis=2)
        child_sent[:, :, ar, ar] = new_sent
        child_carry = np.repeat(carry[:, :, None, :], n, axis=2)
        child_carry[:, :, ar, ar] = new_carry
        child_sent, child_carry = child_sent.reshape(f, w * n, n), child_carry.reshape(f, w * n, n)
        if exact:
            pick = np.broadcast_to(np.arange(w * n), (f, w * n))
            pv = flat
        else:
            pick, pv = _top_distinct(flat, child_sent, c, min(width, w * n))
        w2 = pick.shape[1]
        parent, choice = pick // n, pick % n
        old_sent = np.take_along_axis(sent, parent[..., None], 1)
        sent = np.take_along_axis(child_sent, pick[..., None], 1)
        carry = np.take_along_axis(child_carry, pick[..., None], 1)
        rows = (fi[:, None] * w + parent).ravel()
        mask = np.take(mask.reshape(f * w, c), rows, axis=0).reshape(f, w2, c)
        terms = np.take(terms.reshape(f * w, -1), rows, axis=0).reshape(f, w2, -1)
        actions = np.concatenate([np.take_along_axis(actions, parent[..., None], 1), choice[..., None]], axis=2)
        score = np.array(pv, dtype=np.float64)
        alive = np.isfinite(score)
        # the kept children's vehicle terms and masks at their arriving cells
        _update_children(terms, mask, pick, choice, alive, old_sent, sent, order, bits, w, upd_cand, upd_veh, upd_q)
    best = np.argmax(score, axis=1)
    return actions[fi, best], score[fi, best]


def assignment_search(tables: ProxyTables, order: np.ndarray, rank: np.ndarray, share_grids: np.ndarray,
                      present: np.ndarray, assignments: np.ndarray, beam_width: int, exact_limit: int
                      ) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`schedule_search` with K > 1 subchannels per slot: the best sequence of assignments per frame.

    ``share_grids`` (F, N, T, K): B_j^t(m) with m = 1..K subchannels (the paired channel); ``assignments`` (A, N):
    each assignment's subchannel counts (scheduling/subchannels.py). A child of a candidate is the candidate with
    one assignment more: every collaborator with m_j > 0 subchannels delivers its next cells (as
    :meth:`~schedcp_cli.scheduling.env.SchedulingEnv.step` computes them). The children are ranked by the sum of
    the proxy changes each scheduled link would make alone (:func:`_arrival_deltas` at each share; cells two links
    deliver in one slot and a vehicle seen by two are counted twice in this ranking only), the best ``beam_width``
    distinct ones kept, and the kept ones scored exactly on their received sets. Where A^T schedules are at most
    ``exact_limit`` every one is kept and scored (the exact optimum of the proxy). Returns (actions (F, T) assignment
    indices, proxy (F,), exact)."""
    f, n, c = order.shape
    t_slots, k = share_grids.shape[2], share_grids.shape[3]
    a_count = len(assignments)
    exact = a_count ** t_slots <= exact_limit
    width = a_count ** t_slots if exact else int(beam_width)
    chunk = max(1, int(2e7 // max(width * a_count * n, width * c, 1)))  # frames per pass: bounds the children
    acts = np.zeros((f, t_slots), np.int64)
    best = np.zeros(f)
    for lo in range(0, f, chunk):
        sl = slice(lo, lo + chunk)
        acts[sl], best[sl] = _assignment_search(tables.rows(sl), order[sl], rank[sl], share_grids[sl], present[sl],
                                                assignments, width, exact, k)
    return acts, best, exact


def _assignment_search(tb: ProxyTables, order: np.ndarray, rank: np.ndarray, share_grids: np.ndarray,
                       present: np.ndarray, assignments: np.ndarray, width: int, exact: bool, k: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    f, n, c = order.shape
    t_slots = share_grids.shape[2]
    a_count = len(assignments)
    bits = (1 << np.arange(n)).astype(np.int64)
    fi = np.arange(f)
    open_ = assignment_mask(present, k)  # (F, A)
    open_[~open_.any(1), 0] = True  # a frame with nobody present keeps assignment 0, as the baselines do
    o_max = tb.vehicle_cells.shape[1]
    vsafe, vvalid, veh_of, vrank = tb.vehicle_index(rank)
    sent, carry, mask = _first_candidate(f, n, c)
    mdt = mask.dtype.type
    score = _masks_value(tb, mask)
    actions = np.zeros((f, 1, 0), np.int64)
    jj = np.arange(n)
    for t in range(t_slots):
        w = sent.shape[1]
        terms = tb.vehicle_terms(mask)  # (F, W, O) at the candidates' received sets
        # per share m: every link's delivery alone and the proxy change it makes, (F, W, N) each
        shares_sent, shares_carry, deltas = [], [], [np.zeros((f, w, n))]
        for m in range(k):
            ns, nc = delivered_cells(share_grids[:, None, :, t, m], carry, sent, c)
            shares_sent.append(ns)
            shares_carry.append(nc)
            kk = int((ns - sent).max())
            d = np.zeros(f * w * n)
            if kk > 0:
                d = _arrival_deltas(tb, order, bits, veh_of, vsafe, vvalid, vrank, mask, terms, sent, ns, kk,
                                    o_max)[0]
            deltas.append(d.reshape(f, w, n))
        dm = np.stack(deltas, -1)  # (F, W, N, K + 1): the change with 0..K subchannels
        approx = score[:, :, None] + dm[:, :, jj[None, :], assignments].sum(-1)  # (F, W, A)
        approx = np.where(np.isfinite(score)[:, :, None] & open_[:, None, :], approx, -np.inf)
        all_sent = np.stack([sent, *shares_sent], -1)  # (F, W, N, K + 1)
        all_carry = np.stack([carry, *shares_carry], -1)
        child_sent = all_sent[:, :, jj[None, :], assignments]  # (F, W, A, N)
        flat = approx.reshape(f, w * a_count)
        if exact:
            pick = np.broadcast_to(np.arange(w * a_count), (f, w * a_count))
            pv = flat
        else:
            pick, pv = _top_distinct(flat, child_sent.reshape(f, w * a_count, n), c, min(width, w * a_count))
        parent, choice = pick // a_count, pick % a_count
        rows = (fi[:, None] * w + parent).ravel()
        w2 = pick.shape[1]
        old_sent = np.take_along_axis(sent, parent[..., None], 1)
        counts = assignments[choice]  # (F, W2, N)
        sent = np.take_along_axis(child_sent.reshape(f, w * a_count, n), pick[..., None], 1)
        carry = np.take_along_axis(all_carry[:, :, jj[None, :], assignments].reshape(f, w * a_count, n),
                                   pick[..., None], 1)
        mask = np.take(mask.reshape(f * w, c), rows, axis=0).reshape(f, w2, c)
        alive = np.isfinite(np.asarray(pv, np.float64))
        for j in range(n):  # the arriving cells of each scheduled link into the kept children's received sets
            lo_j, hi_j = old_sent[..., j], np.where(counts[..., j] > 0, sent[..., j], old_sent[..., j])
            kk = int((hi_j - lo_j).max()) if hi_j.size else 0
            if kk > 0:
                pos = lo_j[..., None] + np.arange(kk)
                ok = (pos < hi_j[..., None]) & alive[..., None]
                af, aw, _ = np.nonzero(ok)
                mask[af, aw, order[af, j, pos[ok]]] |= mdt(bits[j])
        actions = np.concatenate([np.take_along_axis(actions, parent[..., None], 1), choice[..., None]], axis=2)
        score = np.where(alive, _masks_value(tb, mask), -np.inf)  # the kept children's exact proxy
    top = np.argmax(score, axis=1)
    return actions[fi, top], score[fi, top]


def _first_candidate(f: int, n: int, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The searches' start, one candidate per frame with nothing sent: (sent (F, 1, N), carry (F, 1, N), received
    sets (F, 1, C), uint8 for up to 8 collaborators)."""
    return (np.zeros((f, 1, n), np.int64), np.zeros((f, 1, n)),
            np.zeros((f, 1, c), np.uint8 if n <= 8 else np.int64))


def _masks_value(tb: ProxyTables, masks: np.ndarray) -> np.ndarray:
    """:meth:`ProxyTables.value` of W candidates' received sets (F, W, C) per frame: (F, W)."""
    m = masks.astype(np.int64)
    cells = np.take_along_axis(tb.cell_values, m, axis=1).sum(-1)
    return cells + tb.vehicle_terms(m).sum(-1)


def _arrival_deltas(tb: ProxyTables, order: np.ndarray, bits: np.ndarray, veh_of: np.ndarray, vsafe: np.ndarray,
                    vvalid: np.ndarray, vrank: np.ndarray, mask: np.ndarray, terms: np.ndarray, sent: np.ndarray,
                    new_sent: np.ndarray, k: int, o_max: int) -> tuple[np.ndarray, ...]:
    """Every candidate extended by every collaborator, (F, W, N) flattened: the change of the proxy from the cells
    that arrive (their cell values, and the vehicle terms recomputed at the new received sets, once per candidate
    and vehicle). Returns (delta (F W N,), and the vehicle terms to write into the kept children: candidate,
    vehicle, value)."""
    f, w, n = sent.shape
    delta = np.zeros(f * w * n)
    # the arriving cells, as a flat list of (frame, candidate, link, cell) entries
    pos = sent[..., None] + np.arange(k)
    ef, ew, ej, ek = np.nonzero(pos < new_sent[..., None])
    ecell = order[ef, ej, pos[ef, ew, ej, ek]]
    ecand = (ef * w + ew) * n + ej
    old = mask[ef, ew, ecell].astype(np.int64)
    dv = tb.cell_values[ef, old | bits[ej], ecell] - tb.cell_values[ef, old, ecell]
    delta += np.bincount(ecand, weights=dv, minlength=f * w * n)
    # the vehicles they belong to, once per candidate, recomputed at the new received sets
    ev = veh_of[ef, ecell]
    keep = ev >= 0
    key = ecand[keep] * o_max + ev[keep]
    _, first = np.unique(key, return_index=True)
    sel = np.flatnonzero(keep)[first]
    lf, lw, lj, lv, lc = ef[sel], ew[sel], ej[sel], ev[sel], ecand[sel]
    cells_v = vsafe[lf, lv]  # (L, M)
    sub = mask[lf[:, None], lw[:, None], cells_v].astype(np.int64)
    r_j = vrank[lf, lj, lv]  # (L, M)
    arrived = (r_j >= sent[lf, lw, lj][:, None]) & (r_j < new_sent[lf, lw, lj][:, None])
    sub = sub | np.where(arrived, bits[lj][:, None], 0)
    tau = np.where(vvalid[lf, lv], tb.tau[lf[:, None], sub, cells_v], -np.inf)
    best = np.argmax(tau, axis=1)
    tb_ = tau[np.arange(len(lf)), best]
    iou = tb.iou[lf, sub[np.arange(len(lf)), best], cells_v[np.arange(len(lf)), best]]
    q = (tb_ >= tb.zeta) * tb.score_factor(tb_) * 0.5 * ((iou >= 0.5).astype(np.float64) + (iou >= 0.7))
    delta += np.bincount(lc, weights=q - terms[lf, lw, lv], minlength=f * w * n)
    upd_cand, upd_veh, upd_q = lc, lv, q
    return delta, upd_cand, upd_veh, upd_q


def _update_children(terms: np.ndarray, mask: np.ndarray, pick: np.ndarray, choice: np.ndarray, alive: np.ndarray,
                     old_sent: np.ndarray, sent: np.ndarray, order: np.ndarray, bits: np.ndarray, w: int,
                     upd_cand: np.ndarray, upd_veh: np.ndarray, upd_q: np.ndarray) -> None:
    """In place, for the kept (alive) children: the vehicle terms recomputed for them (:func:`_arrival_deltas`) and
    their masks at the cells that arrived from the chosen link."""
    f, w2, _ = mask.shape
    n = sent.shape[-1]
    fi = np.arange(f)
    child_of = np.full(f * w * n, -1, np.int64)
    child_of[(fi[:, None] * (w * n) + pick).ravel()] = np.arange(f * w2)
    if len(upd_cand):
        ch = child_of[upd_cand]
        ok = ch >= 0
        ch = ch[ok]
        ok2 = alive.ravel()[ch]
        ch = ch[ok2]
        terms.reshape(f * w2, -1)[ch, upd_veh[ok][ok2]] = upd_q[ok][ok2]
    lo = np.take_along_axis(old_sent, choice[..., None], 2)[..., 0]
    hi = np.take_along_axis(sent, choice[..., None], 2)[..., 0]
    kk = int((hi - lo).max())
    if kk > 0:
        pos = lo[..., None] + np.arange(kk)
        ok = (pos < hi[..., None]) & alive[..., None]
        af, aw, _ = np.nonzero(ok)
        jj = choice[af, aw]
        mask[af, aw, order[af, jj, pos[ok]]] |= bits[jj].astype(mask.dtype)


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


def oracle_tables(env: Any, frames: np.ndarray, cfg: OracleConfig,
                  vehicles: tuple[np.ndarray, np.ndarray] | None = None) -> ProxyTables:
    """The proxy's tables for the episodes of ``frames`` from the environment's data (labelled vehicles per cell
    and, for the localised proxy, the box IoU tables), or from ``vehicles`` (the vehicle of each cell, the box IoU
    tables; e.g. :func:`~schedcp_cli.scheduling.data.teacher_box_tables`, the label-free reference's) of the data's
    frames."""
    data = env.data
    vehicle_of_cell, box_iou = (data.vehicle_of_cell, data.box_iou) if vehicles is None else vehicles
    if vehicle_of_cell is None:
        raise SchedcpError("the oracle needs the labelled vehicle of each cell",
                           hint="load the data with load_scheduling_data and vehicle_box_tables")
    iou = None if box_iou is None else box_iou[frames]
    return proxy_tables(data.tau_e[frames], vehicle_of_cell[frames], env.zeta, cfg, iou)


def oracle_rollout(env: Any, frames: np.ndarray, cfg: OracleConfig, candidates: Sequence[RolloutResult] = (),
                   vehicles: tuple[np.ndarray, np.ndarray] | None = None) -> Any:
    """The oracle on the episodes of ``frames`` at the environment's paired channel: the search's schedule, or a
    candidate's (RolloutResults of heuristics run on the same env and frames) where that one scores higher on the
    proxy; replayed through the environment, so every metric is measured as for any scheduler. The result carries
    ``proxy`` (E,) and ``exact``. ``vehicles``: the proxy's vehicles in place of the labelled ones
    (:func:`oracle_tables`; the label-free reference passes full collaboration's detections)."""
    from .rollout import rollout

    frames = np.asarray(frames, np.int64)
    tables = oracle_tables(env, frames, cfg, vehicles)
    env.reset(frames)
    data = env.data
    if getattr(env, "subchannels", 1) > 1:
        acts, score, exact = assignment_search(tables, data.order[frames], env.rank, env.channel.share_grids,
                                               data.present[frames], env.assignments, cfg.beam_width,
                                               cfg.exact_limit)
        # a schedule of one link per slot is a schedule at K (all K subchannels to that link is the paper's slot of
        # it), so the one-link search's schedule is a candidate too: the reference at K is never below it
        whole = env.action_of(env.subchannels * np.eye(env.n, dtype=np.int64))  # (N,) all K to link j
        single, single_score, _ = schedule_search(tables, data.order[frames], env.rank,
                                                  env.channel.share_grids[..., -1], data.present[frames],
                                                  cfg.beam_width, cfg.exact_limit)
        better = single_score > score
        acts = np.where(better[:, None], whole[single], acts)
        score = np.where(better, single_score, score)
    else:
        acts, score, exact = schedule_search(tables, data.order[frames], env.rank, env.channel.grids_per_slot,
                                             data.present[frames], cfg.beam_width, cfg.exact_limit)
    for res in candidates:
        other = tables.value(res.masks)
        better = other > score
        acts = np.where(better[:, None], res.actions, acts)
        score = np.where(better, other, score)
    out: Any = rollout(env, FixedSchedule(acts), frames)  # a RolloutResult, given two attributes of the oracle's own
    out.proxy = tables.value(out.masks)
    out.exact = exact
    return out
