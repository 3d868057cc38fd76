"""Small rigid-body helpers shared by the world generator, the ray caster and the occlusion statistics.

All transforms are yaw-only (rotation about z), as in V2X-Sim's ground vehicles and pole-mounted RSU: an agent's body
frame is the global frame rotated by the agent's yaw and shifted to its body origin; the LiDAR sensor frame is the body
frame shifted by ``sensor_translation`` (see :mod:`schedcp_cli.world.records`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .records import AgentFrame, AgentSpec, ObjectBox

BOX_COLUMNS = ("cx", "cy", "cz", "w", "l", "h", "yaw")  # layout of the (M, 7) oriented-box arrays used everywhere


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def sensor_to_global(points_xyz: np.ndarray, translation: np.ndarray, yaw: float,
                     sensor_translation: Sequence[float]) -> np.ndarray:
    """Sensor-frame points (P, 3) to the global frame: p_g = R(yaw) (p_s + t_sensor) + t_body."""
    body = np.asarray(points_xyz, dtype=np.float64) + np.asarray(sensor_translation, dtype=np.float64)
    out = np.empty_like(body)
    c, s = np.cos(yaw), np.sin(yaw)
    out[:, 0] = c * body[:, 0] - s * body[:, 1] + translation[0]
    out[:, 1] = s * body[:, 0] + c * body[:, 1] + translation[1]
    out[:, 2] = body[:, 2] + translation[2]
    return out


def global_to_body(points_xyz: np.ndarray, translation: np.ndarray, yaw: float) -> np.ndarray:
    """Global-frame points (P, 3) to an agent's body frame: p_b = R(yaw)^T (p_g - t_body)."""
    d = np.asarray(points_xyz, dtype=np.float64) - np.asarray(translation, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(d)
    out[:, 0] = c * d[:, 0] + s * d[:, 1]
    out[:, 1] = -s * d[:, 0] + c * d[:, 1]
    out[:, 2] = d[:, 2]
    return out


def agent_points_global(frame: AgentFrame, spec: AgentSpec) -> np.ndarray:
    """An agent's LiDAR points (sensor frame, :class:`AgentFrame`) as (P, 3) float64 global coordinates."""
    return sensor_to_global(frame.points[:, :3], frame.translation, frame.yaw, spec.sensor_translation)


def boxes_to_array(boxes: Sequence[ObjectBox]) -> np.ndarray:
    """ObjectBoxes to the (M, 7) array ``cx, cy, cz, w, l, h, yaw`` (global frame)."""
    if len(boxes) == 0:
        return np.zeros((0, 7))
    return np.array([[*b.center, *b.size, b.yaw] for b in boxes], dtype=np.float64)


def box_corners_xy(boxes: np.ndarray) -> np.ndarray:
    """The four footprint corners (M, 4, 2) of oriented boxes (M, 7); length ``l`` runs along the heading."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    hl, hw = boxes[:, 4] / 2.0, boxes[:, 3] / 2.0
    local = np.stack([np.stack([hl, hw], 1), np.stack([-hl, hw], 1),
                      np.stack([-hl, -hw], 1), np.stack([hl, -hw], 1)], axis=1)  # (M, 4, 2)
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + boxes[:, 0:1]
    y = s * local[..., 0] + c * local[..., 1] + boxes[:, 1:2]
    return np.stack([x, y], axis=-1)


def points_in_boxes_count(points_xyz: np.ndarray, boxes: np.ndarray, inflate_m: float = 0.1,
                          ground_margin_m: float = 0.15) -> np.ndarray:
    """Number of points inside each oriented box (M, 7), all in one frame.

    The box is inflated by ``inflate_m`` horizontally and at the top, so that returns lying on a face (with range noise)
    still count; its lowest ``ground_margin_m`` is excluded, so that ground returns around a box resting on the road
    are never counted as hits on the box.
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    counts = np.zeros(len(boxes), dtype=np.int64)
    if len(pts) == 0 or len(boxes) == 0:
        return counts
    reach = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) + inflate_m
    for m, (cx, cy, cz, w, l, h, yaw) in enumerate(boxes):
        dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
        near = (np.abs(dx) <= reach[m]) & (np.abs(dy) <= reach[m])
        if not near.any():
            continue
        dx, dy, z = dx[near], dy[near], pts[near, 2]
        c, s = np.cos(yaw), np.sin(yaw)
        u = c * dx + s * dy  # along the heading
        v = -s * dx + c * dy  # across
        inside = ((np.abs(u) <= l / 2 + inflate_m) & (np.abs(v) <= w / 2 + inflate_m)
                  & (z >= cz - h / 2 + ground_margin_m) & (z <= cz + h / 2 + inflate_m))
        counts[m] = int(inside.sum())
    return counts
