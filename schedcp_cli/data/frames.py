"""The ``frames.h5`` cache: writer and reader (schema in docs/cache.md)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import CacheError

FRAMES_SCHEMA_VERSION = 1
SPLITS = ("train", "val", "test")
SPLIT_CODES = {name: i for i, name in enumerate(SPLITS)}


@dataclass
class FrameData:
    """One frame, everything in the ego frame. ``points[a]`` is (P_a, 4) float32 (x, y, z, intensity)."""

    index: int
    scene: int
    keyframe: int
    split: str
    points: list[np.ndarray]  # by agent slot (0 = ego)
    present: np.ndarray  # (A,) bool
    pose: np.ndarray  # (A, 4) x, y, z, yaw in the ego frame
    velocity: np.ndarray  # (A, 3) global frame, m/s
    boxes: np.ndarray  # (B, 7) x, y, z, w, l, h, yaw
    box_num_points: np.ndarray  # (B, A)
    box_agent: np.ndarray  # (B,) agent slot owning the box, -1 otherwise


class FramesCache:
    """Read-only view of a ``frames.h5`` file. Opens lazily, so it can be handed to worker processes unopened."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise CacheError(f"{self.path}: frames cache not found", hint="run `schedcp preprocess` first")
        try:
            with h5py.File(self.path, "r") as f:
                self.attrs: dict[str, Any] = {k: _attr(v) for k, v in f.attrs.items()}
                version = int(self.attrs.get("schema_version", -1))
                if version != FRAMES_SCHEMA_VERSION:
                    raise CacheError(
                        f"{self.path}: frames cache schema version {version}, this schedcp reads "
                        f"{FRAMES_SCHEMA_VERSION}",
                        hint="rebuild it with `schedcp preprocess --force`",
                    )
                self.scene = f["frames/scene"][...]
                self.keyframe = f["frames/keyframe"][...]
                self.split_code = f["frames/split"][...]
                self.point_offsets = f["points/offsets"][...]
                self.box_offsets = f["boxes/offsets"][...]
                self.present = f["agents/present"][...]
        except CacheError:
            raise
        except (OSError, KeyError) as exc:
            raise CacheError(f"{self.path}: unreadable frames cache ({exc})",
                             hint="rebuild it with `schedcp preprocess --force`") from None
        self.agent_names: list[str] = json.loads(self.attrs["agent_names"])
        self.agent_kinds: list[str] = json.loads(self.attrs["agent_kinds"])
        self.num_agents = len(self.agent_names)
        self.num_collaborators = self.num_agents - 1
        self.bev_range_m = float(self.attrs["bev_range_m"])
        self.config = json.loads(self.attrs["config"])
        self._h5: h5py.File | None = None

    # ---------------------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.scene.shape[0])

    def __getstate__(self) -> dict[str, Any]:  # never pickle an open handle
        state = self.__dict__.copy()
        state["_h5"] = None
        return state

    def _file(self) -> h5py.File:
        if self._h5 is None:
            self._h5 = h5py.File(self.path, "r")
        return self._h5

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None

    def __enter__(self) -> "FramesCache":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------------------------------
    def split_indices(self, split: str) -> np.ndarray:
        """Frame indices of ``split`` ("train", "val" or "test"), in file order."""
        if split not in SPLIT_CODES:
            raise CacheError(f"unknown split '{split}'", hint=f"choose one of {', '.join(SPLITS)}")
        return np.flatnonzero(self.split_code == SPLIT_CODES[split])

    def points(self, frame: int, agent: int) -> np.ndarray:
        a = self.num_agents
        lo, hi = self.point_offsets[frame * a + agent], self.point_offsets[frame * a + agent + 1]
        return self._file()["points/data"][lo:hi].astype(np.float32)

    def boxes(self, frame: int) -> np.ndarray:
        lo, hi = self.box_offsets[frame], self.box_offsets[frame + 1]
        return self._file()["boxes/data"][lo:hi].astype(np.float32)

    def frame(self, frame: int) -> FrameData:
        f = self._file()
        a = self.num_agents
        plo, phi = self.point_offsets[frame * a], self.point_offsets[(frame + 1) * a]
        block = f["points/data"][plo:phi].astype(np.float32)
        offs = self.point_offsets[frame * a:(frame + 1) * a + 1] - plo
        blo, bhi = self.box_offsets[frame], self.box_offsets[frame + 1]
        return FrameData(
            index=frame,
            scene=int(self.scene[frame]),
            keyframe=int(self.keyframe[frame]),
            split=SPLITS[int(self.split_code[frame])],
            points=[block[offs[i]:offs[i + 1]] for i in range(a)],
            present=self.present[frame].copy(),
            pose=f["agents/pose"][frame].astype(np.float32),
            velocity=f["agents/velocity"][frame].astype(np.float32),
            boxes=f["boxes/data"][blo:bhi].astype(np.float32),
            box_num_points=f["boxes/num_points"][blo:bhi],
            box_agent=f["boxes/agent"][blo:bhi],
        )


def _attr(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


class FramesWriter:
    """Streams frames into a new ``frames.h5`` (resizable, chunked, LZF-compressed datasets)."""

    def __init__(self, path: str | Path, agent_names: list[str], agent_kinds: list[str], attrs: dict[str, Any]):
        self.path = Path(path)
        self.f = h5py.File(self.path, "w")
        self.num_agents = len(agent_names)
        a = self.num_agents
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["agent_names"] = json.dumps(agent_names)
        self.f.attrs["agent_kinds"] = json.dumps(agent_kinds)
        comp = dict(compression="lzf")

        def ds(name: str, shape: tuple, dtype: Any, chunk_rows: int, **kw: Any) -> h5py.Dataset:
            return self.f.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                         chunks=(chunk_rows,) + shape, **kw)

        self.d = {
            "frames/scene": ds("frames/scene", (), np.int32, 1024),
            "frames/keyframe": ds("frames/keyframe", (), np.int32, 1024),
            "frames/split": ds("frames/split", (), np.uint8, 1024),
            "frames/timestamp_us": ds("frames/timestamp_us", (), np.int64, 1024),
            "frames/token": ds("frames/token", (), h5py.string_dtype("ascii"), 1024),
            "agents/present": ds("agents/present", (a,), bool, 256),
            "agents/pose": ds("agents/pose", (a, 4), np.float32, 256),
            "agents/global_pose": ds("agents/global_pose", (a, 4), np.float64, 256),
            "agents/velocity": ds("agents/velocity", (a, 3), np.float32, 256),
            "agents/sensor_height": ds("agents/sensor_height", (a,), np.float32, 256),
            "points/data": ds("points/data", (4,), np.float16, 32768, **comp),
            "boxes/data": ds("boxes/data", (7,), np.float32, 4096, **comp),
            "boxes/num_points": ds("boxes/num_points", (a,), np.int32, 4096, **comp),
            "boxes/agent": ds("boxes/agent", (), np.int8, 4096),
            "boxes/instance": ds("boxes/instance", (), h5py.string_dtype("ascii"), 4096),
        }
        self.point_offsets = [0]
        self.box_offsets = [0]
        self.frames = 0

    def _append(self, name: str, values: np.ndarray) -> None:
        d = self.d[name]
        n = len(values)
        if n == 0:
            return
        d.resize(d.shape[0] + n, axis=0)
        d[-n:] = values

    def add_frame(self, *, scene: int, keyframe: int, split: str, timestamp_us: int, token: str,
                  present: np.ndarray, pose: np.ndarray, global_pose: np.ndarray, velocity: np.ndarray,
                  sensor_height: np.ndarray, points: list[np.ndarray], boxes: np.ndarray,
                  box_num_points: np.ndarray, box_agent: np.ndarray, box_instance: list[str]) -> None:
        self._append("frames/scene", np.array([scene], np.int32))
        self._append("frames/keyframe", np.array([keyframe], np.int32))
        self._append("frames/split", np.array([SPLIT_CODES[split]], np.uint8))
        self._append("frames/timestamp_us", np.array([timestamp_us], np.int64))
        self._append("frames/token", np.array([token], dtype=object))
        self._append("agents/present", present[None])
        self._append("agents/pose", pose[None].astype(np.float32))
        self._append("agents/global_pose", global_pose[None])
        self._append("agents/velocity", velocity[None].astype(np.float32))
        self._append("agents/sensor_height", sensor_height[None].astype(np.float32))
        for pts in points:
            self._append("points/data", pts.astype(np.float16))
            self.point_offsets.append(self.point_offsets[-1] + len(pts))
        self._append("boxes/data", boxes.astype(np.float32))
        self._append("boxes/num_points", box_num_points.astype(np.int32))
        self._append("boxes/agent", box_agent.astype(np.int8))
        self._append("boxes/instance", np.array(box_instance, dtype=object))
        self.box_offsets.append(self.box_offsets[-1] + len(boxes))
        self.frames += 1

    def close(self) -> None:
        self.f.create_dataset("points/offsets", data=np.asarray(self.point_offsets, np.int64))
        self.f.create_dataset("boxes/offsets", data=np.asarray(self.box_offsets, np.int64))
        self.f.close()

    def abort(self) -> None:
        try:
            self.f.close()
        except Exception:  # pragma: no cover - closing a broken file
            pass
