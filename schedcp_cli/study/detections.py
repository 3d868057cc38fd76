"""Detections decoded from the final per-cell received sets of episodes, matched against the GT for AP."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..perception.ap import match_frame_thresholds, match_frames_thresholds
from ..perception.config import detector_config_from_dict
from ..perception.decode import decode_detections, decode_detections_batch


@dataclass
class EpisodeOutcome:
    """Detections of each episode's final fused map, with the GT needed for AP."""

    detections: list
    gts: list[np.ndarray]
    ignores: list[np.ndarray]


class FrameMatcher:
    """AP matches of final received sets, frame by frame, computed once per distinct detection input.

    A frame's detections depend on its received sets only through the anchors that pass the score threshold and the
    subsets at their cells (every other anchor is dropped before decoding), so the matches are memoised per (frame,
    those anchors and subsets): methods, seeds and bandwidths that end with the same received sets where the
    detector fires share one decode and one match. Each frame's head-output tables and GT are read once."""

    def __init__(self, features, rows_by_frame: dict[int, int], thresholds: tuple[float, ...] = (0.5, 0.7)):
        self.features = features
        self.rows = rows_by_frame
        self.thresholds = thresholds
        self.cfg = detector_config_from_dict(features.detector_config)
        self.anchors = features.anchors
        # a margin below logit(threshold): a cell whose float32 sigmoid lands on the threshold is in the key too
        self.logit_threshold = float(np.log(self.cfg.score_threshold / (1.0 - self.cfg.score_threshold))) - 1e-3
        self._tables: dict[int, dict[str, np.ndarray]] = {}
        self._gt: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._memo: dict[tuple[int, bytes], dict[float, tuple[np.ndarray, np.ndarray, int]]] = {}
        self.decodes = 0
        self.lookups = 0

    def _frame(self, row: int) -> tuple[dict[str, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        if row not in self._tables:
            self._tables[row] = self.features.tables(row, ("cls", "reg", "dir"))
            self._gt[row] = self.features.gt(row)
        return self._tables[row], self._gt[row]

    def _key(self, row: int, sub: np.ndarray) -> tuple[int, bytes]:
        cls = self._frame(row)[0]["cls"]  # (S, H, W, A) logits
        s, h, w, a = cls.shape
        logits = cls.reshape(s, h * w, a)[sub, np.arange(h * w)]  # (C, A) at each cell's subset
        fires = np.flatnonzero((logits >= self.logit_threshold).any(1))
        return row, fires.astype(np.int32).tobytes() + sub[fires].astype(np.int16).tobytes()

    def _inputs(self, row: int, sub: np.ndarray) -> tuple:
        tables, (gt, ignore) = self._frame(row)
        s, h, w = tables["cls"].shape[:3]
        out = {k: np.asarray(v).reshape((s, h * w) + v.shape[3:])[sub, np.arange(h * w)]
               .reshape((h, w) + v.shape[3:]) for k, v in tables.items()}
        return out["cls"], out["reg"], out["dir"], gt, ignore

    def matches(self, frame_id: int, mask: np.ndarray) -> dict[float, tuple[np.ndarray, np.ndarray, int]]:
        """Per IoU threshold, (scores, is_tp, num_gt) of the detections decoded at per-cell subsets ``mask``: the
        plain path, one frame through decode_detections and match_frame_thresholds."""
        self.lookups += 1
        row = self.rows[int(frame_id)]
        sub = np.asarray(mask, np.int64).reshape(-1)
        key = self._key(row, sub)
        hit = self._memo.get(key)
        if hit is None:
            self.decodes += 1
            cls, reg, dr, gt, ignore = self._inputs(row, sub)
            d = decode_detections(cls, reg, dr, self.anchors, self.cfg)
            hit = match_frame_thresholds(d.boxes, d.scores, gt, self.thresholds, ignore)
            self._memo[key] = hit
        return hit


class BatchFrameMatcher(FrameMatcher):
    """:class:`FrameMatcher` with :meth:`matches_many`: the decodes and matches that the memo misses, for many
    (frame, received sets) at once, through the vectorised :func:`decode_detections_batch` and
    :func:`match_frames_thresholds` (the same matches as :meth:`FrameMatcher.matches`, bit for bit; tested). Each
    frame's firing cells per subset are tabulated once, so a key is a lookup, and only those cells are decoded."""

    def __init__(self, features, rows_by_frame: dict[int, int], thresholds: tuple[float, ...] = (0.5, 0.7)):
        super().__init__(features, rows_by_frame, thresholds)
        self._fires: dict[int, np.ndarray] = {}

    def _fire_table(self, row: int) -> np.ndarray:
        """(S, C): whether any anchor of cell c passes the score threshold's margin under subset s."""
        if row not in self._fires:
            cls = self._frame(row)[0]["cls"]
            s, h, w, a = cls.shape
            # asarray: an array already (numpy's stubs also allow a scalar for any(axis))
            self._fires[row] = np.asarray((cls.reshape(s, h * w, a) >= self.logit_threshold).any(2))
        return self._fires[row]

    def _firing_cells(self, row: int, sub: np.ndarray) -> np.ndarray:
        """The cells, ascending, where some anchor can pass the score threshold at their received subsets ``sub``."""
        return np.flatnonzero(self._fire_table(row)[sub, np.arange(len(sub))])

    def _key(self, row: int, sub: np.ndarray, cells: np.ndarray | None = None) -> tuple[int, bytes]:
        fires = self._firing_cells(row, sub) if cells is None else cells
        return row, fires.astype(np.int32).tobytes() + sub[fires].astype(np.int16).tobytes()

    def _fired_inputs(self, row: int, sub: np.ndarray, cells: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The head outputs (cls, reg, dir, anchors) at the firing ``cells`` only, in ascending cell order."""
        tables = self._frame(row)[0]
        s, h, w, a = tables["cls"].shape
        pick = sub[cells]
        cls = tables["cls"].reshape(s, h * w, a)[pick, cells]
        reg = tables["reg"].reshape(s, h * w, a, -1)[pick, cells]
        dr = tables["dir"].reshape(s, h * w, a, -1)[pick, cells]
        return cls, reg, dr, self.anchors.reshape(h * w, a, -1)[cells]

    def matches_many(self, frame_ids: np.ndarray, masks: np.ndarray
                     ) -> list[dict[float, tuple[np.ndarray, np.ndarray, int]]]:
        """:meth:`matches` of each (frame, per-cell subsets) pair, the memo's misses decoded and matched together."""
        keys: list[tuple[int, bytes]] = []
        todo: dict[tuple[int, bytes], int] = {}  # a memo miss: its index in subs
        subs: list[tuple[int, np.ndarray, np.ndarray]] = []  # (row, per-cell subsets, firing cells)
        for fid, mask in zip(frame_ids, masks, strict=True):
            self.lookups += 1
            row = self.rows[int(fid)]
            sub = np.asarray(mask, np.int64).reshape(-1)
            cells = self._firing_cells(row, sub)
            key = self._key(row, sub, cells)
            keys.append(key)
            if key not in self._memo and key not in todo:
                todo[key] = len(subs)
                subs.append((row, sub, cells))
        if subs:
            self.decodes += len(subs)
            dets = decode_detections_batch([self._fired_inputs(*item) for item in subs], self.cfg)
            gts = [self._frame(row)[1] for row, _, _ in subs]
            found = match_frames_thresholds([(d.boxes, d.scores) for d in dets], [g for g, _ in gts],
                                            self.thresholds, [i for _, i in gts])
            for key, i in todo.items():
                self._memo[key] = found[i]
        return [self._memo[k] for k in keys]


def decode_final(features, rows_by_frame: dict[int, int], frame_ids: np.ndarray, masks: np.ndarray,
                 tables_cache: dict[int, dict[str, np.ndarray]] | None = None) -> EpisodeOutcome:
    """Decode each episode's detections from the head-output tables at its final per-cell received sets
    (``tables_cache``: a dict the caller keeps, so each frame's tables are read from disk once)."""
    from ..perception.features import gather_subset_tables

    cfg = detector_config_from_dict(features.detector_config)
    anchors = features.anchors
    h = anchors.shape[0]
    dets, gts, igns = [], [], []
    for fid, mask in zip(frame_ids, masks, strict=True):
        row = rows_by_frame[int(fid)]
        if tables_cache is None:
            tables = features.tables(row, ("cls", "reg", "dir"))
        else:
            if row not in tables_cache:
                tables_cache[row] = features.tables(row, ("cls", "reg", "dir"))
            tables = tables_cache[row]
        out = gather_subset_tables(tables, np.asarray(mask).reshape(h, h))
        dets.append(decode_detections(out["cls"], out["reg"], out["dir"], anchors, cfg))
        g, ign = features.gt(row)
        gts.append(g)
        igns.append(ign)
    return EpisodeOutcome(dets, gts, igns)
