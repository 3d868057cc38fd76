"""CARLA's left-handed world frame (x forward, y right, z up; angles in degrees) to this toolkit's right-handed one.

The OpenCOOD datasets (OPV2V, V2XSet, V2X-Real) store every pose as ``[x, y, z, roll, yaw, pitch]`` in CARLA's world
frame, the rotation composed as Unreal does it: yaw about z, then pitch about y, then roll about x, each with the
left-handed sign (a positive yaw turns the nose towards +y, the right; a positive pitch lifts it; a positive roll lowers
the right side). This toolkit's frames are right-handed (x forward, y left, z up, yaw counter-clockwise in radians;
``world/records.py``). The two are one mirror apart, ``S = diag(1, -1, 1)``: a point ``p`` is ``S p`` and a transform
``T`` is ``S T S``. Under that mirror a rotation about z or x changes sign and one about y does not, so the CARLA pose is
``Rz(-yaw) Ry(-pitch) Rx(roll)`` in the right-handed frame.
"""

from __future__ import annotations

import numpy as np

MIRROR = np.diag([1.0, -1.0, 1.0])  # left-handed <-> right-handed (y flips)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def carla_pose_to_transform(pose: list[float] | np.ndarray) -> np.ndarray:
    """4x4 right-handed transform of a CARLA ``[x, y, z, roll, yaw, pitch]`` pose (metres, degrees)."""
    x, y, z, roll, yaw, pitch = (float(v) for v in pose)
    t = np.eye(4)
    t[:3, :3] = _rz(-np.radians(yaw)) @ _ry(-np.radians(pitch)) @ _rx(np.radians(roll))
    t[:3, 3] = [x, -y, z]
    return t


def transform_to_carla_pose(t: np.ndarray) -> list[float]:
    """The CARLA ``[x, y, z, roll, yaw, pitch]`` of a right-handed 4x4 transform (the inverse of
    :func:`carla_pose_to_transform` for pitch within (-90, 90) degrees)."""
    r = t[:3, :3]
    pitch = np.arcsin(np.clip(r[2, 0], -1.0, 1.0))  # R[2, 0] = sin(pitch) for Rz(-yaw) Ry(-pitch) Rx(roll)
    yaw = -np.arctan2(r[1, 0], r[0, 0])
    roll = np.arctan2(r[2, 1], r[2, 2])
    return [float(t[0, 3]), float(-t[1, 3]), float(t[2, 3]),
            float(np.degrees(roll)), float(np.degrees(yaw)), float(np.degrees(pitch))]


def carla_points_to_right_handed(points: np.ndarray) -> np.ndarray:
    """(P, >=3) points of a left-handed sensor frame in the right-handed one (y flips; other columns kept)."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, 1] = -out[:, 1]
    return out


__all__ = ["carla_pose_to_transform", "transform_to_carla_pose", "carla_points_to_right_handed", "MIRROR"]
