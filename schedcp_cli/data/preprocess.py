"""``schedcp preprocess``: a V2X-Sim 2.0 layout (real, or the synthetic world) into ``cache/<dataset>/frames.h5``."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..config import PreprocessConfig, WorldConfig, drop_unsigned_defaults, to_dict
from ..errors import CacheError, DataError
from ..io import (
    atomic_dir,
    atomic_path,
    cache_relative,
    provenance,
    remove_stale_temporaries,
    sha256_json,
    write_json,
)
from ..paths import DatasetDir
from ..progress import NullProgress
from ..world import count_scenes, generate_world
from ..world.v2xsim_writer import V2XSimWriter
from .frames import FRAMES_SCHEMA_VERSION, SPLITS, FramesCache, FramesWriter
from .opencood import OpenCOODDataset, OpenCOODWarnings, is_opencood_layout
from .opencood_writer import OpenCOODWriter
from .transforms import invert_transform, points_in_boxes
from .v2xsim import Keyframe, ReadWarnings, V2XSimDataset, boxes_to_frame, sweep_points_in_frame

OWN_BOX_RADIUS_M = 2.0  # a box centred this close to an agent's body origin is that agent's own vehicle
BOX_XY_MARGIN_M = 0.1  # points-in-box test: boxes inflated by this much in x, y
BOX_GROUND_CLEARANCE_M = 0.15  # and points this close to the box floor (the road) are not counted


@dataclass
class PreprocessResult:
    dataset: str
    frames_path: Path
    summary: dict[str, Any]
    reused: bool = False
    generated_world: bool = False
    timings_s: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------------------------
# The synthetic world on disk
# --------------------------------------------------------------------------------------------------------------------
def world_layout(cfg: PreprocessConfig) -> str:
    """The layout the synthetic world is written in: ``opencood`` when the format says so, else V2X-Sim's."""
    return "opencood" if cfg.format == "opencood" else "v2xsim"


def world_hash(cfg: PreprocessConfig) -> str:
    """What identifies a generated world on disk: its config (new options at their defaults left out, so a world
    written before they existed stays current), the layout it is written in, and the package version."""
    world = drop_unsigned_defaults(to_dict(cfg.world), WorldConfig)
    key: dict[str, Any] = {"world": world, "package": __version__}
    if world_layout(cfg) != "v2xsim":
        key["layout"] = world_layout(cfg)
    return sha256_json(key)


def ensure_synthetic_world(cfg: PreprocessConfig, raw_dir: Path, progress=None, force: bool = False) -> bool:
    """Generate the synthetic world into ``raw_dir`` unless an identical one (same world config) is there.

    Returns True when it (re)generated. The folder is swapped in atomically: a killed run leaves the old world or none.
    """
    progress = progress or NullProgress()
    digest = world_hash(cfg)
    manifest = raw_dir / "world_manifest.json"
    if not force and manifest.is_file():
        try:
            if json.loads(manifest.read_text()).get("world_hash") == digest:
                return False
        except json.JSONDecodeError:
            pass
    with atomic_dir(raw_dir) as tmp:
        layout = world_layout(cfg)
        writer = OpenCOODWriter(tmp) if layout == "opencood" else V2XSimWriter(tmp, cfg.world.version)
        task = progress.add("generating synthetic world", count_scenes(cfg.world))
        for scene in generate_world(cfg.world):
            writer.add_scene(scene)
            progress.advance(task, 1, scene=scene.name)
        writer.close()
        (tmp / "world_manifest.json").write_text(json.dumps(
            {"world_hash": digest, "world": to_dict(cfg.world), "layout": layout, "package_version": __version__},
            indent=2))
    return True


# --------------------------------------------------------------------------------------------------------------------
# The dataset's layout
# --------------------------------------------------------------------------------------------------------------------
def detect_format(dataroot: Path, requested: str, version: str) -> str:
    """``requested`` when it is a layout; for ``auto``, the layout ``dataroot`` holds (a one-line error otherwise)."""
    if requested != "auto":
        return requested
    if not dataroot.is_dir():
        raise DataError(f"--dataroot {dataroot}: directory not found")
    if (dataroot / version / "scene.json").is_file() or any(
            p.is_dir() and (p / "scene.json").is_file() for p in dataroot.iterdir()):
        return "v2xsim"
    if is_opencood_layout(dataroot):
        return "opencood"
    found = sorted(p.name + ("/" if p.is_dir() else "") for p in dataroot.iterdir())[:8]
    raise DataError(f"--dataroot {dataroot}: neither layout found: expected <version>/scene.json (v2xsim) or "
                    f"train|validate|test/<scenario>/<agent id>/ (opencood); found "
                    f"{', '.join(found) if found else 'an empty folder'}",
                    hint="or say which with --format v2xsim|opencood")


def open_dataset(cfg: PreprocessConfig, dataroot: Path, version: str) -> tuple[Any, str, list[str], list[str]]:
    """The dataset reader of ``dataroot``'s layout, the layout's name, the agent slots and their kinds."""
    fmt = detect_format(dataroot, cfg.format, version)
    if fmt == "opencood":
        ods = OpenCOODDataset(dataroot, cfg.ego_agent, cfg.max_collaborators)
        slots = ods.collaborator_order(cfg.ego_agent, cfg.max_collaborators)
        return ods, fmt, slots, ods.slot_kinds(slots)
    vds = V2XSimDataset(dataroot, version)
    slots = vds.collaborator_order(v2xsim_ego(cfg), cfg.max_collaborators)
    return vds, fmt, slots, vds.slot_kinds(slots)


def v2xsim_ego(cfg: PreprocessConfig) -> str:
    """The V2X-Sim ego agent: ``id_1`` (the first vehicle) unless ``ego_agent`` names another."""
    return "id_1" if cfg.ego_agent == "auto" else cfg.ego_agent


# --------------------------------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------------------------------
def reader_config(cfg: PreprocessConfig, fmt: str = "v2xsim") -> dict[str, Any]:
    """The part of the config that shapes frames.h5 (the world is covered by the input hash), with the layout and the
    ego resolved; a V2X-Sim read is recorded as it was before the OpenCOOD layout existed."""
    d = to_dict(cfg)
    d.pop("world", None)
    d.pop("dataroot", None)
    if fmt == "v2xsim":
        d["ego_agent"] = v2xsim_ego(cfg)
        d.pop("format")
    else:
        d["format"] = fmt
    return d


# --------------------------------------------------------------------------------------------------------------------
# One keyframe into the ego frame
# --------------------------------------------------------------------------------------------------------------------
def _crop(points: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    r = cfg.bev_range_m
    zlo, zhi = cfg.z_range_m
    keep = ((np.abs(points[:, 0]) < r) & (np.abs(points[:, 1]) < r) & (points[:, 2] >= zlo) & (points[:, 2] < zhi))
    return points[keep]


def keyframe_to_ego(kf: Keyframe, slots: list[str], kinds: list[str], cfg: PreprocessConfig,
                    warnings: ReadWarnings) -> dict[str, Any] | None:
    """Everything of one keyframe in the ego's body frame; None (counted) when the ego has no sweep."""
    ego = slots[0]
    if ego not in kf.sweeps:
        warnings.frames_without_ego += 1
        return None
    a = len(slots)
    global_to_ego = invert_transform(kf.sweeps[ego].body_to_global)
    present = np.zeros(a, bool)
    pose = np.zeros((a, 4))
    gpose = np.zeros((a, 4))
    sensor_h = np.zeros(a)
    points: list[np.ndarray] = []
    for i, agent in enumerate(slots):
        sw = kf.sweeps.get(agent)
        if sw is None:
            warnings.missing_agent_sweeps += 1
            points.append(np.zeros((0, 4)))
            continue
        present[i] = True
        b2g = sw.body_to_global
        gpose[i] = [*b2g[:3, 3], np.arctan2(b2g[1, 0], b2g[0, 0])]
        b2e = global_to_ego @ b2g
        pose[i] = [*b2e[:3, 3], np.arctan2(b2e[1, 0], b2e[0, 0])]
        sensor_h[i] = sw.sensor_to_body[2, 3]
        points.append(_crop(sweep_points_in_frame(sw, global_to_ego), cfg))
    boxes = boxes_to_frame(kf.boxes_global, global_to_ego)
    instances = list(kf.box_instances)
    # the agent whose own vehicle each box is (by proximity of the box centre to the agent's body origin)
    box_agent = np.full(len(boxes), -1, np.int64)
    for i in range(a):
        if not present[i] or kinds[i] == "rsu" or len(boxes) == 0:
            continue
        d = np.hypot(boxes[:, 0] - pose[i, 0], boxes[:, 1] - pose[i, 1])
        j = int(np.argmin(d))
        if d[j] < OWN_BOX_RADIUS_M:
            box_agent[j] = i
    r = cfg.bev_range_m
    keep = (np.abs(boxes[:, 0]) < r) & (np.abs(boxes[:, 1]) < r) & (box_agent != 0)
    boxes, box_agent = boxes[keep], box_agent[keep]
    instances = [inst for inst, k in zip(instances, keep, strict=True) if k]
    num_points = np.zeros((len(boxes), a), np.int32)
    if len(boxes):
        counted = boxes.copy()
        counted[:, 2] += BOX_GROUND_CLEARANCE_M / 2  # lift the floor above the road surface
        counted[:, 5] -= BOX_GROUND_CLEARANCE_M
        for i in range(a):
            if len(points[i]):
                num_points[:, i] = points_in_boxes(points[i][:, :3], counted, margin=BOX_XY_MARGIN_M)
    if len(boxes) == 0:
        warnings.frames_without_boxes += 1
    return dict(present=present, pose=pose, global_pose=gpose, sensor_height=sensor_h, points=points,
                boxes=boxes, box_num_points=num_points, box_agent=box_agent, box_instance=instances)


def scene_velocities(timestamps_us: np.ndarray, positions: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Per-keyframe agent velocities (m/s, global frame) by finite differences of ego_pose within the scene."""
    t = np.asarray(timestamps_us, np.float64) * 1e-6
    n, a = present.shape
    vel = np.zeros((n, a, 3))
    for j in range(a):
        idx = np.flatnonzero(present[:, j])
        if len(idx) < 2:
            continue
        for k, i in enumerate(idx):
            lo = idx[max(k - 1, 0)]
            hi = idx[min(k + 1, len(idx) - 1)]
            dt = t[hi] - t[lo]
            if dt > 0:
                vel[i, j] = (positions[hi, j, :3] - positions[lo, j, :3]) / dt
    return vel


# --------------------------------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------------------------------
def run_preprocess(cfg: PreprocessConfig, cache_root: str | Path = "cache", *, force: bool = False,
                   progress=None, wait: bool = False, on_wait=None) -> PreprocessResult:
    """Build (or reuse) ``<cache_root>/<dataset>/frames.h5`` and ``results/preprocess.json`` (the dataset's frames
    cache is locked meanwhile: a second run fails at once, or waits with ``wait``)."""
    d = DatasetDir(cache_root, cfg.dataset)
    with d.lock("preprocess", d.frames, wait=wait, on_wait=on_wait, create=True):
        return _run_preprocess(cfg, d, force=force, progress=progress)


def _run_preprocess(cfg: PreprocessConfig, d: DatasetDir, *, force: bool, progress) -> PreprocessResult:
    ddir = d.path
    progress = progress or NullProgress()
    timings: dict[str, float] = {}
    remove_stale_temporaries(ddir)
    generated = False
    t0 = time.perf_counter()
    if cfg.dataroot is None:
        dataroot = d.raw
        generated = ensure_synthetic_world(cfg, dataroot, progress, force=force)
        version = cfg.world.version
    else:
        dataroot = Path(cfg.dataroot)
        version = cfg.version
    timings["world_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ds, fmt, slots, kinds = open_dataset(cfg, dataroot, version)
    input_hash = ds.input_hash()
    rcfg = reader_config(cfg, fmt)
    frames_path, summary_path = d.frames, d.result("preprocess")
    summary = None if force else current_summary(frames_path, summary_path, input_hash, rcfg)
    if summary is not None:
        return PreprocessResult(cfg.dataset, frames_path, summary, reused=True, generated_world=generated,
                                timings_s=timings)

    if fmt == "opencood":
        version = "opencood"
    # what this frames cache is built from, not when: the same inputs give the same file, byte for byte
    build_id = sha256_json({"schema": FRAMES_SCHEMA_VERSION, "config": rcfg, "input_hash": input_hash,
                            "slots": slots, "kinds": kinds, "package": __version__})
    attrs = provenance(FRAMES_SCHEMA_VERSION, rcfg, input_hash, dataset=cfg.dataset,
                       dataroot=cache_relative(dataroot, ddir), version=version, bev_range_m=float(cfg.bev_range_m),
                       z_range_m=json.dumps(list(cfg.z_range_m)), build_id=build_id)
    warnings = OpenCOODWarnings() if fmt == "opencood" else ReadWarnings()
    stats = _Stats(len(slots), cfg.min_points_visible)
    scenes = progress.add("scenarios" if fmt == "opencood" else "scenes", ds.num_scenes())
    task = progress.add("preprocessing keyframes", ds.num_keyframes())
    with atomic_path(frames_path) as tmp:
        writer = FramesWriter(tmp, slots, kinds, attrs)
        try:
            scene_buf: list[tuple[Keyframe, dict[str, Any]]] = []
            current = None
            for kf in ds.keyframes(warnings):
                if current is not None and kf.scene_name != current:
                    _flush_scene(writer, scene_buf, stats)
                    scene_buf = []
                    progress.advance(scenes, 1)
                current = kf.scene_name
                rec = keyframe_to_ego(kf, slots, kinds, cfg, warnings)
                if rec is not None:
                    scene_buf.append((kf, rec))
                progress.advance(task, 1)
            _flush_scene(writer, scene_buf, stats)
            progress.advance(scenes, 1)
            if writer.frames == 0:
                raise DataError(f"{ds.meta}: no keyframe with an ego ({slots[0]}) sweep was found")
            writer.close()
        except BaseException:
            writer.abort()
            raise
    timings["preprocess_s"] = time.perf_counter() - t0
    summary = stats.summary(slots, kinds)
    if fmt == "opencood":
        summary.update(format=fmt, scenarios=ds.scenario_table(), skipped=ds.skipped.as_dict())
    summary.update(dataset=cfg.dataset, dataroot=cache_relative(dataroot, ddir), version=version,
                   warnings=warnings.as_dict(), frames_path=cache_relative(frames_path, ddir), input_hash=input_hash,
                   frames_build_id=build_id, timings_s=timings)
    write_json(summary_path, summary)
    return PreprocessResult(cfg.dataset, frames_path, summary, generated_world=generated, timings_s=timings)


def current_summary(frames_path: Path, summary_path: Path, input_hash: str, rcfg: dict[str, Any]
                    ) -> dict[str, Any] | None:
    """``results/preprocess.json`` when it and the frames cache beside it are up to date (the same input and reader
    config, and the summary written with this very frames cache: its ``build_id``), else None."""
    if not (frames_path.is_file() and summary_path.is_file()):
        return None
    try:
        existing = FramesCache(frames_path)
        if existing.attrs.get("input_hash") != input_hash or \
                json.loads(existing.attrs["config"]) != json.loads(json.dumps(rcfg)):
            return None
        summary = json.loads(summary_path.read_text())
        build = existing.attrs.get("build_id")
        return summary if build is not None and summary.get("frames_build_id") == build else None
    except (CacheError, OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _flush_scene(writer: FramesWriter, buf: list[tuple[Keyframe, dict[str, Any]]], stats: _Stats) -> None:
    if not buf:
        return
    ts = np.array([kf.timestamp_us for kf, _ in buf])
    pos = np.stack([rec["global_pose"] for _, rec in buf])
    pres = np.stack([rec["present"] for _, rec in buf])
    vel = scene_velocities(ts, pos, pres)
    for (kf, rec), v in zip(buf, vel, strict=True):
        writer.add_frame(scene=kf.scene_number, keyframe=kf.index, split=kf.split, timestamp_us=kf.timestamp_us,
                         token=kf.token, velocity=v, **rec)
        stats.add(kf.split, rec)


class _Stats:
    """Summary figures, including the occlusion figures that show collaboration matters."""

    def __init__(self, num_agents: int, min_points: int):
        self.min_points = min_points
        self.frames = {s: 0 for s in SPLITS}
        self.points: list[list[int]] = [[] for _ in range(num_agents)]  # each agent's point count per frame
        self.boxes_per_frame: list[int] = []
        self.hidden = 0
        self.recovered = 0
        self.in_range = 0
        self.by_split = {s: [0, 0, 0] for s in SPLITS}  # in range, hidden, recovered

    def add(self, split: str, rec: dict[str, Any]) -> None:
        self.frames[split] += 1
        for i, p in enumerate(rec["points"]):
            if rec["present"][i]:
                self.points[i].append(len(p))
        n = rec["box_num_points"]
        self.boxes_per_frame.append(len(n))
        if len(n):
            hidden = n[:, 0] < self.min_points
            recovered = hidden & (n[:, 1:] >= self.min_points).any(axis=1)
            for k, v in ((0, len(n)), (1, int(hidden.sum())), (2, int(recovered.sum()))):
                self.by_split[split][k] += v

    def summary(self, slots: list[str], kinds: list[str]) -> dict[str, Any]:
        tot = np.sum([v for v in self.by_split.values()], axis=0)
        frac = lambda a, b: float(a / b) if b else 0.0  # noqa: E731
        return {
            "frames": dict(self.frames),
            "frames_total": int(sum(self.frames.values())),
            "agents": [{"slot": i, "name": s, "kind": k,
                        "mean_points": float(np.mean(self.points[i])) if self.points[i] else 0.0,
                        "frames_present": len(self.points[i])}
                       for i, (s, k) in enumerate(zip(slots, kinds, strict=True))],
            "boxes_per_frame": float(np.mean(self.boxes_per_frame)) if self.boxes_per_frame else 0.0,
            "gt_boxes_in_range": int(tot[0]),
            "ego_occluded_fraction": frac(tot[1], tot[0]),
            "collaborator_recovered_fraction": frac(tot[2], tot[1]),
            "occlusion_by_split": {s: {"boxes": int(v[0]), "ego_occluded_fraction": frac(v[1], v[0]),
                                       "collaborator_recovered_fraction": frac(v[2], v[1])}
                                   for s, v in self.by_split.items()},
            "min_points_visible": self.min_points,
        }
