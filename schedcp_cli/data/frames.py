"""The ``frames.h5`` cache: writer and reader (schema in docs/cache.md)."""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import CacheError, cache_read_errors, short_error
from ..io import ATTRS_DIGEST, HEADROOM_BYTES, attrs_digest, check_attrs_digest, check_free_space

FRAMES_SCHEMA_VERSION = 1
SPLITS = ("train", "val", "test", "select")  # codes 0-3; "select" (after the others, so older caches read the same)
# decides between finished candidates (docs/training.md, "Which split decides")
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
    """Read-only view of a ``frames.h5`` file. Opens lazily, so it can be handed to worker processes unopened.

    Every attribute is parsed and checked when it opens, and every read turns an HDF5 error (a corrupt chunk fails
    its fletcher32 checksum) into a one-line :class:`CacheError` naming the file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise CacheError(f"{self.path}: frames cache not found", hint="run `schedcp preprocess` first")
        fix = "rebuild it with `schedcp preprocess --force`"
        try:
            with h5py.File(self.path, "r") as f:
                self.attrs: dict[str, Any] = {k: _attr(v) for k, v in f.attrs.items()}
                check_attrs_digest(f.attrs, self.path, fix)
                try:
                    version = int(self.attrs.get("schema_version", -1))
                except (TypeError, ValueError):
                    version = -1
                if version != FRAMES_SCHEMA_VERSION:
                    raise CacheError(
                        f"{self.path}: frames cache schema version {self.attrs.get('schema_version')}, this schedcp "
                        f"reads {FRAMES_SCHEMA_VERSION}", hint=fix)
                self.scene = f["frames/scene"][...]
                self.keyframe = f["frames/keyframe"][...]
                self.split_code = f["frames/split"][...]
                self.point_offsets = f["points/offsets"][...]
                self.box_offsets = f["boxes/offsets"][...]
                self.present = f["agents/present"][...]
        except CacheError:
            raise
        except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
            raise CacheError(f"{self.path}: unreadable frames cache ({short_error(exc)})", hint=fix) from None
        self.agent_names: list[str] = self._json_attr("agent_names", list, fix)
        self.agent_kinds: list[str] = self._json_attr("agent_kinds", list, fix)
        if not all(isinstance(a, str) for a in self.agent_names + self.agent_kinds) or \
                len(self.agent_names) != len(self.agent_kinds) or not self.agent_names:
            raise CacheError(f"{self.path}: malformed attributes agent_names / agent_kinds", hint=fix)
        self.num_agents = len(self.agent_names)
        self.num_collaborators = self.num_agents - 1
        try:
            self.bev_range_m = float(self.attrs["bev_range_m"])
        except (KeyError, TypeError, ValueError):
            raise CacheError(f"{self.path}: missing or malformed attribute 'bev_range_m'", hint=fix) from None
        if not (math.isfinite(self.bev_range_m) and self.bev_range_m > 0):
            raise CacheError(f"{self.path}: attribute 'bev_range_m' = {self.bev_range_m}: not a positive range",
                             hint=fix)
        self.config = self._json_attr("config", dict, fix)
        z = self.attrs.get("z_range_m", json.dumps([-1.0, 4.0]))
        z = self._json_attr("z_range_m", list, fix) if isinstance(z, str) else np.asarray(z).tolist()
        if len(z) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in z) or not z[0] < z[1]:
            raise CacheError(f"{self.path}: malformed attribute 'z_range_m' ({z!r})", hint=fix)
        self.z_range_m = (float(z[0]), float(z[1]))
        n = len(self.scene)
        a = self.num_agents
        if (self.keyframe.shape != (n,) or self.split_code.shape != (n,) or self.present.shape != (n, a)
                or self.point_offsets.shape != (n * a + 1,) or self.box_offsets.shape != (n + 1,)
                or (n and (np.diff(self.point_offsets) < 0).any()) or (n and (np.diff(self.box_offsets) < 0).any())
                or (len(self.split_code) and self.split_code.max() >= len(SPLITS))):
            raise CacheError(f"{self.path}: inconsistent frames cache (index datasets do not agree with "
                             f"{n} frames of {a} agents)", hint=fix)
        self._h5: h5py.File | None = None

    def _json_attr(self, name: str, kind: type, fix: str) -> Any:
        try:
            value = json.loads(self.attrs[name])
        except KeyError:
            raise CacheError(f"{self.path}: missing attribute '{name}'", hint=fix) from None
        except (TypeError, ValueError):
            raise CacheError(f"{self.path}: malformed attribute '{name}' (not JSON)", hint=fix) from None
        if not isinstance(value, kind):
            raise CacheError(f"{self.path}: malformed attribute '{name}' (expected a JSON {kind.__name__})",
                             hint=fix)
        return value

    @property
    def dataroot(self) -> Path | None:
        """The dataset the frames were read from: stored relative to the dataset folder (``raw`` for the synthetic
        world); an older cache's absolute path to its own ``raw/`` is taken as this folder's ``raw/``."""
        raw = self.attrs.get("dataroot")
        if not raw:
            return None
        p = Path(str(raw))
        if not p.is_absolute():
            return self.path.parent / p
        if p.name == "raw" and p.parent.name == self.path.parent.name:
            return self.path.parent / "raw"
        return p

    def reading(self, what: str) -> contextlib.AbstractContextManager[None]:
        """Read errors inside the block become one-line CacheErrors naming the file and ``what``."""
        return cache_read_errors(self.path, what, "rebuild it with `schedcp preprocess --force`")

    def read(self, name: str, sel: Any = Ellipsis) -> np.ndarray:
        """``dataset[sel]`` of the file, with read errors as one-line CacheErrors."""
        with self.reading(f"'{name}'"):
            return self._file()[name][sel]

    # ---------------------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.scene.shape[0])

    def __getstate__(self) -> dict[str, Any]:  # never pickle an open handle
        state = self.__dict__.copy()
        state["_h5"] = None
        return state

    def _file(self) -> h5py.File:
        if self._h5 is None:
            with self.reading("the file"):
                self._h5 = h5py.File(self.path, "r")
        return self._h5

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None

    def __enter__(self) -> FramesCache:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------------------------------
    def split_indices(self, split: str) -> np.ndarray:
        """Frame indices of ``split`` (one of :data:`SPLITS`), in file order."""
        if split not in SPLIT_CODES:
            raise CacheError(f"unknown split '{split}'", hint=f"choose one of {', '.join(SPLITS)}")
        return np.flatnonzero(self.split_code == SPLIT_CODES[split])

    def points(self, frame: int, agent: int) -> np.ndarray:
        a = self.num_agents
        lo, hi = self.point_offsets[frame * a + agent], self.point_offsets[frame * a + agent + 1]
        return self.read("points/data", slice(lo, hi)).astype(np.float32)

    def boxes(self, frame: int) -> np.ndarray:
        lo, hi = self.box_offsets[frame], self.box_offsets[frame + 1]
        return self.read("boxes/data", slice(lo, hi)).astype(np.float32)

    def frame(self, frame: int) -> FrameData:
        with self.reading(f"frame {frame}"):
            return self._frame(frame)

    def _frame(self, frame: int) -> FrameData:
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
        return v.decode("utf-8", "replace")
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
        self.f.attrs[ATTRS_DIGEST] = attrs_digest(self.f.attrs)  # written last: every attribute is set above
        comp = dict(compression="lzf")

        def ds(name: str, shape: tuple, dtype: Any, chunk_rows: int, **kw: Any) -> h5py.Dataset:
            return self._dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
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

    def _dataset(self, name: str, **kw: Any) -> h5py.Dataset:
        """Every dataset of the file, with a fletcher32 checksum per chunk: in-place corruption fails to read (HDF5
        cannot checksum variable-length strings: the two token datasets go without)."""
        dtype = kw.get("dtype", kw["data"].dtype if "data" in kw else None)
        vlen = dtype is not None and h5py.check_string_dtype(np.dtype(dtype)) is not None
        return self.f.create_dataset(name, fletcher32=not vlen, **kw)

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
        # HDF5 does not survive a full disk: stop while there is room to close the file
        check_free_space(self.path, 8 * sum(len(p) for p in points) + HEADROOM_BYTES)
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
        self._dataset("points/offsets", data=np.asarray(self.point_offsets, np.int64))
        self._dataset("boxes/offsets", data=np.asarray(self.box_offsets, np.int64))
        self.f.close()

    def abort(self) -> None:
        try:
            self.f.close()
        except Exception:  # pragma: no cover - closing a broken file
            pass
