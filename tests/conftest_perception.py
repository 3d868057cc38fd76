"""A tiny ``frames.h5`` written with h5py exactly as docs/cache.md specifies (test fixture, not library code)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np


def _box_surface_points(box: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    x, y, z, w, l, h, yaw = box
    u = rng.uniform(-0.5, 0.5, size=(n, 3)) * np.array([l, w, h])
    side = rng.integers(0, 3, size=n)  # put each point on a face: front/back, left/right or top
    u[side == 0, 0] = np.sign(u[side == 0, 0] + 1e-9) * l / 2
    u[side == 1, 1] = np.sign(u[side == 1, 1] + 1e-9) * w / 2
    u[side == 2, 2] = h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    px = x + u[:, 0] * c - u[:, 1] * s
    py = y + u[:, 0] * s + u[:, 1] * c
    return np.stack([px, py, z + u[:, 2], np.full(n, 0.5)], axis=1)


def write_frames_fixture(path: Path, *, num_frames: int = 6, num_collaborators: int = 2,
                         splits: list[int] | None = None, bev_range: float = 32.0, seed: int = 0,
                         schema_version: int = 1, boxes_per_frame: int = 4) -> Path:
    """Frames where each agent sees the boxes within 30 m of it (points on their faces) plus some ground."""
    rng = np.random.default_rng(seed)
    a = num_collaborators + 1
    splits = splits if splits is not None else ([0] * (num_frames - 2) + [2, 2])
    pose = np.zeros((num_frames, a, 4), np.float32)
    present = np.ones((num_frames, a), bool)
    pts_all, offs = [], [0]
    boxes_all, box_offs, box_np, box_agent, box_inst = [], [0], [], [], []
    for f in range(num_frames):
        pose[f, 1:, 0] = rng.uniform(-25, 25, num_collaborators)
        pose[f, 1:, 1] = rng.uniform(-25, 25, num_collaborators)
        pose[f, :, 2] = 0.0
        pose[f, :, 3] = rng.uniform(-np.pi, np.pi, a)
        pose[f, 0] = 0
        nb = boxes_per_frame if f % 3 else 0  # some frames without GT
        boxes = np.zeros((nb, 7), np.float32)
        if nb:
            boxes[:, 0] = rng.uniform(-28, 28, nb)
            boxes[:, 1] = rng.uniform(-28, 28, nb)
            boxes[:, 3] = rng.uniform(1.7, 2.1, nb)
            boxes[:, 4] = rng.uniform(4.0, 5.0, nb)
            boxes[:, 5] = rng.uniform(1.4, 1.8, nb)
            boxes[:, 2] = boxes[:, 5] / 2
            boxes[:, 6] = rng.uniform(-np.pi, np.pi, nb)
        nump = np.zeros((nb, a), np.int32)
        for ag in range(a):
            chunks = [np.stack([rng.uniform(-bev_range, bev_range, 300), rng.uniform(-bev_range, bev_range, 300),
                                rng.normal(0, 0.02, 300), np.full(300, 0.2)], axis=1)]
            for b in range(nb):
                if np.hypot(*(boxes[b, :2] - pose[f, ag, :2])) < 30:
                    p = _box_surface_points(boxes[b], rng, 60)
                    chunks.append(p)
                    nump[b, ag] = 60
            p = np.concatenate(chunks).astype(np.float16)
            pts_all.append(p)
            offs.append(offs[-1] + len(p))
        boxes_all.append(boxes)
        box_offs.append(box_offs[-1] + nb)
        box_np.append(nump)
        box_agent += [-1] * nb
        box_inst += [f"inst-{f}-{b}".encode() for b in range(nb)]
    with h5py.File(path, "w") as h5:
        h5["frames/scene"] = np.zeros(num_frames, np.int32)
        h5["frames/keyframe"] = np.arange(num_frames, dtype=np.int32)
        h5["frames/split"] = np.asarray(splits, np.uint8)
        h5["frames/timestamp_us"] = (np.arange(num_frames) * 200_000).astype(np.int64)
        h5["frames/token"] = np.array([f"tok{f}".encode() for f in range(num_frames)])
        h5["agents/present"] = present
        h5["agents/pose"] = pose
        h5["agents/global_pose"] = pose.astype(np.float64)
        h5["agents/velocity"] = np.zeros((num_frames, a, 3), np.float32)
        h5["agents/sensor_height"] = np.full((num_frames, a), 1.8, np.float32)
        h5["points/data"] = np.concatenate(pts_all).astype(np.float16)
        h5["points/offsets"] = np.asarray(offs, np.int64)
        h5["boxes/data"] = (np.concatenate(boxes_all) if boxes_all else np.zeros((0, 7))).astype(np.float32)
        h5["boxes/offsets"] = np.asarray(box_offs, np.int64)
        h5["boxes/num_points"] = np.concatenate(box_np).astype(np.int32).reshape(-1, a)
        h5["boxes/agent"] = np.asarray(box_agent, np.int8)
        h5["boxes/instance"] = np.array(box_inst, dtype="S") if box_inst else np.zeros(0, "S8")
        h5.attrs["schema_version"] = schema_version
        h5.attrs["config"] = json.dumps({"fixture": True, "seed": seed})
        h5.attrs["input_hash"] = f"fixture-{seed}-{num_frames}"
        h5.attrs["package_version"] = "0.1.0"
        h5.attrs["dataset"] = path.parent.name
        h5.attrs["agent_names"] = json.dumps([f"id_{i + 1}" for i in range(a)])
        h5.attrs["agent_kinds"] = json.dumps(["vehicle"] * a)
        h5.attrs["bev_range_m"] = bev_range
        h5.attrs["z_range_m"] = json.dumps([-1.0, 4.0])
    return path
