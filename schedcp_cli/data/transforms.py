"""Rigid transforms between the sensor, agent-body, global and ego frames (quaternions w, x, y, z)."""

from __future__ import annotations

import numpy as np


def quaternion_to_matrix(q: np.ndarray | list[float]) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_yaw(q: np.ndarray | list[float]) -> float:
    """Heading (rotation about +z) of a (w, x, y, z) quaternion."""
    r = quaternion_to_matrix(q)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def make_transform(rotation: np.ndarray, translation: np.ndarray | list[float]) -> np.ndarray:
    """4x4 homogeneous transform ``x -> R x + t``."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def invert_transform(t: np.ndarray) -> np.ndarray:
    r, p = t[:3, :3], t[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ p
    return out


def apply_transform(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (P, 3) points (float64 arithmetic, returned as float64)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ t[:3, :3].T + t[:3, 3]


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Count of points inside each oriented box. ``boxes`` (B, 7): x, y, z (centre), w, l, h, yaw; l along yaw."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if len(boxes) == 0 or len(xyz) == 0:
        return np.zeros(len(boxes), dtype=np.int32)
    xyz = np.asarray(xyz, dtype=np.float64)
    counts = np.zeros(len(boxes), dtype=np.int32)
    for i, (cx, cy, cz, w, l, h, yaw) in enumerate(boxes):
        r = max(l, w) / 2 + margin
        near = (np.abs(xyz[:, 0] - cx) <= r * 1.5) & (np.abs(xyz[:, 1] - cy) <= r * 1.5)
        if not near.any():
            continue
        p = xyz[near]
        dx, dy = p[:, 0] - cx, p[:, 1] - cy
        c, s = np.cos(yaw), np.sin(yaw)
        along = c * dx + s * dy
        across = -s * dx + c * dy
        inside = ((np.abs(along) <= l / 2 + margin) & (np.abs(across) <= w / 2 + margin)
                  & (np.abs(p[:, 2] - cz) <= h / 2 + margin))
        counts[i] = int(inside.sum())
    return counts
