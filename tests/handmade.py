"""A small hand-made scene (no ray casting) whose geometry is known exactly, for reader and transform tests."""

from __future__ import annotations

import numpy as np

from schedcp_cli.world.records import AgentFrame, AgentSpec, KeyframeRecord, ObjectBox, SceneRecord, WorldMap


def _global_to_sensor(xyz: np.ndarray, translation: np.ndarray, yaw: float, sensor: tuple) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    d = xyz - translation
    body = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    return body - np.asarray(sensor)


def box_surface_points(center, size, yaw, n: int, rng) -> np.ndarray:
    """``n`` points strictly inside an oriented box (global frame)."""
    w, l, h = size
    local = rng.uniform(-0.45, 0.45, size=(n, 3)) * np.array([l, w, h])
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], axis=1)
    return np.concatenate([xy, local[:, 2:3]], axis=1) + np.asarray(center)


def handmade_scene(index: int = 1, split: str = "train", frames: int = 2, seed: int = 0,
                   ego_yaw: float = 0.7) -> SceneRecord:
    """Ego ``id_1`` at (100, 50) heading ``ego_yaw``, CAV ``id_2`` 15 m ahead of it, RSU ``id_0`` on a pole.

    One target car 10 m to the ego's left; the ego sees 40 of its points, the CAV 25, the RSU none. Each keyframe the
    vehicles move 1 m along their heading (5 m/s at 5 Hz).
    """
    rng = np.random.default_rng(seed)
    agents = [AgentSpec("id_0", "rsu", (0.0, 0.0, 5.5)),
              AgentSpec("id_1", "vehicle", (0.0, 0.0, 1.9), instance_token="inst-ego"),
              AgentSpec("id_2", "vehicle", (0.0, 0.0, 1.9), instance_token="inst-cav")]
    fwd = np.array([np.cos(ego_yaw), np.sin(ego_yaw), 0.0])
    left = np.array([-np.sin(ego_yaw), np.cos(ego_yaw), 0.0])
    keyframes = []
    for k in range(frames):
        ego_t = np.array([100.0, 50.0, 0.0]) + fwd * k
        cav_t = ego_t + 15.0 * fwd
        rsu_t = np.array([90.0, 60.0, 0.0])
        target_c = ego_t + 10.0 * left + np.array([0, 0, 0.8])
        size = np.array([1.9, 4.5, 1.6])
        boxes = [
            ObjectBox("inst-ego", "vehicle.car", ego_t + np.array([0, 0, 0.8]), size, ego_yaw, fwd * 5.0),
            ObjectBox("inst-cav", "vehicle.car", cav_t + np.array([0, 0, 0.8]), size, ego_yaw, fwd * 5.0),
            ObjectBox("inst-target", "vehicle.car", target_c, size, ego_yaw, fwd * 5.0),
            ObjectBox("inst-ped", "human.pedestrian.adult", ego_t + 5 * left, np.array([0.6, 0.6, 1.7]), 0.0),
        ]
        ground = np.concatenate([rng.uniform(-20, 20, (200, 2)), np.full((200, 1), -0.2)], axis=1) + ego_t
        frames_ = {}
        for spec, t, yaw, n_target in ((agents[1], ego_t, ego_yaw, 40), (agents[2], cav_t, ego_yaw, 25),
                                       (agents[0], rsu_t, 0.0, 0)):
            pts = [ground]
            if n_target:
                pts.append(box_surface_points(target_c, size, ego_yaw, n_target, rng))
            g = np.concatenate(pts)
            sensor = _global_to_sensor(g, t, yaw, spec.sensor_translation)
            intensity = rng.uniform(0, 1, (len(g), 1))
            ring = rng.integers(0, 32, (len(g), 1)).astype(np.float64)
            frames_[spec.name] = AgentFrame(t, yaw, np.concatenate([sensor, intensity, ring], 1).astype(np.float32))
        keyframes.append(KeyframeRecord(timestamp_us=1_000_000 + 200_000 * k, agents=frames_, boxes=boxes))
    wm = WorldMap("handmade", buildings=[(80.0, 80.0, 90.0, 90.0, 20.0)], lanes=[[(0.0, 0.0), (1.0, 1.0)]],
                  road_half_width=7.0)
    return SceneRecord(name=f"scene_{index}", index=index, description="hand-made", split=split, agents=agents,
                       keyframes=keyframes, world_map=wm)
