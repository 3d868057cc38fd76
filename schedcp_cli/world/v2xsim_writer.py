"""Write generated scenes in the real V2X-Sim 2.0 layout (nuScenes tables + ``sweeps/LIDAR_TOP_id_k/*.pcd.bin``).

The layout, so that :mod:`schedcp_cli.data.v2xsim` reads the synthetic world through the same code path as a real copy:

```
<dataroot>/<version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,sample_annotation,
                      sample_data,scene,sensor,visibility}.json
<dataroot>/<version>/split.json         {"train": [scene names], "val": [...], "test": [...], "select": [...]}  (our extension)
<dataroot>/<version>/world_map.json     buildings and lanes per scene, for plots                  (our extension)
<dataroot>/sweeps/LIDAR_TOP_id_<k>/scene_<S>_<FFFFFF>.pcd.bin   float32 x 5 per point, sensor frame
```
Quaternions are (w, x, y, z); timestamps are microseconds; annotations are in the global frame; ``size`` is
(w, l, h) as in nuScenes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..io import confined_path
from .records import SceneRecord

TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
    "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)


def yaw_to_quaternion(yaw: float) -> list[float]:
    """Rotation about +z by ``yaw`` as a (w, x, y, z) unit quaternion."""
    return [float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0))]


def _token(*parts: object) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


class V2XSimWriter:
    """Accumulates tables scene by scene (point clouds are written immediately) and writes the JSON at ``close``."""

    def __init__(self, dataroot: str | Path, version: str, map_name: str = "synthetic-intersection"):
        self.root = Path(dataroot)
        self.version = version
        self.meta = confined_path(self.root, version, "[preprocess.world] version")
        self.meta.mkdir(parents=True, exist_ok=True)
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.split: dict[str, list[str]] = {"train": [], "val": [], "test": []}  # "select" joins when it has scenes
        self.world_maps: dict[str, dict] = {}
        self._sensor_tokens: dict[str, str] = {}
        self._category_tokens: dict[str, str] = {}
        self._instances: dict[str, dict] = {}
        self._last_ann: dict[str, dict] = {}
        self.log_token = _token("log", map_name)
        self.tables["log"].append({"token": self.log_token, "logfile": "", "vehicle": "synthetic",
                                   "date_captured": "2026-01-01", "location": map_name})
        self.tables["map"].append({"token": _token("map", map_name), "log_tokens": [self.log_token],
                                   "category": "semantic_prior", "filename": ""})
        self.tables["visibility"] = [
            {"token": str(i + 1), "level": lvl, "description": f"visibility of whole object is {lvl}"}
            for i, lvl in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"])
        ]
        self.tables["attribute"] = [
            {"token": _token("attr", n), "name": n, "description": n}
            for n in ("vehicle.moving", "vehicle.parked", "vehicle.stopped")
        ]

    # ----------------------------------------------------------------------------------------------------------------
    def _sensor(self, agent: str) -> str:
        if agent not in self._sensor_tokens:
            tok = _token("sensor", agent)
            self._sensor_tokens[agent] = tok
            self.tables["sensor"].append({"token": tok, "channel": f"LIDAR_TOP_{agent}", "modality": "lidar"})
        return self._sensor_tokens[agent]

    def _category(self, name: str) -> str:
        if name not in self._category_tokens:
            tok = _token("category", name)
            self._category_tokens[name] = tok
            self.tables["category"].append({"token": tok, "name": name, "description": name})
        return self._category_tokens[name]

    def add_scene(self, scene: SceneRecord) -> None:
        """Write the scene's point clouds now and queue its table rows."""
        sname = scene.name
        scene_tok = _token("scene", sname)
        calib: dict[str, str] = {}
        for spec in scene.agents:
            tok = _token("calib", sname, spec.name)
            calib[spec.name] = tok
            self.tables["calibrated_sensor"].append({
                "token": tok, "sensor_token": self._sensor(spec.name),
                "translation": [float(v) for v in spec.sensor_translation],
                "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": [],
            })
        sample_tokens = [_token("sample", sname, i) for i in range(len(scene.keyframes))]
        last_sd: dict[str, dict] = {}
        for i, kf in enumerate(scene.keyframes):
            stok = sample_tokens[i]
            self.tables["sample"].append({
                "token": stok, "timestamp": int(kf.timestamp_us), "scene_token": scene_tok,
                "prev": sample_tokens[i - 1] if i > 0 else "",
                "next": sample_tokens[i + 1] if i + 1 < len(scene.keyframes) else "",
            })
            for agent, af in kf.agents.items():
                rel = f"sweeps/LIDAR_TOP_{agent}/{sname}_{i:06d}.pcd.bin"
                path = self.root / rel
                path.parent.mkdir(parents=True, exist_ok=True)
                pts = np.ascontiguousarray(af.points, dtype=np.float32).reshape(-1, 5)
                pts.tofile(path)
                ep_tok = _token("ego_pose", sname, agent, i)
                self.tables["ego_pose"].append({
                    "token": ep_tok, "timestamp": int(kf.timestamp_us),
                    "rotation": yaw_to_quaternion(af.yaw), "translation": [float(v) for v in af.translation],
                })
                sd = {
                    "token": _token("sd", sname, agent, i), "sample_token": stok, "ego_pose_token": ep_tok,
                    "calibrated_sensor_token": calib[agent], "timestamp": int(kf.timestamp_us),
                    "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0, "filename": rel,
                    "prev": "", "next": "",
                }
                if agent in last_sd:
                    sd["prev"] = last_sd[agent]["token"]
                    last_sd[agent]["next"] = sd["token"]
                last_sd[agent] = sd
                self.tables["sample_data"].append(sd)
            for box in kf.boxes:
                self._annotate(stok, box)
        self.tables["scene"].append({
            "token": scene_tok, "log_token": self.log_token, "nbr_samples": len(scene.keyframes),
            "first_sample_token": sample_tokens[0] if sample_tokens else "",
            "last_sample_token": sample_tokens[-1] if sample_tokens else "",
            "name": sname, "description": scene.description,
        })
        self.split.setdefault(scene.split, []).append(sname)
        wm = asdict(scene.world_map)
        self.world_maps[sname] = wm

    def _annotate(self, sample_token: str, box) -> None:
        inst = self._instances.get(box.instance_token)
        if inst is None:
            inst = {"token": box.instance_token, "category_token": self._category(box.category),
                    "nbr_annotations": 0, "first_annotation_token": "", "last_annotation_token": ""}
            self._instances[box.instance_token] = inst
            self.tables["instance"].append(inst)
        tok = _token("ann", sample_token, box.instance_token)
        attr = "vehicle.parked" if box.parked else (
            "vehicle.moving" if float(np.linalg.norm(box.velocity[:2])) > 0.2 else "vehicle.stopped")
        ann = {
            "token": tok, "sample_token": sample_token, "instance_token": box.instance_token,
            "visibility_token": "4", "attribute_tokens": [_token("attr", attr)],
            "translation": [float(v) for v in box.center], "size": [float(v) for v in box.size],
            "rotation": yaw_to_quaternion(box.yaw), "prev": "", "next": "",
            "num_lidar_pts": -1, "num_radar_pts": 0,
        }
        prev = self._last_ann.get(box.instance_token)
        if prev is not None:
            ann["prev"] = prev["token"]
            prev["next"] = tok
        else:
            inst["first_annotation_token"] = tok
        inst["last_annotation_token"] = tok
        inst["nbr_annotations"] += 1
        self._last_ann[box.instance_token] = ann
        self.tables["sample_annotation"].append(ann)

    def close(self) -> None:
        for name in TABLES:
            (self.meta / f"{name}.json").write_text(json.dumps(self.tables[name], indent=0))
        (self.meta / "split.json").write_text(json.dumps(self.split, indent=1))
        (self.meta / "world_map.json").write_text(json.dumps(self.world_maps))


def write_v2xsim(dataroot: str | Path, version: str, scenes: Iterable[SceneRecord]) -> Path:
    """Write ``scenes`` under ``dataroot`` in the V2X-Sim 2.0 layout; returns the metadata folder."""
    writer = V2XSimWriter(dataroot, version)
    for scene in scenes:
        writer.add_scene(scene)
    writer.close()
    return writer.meta
