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


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def quad_intersection_area(ca: np.ndarray, cb: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Area of the intersection of convex quadrilaterals, vectorised over pairs: (K, 4, 2) x (K, 4, 2) -> (K,).

    Corners counter-clockwise. The intersection polygon's vertices are the corners of each quad inside the other and
    the crossings of their edges; sorted by angle around their mean, the shoelace formula gives the area (unused
    slots repeat a valid vertex and add nothing)."""
    ca = np.asarray(ca, np.float64)
    cb = np.asarray(cb, np.float64)
    k = len(ca)
    if k == 0:
        return np.zeros(0)
    ea, eb = np.roll(ca, -1, axis=1), np.roll(cb, -1, axis=1)  # edge ends
    # corners of a inside b (left of or on every edge of b), and of b inside a
    in_b = (_cross(cb[:, None, :, :], eb[:, None, :, :], ca[:, :, None, :]) >= -eps).all(-1)  # (K, 4)
    in_a = (_cross(ca[:, None, :, :], ea[:, None, :, :], cb[:, :, None, :]) >= -eps).all(-1)
    # edge i of a against edge j of b: p + t r = q + u s
    p, r = ca[:, :, None, :], (ea - ca)[:, :, None, :]
    q, sv = cb[:, None, :, :], (eb - cb)[:, None, :, :]
    denom = r[..., 0] * sv[..., 1] - r[..., 1] * sv[..., 0]  # (K, 4, 4)
    qp = q - p
    safe = np.where(np.abs(denom) > eps, denom, 1.0)
    t = (qp[..., 0] * sv[..., 1] - qp[..., 1] * sv[..., 0]) / safe
    u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / safe
    hit = (np.abs(denom) > eps) & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    cross_pts = (p + t[..., None] * r).reshape(k, 16, 2)
    pts = np.concatenate([ca, cb, cross_pts], axis=1)  # (K, 24, 2)
    valid = np.concatenate([in_b, in_a, hit.reshape(k, 16)], axis=1)
    n = valid.sum(1)
    centre = (pts * valid[..., None]).sum(1) / np.maximum(n, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    ang = np.where(valid, ang, np.inf)
    order = np.argsort(ang, axis=1, kind="stable")
    sp = np.take_along_axis(pts, order[..., None], axis=1)
    sv_ok = np.take_along_axis(valid, order, axis=1)
    sp = np.where(sv_ok[..., None], sp, sp[:, :1, :])  # unused slots repeat the first vertex
    nxt = np.roll(sp, -1, axis=1)
    area = 0.5 * np.abs((sp[..., 0] * nxt[..., 1] - sp[..., 1] * nxt[..., 0]).sum(1))
    return np.where(n >= 3, area, 0.0)


def iou_candidate_pairs(a: np.ndarray, b: np.ndarray, min_iou: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The (i, j) pairs of (Na, 7) x (Nb, 7) boxes whose rotated BEV IoU can be non-zero (circumscribed circles
    overlap) and, with ``min_iou`` > 0, can reach ``min_iou`` (bound from the axis-aligned bounding boxes)."""
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    ii, jj = np.nonzero(dist < ra[:, None] + rb[None, :])
    if len(ii) == 0 or min_iou <= 0:
        return ii, jj
    area_a = a[:, 3] * a[:, 4]
    area_b = b[:, 3] * b[:, 4]
    ca, cb = box_corners_bev(a), box_corners_bev(b)
    lo_a, hi_a, lo_b, hi_b = ca.min(1), ca.max(1), cb.min(1), cb.max(1)
    ext = np.clip(np.minimum(hi_a[ii], hi_b[jj]) - np.maximum(lo_a[ii], lo_b[jj]), 0.0, None)
    bound = ext[:, 0] * ext[:, 1]  # the intersection lies inside the intersection of the bounding boxes
    ub = bound / np.maximum(area_a[ii] + area_b[jj] - bound, 1e-12)
    ok = ub >= min_iou
    return ii[ok], jj[ok]


def pair_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU of box pairs a[k], b[k]: (K, 7) x (K, 7) -> (K,)."""
    inter = quad_intersection_area(box_corners_bev(a), box_corners_bev(b))
    union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def rotated_iou_bev(a: np.ndarray, b: np.ndarray, min_iou: float = 0.0) -> np.ndarray:
    """BEV IoU of rotated boxes, (Na, 7) x (Nb, 7) -> (Na, Nb), exact convex-quadrilateral intersections.

    Only pairs whose circumscribed circles overlap are intersected; all others are 0. With ``min_iou`` > 0, pairs
    whose IoU bound from their axis-aligned bounding boxes is below ``min_iou`` are also 0 (so every entry
    >= ``min_iou`` is exact and no pruned pair could reach it): what NMS and matching at a threshold need.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    iou = np.zeros((len(a), len(b)), dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return iou
    ii, jj = iou_candidate_pairs(a, b, min_iou)
    if len(ii):
        iou[ii, jj] = pair_iou(a[ii], b[jj])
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


def grouped_pair_iou(a: np.ndarray, b: np.ndarray, ii: np.ndarray, jj: np.ndarray, min_iou: float = 0.0
                     ) -> np.ndarray:
    """The IoU of box pairs (a[ii[k]], b[jj[k]]) as :func:`rotated_iou_bev` gives it entry by entry: 0 where the
    circumscribed circles do not overlap or (``min_iou`` > 0) the bounding-box bound is below ``min_iou``, else the
    exact intersection. For many small IoU matrices (frames, decodes) at once: one vectorised call over their pairs."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    out = np.zeros(len(ii), np.float64)
    if len(ii) == 0:
        return out
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    k = np.flatnonzero(np.hypot(ax[ii] - bx[jj], ay[ii] - by[jj]) < ra[ii] + rb[jj])
    ii, jj = ii[k], jj[k]
    if min_iou > 0 and len(k):
        ca, cb = box_corners_bev(a), box_corners_bev(b)
        lo_a, hi_a, lo_b, hi_b = ca.min(1), ca.max(1), cb.min(1), cb.max(1)
        ext = np.clip(np.minimum(hi_a[ii], hi_b[jj]) - np.maximum(lo_a[ii], lo_b[jj]), 0.0, None)
        bound = ext[:, 0] * ext[:, 1]
        area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
        ok = bound / np.maximum(area_a[ii] + area_b[jj] - bound, 1e-12) >= min_iou
        k, ii, jj = k[ok], ii[ok], jj[ok]
    if len(k):
        out[k] = pair_iou(a[ii], b[jj])
    return out
