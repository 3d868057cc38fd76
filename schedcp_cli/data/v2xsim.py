"""Reader for the V2X-Sim 2.0 layout (nuScenes tables); the real dataset and the synthetic world share this path.

What it does, per keyframe (``sample``):
- finds every agent's ``LIDAR_TOP_id_<k>`` sweep through ``sample_data`` -> ``calibrated_sensor`` -> ``sensor``;
- resolves the file through ``sample_data.filename`` and reads float32 x 5 points (x, y, z, intensity, ring);
- brings the points sensor -> agent body (``calibrated_sensor``) -> global (``ego_pose``) -> ego body frame;
- takes ``vehicle.*`` annotations (global frame) into the ego frame as (x, y, z, w, l, h, yaw) boxes.

Agents: ``id_0`` is the RSU, ``id_1``.. the vehicles. The ego is a parameter (default ``id_1``, the first vehicle);
collaborators are the other vehicles in id order, then the RSU, up to ``max_collaborators``.
Split: ``<version>/split.json`` when present (the synthetic world writes one), else the official V2X-Sim split.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError
from ..io import confined_path, sha256_bytes
from .frames import SPLITS
from .transforms import (
    apply_transform,
    invert_transform,
    make_transform,
    quaternion_to_matrix,
    quaternion_yaw,
    wrap_angle,
)

FLOAT16_MAX = float(np.finfo(np.float16).max)  # 65504: the largest value frames.h5's points hold

REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                   "sample_annotation", "instance", "category")
OPTIONAL_TABLES = ("attribute", "log", "map", "visibility")
OFFICIAL_SPLIT = {
    "val": {1, 3, 4, 63, 65, 68, 76, 78, 79, 84},
    "test": {5, 8, 19, 27, 28, 29, 91, 92, 96, 97},
}
POINT_DIM = 5
SPLIT_KEYS = "|".join(f"'{s}'" for s in SPLITS)  # split.json's keys, for its errors
RSU_AGENT = "id_0"
_CHANNEL_RE = re.compile(r"^LIDAR_TOP_(id_\d+)$")


def official_split(scene_number: int) -> str:
    """The official V2X-Sim 2.0 split of a scene number."""
    for name, scenes in OFFICIAL_SPLIT.items():
        if scene_number in scenes:
            return name
    return "train"


def scene_number(name: str) -> int:
    m = re.search(r"(\d+)\s*$", name)
    if not m:
        raise DataError(f"scene name '{name}' carries no scene number")
    if len(m.group(1).lstrip("0")) > 9:  # frames.h5 stores scene numbers as int32
        raise DataError(f"scene name '{name[:60]}': the scene number has more than 9 digits")
    return int(m.group(1))


def agent_sort_key(agent: str) -> int:
    return int(agent.split("_")[1])


def read_pcd_bin(path: Path) -> np.ndarray:
    """Read a V2X-Sim ``.pcd.bin`` (float32 x 5 per point). Raises DataError on a missing or truncated file."""
    if not path.is_file():
        raise DataError(f"{path}: point cloud file not found")
    size = path.stat().st_size
    if size % (4 * POINT_DIM) != 0:
        raise DataError(f"{path}: size {size} bytes is not a multiple of {4 * POINT_DIM} (float32 x {POINT_DIM})")
    return np.fromfile(path, dtype=np.float32).reshape(-1, POINT_DIM)


@dataclass
class AgentSweep:
    agent: str
    points_sensor: np.ndarray  # (P, 5) float32 as stored
    sensor_to_body: np.ndarray  # 4x4
    body_to_global: np.ndarray  # 4x4
    filename: str


@dataclass
class Keyframe:
    token: str
    scene_name: str
    scene_number: int
    index: int  # keyframe index within the scene
    timestamp_us: int
    split: str
    sweeps: dict[str, AgentSweep]
    boxes_global: np.ndarray  # (B, 7): x, y, z, w, l, h, yaw in the global frame
    box_instances: list[str] = field(default_factory=list)


@dataclass
class ReadWarnings:
    """Counted problems a real dataset may have; each skipped or repaired, never silently."""

    missing_agent_sweeps: int = 0
    frames_without_ego: int = 0
    empty_point_clouds: int = 0
    nonfinite_points: int = 0
    frames_without_boxes: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)

    def total(self) -> int:
        return sum(self.__dict__.values())


class V2XSimDataset:
    """The tables of one V2X-Sim 2.0 copy, indexed; iterate keyframes with :meth:`keyframes`."""

    def __init__(self, dataroot: str | Path, version: str = "v2.0-mini"):
        self.root = Path(dataroot)
        self.version = version
        if not self.root.is_dir():
            raise DataError(f"--dataroot {self.root}: directory not found")
        self.meta = confined_path(self.root, version, "--version")
        if not self.meta.is_dir():
            found = sorted(p.name for p in self.root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
            hint = f"versions found: {', '.join(found)}" if found else "no version folder with scene.json found"
            raise DataError(f"--version {version}: no folder {self.meta}", hint=hint)
        self.tables: dict[str, list[dict[str, Any]]] = {}
        for name in REQUIRED_TABLES:
            self.tables[name] = self._load_table(name, required=True)
        for name in OPTIONAL_TABLES:
            self.tables[name] = self._load_table(name, required=False)
        self._index()
        self.split_map = self._load_split()

    # ----------------------------------------------------------------------------------------------------------------
    def table_path(self, name: str) -> Path:
        return self.meta / f"{name}.json"

    def _load_table(self, name: str, required: bool) -> list[dict[str, Any]]:
        path = self.table_path(name)
        if not path.is_file():
            if required:
                raise DataError(f"{path}: required table '{name}' is missing")
            return []
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
        except UnicodeDecodeError:
            raise DataError(f"{path}: not UTF-8 text") from None
        if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
            raise DataError(f"{path}: expected a JSON list of records")
        return data

    def _by_token(self, name: str) -> dict[str, dict[str, Any]]:
        path = self.table_path(name)
        out: dict[str, dict[str, Any]] = {}
        for i, rec in enumerate(self.tables[name]):
            if "token" not in rec:
                raise DataError(f"{path}: record {i} has no 'token'")
            if not isinstance(rec["token"], str):
                raise DataError(f"{path}: record {i} has a 'token' of type {type(rec['token']).__name__}, "
                                "expected a string")
            if rec["token"] in out:  # a second record of one token would silently replace the first (a frame lost)
                raise DataError(f"{path}: records {list(out).index(rec['token'])} and {i} share the token "
                                f"{rec['token'][:40]!r}", hint="every record of a table needs its own token")
            out[rec["token"]] = rec
        return out

    def _field(self, table: str, rec: dict[str, Any], key: str, kind: str | None = None) -> Any:
        """``rec[key]``, a one-line DataError naming the table, the record and the key when it is missing or (with
        ``kind``: str, int, vec3, vec4, bool) of the wrong type."""
        if key not in rec:
            raise DataError(f"{self.table_path(table)}: record {rec.get('token', '?')} has no '{key}'")
        value = rec[key]
        ok = {None: lambda v: True,
              "str": lambda v: isinstance(v, str),
              "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "bool": lambda v: isinstance(v, bool),
              "vec3": lambda v: _is_vector(v, 3),
              "vec4": lambda v: _is_vector(v, 4)}[kind](value)
        if not ok:
            assert kind is not None  # kind None accepts every value
            want = {"str": "a string", "int": "an integer", "bool": "true or false",
                    "vec3": "a list of 3 finite numbers", "vec4": "a list of 4 finite numbers"}[kind]
            raise DataError(f"{self.table_path(table)}: record {rec.get('token', '?')} has '{key}' = "
                            f"{str(value)[:40]!s}, expected {want}")
        return value

    def _index(self) -> None:
        self.scene_by_token = self._by_token("scene")
        self.sample_by_token = self._by_token("sample")
        self.ego_pose_by_token = self._by_token("ego_pose")
        self.calib_by_token = self._by_token("calibrated_sensor")
        self.sensor_by_token = self._by_token("sensor")
        self.instance_by_token = self._by_token("instance")
        self.category_by_token = self._by_token("category")
        # which agent each calibrated sensor belongs to (LIDAR_TOP_id_k channels only)
        self.calib_agent: dict[str, str] = {}
        for tok, cs in self.calib_by_token.items():
            sensor = self.sensor_by_token.get(self._field("calibrated_sensor", cs, "sensor_token", "str"))
            if sensor is None:
                raise DataError(f"{self.table_path('calibrated_sensor')}: record {tok} names an unknown sensor")
            m = _CHANNEL_RE.match(str(sensor.get("channel", "")))
            if m:
                self.calib_agent[tok] = m.group(1)
        self.lidar_by_sample: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for sd in self.tables["sample_data"]:
            if "is_key_frame" in sd and not self._field("sample_data", sd, "is_key_frame", "bool"):
                continue
            ctok = self._field("sample_data", sd, "calibrated_sensor_token", "str")
            if ctok in self.calib_agent:
                self._field("sample_data", sd, "token", "str")
                self._field("sample_data", sd, "filename", "str")
                self._field("sample_data", sd, "ego_pose_token", "str")
                self.lidar_by_sample[self._field("sample_data", sd, "sample_token", "str")].append(sd)
        self.anns_by_sample: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for ann in self.tables["sample_annotation"]:
            self.anns_by_sample[self._field("sample_annotation", ann, "sample_token", "str")].append(ann)
        for scene in self.tables["scene"]:
            self._field("scene", scene, "name", "str")
            if "first_sample_token" in scene:
                self._field("scene", scene, "first_sample_token", "str")
        for rec in self.tables["sample"]:
            if "next" in rec:
                self._field("sample", rec, "next", "str")
            if "timestamp" in rec:
                self._field("sample", rec, "timestamp", "int")
        self.agents = sorted(set(self.calib_agent.values()), key=agent_sort_key)
        if not self.agents:
            raise DataError(f"{self.table_path('sensor')}: no LIDAR_TOP_id_<k> channel found")

    def _load_split(self) -> dict[str, str]:
        path = self.meta / "split.json"
        names = [self._field("scene", s, "name", "str") for s in self.tables["scene"]]
        if not path.is_file():
            return {n: official_split(scene_number(n)) for n in names}
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
        except UnicodeDecodeError:
            raise DataError(f"{path}: not UTF-8 text") from None
        if not isinstance(data, dict):
            raise DataError(f"{path}: expected {{{SPLIT_KEYS}: [scene names]}}")
        out: dict[str, str] = {}
        for split, scenes in data.items():
            if split not in SPLITS or not isinstance(scenes, list):
                raise DataError(f"{path}: expected {{{SPLIT_KEYS}: [scene names]}}, got key '{split}'")
            for s in scenes:
                out[str(s)] = split
        return {n: out.get(n, official_split(scene_number(n))) for n in names}

    # ----------------------------------------------------------------------------------------------------------------
    def collaborator_order(self, ego: str, max_collaborators: int) -> list[str]:
        """Agent slots: the ego, then the other vehicles in id order, then the RSU; at most N collaborators."""
        if ego not in self.agents:
            raise DataError(f"ego agent '{ego}' has no LiDAR channel", hint=f"agents: {', '.join(self.agents)}")
        vehicles = [a for a in self.agents if a != ego and a != RSU_AGENT]
        rsu = [RSU_AGENT] if RSU_AGENT in self.agents and ego != RSU_AGENT else []
        return [ego] + (vehicles + rsu)[:max_collaborators]

    def slot_kinds(self, slots: list[str]) -> list[str]:
        """``rsu`` for the roadside unit ``id_0``, ``vehicle`` for the others."""
        return ["rsu" if s == RSU_AGENT else "vehicle" for s in slots]

    def input_hash(self) -> str:
        """SHA-256 of every table's bytes plus the name and size of every LiDAR file the tables reference."""
        parts = []
        for p in sorted(self.meta.glob("*.json")):
            parts.append(p.name + ":" + sha256_bytes(p.read_bytes()))
        for sds in sorted(self.lidar_by_sample.items()):
            for sd in sds[1]:
                path = self.root / sd["filename"]
                size = path.stat().st_size if path.is_file() else -1
                parts.append(f"{sd['filename']}:{size}")
        return sha256_bytes("\n".join(parts).encode())

    def num_scenes(self) -> int:
        return len(self.tables["scene"])

    def scenes_in_order(self) -> list[dict[str, Any]]:
        """The scenes by number; two scenes of one number ("scene_1" and "scene_1 ", "scene_01") are refused: their
        frames would form one scene, the unit the evaluation's intervals resample."""
        by_number: dict[int, str] = {}
        for rec in self.tables["scene"]:
            name = self._field("scene", rec, "name", "str")
            n = scene_number(name)
            if n in by_number:
                raise DataError(f"{self.table_path('scene')}: scenes {by_number[n]!r} and {name!r} share the "
                                f"scene number {n}", hint="every scene needs its own number")
            by_number[n] = name
        return sorted(self.tables["scene"], key=lambda s: scene_number(s["name"]))

    def num_keyframes(self) -> int:
        return sum(len(self._scene_samples(s)) for s in self.tables["scene"])

    def _scene_samples(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        samples, tok, seen = [], scene.get("first_sample_token", ""), set()
        while tok:
            if tok in seen:
                raise DataError(f"{self.table_path('sample')}: 'next' links loop at sample {tok}")
            seen.add(tok)
            rec = self.sample_by_token.get(tok)
            if rec is None:
                raise DataError(f"{self.table_path('scene')}: scene {scene.get('name')} links to unknown sample {tok}")
            owner = rec.get("scene_token")
            if owner is not None and owner != scene.get("token"):  # a 'next' link into another scene's chain
                raise DataError(f"{self.table_path('sample')}: sample {tok} is reached from scene "
                                f"{scene.get('name')}'s chain but belongs to scene token {str(owner)[:40]}")
            samples.append(rec)
            tok = rec.get("next", "")
        return samples

    def _pose(self, table: str, rec: dict[str, Any]) -> np.ndarray:
        rot = self._field(table, rec, "rotation", "vec4")
        trans = self._field(table, rec, "translation", "vec3")
        if not np.linalg.norm(np.asarray(rot, np.float64)) > 0:
            raise DataError(f"{self.table_path(table)}: record {rec.get('token')} has a zero rotation quaternion")
        return make_transform(quaternion_to_matrix(rot), trans)

    def keyframes(self, warnings: ReadWarnings | None = None) -> Iterator[Keyframe]:
        """Every keyframe of every scene, scenes by number, keyframes in time order."""
        warnings = warnings if warnings is not None else ReadWarnings()
        claimed: dict[str, str] = {}  # sample token -> the scene whose chain reached it: no frame read twice
        for scene in self.scenes_in_order():
            name = scene["name"]
            for i, sample in enumerate(self._scene_samples(scene)):
                if sample["token"] in claimed:
                    raise DataError(f"{self.table_path('sample')}: sample {sample['token']} is in the chains of "
                                    f"scenes {claimed[sample['token']]} and {name}")
                claimed[sample["token"]] = name
                try:
                    kf = self._keyframe(name, i, sample, warnings)
                except DataError:
                    raise
                except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:  # a malformed record
                    raise DataError(f"{self.meta}: malformed record in scene {name}, sample "
                                    f"{sample.get('token', '?')} ({type(exc).__name__}: {str(exc)[:120]})") from None
                yield kf

    def _keyframe(self, name: str, i: int, sample: dict[str, Any], warnings: ReadWarnings) -> Keyframe:
        sweeps: dict[str, AgentSweep] = {}
        for sd in self.lidar_by_sample.get(sample["token"], []):
            agent = self.calib_agent[sd["calibrated_sensor_token"]]
            path = confined_path(self.root, self._field("sample_data", sd, "filename", "str"),
                                 f"{self.table_path('sample_data')}: {sd.get('token', '?')} filename")
            pts = clean_points(read_pcd_bin(path), path, warnings)
            ep = self.ego_pose_by_token.get(sd["ego_pose_token"])
            if ep is None:
                raise DataError(f"{self.table_path('sample_data')}: {sd['token']} names an unknown ego_pose")
            cs = self.calib_by_token[sd["calibrated_sensor_token"]]
            sweeps[agent] = AgentSweep(agent, pts, self._pose("calibrated_sensor", cs),
                                       self._pose("ego_pose", ep), sd["filename"])
        boxes, instances = [], []
        for ann in self.anns_by_sample.get(sample["token"], []):
            inst = self.instance_by_token.get(self._field("sample_annotation", ann, "instance_token", "str"))
            cat = self.category_by_token.get(self._field("instance", inst, "category_token", "str")) \
                if inst else None
            if cat is None or not str(cat.get("name", "")).startswith("vehicle."):
                continue
            t = self._field("sample_annotation", ann, "translation", "vec3")
            s = self._field("sample_annotation", ann, "size", "vec3")
            if min(s) <= 0:  # a box of no extent matches no anchor: pretraining would see no positive
                raise DataError(f"{self.table_path('sample_annotation')}: record {ann.get('token', '?')} has size "
                                f"{[float(x) for x in s]}: every side must be > 0 m")
            rot = self._field("sample_annotation", ann, "rotation", "vec4")
            if not np.linalg.norm(np.asarray(rot, np.float64)) > 0:
                raise DataError(f"{self.table_path('sample_annotation')}: record {ann.get('token', '?')} "
                                "has a zero rotation quaternion")
            yaw = quaternion_yaw(rot)
            boxes.append([t[0], t[1], t[2], s[0], s[1], s[2], yaw])
            instances.append(ann["instance_token"])
        return Keyframe(
            token=sample["token"], scene_name=name, scene_number=scene_number(name), index=i,
            timestamp_us=int(sample.get("timestamp", 0)), split=self.split_map[name], sweeps=sweeps,
            boxes_global=np.asarray(boxes, dtype=np.float64).reshape(-1, 7), box_instances=instances,
        )


def clean_points(pts: np.ndarray, path: Path, warnings: ReadWarnings) -> np.ndarray:
    """A sweep without its non-finite points (counted); an intensity frames.h5 cannot hold is refused naming ``path``."""
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        warnings.nonfinite_points += int((~finite).sum())
        pts = pts[finite]
    loud = np.flatnonzero(np.abs(pts[:, 3]) > FLOAT16_MAX)
    if len(loud):  # frames.h5 stores points as float16: such an intensity would become inf
        raise DataError(f"{path}: point {int(loud[0])} has intensity {float(pts[loud[0], 3]):g}, beyond "
                        f"{FLOAT16_MAX:g}, the largest frames.h5 stores (float16)",
                        hint="rescale the intensities (V2X-Sim's lie in 0-255)")
    if len(pts) == 0:
        warnings.empty_point_clouds += 1
    return pts


def _is_vector(v: Any, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))


def boxes_to_frame(boxes_global: np.ndarray, global_to_frame: np.ndarray) -> np.ndarray:
    """Transform (B, 7) global boxes into another frame given its 4x4 global->frame transform (yaw about z only)."""
    if len(boxes_global) == 0:
        return np.zeros((0, 7))
    out = boxes_global.copy()
    out[:, :3] = apply_transform(global_to_frame, boxes_global[:, :3])
    dyaw = np.arctan2(global_to_frame[1, 0], global_to_frame[0, 0])
    out[:, 6] = wrap_angle(boxes_global[:, 6] + dyaw)
    return out


def sweep_points_in_frame(sweep: AgentSweep, global_to_frame: np.ndarray) -> np.ndarray:
    """An agent's points (x, y, z, intensity) in the frame given by ``global_to_frame`` (chi_{j->e})."""
    t = global_to_frame @ sweep.body_to_global @ sweep.sensor_to_body
    xyz = apply_transform(t, sweep.points_sensor[:, :3])
    return np.concatenate([xyz, sweep.points_sensor[:, 3:4].astype(np.float64)], axis=1)


__all__ = ["V2XSimDataset", "Keyframe", "AgentSweep", "ReadWarnings", "official_split", "read_pcd_bin", "clean_points",
           "boxes_to_frame", "sweep_points_in_frame", "invert_transform"]
