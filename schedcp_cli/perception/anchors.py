"""The BEV grid, anchors, box encoding/decoding and anchor target assignment (SECOND / PointPillars conventions).

Grid: x, y in [-R, R]; arrays are indexed ``[iy, ix]`` (rows along y, columns along x); cell ``(iy, ix)`` has its
centre at ``x = -R + (ix + 0.5) c``, ``y = -R + (iy + 0.5) c``. Anchors are ``(H, W, A, 7)``: one vehicle size, yaws
``anchor_yaws`` (0 and 90 degrees by default) at every cell centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .config import DetectorConfig
from .geometry import limit_period, nearest_bev_iou


@dataclass(frozen=True)
class BevGrid:
    """The pillar pseudo-image and the (coarser) fusion grid derived from it."""

    range_m: float  # R: x, y in [-R, R]
    pillar_size_m: float
    stride: int

    @property
    def pillars(self) -> int:  # pseudo-image side
        return int(round(2 * self.range_m / self.pillar_size_m))

    @property
    def cells(self) -> int:  # fusion grid side (H = W)
        return self.pillars // self.stride

    @property
    def cell_size_m(self) -> float:
        return self.pillar_size_m * self.stride

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) arrays of cell-centre x and y."""
        c = -self.range_m + (np.arange(self.cells) + 0.5) * self.cell_size_m
        xs, ys = np.meshgrid(c, c, indexing="xy")  # xs[iy, ix] = c[ix]
        return xs.astype(np.float32), ys.astype(np.float32)

    @staticmethod
    def from_config(cfg: DetectorConfig, range_m: float) -> BevGrid:
        grid = BevGrid(float(range_m), float(cfg.pillar_size_m), int(cfg.stride))
        n = 2 * range_m / cfg.pillar_size_m
        if abs(n - round(n)) > 1e-6 or grid.pillars % 8 != 0 or grid.pillars % grid.stride != 0:
            raise ValueError(f"BEV range 2x{range_m} m / pillar {cfg.pillar_size_m} m must give a pseudo-image "
                             f"side divisible by 8 and by the stride {cfg.stride}")
        return grid


def make_anchors(grid: BevGrid, size_wlh: Sequence[float], z: float,
                 yaws: tuple[float, ...]) -> np.ndarray:
    """(H, W, A, 7) anchors: every cell centre x every yaw, one vehicle size."""
    xs, ys = grid.cell_centres()
    h, w_ = xs.shape
    a = len(yaws)
    anchors = np.zeros((h, w_, a, 7), dtype=np.float32)
    anchors[..., 0] = xs[:, :, None]
    anchors[..., 1] = ys[:, :, None]
    anchors[..., 2] = z
    anchors[..., 3] = size_wlh[0]
    anchors[..., 4] = size_wlh[1]
    anchors[..., 5] = size_wlh[2]
    anchors[..., 6] = np.asarray(yaws, dtype=np.float32)[None, None, :]
    return anchors


def encode_boxes(boxes: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Regression targets of ``boxes`` w.r.t. ``anchors`` (both (..., 7)), SECOND's residual coding:
    dx = (x - xa) / da, dy = (y - ya) / da, dz = (z - za) / ha, dw = log(w / wa), dl = log(l / la),
    dh = log(h / ha), dyaw = yaw - yawa, with da = sqrt(wa^2 + la^2)."""
    boxes = np.asarray(boxes, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.float32)
    da = np.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
    out = np.empty(np.broadcast_shapes(boxes.shape, anchors.shape), dtype=np.float32)
    out[..., 0] = (boxes[..., 0] - anchors[..., 0]) / da
    out[..., 1] = (boxes[..., 1] - anchors[..., 1]) / da
    out[..., 2] = (boxes[..., 2] - anchors[..., 2]) / anchors[..., 5]
    out[..., 3] = np.log(np.maximum(boxes[..., 3], 1e-3) / anchors[..., 3])
    out[..., 4] = np.log(np.maximum(boxes[..., 4], 1e-3) / anchors[..., 4])
    out[..., 5] = np.log(np.maximum(boxes[..., 5], 1e-3) / anchors[..., 5])
    out[..., 6] = boxes[..., 6] - anchors[..., 6]
    return out


def decode_boxes(deltas: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_boxes` (yaw not yet direction-corrected, see :func:`apply_direction`)."""
    deltas = np.asarray(deltas, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.float32)
    da = np.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
    out = np.empty(np.broadcast_shapes(deltas.shape, anchors.shape), dtype=np.float32)
    out[..., 0] = deltas[..., 0] * da + anchors[..., 0]
    out[..., 1] = deltas[..., 1] * da + anchors[..., 1]
    out[..., 2] = deltas[..., 2] * anchors[..., 5] + anchors[..., 2]
    out[..., 3] = np.exp(np.clip(deltas[..., 3], -5, 5)) * anchors[..., 3]
    out[..., 4] = np.exp(np.clip(deltas[..., 4], -5, 5)) * anchors[..., 4]
    out[..., 5] = np.exp(np.clip(deltas[..., 5], -5, 5)) * anchors[..., 5]
    out[..., 6] = deltas[..., 6] + anchors[..., 6]
    return out


def direction_target(yaw: np.ndarray, dir_offset: float) -> np.ndarray:
    """Direction bin (0/1) of a heading: which half-turn, starting at ``dir_offset``, it lies in."""
    return np.floor(limit_period(np.asarray(yaw) - dir_offset, 0.0, 2 * np.pi) / np.pi).clip(0, 1).astype(np.int64)


def apply_direction(yaw: np.ndarray, dir_bin: np.ndarray, dir_offset: float) -> np.ndarray:
    """Resolve the pi ambiguity of a regressed yaw with the direction classifier's bin."""
    return limit_period(np.asarray(yaw) - dir_offset, 0.0, np.pi) + dir_offset + np.pi * np.asarray(dir_bin)


@dataclass
class AnchorTargets:
    """Per-anchor training targets of one frame, each (H, W, A[, k])."""

    labels: np.ndarray  # int8: 1 positive, 0 negative, -1 ignored
    reg: np.ndarray  # float32 (H, W, A, 7): encoded box (only meaningful at positives)
    dir: np.ndarray  # int64 (H, W, A): direction bin (only meaningful at positives)
    num_pos: int


def object_cells(labels: np.ndarray) -> np.ndarray:
    """The object cells of a frame: the cells holding at least one positive anchor, from the anchor labels
    (..., H, W, A) -> (..., H * W) bool. What the "objects" label term, the oracle's vehicle cells and the
    observations' O_cls all count."""
    labels = np.asarray(labels)
    return (labels == 1).any(-1).reshape(*labels.shape[:-3], -1)


def background_cells(labels: np.ndarray) -> np.ndarray:
    """The cells whose every anchor is a negative (a detection there is a false one): (..., H * W) bool."""
    labels = np.asarray(labels)
    return (labels == 0).all(-1).reshape(*labels.shape[:-3], -1)


def assign_targets(anchors: np.ndarray, gt: np.ndarray, gt_ignore: np.ndarray | None,
                   cfg: DetectorConfig) -> AnchorTargets:
    """Anchor labels: positive at nearest-BEV IoU >= pos_iou with a GT box, plus every GT's best anchor; negative
    below neg_iou with all boxes; ignored in between and wherever an unobservable (ignored) GT box overlaps."""
    shape = anchors.shape[:-1]
    flat = anchors.reshape(-1, 7)
    m = len(flat)
    labels = np.zeros(m, dtype=np.int8)
    reg = np.zeros((m, 7), dtype=np.float32)
    dirs = np.zeros(m, dtype=np.int64)
    gt = np.asarray(gt, dtype=np.float32).reshape(-1, 7)
    ignore = np.zeros(len(gt), dtype=bool) if gt_ignore is None else np.asarray(gt_ignore, dtype=bool)
    valid, hidden = gt[~ignore], gt[ignore]
    if len(hidden):
        iou_h = nearest_bev_iou(flat, hidden).max(axis=1)
        labels[iou_h >= cfg.neg_iou] = -1
    if len(valid):
        iou = nearest_bev_iou(flat, valid)  # (M, G)
        best_gt = iou.argmax(axis=1)
        best_iou = iou[np.arange(m), best_gt]
        labels[(best_iou >= cfg.neg_iou) & (best_iou < cfg.pos_iou)] = -1
        pos = best_iou >= cfg.pos_iou
        # every GT's best anchor is positive (ties included)
        gbest = iou.max(axis=0)
        forced_a, forced_g = np.nonzero((iou == gbest[None, :]) & (gbest[None, :] > 0))
        pos[forced_a] = True
        best_gt[forced_a] = forced_g
        labels[pos] = 1
        idx = np.flatnonzero(pos)
        matched = valid[best_gt[idx]]
        reg[idx] = encode_boxes(matched, flat[idx])
        dirs[idx] = direction_target(matched[:, 6], cfg.dir_offset)
    return AnchorTargets(labels.reshape(shape), reg.reshape(*shape, 7), dirs.reshape(shape),
                         int((labels == 1).sum()))
