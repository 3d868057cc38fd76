"""The label-aware reference's per-frame proxy of AP and its tables (the formula: :mod:`schedcp_cli.scheduling.oracle`).

Below both its users: the reference search (``oracle.py``) maximises the proxy, and the environment's teacher reward
(``env.py``) reads the same tables, so neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import Field

from ..errors import SchedcpError
from ..settings import Int, NonNegative, Str, one_of, settings

PROXIES = ("localised", "scored", "detected")


MAX_BEAM_WIDTH = 4096  # the beam's tables grow as beam x N per frame: 256 times the default, far past where it helps


@settings
class OracleConfig:
    beam_width: Annotated[Int, Field(ge=1, le=MAX_BEAM_WIDTH)] = 16  # candidates kept per frame after each slot
    # enumerate every schedule when N^T is at most this
    exact_limit: Annotated[Int, Field(ge=0, le=MAX_BEAM_WIDTH)] = 4096
    # "scored": a vehicle counts its detection score x (1/2 at IoU >= 0.5, 1/2 more at >= 0.7); "localised": the same
    # without the score; "detected": 1 once its best cell fires
    proxy: Annotated[Str, one_of(PROXIES)] = "scored"
    fp_weight: NonNegative = 0.1  # weight of a detection (its score for "scored") on a background cell
    tie_weight: NonNegative = 1e-3  # weight of the continuous confidence term (breaks ties between equal counts)


@dataclass
class ProxyTables:
    """What the proxy reads, for F frames (S subsets, C cells, O vehicles of at most M cells each)."""

    cell_values: np.ndarray  # (F, S, C) float64: the per-cell terms (false detections, the tie-breaking term)
    tau: np.ndarray  # (F, S, C) float32: tau_e per subset and cell
    iou: np.ndarray  # (F, S, C) float32: the IoU of each cell's best positive box (1 for the "detected" proxy)
    vehicle_cells: np.ndarray  # (F, O, M) int: each vehicle's cells, -1 padded
    zeta: float
    scored: bool = False  # vehicles and false detections weighted by their score ("scored" proxy)

    @property
    def frames(self) -> int:
        return int(self.tau.shape[0])

    def vehicle_terms(self, masks: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """q_o of every vehicle at per-cell received subsets ``masks`` (F, ..., C) of these frames: (F, ..., O).
        ``rows`` (E,): masks (E, ..., C) of frames ``rows`` instead (what ``take(rows)`` would read, uncopied)."""
        f = self.frames if rows is None else len(rows)
        vc = self.vehicle_cells if rows is None else self.vehicle_cells[rows]
        lead = masks.shape[1:-1]
        flat = masks.reshape(f, -1, masks.shape[-1])  # (F, B, C)
        safe = np.maximum(vc, 0)
        sub = flat[np.arange(f)[:, None, None, None], np.arange(flat.shape[1])[None, :, None, None], safe[:, None]]
        return self._terms(sub.astype(np.int64), safe[:, None], vc[:, None] >= 0, rows).reshape(f, *lead, vc.shape[1])

    def _terms(self, subsets: np.ndarray, cells: np.ndarray, valid: np.ndarray, rows: np.ndarray | None = None
               ) -> np.ndarray:
        """q_o from the subsets (F, ..., O, M) at vehicle cells ``cells`` (broadcastable): (F, ..., O) (of frames
        ``rows``, if given)."""
        f = subsets.shape[0]
        fi = (np.arange(f) if rows is None else np.asarray(rows, np.int64)).reshape((f,) + (1,) * (subsets.ndim - 1))
        tau = np.where(valid, self.tau[fi, subsets, cells], -np.inf)
        best = np.argmax(tau, axis=-1)[..., None]
        t = np.take_along_axis(tau, best, -1)[..., 0]
        q = np.take_along_axis(np.broadcast_to(self.iou[fi, subsets, cells], tau.shape), best, -1)[..., 0]
        hit = t >= self.zeta
        return np.where(hit, self.score_factor(np.where(hit, t, 0.0)), 0.0) * 0.5 * (
            (q >= 0.5).astype(np.float64) + (q >= 0.7))

    def score_factor(self, tau: np.ndarray) -> np.ndarray | float:
        """1 for the counting proxies; the detection's score for "scored" (a confident true positive ranks above
        more false ones in the pooled AP)."""
        return tau if self.scored else 1.0

    def take(self, frames: np.ndarray) -> ProxyTables:
        """The tables of ``frames`` (indices, repeats allowed: one row per episode)."""
        f = np.asarray(frames, np.int64)
        return ProxyTables(self.cell_values[f], self.tau[f], self.iou[f], self.vehicle_cells[f], self.zeta,
                           self.scored)

    def rows(self, sl: slice) -> ProxyTables:
        """The tables of the frames ``sl`` (the searches run a chunk of frames at a time)."""
        return ProxyTables(self.cell_values[sl], self.tau[sl], self.iou[sl], self.vehicle_cells[sl], self.zeta,
                           self.scored)

    def vehicle_index(self, rank: np.ndarray) -> tuple[np.ndarray, ...]:
        """What the searches' arrival deltas read: (vehicle cells clipped to >= 0 (F, O, M), which are real, the vehicle
        of each cell (F, C) (-1: none), the rank of each vehicle cell in every collaborator's order (F, N, O, M))."""
        vc = self.vehicle_cells
        f, n = rank.shape[0], rank.shape[1]
        vsafe = np.maximum(vc, 0)
        vvalid = vc >= 0
        veh_of = np.full((f, rank.shape[2]), -1, np.int64)
        ff, oo, mm = np.nonzero(vvalid)
        veh_of[ff, vc[ff, oo, mm]] = oo
        vrank = rank[np.arange(f)[:, None, None, None], np.arange(n)[None, :, None, None], vsafe[:, None]]
        return vsafe, vvalid, veh_of, vrank

    def cell_terms(self, masks: np.ndarray) -> np.ndarray:
        """The per-cell terms at received-subset masks (F, C): (F, C)."""
        m = np.asarray(masks, np.int64)
        return np.take_along_axis(self.cell_values, m[:, None, :], axis=1)[:, 0, :]

    def value(self, masks: np.ndarray) -> np.ndarray:
        """The proxy of final received-subset masks (F, C), one per frame: (F,)."""
        m = np.asarray(masks, np.int64)
        return self.cell_terms(m).sum(-1) + self.vehicle_terms(m).sum(-1)

    def running(self, masks: np.ndarray, rows: np.ndarray | None = None) -> RunningProxy:
        """:meth:`value` kept up to date while cells arrive (:class:`RunningProxy`), from the masks (F, C) now; with
        ``rows`` (E,), of masks (E, C) of those frames (``take(rows).running(masks)`` without copying the tables)."""
        return RunningProxy(self, masks, rows)


class RunningProxy:
    """:meth:`ProxyTables.value` of masks that change a few cells at a time (the environment's slots): the per-cell
    terms are kept and rewritten only at the cells that arrive, then summed as :meth:`ProxyTables.value` sums them,
    so every value is the one a full recompute gives, bit for bit (the tests check it over whole episodes)."""

    def __init__(self, tables: ProxyTables, masks: np.ndarray, rows: np.ndarray | None = None) -> None:
        self.tables = tables
        f, s, c = tables.cell_values.shape
        self.rows = np.arange(f, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)
        self._flat = tables.cell_values.reshape(-1)
        self._base = self.rows * (s * c)  # where each episode's frame's (S, C) table starts
        self._c = c
        m = np.asarray(masks, np.int64)
        self._cells = self._flat[self._base[:, None] + m * c + np.arange(c)]  # (E, C): the terms now

    def arrive(self, episodes: np.ndarray, cells: np.ndarray, masks: np.ndarray) -> None:
        """Cells ``cells`` of episodes ``episodes`` (paired 1-D indices; repeats allowed) now have subsets ``masks``
        (E, C), the whole current masks: their terms are read again."""
        sub = masks[episodes, cells].astype(np.int64)
        self._cells[episodes, cells] = self._flat[self._base[episodes] + sub * self._c + cells]

    def value(self, masks: np.ndarray) -> np.ndarray:
        """The proxy at the current masks (E, C), which must be those of the last :meth:`arrive`: (E,)."""
        return self._cells.sum(-1) + self.tables.vehicle_terms(np.asarray(masks, np.int64), self.rows).sum(-1)


def proxy_tables(tau_e: np.ndarray, vehicle_of_cell: np.ndarray, zeta: float, cfg: OracleConfig,
                 box_iou: np.ndarray | None = None) -> ProxyTables:
    """The proxy's tables from tau_e (F, S, C), the labelled vehicle of each cell (F, C) (-1: none, -2: background,
    where a detection is a false one) and, for the "localised" proxy, the IoU of each cell's best positive box
    (F, S, C) (:func:`schedcp_cli.scheduling.data.vehicle_box_tables`). Cells beside a vehicle (neither its nor
    background: their anchors overlap it) count neither way: non-maximum suppression folds them into its
    detection."""
    veh = np.asarray(vehicle_of_cell, np.int64)
    f, s, c = tau_e.shape
    if cfg.proxy in ("localised", "scored"):
        if box_iou is None:
            raise SchedcpError("the localised oracle proxy needs the box IoU tables")
        iou = np.asarray(box_iou, np.float32)
    else:
        iou = np.ones_like(tau_e, dtype=np.float32)
    obj = (veh >= 0)[:, None, :]
    bg = (veh == -2)[:, None, :]
    hit = (tau_e >= zeta).astype(np.float64)
    if cfg.proxy == "scored":
        hit = hit * tau_e
    cell_values = np.where(bg, -cfg.fp_weight * hit - cfg.tie_weight * tau_e, 0.0) \
        + np.where(obj, cfg.tie_weight * tau_e, 0.0)
    o = int(veh.max()) + 1 if veh.size and veh.max() >= 0 else 0
    counts = np.zeros((f, max(o, 1)), np.int64)
    for i in range(f):
        counts[i, :o] = np.bincount(veh[i][veh[i] >= 0], minlength=o)[:o]
    m = max(int(counts.max()), 1)
    vehicle_cells = np.full((f, max(o, 1), m), -1, np.int64)
    for i in range(f):
        cells = np.flatnonzero(veh[i] >= 0)
        ids = veh[i, cells]
        order = np.argsort(ids, kind="stable")
        cells, ids = cells[order], ids[order]
        slot = np.arange(len(ids)) - np.searchsorted(ids, ids)
        vehicle_cells[i, ids, slot] = cells
    return ProxyTables(cell_values, np.asarray(tau_e, np.float32), iou, vehicle_cells, float(zeta),
                       scored=cfg.proxy == "scored")
