"""BEV box geometry: corners, rotated IoU (shapely polygons) and the fast "nearest axis" IoU used to assign anchors.

Boxes are ``(x, y, z, w, l, h, yaw)`` in the ego frame: centre, width across the heading, length along it, height,
heading counter-clockwise from +x (the frames.h5 convention, docs/cache.md).
"""

from __future__ import annotations

import numpy as np
import shapely


def limit_period(val: np.ndarray, offset: float = 0.5, period: float = np.pi) -> np.ndarray:
    """Map angles into ``[-offset * period, (1 - offset) * period)``."""
    return val - np.floor(val / period + offset) * period


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """(B, 7) boxes -> (B, 4, 2) BEV corners, counter-clockwise."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    x, y, w, l, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    c, s = np.cos(yaw), np.sin(yaw)
    # local corners (along heading, across heading)
    lx = np.array([0.5, -0.5, -0.5, 0.5])[None, :] * l[:, None]
    ly = np.array([0.5, 0.5, -0.5, -0.5])[None, :] * w[:, None]
    cx = x[:, None] + lx * c[:, None] - ly * s[:, None]
    cy = y[:, None] + lx * s[:, None] + ly * c[:, None]
    return np.stack([cx, cy], axis=-1)


def box_polygons(boxes: np.ndarray) -> np.ndarray:
    """(B, 7) boxes -> (B,) array of shapely polygons."""
    corners = box_corners_bev(boxes)
    if len(corners) == 0:
        return np.empty(0, dtype=object)
    return shapely.polygons(corners)


def rotated_iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV IoU of rotated boxes, (Na, 7) x (Nb, 7) -> (Na, Nb), from shapely polygon intersections.

    Only pairs whose circumscribed circles overlap are intersected; all others are 0.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    iou = np.zeros((len(a), len(b)), dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return iou
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    ii, jj = np.nonzero(dist < ra[:, None] + rb[None, :])
    if len(ii) == 0:
        return iou
    pa, pb = box_polygons(a), box_polygons(b)
    inter = shapely.area(shapely.intersection(pa[ii], pb[jj]))
    area_a = a[:, 3] * a[:, 4]
    area_b = b[:, 3] * b[:, 4]
    union = area_a[ii] + area_b[jj] - inter
    iou[ii, jj] = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    return iou


def nearest_bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Axis-aligned IoU after snapping each box's yaw to the nearest of 0 / 90 degrees (SECOND's anchor matching).

    (Na, 7) x (Nb, 7) -> (Na, Nb), float32. Exact for anchors, which are axis-aligned.
    """
    def standup(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32).reshape(-1, 7)
        swap = np.abs(np.sin(x[:, 6])) > np.abs(np.cos(x[:, 6]))
        ex = np.where(swap, x[:, 3], x[:, 4])  # extent along x
        ey = np.where(swap, x[:, 4], x[:, 3])
        return np.stack([x[:, 0] - ex / 2, x[:, 1] - ey / 2, x[:, 0] + ex / 2, x[:, 1] + ey / 2], axis=1)

    sa, sb = standup(a), standup(b)
    iw = np.minimum(sa[:, None, 2], sb[None, :, 2]) - np.maximum(sa[:, None, 0], sb[None, :, 0])
    ih = np.minimum(sa[:, None, 3], sb[None, :, 3]) - np.maximum(sa[:, None, 1], sb[None, :, 1])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    area_a = (sa[:, 2] - sa[:, 0]) * (sa[:, 3] - sa[:, 1])
    area_b = (sb[:, 2] - sb[:, 0]) * (sb[:, 3] - sb[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return (inter / np.maximum(union, 1e-9)).astype(np.float32)
