"""Average precision of BEV detections (the paper's AP@0.5 / AP@0.7, eq. obj1).

- IoU: rotated BEV boxes, exact convex-quadrilateral intersection (:func:`rotated_iou_bev`; checked against shapely).
- Matching, per frame, in descending score order (PASCAL VOC): a detection is compared with the GT box it overlaps
  most; it is a true positive if that IoU >= the threshold and the box is not yet taken, otherwise a false positive
  (so duplicates of a found object are false positives). A detection whose best match (IoU >= threshold) is an
  *ignored* GT box (one no agent has any LiDAR point on) counts neither way; ignored boxes are not in the recall
  denominator.
- Pooling: the matches of all frames are sorted by score together; frames without GT still contribute their false
  positives.
- AP: all-point interpolation (VOC 2010+ "area" mode): the area under the precision envelope over recall. Detections
  of equal score form one point of the curve (read after the whole group), so tied scores give one AP whatever their
  order.
- Degenerate cases: no GT in the whole set gives 0.0; no detections gives 0.0.

Detections come from :func:`~schedcp_cli.perception.decode.decode_detections` (score threshold and NMS rule there).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .geometry import grouped_pair_iou, rotated_iou_bev

__all__ = ["rotated_iou_bev", "match_frame", "match_frame_thresholds", "match_frames_thresholds",
           "average_precision_from_matches", "tie_group_ends", "average_precision", "evaluate_ap",
           "ap_from_frame_matches"]


def match_frame_thresholds(boxes: np.ndarray, scores: np.ndarray, gt: np.ndarray, thresholds: Sequence[float],
                           gt_ignore: np.ndarray | None = None) -> dict[float, tuple[np.ndarray, np.ndarray, int]]:
    """:func:`match_frame` at several IoU thresholds from one IoU computation."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 7)
    iou = None
    if len(boxes) and len(gt):
        order = np.argsort(-scores, kind="stable")
        iou = rotated_iou_bev(boxes[order], gt, min_iou=min(float(t) for t in thresholds))
    return {float(t): match_frame(boxes, scores, gt, t, gt_ignore, _iou_sorted=iou) for t in thresholds}


def match_frames_thresholds(detections: Sequence[tuple[np.ndarray, np.ndarray]], gts: Sequence[np.ndarray],
                            thresholds: Sequence[float], gt_ignores: Sequence[np.ndarray | None]
                            ) -> list[dict[float, tuple[np.ndarray, np.ndarray, int]]]:
    """:func:`match_frame_thresholds` of many frames in one vectorised pass (the same matches, bit for bit; tested):
    the IoUs of every frame's (detection, GT) pairs in one call, then the greedy matching in score order, one
    detection rank at a time across all frames. ``detections[f]`` = (boxes (K, 7), scores (K,))."""
    g_n = len(detections)
    if g_n == 0:
        return []
    det_b, det_s, det_f, gt_b, gt_f, ign_all, n_det, n_gt = [], [], [], [], [], [], [], []
    for f, ((boxes, scores), gt, ign) in enumerate(zip(detections, gts, gt_ignores, strict=True)):
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        order = np.argsort(-scores, kind="stable")
        det_b.append(boxes[order])
        det_s.append(scores[order])
        det_f.append(np.full(len(scores), f, np.int64))
        gt = np.asarray(gt, dtype=np.float64).reshape(-1, 7)
        gt_b.append(gt)
        gt_f.append(np.full(len(gt), f, np.int64))
        ign_all.append(np.zeros(len(gt), bool) if ign is None else np.asarray(ign, dtype=bool).reshape(-1))
        n_det.append(len(scores))
        n_gt.append(len(gt))
    n_det_a, n_gt_a = np.asarray(n_det), np.asarray(n_gt)
    d_start = np.r_[0, np.cumsum(n_det_a)[:-1]]
    g_start = np.r_[0, np.cumsum(n_gt_a)[:-1]]
    dmax, gmax = int(n_det_a.max()), max(int(n_gt_a.max()), 1)
    boxes_d, boxes_g = np.concatenate(det_b), np.concatenate(gt_b)
    frame_d = np.concatenate(det_f)
    # every (detection, GT) pair of a frame
    per = n_gt_a[frame_d]
    ii = np.repeat(np.arange(len(frame_d)), per)
    jj = g_start[frame_d][ii] + (np.arange(len(ii)) - np.repeat(np.cumsum(per) - per, per))
    iou = np.full((g_n, dmax, gmax), -1.0)  # -1: no such GT box (never an argmax where a real one exists)
    rank_d = np.arange(len(frame_d)) - d_start[frame_d]
    rank_g = np.arange(len(boxes_g)) - g_start[np.concatenate(gt_f)] if len(boxes_g) else np.zeros(0, np.int64)
    iou[frame_d[ii], rank_d[ii], rank_g[jj]] = grouped_pair_iou(boxes_d, boxes_g, ii, jj,
                                                                min_iou=min(float(t) for t in thresholds))
    ignore = np.zeros((g_n, gmax), bool)
    if len(boxes_g):
        ignore[np.concatenate(gt_f), rank_g] = np.concatenate(ign_all)
    num_gt = [int((~i).sum()) for i in ign_all]
    rows = np.arange(g_n)
    out: list[dict[float, tuple[np.ndarray, np.ndarray, int]]] = [{} for _ in range(g_n)]
    for t in thresholds:
        taken = np.zeros((g_n, gmax), bool)
        counted = np.zeros((g_n, dmax), bool)
        tp = np.zeros((g_n, dmax), bool)
        for r in range(dmax):
            row = iou[:, r, :]
            j = np.argmax(row, axis=1)
            valid = r < n_det_a
            hit = valid & (row[rows, j] >= t)
            ign = hit & ignore[rows, j]
            new = hit & ~ign & ~taken[rows, j]
            taken[rows[new], j[new]] = True
            tp[:, r] = new
            counted[:, r] = valid & ~ign
        for f in range(g_n):
            if n_gt[f] == 0:
                out[f][float(t)] = (det_s[f], np.zeros(n_det[f], dtype=bool), 0)
                continue
            c = counted[f, :n_det[f]]
            out[f][float(t)] = (det_s[f][c], tp[f, :n_det[f]][c], num_gt[f])
    return out


def match_frame(boxes: np.ndarray, scores: np.ndarray, gt: np.ndarray, iou_threshold: float,
                gt_ignore: np.ndarray | None = None, _iou_sorted: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, int]:
    """Match one frame's detections to its GT. Returns (scores, is_tp) of the counted detections and the number of
    counted (non-ignored) GT boxes."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 7)
    ignore = np.zeros(len(gt), dtype=bool) if gt_ignore is None else np.asarray(gt_ignore, dtype=bool)
    num_gt = int((~ignore).sum())
    if len(boxes) == 0:
        return np.zeros(0), np.zeros(0, dtype=bool), num_gt
    order = np.argsort(-scores, kind="stable")
    boxes, scores = boxes[order], scores[order]
    if len(gt) == 0:
        return scores, np.zeros(len(scores), dtype=bool), 0
    iou = rotated_iou_bev(boxes, gt) if _iou_sorted is None else _iou_sorted
    taken = np.zeros(len(gt), dtype=bool)
    counted = np.ones(len(boxes), dtype=bool)
    tp = np.zeros(len(boxes), dtype=bool)
    for i in range(len(boxes)):
        j = int(np.argmax(iou[i]))
        if iou[i, j] >= iou_threshold:
            if ignore[j]:
                counted[i] = False
            elif not taken[j]:
                taken[j] = True
                tp[i] = True
    return scores[counted], tp[counted], num_gt


def tie_group_ends(sorted_scores: np.ndarray) -> np.ndarray:
    """For detections in descending score order: (D,) the position of the last detection of each one's group of
    equal scores. Tied scores are one operating point: precision and recall are read at the group's end, so the AP
    does not depend on the order of tied detections (nor, for a weighted pool, on where duplicated frames stand)."""
    s = np.asarray(sorted_scores)
    if len(s) == 0:
        return np.zeros(0, np.int64)
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True])  # the end of every group, ascending
    return last[np.searchsorted(last, np.arange(len(s)))]


def average_precision_from_matches(scores: np.ndarray, tp: np.ndarray, num_gt: int) -> float:
    """All-point interpolated AP of pooled matches (scores, is_tp) against ``num_gt`` GT boxes; a group of tied
    scores is one point of the precision-recall curve (:func:`tie_group_ends`)."""
    if num_gt <= 0 or len(scores) == 0:
        return 0.0
    scores = np.asarray(scores, dtype=np.float64)
    order = np.argsort(-scores, kind="stable")
    tp = np.asarray(tp, dtype=bool)[order]
    at = np.unique(tie_group_ends(scores[order]))  # one point per group of equal scores
    ctp = np.cumsum(tp)[at]
    recall = ctp / num_gt
    precision = ctp / (at + 1.0)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]  # the precision envelope: max over every point of higher recall
    idx = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def average_precision(detections: Sequence[tuple[np.ndarray, np.ndarray]], gts: Sequence[np.ndarray],
                      iou_threshold: float, gt_ignore: Sequence[np.ndarray] | None = None) -> float:
    """AP at one IoU threshold, pooled over frames (eq. obj1's metric).

    ``detections[f]`` = (boxes (K, 7), scores (K,)); ``gts[f]`` (G, 7); ``gt_ignore[f]`` (G,) bool."""
    if len(detections) != len(gts):
        raise ValueError("one detection set per GT frame expected")
    all_s, all_tp, n = [], [], 0
    for f, (boxes, scores) in enumerate(detections):
        ign = None if gt_ignore is None else gt_ignore[f]
        s, tp, g = match_frame(boxes, scores, gts[f], iou_threshold, ign)
        all_s.append(s)
        all_tp.append(tp)
        n += g
    if not all_s:
        return 0.0
    return average_precision_from_matches(np.concatenate(all_s), np.concatenate(all_tp), n)


def evaluate_ap(detections: Sequence, gts: Sequence[np.ndarray], gt_ignore: Sequence[np.ndarray] | None = None,
                thresholds: Sequence[float] = (0.5, 0.7)) -> dict[float, float]:
    """AP at every threshold; ``detections[f]`` may be a (boxes, scores) pair or a ``Detections``."""
    pairs = [(d.boxes, d.scores) if hasattr(d, "boxes") else d for d in detections]
    if len(pairs) != len(gts):
        raise ValueError("one detection set per GT frame expected")
    matches = [match_frame_thresholds(b, s, gts[f], thresholds, None if gt_ignore is None else gt_ignore[f])
               for f, (b, s) in enumerate(pairs)]
    return ap_from_frame_matches(matches, thresholds)


def ap_from_frame_matches(matches: Sequence[dict[float, tuple[np.ndarray, np.ndarray, int]]],
                          thresholds: Sequence[float] = (0.5, 0.7)) -> dict[float, float]:
    """Pooled AP per threshold from per-frame matches (:func:`match_frame_thresholds`)."""
    out = {}
    for t in thresholds:
        t = float(t)
        if not matches:
            out[t] = 0.0
            continue
        s = np.concatenate([m[t][0] for m in matches])
        tp = np.concatenate([m[t][1] for m in matches])
        out[t] = average_precision_from_matches(s, tp, int(sum(m[t][2] for m in matches)))
    return out
