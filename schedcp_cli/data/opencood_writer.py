"""Write generated scenes in the OpenCOOD layout (OPV2V, V2XSet, V2X-Real), the round trip of ``data/opencood.py``.

```
<dataroot>/{train,validate,test,select}/scene_<S>/data_protocol.yaml
<dataroot>/{train,validate,test,select}/scene_<S>/<agent id>/<FFFFFF>.yaml   lidar_pose, true_ego_pos, ego_speed, vehicles
<dataroot>/{train,validate,test,select}/scene_<S>/<agent id>/<FFFFFF>.pcd    the sweep in the sensor frame
```
Agent ids: ``id_k`` -> ``k`` (the ego ``id_1`` is the lowest non-negative id), the RSU ``id_0`` -> ``-1``. Every other
vehicle gets ``1000 + j`` in the order it first appears in the scene. Poses and points are written in CARLA's
left-handed frame (``data/carla.py``); frame numbers count 50 ms ticks from the scene's first keyframe. An agent lists
the vehicles whose centre lies within ``COMM_RANGE_M`` of its sensor, itself excepted; an agent absent from a keyframe
(it entered later or left) has no files for it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml

from ..world.records import ObjectBox, SceneRecord
from .carla import transform_to_carla_pose
from .opencood import FRAME_TICK_US, SPLIT_FOLDERS
from .pcd import write_pcd
from .transforms import make_transform

COMM_RANGE_M = 70.0  # an agent annotates the vehicles within this distance (the LiDAR's range)
ENCODINGS = ("binary", "ascii", "mixed")  # mixed: ASCII for roadside units, binary for vehicles
_FOLDER_OF_SPLIT = {split: folder for folder, split in SPLIT_FOLDERS.items()}


def agent_id(name: str) -> int:
    """The OpenCOOD id of a V2X-Sim-named agent: ``id_0`` (the RSU) -> -1, ``id_k`` -> k."""
    k = int(name.split("_")[1])
    return -1 if k == 0 else k


def _pose(translation: np.ndarray, yaw: float) -> list[float]:
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return transform_to_carla_pose(make_transform(rot, translation))


def _vehicle(box: ObjectBox) -> dict[str, list[float] | float]:
    """One ``vehicles`` entry: ``location`` on the ground under the box, ``center`` the offset up to its middle."""
    w, length, h = (float(v) for v in box.size)
    x, y, z = (float(v) for v in box.center)
    return {"location": [x, -y, z - h / 2], "center": [0.0, 0.0, h / 2], "angle": [0.0, float(-np.degrees(box.yaw)), 0.0],
            "extent": [length / 2, w / 2, h / 2], "speed": float(np.linalg.norm(box.velocity[:2]) * 3.6)}


class OpenCOODWriter:
    """Writes each scene's folders at :meth:`add_scene`; nothing is kept in memory between scenes."""

    def __init__(self, dataroot: str | Path, encoding: str = "binary"):
        if encoding not in ENCODINGS:
            raise ValueError(f"unknown PCD encoding {encoding!r}; one of {ENCODINGS}")
        self.root = Path(dataroot)
        self.encoding = encoding
        self.root.mkdir(parents=True, exist_ok=True)

    def add_scene(self, scene: SceneRecord) -> None:
        folder = self.root / _FOLDER_OF_SPLIT[scene.split] / scene.name
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "data_protocol.yaml").write_text(yaml.safe_dump(
            {"description": scene.description, "writer": "schedcp synthetic world", "frame_tick_s": FRAME_TICK_US / 1e6},
            sort_keys=True))
        own = {spec.instance_token: agent_id(spec.name) for spec in scene.agents if spec.instance_token}
        ids: dict[str, int] = {}
        sensor = {spec.name: np.asarray(spec.sensor_translation, np.float64) for spec in scene.agents}
        t0 = scene.keyframes[0].timestamp_us if scene.keyframes else 0
        for kf in scene.keyframes:
            frame = int(round((kf.timestamp_us - t0) / FRAME_TICK_US))
            vehicles = [b for b in kf.boxes if b.category.startswith("vehicle.")]
            for b in vehicles:
                if b.instance_token not in own and b.instance_token not in ids:
                    ids[b.instance_token] = 1000 + len(ids)
            for name, af in kf.agents.items():
                aid = agent_id(name)
                adir = folder / str(aid)
                adir.mkdir(exist_ok=True)
                origin = af.translation + sensor[name]
                listed = {}
                for b in vehicles:
                    vid = own.get(b.instance_token, ids.get(b.instance_token))
                    if vid != aid and np.hypot(*(b.center[:2] - origin[:2])) <= COMM_RANGE_M:
                        listed[int(vid)] = _vehicle(b)  # type: ignore[arg-type]
                own_box = next((b for b in vehicles if own.get(b.instance_token) == aid), None)
                doc = {"lidar_pose": _pose(origin, af.yaw), "true_ego_pos": _pose(af.translation, af.yaw),
                       "ego_speed": float(np.linalg.norm(own_box.velocity[:2]) * 3.6) if own_box else 0.0,
                       "vehicles": listed}
                (adir / f"{frame:06d}.yaml").write_text(yaml.safe_dump(doc, sort_keys=True))
                pts = np.asarray(af.points, np.float32)[:, :4].copy()
                pts[:, 1] = -pts[:, 1]
                encoding = self.encoding if self.encoding != "mixed" else ("ascii" if aid < 0 else "binary")
                write_pcd(adir / f"{frame:06d}.pcd", pts, encoding)

    def close(self) -> None:
        (self.root / "layout.json").write_text(json.dumps({"layout": "opencood", "writer": "schedcp synthetic world"}))


__all__ = ["OpenCOODWriter", "agent_id", "COMM_RANGE_M", "ENCODINGS"]
