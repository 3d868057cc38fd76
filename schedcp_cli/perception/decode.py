"""Head outputs -> scored boxes: score threshold, top-k, box decoding, direction, rotated NMS.

The rule (also used for AP): keep anchors with sigmoid(cls) >= score_threshold, the pre_nms_top_k highest, decode
them, then greedy NMS in score order removing any box whose rotated BEV IoU with a kept box exceeds nms_iou; at most
max_detections boxes per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .anchors import apply_direction, decode_boxes
from .config import DetectorConfig
from .geometry import grouped_pair_iou, rotated_iou_bev


@dataclass
class Detections:
    boxes: np.ndarray  # (K, 7) float32
    scores: np.ndarray  # (K,) float32, descending

    def __len__(self) -> int:
        return len(self.scores)


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS on rotated BEV IoU; returns the kept indices in descending score order."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    iou = rotated_iou_bev(boxes[order], boxes[order], min_iou=iou_threshold)
    keep: list[int] = []
    suppressed = np.zeros(len(order), dtype=bool)
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > iou_threshold
    return order[np.asarray(keep, dtype=np.int64)]


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return 1.0 / (1.0 + np.exp(-x))


def decode_detections(cls: np.ndarray, reg: np.ndarray, dr: np.ndarray, anchors: np.ndarray,
                      cfg: DetectorConfig) -> Detections:
    """One frame's head outputs cls (H, W, A), reg (H, W, A, 7), dir (H, W, A, 2) -> NMS-ed detections."""
    scores = sigmoid(cls).reshape(-1)
    cand = np.flatnonzero(scores >= cfg.score_threshold)
    if len(cand) > cfg.pre_nms_top_k:
        cand = cand[np.argsort(-scores[cand], kind="stable")[:cfg.pre_nms_top_k]]
    if len(cand) == 0:
        return Detections(np.zeros((0, 7), np.float32), np.zeros(0, np.float32))
    boxes = decode_boxes(np.asarray(reg, np.float32).reshape(-1, 7)[cand], anchors.reshape(-1, 7)[cand])
    d = np.asarray(dr, np.float32).reshape(-1, 2)[cand]
    boxes[:, 6] = apply_direction(boxes[:, 6], (d[:, 1] > d[:, 0]).astype(np.int64), cfg.dir_offset)
    s = scores[cand]
    keep = rotated_nms(boxes, s, cfg.nms_iou)[:cfg.max_detections]
    return Detections(boxes[keep].astype(np.float32), s[keep].astype(np.float32))


def greedy_suppression(rank: np.ndarray, group: np.ndarray, ii: np.ndarray, jj: np.ndarray,
                       over: np.ndarray) -> np.ndarray:
    """Greedy NMS over many groups at once, as :func:`rotated_nms` takes it group by group: boxes visited by
    ``rank`` (0 = the highest score of its group), a box kept unless a kept box of its group ranked before it
    overlaps it (``over[k]`` for the pair (ii[k], jj[k]), ii ranked before jj). Returns the kept mask."""
    keep = np.zeros(len(rank), bool)
    suppressed = np.zeros(len(rank), bool)
    if len(rank) == 0:
        return keep
    by_rank = np.argsort(rank, kind="stable")
    rank_end = np.searchsorted(rank[by_rank], np.arange(int(rank.max()) + 2))
    ii, jj = ii[over], jj[over]
    pair_order = np.argsort(rank[ii], kind="stable")
    ii, jj = ii[pair_order], jj[pair_order]
    pair_end = np.searchsorted(rank[ii], np.arange(int(rank.max()) + 2))
    for r in range(int(rank.max()) + 1):
        boxes_r = by_rank[rank_end[r]:rank_end[r + 1]]
        keep[boxes_r] = ~suppressed[boxes_r]
        src, dst = ii[pair_end[r]:pair_end[r + 1]], jj[pair_end[r]:pair_end[r + 1]]
        suppressed[dst[keep[src]]] = True
    return keep


def rank_in_group(group: np.ndarray) -> np.ndarray:
    """Each element's position within its run of equal ``group`` values (``group`` sorted ascending)."""
    if len(group) == 0:
        return np.zeros(0, np.int64)
    start = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    return np.arange(len(group)) - np.repeat(start, np.diff(np.r_[start, len(group)]))


def pairs_within_groups(group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs (i, j), i < j, of elements of the same group (``group`` sorted ascending)."""
    if len(group) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    start = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    ends = np.r_[start[1:], len(group)]
    ii, jj = [], []
    for s, e in zip(start, ends, strict=True):
        a, b = np.triu_indices(int(e - s), 1)
        ii.append(a + s)
        jj.append(b + s)
    return np.concatenate(ii), np.concatenate(jj)


def decode_detections_batch(items: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                            cfg: DetectorConfig) -> list[Detections]:
    """:func:`decode_detections` of many inputs in one vectorised pass (the same detections, bit for bit; tested).

    ``items[g]`` = (cls (M, A), reg (M, A, 7), dir (M, A, 2), anchors (M, A, 7)) at M cells in ascending cell order:
    a whole map (M = H W), or only the cells where some anchor can pass the score threshold."""
    cand_reg, cand_anc, cand_dir, cand_s, cand_g = [], [], [], [], []
    for g, (cls, reg, dr, anc) in enumerate(items):
        scores = sigmoid(cls).reshape(-1)
        cand = np.flatnonzero(scores >= cfg.score_threshold)
        if len(cand) > cfg.pre_nms_top_k:
            cand = cand[np.argsort(-scores[cand], kind="stable")[:cfg.pre_nms_top_k]]
        cand_reg.append(np.asarray(reg, np.float32).reshape(-1, 7)[cand])
        cand_anc.append(np.asarray(anc, np.float32).reshape(-1, 7)[cand])
        cand_dir.append(np.asarray(dr, np.float32).reshape(-1, 2)[cand])
        cand_s.append(scores[cand])
        cand_g.append(np.full(len(cand), g, np.int64))
    if not items:
        return []
    group = np.concatenate(cand_g)
    scores = np.concatenate(cand_s)
    boxes = decode_boxes(np.concatenate(cand_reg), np.concatenate(cand_anc))
    d = np.concatenate(cand_dir)
    boxes[:, 6] = apply_direction(boxes[:, 6], (d[:, 1] > d[:, 0]).astype(np.int64), cfg.dir_offset)
    # each group in descending score order (stable), as rotated_nms sorts
    order = np.lexsort((-scores, group))
    boxes, scores, group = boxes[order], scores[order], group[order]
    rank = rank_in_group(group)
    ii, jj = pairs_within_groups(group)
    over = grouped_pair_iou(boxes, boxes, ii, jj, min_iou=cfg.nms_iou) > cfg.nms_iou
    keep = greedy_suppression(rank, group, ii, jj, over)
    kept = np.flatnonzero(keep)
    kept = kept[rank_in_group(group[kept]) < cfg.max_detections]
    bounds = np.searchsorted(group[kept], np.arange(len(items) + 1))
    out = []
    for g in range(len(items)):
        k = kept[bounds[g]:bounds[g + 1]]
        out.append(Detections(boxes[k].astype(np.float32), scores[k].astype(np.float32)))
    return out
