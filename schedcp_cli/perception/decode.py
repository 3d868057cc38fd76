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
from .geometry import rotated_iou_bev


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
