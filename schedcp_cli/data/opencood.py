"""Reader for the OpenCOOD layout (OPV2V, V2XSet, V2X-Real) into the same keyframes as the V2X-Sim reader.

The layout (docs/datasets.md):

```
<dataroot>/{train,validate,test}/<scenario>/data_protocol.yaml          (optional; not read beyond its bytes' hash)
<dataroot>/{train,validate,test}/<scenario>/<agent id>/<frame>.yaml      pose and the vehicles the agent annotates
<dataroot>/{train,validate,test}/<scenario>/<agent id>/<frame>.pcd       its LiDAR sweep (ASCII or binary)
```
``select/`` is this toolkit's own extension (the selection split the synthetic world writes). An agent id is an integer;
a negative one is a roadside unit. Every pose is CARLA's left-handed ``[x, y, z, roll, yaw, pitch]`` (degrees), turned
into the right-handed frames of ``world/records.py`` by :mod:`schedcp_cli.data.carla`.

Per keyframe: the agent's body frame is ``true_ego_pos`` (the ground under the vehicle; the LiDAR pose when a file has
none, counted), its sensor is at ``lidar_pose``; the ground truth is the union of the ``vehicles`` the present agents
annotate (OpenCOOD's datasets annotate only within a communication range), each box centred at ``location + center``
with half sizes ``extent`` and heading ``angle[1]``.

Slots are the same in every scenario, so that frames.h5 holds one agent list: the ego (the lowest non-negative id, or
``ego_agent``), then ``cav_1 .. cav_V`` (the other vehicles by id; V the most any scenario has), then ``rsu_1 ..
rsu_R`` (roadside units, -1 first), at most ``max_collaborators`` in all. Which id sits in which slot of each scenario
is written to ``results/preprocess.json``. An agent may enter or leave inside a scenario: a frame it has no files for
is a frame where it is absent.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import DataError
from ..io import sha256_bytes
from .carla import carla_points_to_right_handed, carla_pose_to_transform
from .pcd import read_pcd
from .transforms import invert_transform, wrap_angle
from .v2xsim import AgentSweep, Keyframe, ReadWarnings, clean_points

SPLIT_FOLDERS = {"train": "train", "validate": "val", "test": "test", "select": "select"}  # folder -> split
FRAME_TICK_US = 50_000  # frame numbers count the simulator's 20 Hz ticks (OPV2V, V2XSet: 10 Hz frames step by 2)
MAX_YAML_BYTES = 16 * 2 ** 20  # a frame's YAML is a few kB; a larger file is refused before it is parsed
EGO_SLOT = "ego"
_FRAME_RE = re.compile(r"^(\d{1,9})\.(yaml|pcd)$")
_AGENT_RE = re.compile(r"^-?\d{1,9}$")


_EXPONENT_ONLY = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$")  # 1e-3: YAML 1.1 says string


def _numbers_as_written(value: Any) -> Any:
    """``value`` with the scalars YAML 1.1 reads as strings but the datasets' writers mean as numbers (``1e-3``,
    without a dot) turned into floats, in every list and mapping value (keys are left as they are)."""
    if isinstance(value, dict):
        return {k: _numbers_as_written(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_numbers_as_written(v) for v in value]
    if isinstance(value, str) and _EXPONENT_ONLY.match(value):
        return float(value)
    return value


@dataclass
class OpenCOODWarnings(ReadWarnings):
    """The V2X-Sim reader's counted problems, and the OpenCOOD layout's own."""

    poses_without_true_ego_pos: int = 0  # the LiDAR pose stood in for the body pose


@dataclass
class Scenario:
    name: str
    split: str
    folder: Path
    number: int  # the scene number in frames.h5 (1-based, in split then name order)
    ego: int
    slots: dict[str, int]  # slot name -> agent id
    frames: list[int]  # frame numbers, in time order


@dataclass
class Skipped:
    """What the reader passed over, counted in ``results/preprocess.json``."""

    folders_not_a_split: list[str] = field(default_factory=list)
    agent_folders_not_an_id: int = 0
    scenarios_with_one_agent: list[str] = field(default_factory=list)
    scenarios_without_ego: list[str] = field(default_factory=list)
    agents_beyond_max_collaborators: int = 0

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def natural_key(path: Path) -> list[Any]:
    """Names with their digit runs compared as numbers: ``scene_2`` before ``scene_10``; OPV2V's timestamped names
    (``2021_08_16_22_26_54``) keep their order."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def parse_ego(ego: str) -> int | None:
    """``auto`` (None: the lowest non-negative id) or an integer agent id."""
    if ego == "auto":
        return None
    if not _AGENT_RE.fullmatch(ego.strip()):
        raise DataError(f"ego_agent '{ego[:40]}': the OpenCOOD layout names agents by integer id",
                        hint="give an id such as 650, or 'auto' for the lowest non-negative id of each scenario")
    return int(ego)


def is_opencood_layout(root: Path) -> bool:
    """True when ``root`` holds an OpenCOOD split folder (train, validate or test) with a scenario folder in it."""
    return any((root / s).is_dir() and any(p.is_dir() for p in (root / s).iterdir()) for s in SPLIT_FOLDERS)


def read_yaml(path: Path) -> dict[str, Any]:
    """A frame's YAML as a mapping; one-line errors naming the file."""
    if not path.is_file():
        raise DataError(f"{path}: YAML file not found (its .pcd is there)")
    size = path.stat().st_size
    if size > MAX_YAML_BYTES:
        raise DataError(f"{path}: {size:,} bytes, more than the {MAX_YAML_BYTES:,} a frame's YAML may hold")
    try:
        doc = _numbers_as_written(yaml.safe_load(path.read_bytes()))  # plain data only: no tag builds an object
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise DataError(f"{path}: malformed YAML{where} ({str(getattr(exc, 'problem', exc))[:80]})") from None
    except RecursionError:
        raise DataError(f"{path}: YAML nested too deeply") from None
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected a YAML mapping with lidar_pose, got {type(doc).__name__}")
    return doc


# --------------------------------------------------------------------------------------------------------------------
# A frame's YAML, fast: the plain form is :func:`read_yaml`; this reads the same values where the text is simple
# --------------------------------------------------------------------------------------------------------------------
FRAME_KEYS = ("lidar_pose", "true_ego_pos", "vehicles")  # what the reader uses of a frame's YAML
_TOP_KEY = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*):(?: +(.*))?$")
_KEY = re.compile(r"^(-?[0-9]+|[A-Za-z_][A-Za-z0-9_]*):(?: +(.*))?$")
_LINE = re.compile(r"(?m)^( *)(\S[^\n]*?) *$")
_INT = re.compile(r"^[-+]?(?:0|[1-9][0-9]*)$")
_FLOAT = re.compile(r"^[-+]?(?:(?:[0-9]+\.[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|[0-9]+[eE][-+]?[0-9]+)$")


class _NotSimple(Exception):
    """The text holds a construct the fast path leaves to PyYAML."""


def _scalar(text: str, memo: dict[str, int | float]) -> int | float:
    value = memo.get(text)
    if value is None:
        if _INT.match(text):
            value = int(text)
        elif _FLOAT.match(text):
            value = float(text)
        else:
            raise _NotSimple
        memo[text] = value
    return value


def _node(lines: list[tuple[int, str]], i: int, indent: int, memo: dict[str, int | float]) -> tuple[Any, int]:
    """The block node starting at ``lines[i]`` (at ``indent``): a sequence of numbers or a mapping."""
    n = len(lines)
    if lines[i][1][:2] == "- ":
        items = []
        while i < n:
            ind, text = lines[i]
            if ind != indent or text[:2] != "- ":
                break
            items.append(_scalar(text[2:].strip(), memo))
            i += 1
        return items, i
    out: dict[Any, Any] = {}
    while i < n and lines[i][0] == indent:
        m = _KEY.match(lines[i][1])
        if not m:
            raise _NotSimple
        name, inline = m.groups()
        key: Any = int(name) if name[-1].isdigit() else name
        if key in out:
            raise _NotSimple  # PyYAML keeps the last of repeated keys; the plain path decides
        i += 1
        if inline is not None:
            out[key] = _scalar(inline.strip(), memo)
            continue
        if i >= n or lines[i][0] < indent or (lines[i][0] == indent and lines[i][1][:2] != "- "):
            raise _NotSimple  # an empty value (null)
        out[key], i = _node(lines, i, lines[i][0], memo)
    if i < n and lines[i][0] > indent:
        raise _NotSimple
    return out, i


# a number read_yaml reads as the same value float() gives (no octal 0-prefixed integers)
_NUM = r"([-+]?(?:(?:0|[1-9][0-9]*)(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?)"
_VEC3 = "".join(f"    - {_NUM}\n" for _ in range(3))
# one ``vehicles`` entry exactly as PyYAML's dump writes it (sorted keys, indent 2), the form the datasets hold
_VEHICLE = re.compile(r"  (-?[0-9]+):\n" + "".join(f"    {k}:\n{_VEC3}" for k in ("angle", "center", "extent", "location"))
                      + rf"    speed: {_NUM}\n")


def _vehicles_fast(body: str) -> dict[int, dict[str, Any]] | None:
    """The ``vehicles`` block when every entry has PyYAML's own layout (one regular-expression match each);
    None otherwise."""
    out: dict[int, dict[str, Any]] = {}
    pos = 0
    for m in _VEHICLE.finditer(body):
        if m.start() != pos:
            return None
        pos = m.end()
        g = list(map(float, m.groups()[1:]))  # equal to PyYAML's int where it reads one (1 == 1.0)
        vid = int(m.group(1))
        if vid in out:
            return None
        out[vid] = {"angle": g[0:3], "center": g[3:6], "extent": g[6:9], "location": g[9:12], "speed": g[12]}
    return out if pos == len(body) else None


def frame_yaml_fast(text: str) -> dict[str, Any] | None:
    """The :data:`FRAME_KEYS` of a frame's YAML, as :func:`read_yaml` gives them, where the text is block-style
    numbers (what PyYAML's ``dump`` writes and the OpenCOOD datasets hold); None where it holds anything else
    (flow style, quotes, anchors, tags, tabs, comments, nulls, strings), which the plain path then reads. The other
    top-level keys (cameras, trajectories) are passed over unparsed."""
    out: dict[str, Any] = {}
    memo: dict[str, int | float] = {}
    blocks = re.split(r"(?m)^(?=[^\s\-])", text)
    if blocks and blocks[0].strip():
        return None  # text before the first key
    for block in blocks[1:]:
        head, _, body = block.partition("\n")
        m = _TOP_KEY.match(head.rstrip())
        if not m:
            return None
        if m.group(1) not in FRAME_KEYS:
            continue
        if m.group(1) in out or any(c in block for c in "&*!{}[]\"'#\t|>%"):
            return None
        try:
            if m.group(2) is not None:
                out[m.group(1)] = _scalar(m.group(2).strip(), memo)
                continue
            if m.group(1) == "vehicles":
                fast = _vehicles_fast(body if body.endswith("\n") else body + "\n")
                if fast is not None:
                    out["vehicles"] = fast
                    continue
            lines = [(len(a), b) for a, b in _LINE.findall(body)]
            if not lines:
                return None
            out[m.group(1)], end = _node(lines, 0, lines[0][0], memo)
            if end != len(lines):
                return None
        except _NotSimple:
            return None
    return out


def read_frame_yaml(path: Path) -> tuple[dict[str, Any], bool]:
    """A frame's YAML, and whether :func:`frame_yaml_fast` read it (every value then a number), else PyYAML did."""
    try:
        if path.stat().st_size <= MAX_YAML_BYTES:
            doc = frame_yaml_fast(path.read_bytes().decode("utf-8"))
            if doc is not None and "lidar_pose" in doc:
                return doc, True
    except (OSError, UnicodeDecodeError):
        pass  # the plain path says what is wrong
    return read_yaml(path), False


def _vector(path: Path, doc: dict[str, Any], key: str, n: int, where: str = "") -> list[float]:
    v = doc.get(key)
    ok = (isinstance(v, list) and len(v) == n
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))
    if not ok or not isinstance(v, list):
        raise DataError(f"{path}: {where}'{key}' = {str(v)[:50]}: expected a list of {n} finite numbers"
                        if key in doc else f"{path}: {where}no '{key}'")
    return [float(x) for x in v]


def vehicle_boxes(path: Path, doc: dict[str, Any], scenario: str) -> tuple[list[list[float]], list[str]]:
    """The ``vehicles`` of one frame's YAML as right-handed global (x, y, z, w, l, h, yaw) boxes and instance names."""
    vehicles = doc.get("vehicles") or {}
    if not isinstance(vehicles, dict):
        raise DataError(f"{path}: 'vehicles' must be a mapping of vehicle id to box, got {type(vehicles).__name__}")
    boxes, names = [], []
    for vid, v in vehicles.items():
        where = f"vehicle {str(vid)[:20]}: "
        if not isinstance(v, dict):
            raise DataError(f"{path}: {where}expected a mapping with location, angle and extent")
        loc = _vector(path, v, "location", 3, where)
        ctr = _vector(path, v, "center", 3, where) if "center" in v else [0.0, 0.0, 0.0]
        angle = _vector(path, v, "angle", 3, where)
        ext = _vector(path, v, "extent", 3, where)
        if min(ext) <= 0:
            raise DataError(f"{path}: {where}extent {ext}: every half size must be > 0 m")
        x, y, z = (a + b for a, b in zip(loc, ctr, strict=True))
        boxes.append([x, -y, z, 2 * ext[1], 2 * ext[0], 2 * ext[2], float(wrap_angle(-np.radians(angle[1])))])
        names.append(f"{scenario}/{vid}")
    return boxes, names


def vehicle_boxes_fast(doc: dict[str, Any], scenario: str) -> tuple[np.ndarray, list[str]] | None:
    """:func:`vehicle_boxes` at once for a document whose values are all numbers (:func:`frame_yaml_fast`'s); None
    where a vehicle is malformed, for the plain form to name it."""
    vehicles = doc.get("vehicles") or {}
    if not isinstance(vehicles, dict):
        return None
    if not vehicles:
        return np.zeros((0, 7)), []
    zero = (0.0, 0.0, 0.0)
    try:
        arr = np.array([(v["location"], v.get("center", zero), v["angle"], v["extent"]) for v in vehicles.values()],
                       dtype=np.float64)
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    if arr.shape != (len(vehicles), 4, 3) or not np.isfinite(arr).all() or not (arr[:, 3] > 0).all():
        return None
    centre = arr[:, 0] + arr[:, 1]
    ext = arr[:, 3]
    boxes = np.stack([centre[:, 0], -centre[:, 1], centre[:, 2], 2 * ext[:, 1], 2 * ext[:, 0], 2 * ext[:, 2],
                      wrap_angle(-np.radians(arr[:, 2, 1]))], axis=1)
    return boxes, [f"{scenario}/{vid}" for vid in vehicles]


class OpenCOODDataset:
    """The scenarios of one OpenCOOD-layout copy, indexed; iterate keyframes with :meth:`keyframes`."""

    def __init__(self, dataroot: str | Path, ego: str = "auto", max_collaborators: int = 7):
        self.root = Path(dataroot)
        self.meta = self.root  # what the preprocess stage's errors name
        if not self.root.is_dir():
            raise DataError(f"--dataroot {self.root}: directory not found")
        self.ego = parse_ego(ego)
        self.skipped = Skipped()
        found = self._scan()
        if not found:
            raise DataError(f"--dataroot {self.root}: no scenario with an ego and a collaborator in "
                            f"{', '.join(f'{s}/' for s in SPLIT_FOLDERS)}")
        cavs = max(sum(1 for k in s[3] if k >= 0) for s in found)
        rsus = max(sum(1 for k in s[3] if k < 0) for s in found)
        self.slot_names = ([EGO_SLOT] + [f"cav_{i}" for i in range(1, cavs + 1)]
                           + [f"rsu_{i}" for i in range(1, rsus + 1)])[:1 + max_collaborators]
        self.scenarios = [self._assign(i + 1, *s) for i, s in enumerate(found)]

    def _scan(self) -> list[tuple[str, str, Path, list[int], int]]:
        """(name, split, folder, other agent ids, ego) of every usable scenario, in split then name order."""
        for p in sorted(self.root.iterdir()):
            if p.is_dir() and p.name not in SPLIT_FOLDERS:
                self.skipped.folders_not_a_split.append(p.name)
        out = []
        for folder, split in SPLIT_FOLDERS.items():
            base = self.root / folder
            for sc in sorted((p for p in base.iterdir() if p.is_dir()), key=natural_key) if base.is_dir() else []:
                ids = []
                for a in sorted(os.listdir(sc)):
                    if (sc / a).is_dir():
                        if _AGENT_RE.fullmatch(a):
                            ids.append(int(a))
                        else:
                            self.skipped.agent_folders_not_an_id += 1
                name = f"{folder}/{sc.name}"
                ego = self.ego if self.ego is not None else min((k for k in ids if k >= 0), default=None)
                if ego is None or ego not in ids:
                    self.skipped.scenarios_without_ego.append(name)
                    continue
                if len(ids) < 2:
                    self.skipped.scenarios_with_one_agent.append(name)
                    continue
                out.append((name, split, sc, [k for k in ids if k != ego], ego))
        return out

    def _assign(self, number: int, name: str, split: str, folder: Path, others: list[int], ego: int) -> Scenario:
        cavs = sorted(k for k in others if k >= 0)
        rsus = sorted((k for k in others if k < 0), reverse=True)  # -1 first
        slots = {EGO_SLOT: ego}
        for prefix, ids in (("cav", cavs), ("rsu", rsus)):
            for i, k in enumerate(ids, 1):
                if f"{prefix}_{i}" in self.slot_names:
                    slots[f"{prefix}_{i}"] = k
                else:
                    self.skipped.agents_beyond_max_collaborators += 1
        frames: set[int] = set()
        for k in slots.values():
            for f in os.listdir(folder / str(k)):
                m = _FRAME_RE.match(f)
                if m:
                    frames.add(int(m.group(1)))
        return Scenario(name, split, folder, number, ego, slots, sorted(frames))

    # ----------------------------------------------------------------------------------------------------------------
    def collaborator_order(self, ego: str, max_collaborators: int) -> list[str]:
        """The slots: ``ego``, ``cav_1 ..``, ``rsu_1 ..`` (fixed when the copy was scanned)."""
        return list(self.slot_names)

    def slot_kinds(self, slots: list[str]) -> list[str]:
        return ["rsu" if s.startswith("rsu_") else "vehicle" for s in slots]

    def num_scenes(self) -> int:
        return len(self.scenarios)

    def num_keyframes(self) -> int:
        return sum(len(s.frames) for s in self.scenarios)

    def _files(self, sc: Scenario) -> Iterator[Path]:
        for k in sc.slots.values():
            for f in sorted(os.listdir(sc.folder / str(k))):
                if _FRAME_RE.match(f):
                    yield sc.folder / str(k) / f

    def input_hash(self) -> str:
        """SHA-256 of every YAML's bytes (poses and annotations), the name and size of every sweep read, and which id
        sits in which slot."""
        parts = [f"slots:{','.join(self.slot_names)}"]
        for sc in self.scenarios:
            parts.append(f"{sc.name}:{sorted(sc.slots.items())}")
            protocol = sc.folder / "data_protocol.yaml"
            if protocol.is_file():
                parts.append(f"{sc.name}/data_protocol.yaml:{sha256_bytes(protocol.read_bytes())}")
            for p in self._files(sc):
                rel = p.relative_to(self.root).as_posix()
                parts.append(f"{rel}:{sha256_bytes(p.read_bytes())}" if p.suffix == ".yaml"
                             else f"{rel}:{p.stat().st_size}")
        return sha256_bytes("\n".join(parts).encode())

    def scenario_table(self) -> list[dict[str, Any]]:
        """Which scenario is which scene number, and which agent id sits in which slot (for preprocess.json)."""
        return [{"scene": sc.number, "scenario": sc.name, "split": sc.split, "frames": len(sc.frames),
                 "slots": dict(sc.slots)} for sc in self.scenarios]

    def keyframes(self, warnings: ReadWarnings | None = None) -> Iterator[Keyframe]:
        """Every keyframe of every scenario, scenarios in split then name order, frames in time order."""
        warnings = warnings if warnings is not None else OpenCOODWarnings()
        for sc in self.scenarios:
            for i, frame in enumerate(sc.frames):
                yield self._keyframe(sc, i, frame, warnings)

    def _keyframe(self, sc: Scenario, i: int, frame: int, warnings: ReadWarnings) -> Keyframe:
        sweeps: dict[str, AgentSweep] = {}
        boxes: list[list[float]] = []
        instances: list[str] = []
        seen: set[str] = set()
        for slot, agent in sc.slots.items():
            stem = sc.folder / str(agent) / f"{frame:06d}"
            ypath, ppath = _existing(stem, ".yaml"), _existing(stem, ".pcd")
            if ypath is None and ppath is None:
                continue  # the agent is not in this frame (it entered later or left)
            if ppath is None:
                raise DataError(f"{stem}.pcd: point cloud file not found (its .yaml is there)")
            if ypath is None:
                raise DataError(f"{stem}.yaml: YAML file not found (its .pcd is there)")
            doc, numeric = read_frame_yaml(ypath)
            lidar = carla_pose_to_transform(_vector(ypath, doc, "lidar_pose", 6))
            if "true_ego_pos" in doc:
                body = carla_pose_to_transform(_vector(ypath, doc, "true_ego_pos", 6))
            else:
                body = lidar
                if isinstance(warnings, OpenCOODWarnings):
                    warnings.poses_without_true_ego_pos += 1
            pts = clean_points(carla_points_to_right_handed(read_pcd(ppath)), ppath, warnings)
            sweeps[slot] = AgentSweep(slot, pts, invert_transform(body) @ lidar, body, str(ppath.relative_to(self.root)))
            fast = vehicle_boxes_fast(doc, sc.name) if numeric else None
            b, names = fast if fast is not None else vehicle_boxes(ypath, doc, sc.name)
            for box, name in zip(b, names, strict=True):
                if name not in seen:  # the union over agents; the first agent's annotation of a vehicle kept
                    seen.add(name)
                    boxes.append(list(box))
                    instances.append(name)
        return Keyframe(token=f"{sc.name}/{frame:06d}", scene_name=sc.name, scene_number=sc.number, index=i,
                        timestamp_us=frame * FRAME_TICK_US, split=sc.split, sweeps=sweeps,
                        boxes_global=np.asarray(boxes, np.float64).reshape(-1, 7), box_instances=instances)


def _existing(stem: Path, suffix: str) -> Path | None:
    """``stem + suffix``, or the same frame number written without zero padding, when it exists."""
    for p in (stem.with_name(stem.name + suffix), stem.with_name(str(int(stem.name)) + suffix)):
        if p.is_file():
            return p
    return None


__all__ = ["OpenCOODDataset", "OpenCOODWarnings", "is_opencood_layout", "read_yaml", "vehicle_boxes", "parse_ego"]
