"""Dataclass configs for every stage, the presets (``quick``, ``paper``), TOML loading and unit parsing."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, model_validator

from .errors import SchedcpError
from .settings import NAME_RE, Bool, Fraction, Int, Name, Real, Str, one_of, settings

DEFAULT_CACHE = Path("cache")
CACHE_ENV = "SCHEDCP_CACHE"


def validate_name(value: Any, option: str) -> str:
    """A name that becomes one path component under the cache (a dataset, an agent, a sweep): letters, digits and
    ``_ . , = + -``, starting with a letter or digit, at most 200 characters; no ``/``, no ``..``, not empty."""
    if not isinstance(value, str) or not NAME_RE.fullmatch(value) or ".." in value:
        shown = repr(value) if isinstance(value, str) else f"{value!r} ({type(value).__name__})"
        raise SchedcpError(f"{option} {shown}: not a valid name",
                           hint="one path component: letters, digits and _ . , = + - (starting with a letter or "
                                "digit, no '..'), at most 200 characters")
    return value


def check_number(value: Any, option: str, *, minimum: float | None = None, exclusive: bool = False,
                 maximum: float | None = None, integer: bool = False) -> None:
    """A finite number (an int when ``integer``) within [minimum, maximum] ((minimum, ...] when ``exclusive``);
    otherwise a one-line error naming ``option``."""
    def show(x: Any) -> str:
        return str(x) if isinstance(x, int) else f"{x:g}"

    kind = "an integer" if integer else "a number"
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type:
        raise SchedcpError(f"{option} = {value!r}: expected {kind}, got {type(value).__name__}")
    if not math.isfinite(value):
        raise SchedcpError(f"{option} = {value}: must be a finite number")
    if minimum is not None and (value <= minimum if exclusive else value < minimum):
        raise SchedcpError(f"{option} = {show(value)}: must be {'>' if exclusive else '>='} {show(minimum)}")
    if maximum is not None and value > maximum:
        raise SchedcpError(f"{option} = {show(value)}: must be <= {show(maximum)}")


def resolve_cache_root(cache: str | os.PathLike | None = None) -> Path:
    """The artifact root: the ``--cache`` option, else ``$SCHEDCP_CACHE``, else ``./cache``."""
    if cache is not None and str(cache) != "":
        return Path(cache)
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else DEFAULT_CACHE


SIGNED_SINCE = "signed_since"  # the dataclass field metadata key of :func:`signed_since`


def signed_since(version: int, default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING) -> Any:
    """A config field that joined the signatures at signature ``version`` (1: the first release's fields, which carry
    no mark). While at its default it is left out of every signature (:func:`drop_unsigned_defaults`), so artifacts
    written before it existed stay current; a new field that changes results is declared with the next version."""
    return field(default=default, default_factory=default_factory, metadata={SIGNED_SINCE: int(version)})


# --------------------------------------------------------------------------------------------------------------------
# The synthetic V2X world
# --------------------------------------------------------------------------------------------------------------------
MAX_SEED = 2 ** 32 - 1  # every seed (world, channel, training, evaluation): what numpy and torch take everywhere
MAX_SCENES = 10_000  # per split: a world larger than this is a typo, refused before anything is generated
MAX_COLLABORATORS = 16
FORMATS = ("auto", "v2xsim", "opencood")  # the dataset layouts preprocess reads

Seed = Annotated[Int, Field(ge=0, le=MAX_SEED)]
Scenes = Annotated[Int, Field(ge=0, le=MAX_SCENES)]  # a split may be empty
Count = Annotated[Int, Field(ge=0, le=500)]
Degrees = Annotated[Real, Field(ge=-90, le=90)]
Speed = Annotated[Real, Field(ge=0, le=250)]
Lanes = Annotated[Int, Field(ge=1, le=4)]
Height = Annotated[Real, Field(ge=-100, le=100)]


def ordered_pair(pair: tuple, name: str, *, strict: bool = False) -> None:
    """A (low, high) pair with low <= high (low < high when ``strict``): a rule across two values."""
    if pair[0] > pair[1] or (strict and pair[0] == pair[1]):
        raise ValueError(f"{name} = [{pair[0]:g}, {pair[1]:g}]: the low end must be "
                         f"{'below' if strict else 'at most'} the high end")


@settings
class LidarConfig:
    """A 32-beam spinning LiDAR (V2X-Sim uses 32 channels, 70 m range)."""

    beams: Annotated[Int, Field(ge=1, le=256)] = 32
    fov_up_deg: Degrees = 10.0
    fov_down_deg: Degrees = -25.0
    azimuth_step_deg: Annotated[Real, Field(ge=0.01, le=45)] = 0.4
    max_range_m: Annotated[Real, Field(gt=0, le=1000)] = 70.0
    range_noise_m: Annotated[Real, Field(ge=0, le=10)] = 0.02  # std of Gaussian range noise
    dropout: Annotated[Real, Field(ge=0, le=0.99)] = 0.02  # probability a return is lost

    @model_validator(mode="after")
    def _field_of_view(self) -> LidarConfig:
        ordered_pair((self.fov_down_deg, self.fov_up_deg), "[fov_down_deg, fov_up_deg]", strict=True)
        return self


@settings
class WorldConfig:
    """The built-in synthetic V2X world (docs/world.md); everything is deterministic from ``seed``."""

    seed: Seed = 0
    version: Str = "v2.0-mini"  # metadata folder name, as in V2X-Sim 2.0
    train_scenes: Scenes = 24
    val_scenes: Scenes = 8  # 80 validation frames: what training keeps its best checkpoint on (docs/training.md)
    test_scenes: Scenes = 40  # 400 test frames from 40 scenes: enough scenes for intervals that resample scenes
    # the selection split (after the test scenes, so no other scene changes): 600 frames from 60 scenes shaped like
    # the test's, on which finished candidates are chosen (docs/training.md, "Which split decides"); 0: none
    select_scenes: Scenes = 60
    # keyframes at 5 Hz (quick: many short scenes, 720 frames, for layout diversity)
    frames_per_scene: Annotated[Int, Field(ge=1, le=10_000)] = 10
    max_train_frames: Annotated[Int, Field(ge=1)] | None = None  # cap (the paper preset uses 2,574 training frames)
    max_test_frames: Annotated[Int, Field(ge=1)] | None = None
    # collaborating vehicles besides the ego (V2X-Sim has up to 5 vehicles)
    num_cavs: Annotated[Int, Field(ge=0, le=MAX_COLLABORATORS)] = 3
    rsu: Bool = True  # one roadside unit, agent id_0
    # the chance that a CAV is in communication range for only part of a scene: it enters or leaves (as agents do in
    # OPV2V, V2XSet and V2X-Real); 0 (V2X-Sim's case): every agent in every keyframe
    part_time: Fraction = signed_since(2, 0.0)
    moving_vehicles: tuple[Count, Count] = (20, 30)  # min, max other moving vehicles per scene (a busy town centre)
    parked_vehicles: tuple[Count, Count] = (14, 24)  # min, max parked vehicles (only on roads with parking strips)
    speed_kmh: tuple[Speed, Speed] = (0.0, 25.0)  # the paper's Table II
    lanes_per_direction: tuple[Lanes, Lanes] = (1, 2)  # min, max lanes each way, drawn per road and scene
    parking_lane_prob: Fraction = 0.5  # chance that a road has parking strips along its curbs
    keyframe_hz: Annotated[Real, Field(gt=0, le=100)] = 5.0
    lidar: LidarConfig = field(default_factory=LidarConfig)

    @model_validator(mode="after")
    def _a_world(self) -> WorldConfig:
        if self.train_scenes + self.val_scenes + self.test_scenes + self.select_scenes == 0:
            raise ValueError("no scenes (train_scenes, val_scenes, test_scenes and select_scenes are all 0)")
        if self.num_cavs == 0 and not self.rsu:
            raise ValueError("no collaborator (num_cavs = 0 and rsu = false); nothing to schedule")
        for name in ("moving_vehicles", "parked_vehicles", "speed_kmh", "lanes_per_direction"):
            ordered_pair(getattr(self, name), name)
        return self


# --------------------------------------------------------------------------------------------------------------------
# Preprocessing into frames.h5
# --------------------------------------------------------------------------------------------------------------------
@settings
class PreprocessConfig:
    """Read a V2X-Sim 2.0 layout (real or synthetic) into ``cache/<dataset>/frames.h5``."""

    dataset: Name = "synthetic-quick"
    dataroot: Str | None = None  # None: generate the synthetic world under cache/<dataset>/raw
    # the layout of dataroot (docs/datasets.md): v2xsim (nuScenes tables), opencood (OPV2V, V2XSet, V2X-Real), or auto
    # (detected from the folders; the synthetic world is written in v2xsim's unless this says opencood)
    format: Annotated[Str, one_of(FORMATS)] = signed_since(2, "auto")
    version: Str = "v2.0-mini"  # v2xsim: the metadata folder
    # auto: id_1, the first vehicle (v2xsim); the lowest non-negative agent id of each scenario (opencood);
    # otherwise an agent name (v2xsim: id_<k>) or id (opencood: an integer)
    ego_agent: Str = "auto"
    # N; collaborators are the other vehicles then the RSU, in id order
    max_collaborators: Annotated[Int, Field(ge=1, le=MAX_COLLABORATORS)] = 4
    bev_range_m: Annotated[Real, Field(gt=0, le=500)] = 32.0  # x, y in [-32, 32] m around the ego (V2X-Sim convention)
    z_range_m: tuple[Height, Height] = (-1.0, 4.0)  # ego body frame, ground at z = 0
    # a GT box holding fewer of an agent's points is hidden from that agent
    min_points_visible: Annotated[Int, Field(ge=0, le=100_000)] = 5
    world: WorldConfig = field(default_factory=WorldConfig)

    @model_validator(mode="after")
    def _z_range(self) -> PreprocessConfig:
        ordered_pair(self.z_range_m, "z_range_m", strict=True)
        return self


# --------------------------------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------------------------------
def world_preset(name: str) -> WorldConfig:
    """``quick``: a few hundred frames for the demo and tests; ``paper``: 2,574 training + 500 test frames (Table III)."""
    if name == "quick":
        return WorldConfig()
    if name == "paper":
        return WorldConfig(
            train_scenes=26, val_scenes=1, test_scenes=5, select_scenes=5, frames_per_scene=100,
            max_train_frames=2574, max_test_frames=500,
        )
    if name == "tiny":  # for tests: seconds, not minutes
        return WorldConfig(train_scenes=2, val_scenes=1, test_scenes=1, select_scenes=1, frames_per_scene=3,
                           moving_vehicles=(4, 6), parked_vehicles=(2, 4),
                           lidar=LidarConfig(beams=16, azimuth_step_deg=1.0))
    if name == "opv2v":  # the quick world shaped like OPV2V / V2XSet: 6 CAVs and an RSU, CAVs entering and leaving
        return WorldConfig(num_cavs=6, part_time=0.3)
    raise SchedcpError(f"unknown preset '{name}'", hint=f"choose one of: {', '.join(PRESETS)}")


PRESETS = ("quick", "paper", "tiny", "opv2v")
# OpenCOOD's PointPillars range is x in [-140.8, 140.8] m, y in [-40, 40] m; the detector's grid is square, so the
# opv2v preset reads the widest square inside it (docs/datasets.md)
OPENCOOD_BEV_RANGE_M = 40.0
OPENCOOD_MAX_COLLABORATORS = 7  # OPV2V: up to 7 CAVs in a frame; V2XSet: CAVs and an RSU


def preprocess_preset(name: str) -> PreprocessConfig:
    """The world of :func:`world_preset` and how it is read; ``opv2v`` reads the OpenCOOD layout, a real copy's
    (``--dataroot``) or the synthetic world's, written in it."""
    world = world_preset(name)
    if name == "opv2v":
        return PreprocessConfig(dataset=f"synthetic-{name}", format="opencood", world=world,
                                max_collaborators=OPENCOOD_MAX_COLLABORATORS, bev_range_m=OPENCOOD_BEV_RANGE_M)
    return PreprocessConfig(dataset=f"synthetic-{name}", version=world.version, world=world)


# --------------------------------------------------------------------------------------------------------------------
# TOML and dict round trips
# --------------------------------------------------------------------------------------------------------------------
def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


# --------------------------------------------------------------------------------------------------------------------
# Signatures: which config fields an artifact must match to be current
# --------------------------------------------------------------------------------------------------------------------
def signature_version(*classes: type) -> int:
    """The highest :func:`signed_since` version among the fields of ``classes`` (1 when none is marked)."""
    return max([1, *(f.metadata.get(SIGNED_SINCE, 1) for cls in classes for f in dataclasses.fields(cls))])


def _plain_value(value: Any) -> Any:
    return [_plain_value(v) for v in value] if isinstance(value, (tuple, list)) else value


def drop_unsigned_defaults(section: dict[str, Any], cls: type) -> dict[str, Any]:
    """``section`` (a dict of ``cls``'s fields, as :func:`to_dict` gives) without the :func:`signed_since` fields that
    are at their defaults; the dict is changed in place and returned."""
    for f in dataclasses.fields(cls):
        if SIGNED_SINCE not in f.metadata or f.name not in section:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:  # what calling the MISSING default_factory raised before the check: the field has no default
            raise TypeError(f"{cls.__name__}.{f.name}: a signed_since field without a default")
        if _plain_value(section[f.name]) == _plain_value(default):
            del section[f.name]
    return section


MAX_TOML_DEPTH = 16  # tables and arrays within each other: every config of this package needs 4 at most


def _nesting(value: Any, limit: int = MAX_TOML_DEPTH + 1) -> int:
    """How deeply tables and arrays nest in ``value`` (counted up to ``limit``)."""
    if limit <= 0 or not isinstance(value, (dict, list)):
        return 0
    items = value.values() if isinstance(value, dict) else value
    return 1 + max((_nesting(v, limit - 1) for v in items), default=0)


def load_toml(path: str | os.PathLike, sections: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Read a TOML config; ``sections``: the top-level tables this command reads (any other is refused, as a
    misspelt key is)."""
    path = Path(path)
    if not path.is_file():
        raise SchedcpError(f"{path}: config file not found")
    try:
        doc = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise SchedcpError(f"{path}: not UTF-8 text (byte {exc.start})", hint="save the TOML file as UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise SchedcpError(f"{path}: invalid TOML: {exc}") from None
    except RecursionError:
        raise SchedcpError(f"{path}: values nested too deeply (at most {MAX_TOML_DEPTH} levels)") from None
    except OSError as exc:
        raise SchedcpError(f"{path}: cannot read the config file ({exc.strerror})") from None
    if _nesting(doc) > MAX_TOML_DEPTH:
        raise SchedcpError(f"{path}: values nested too deeply (at most {MAX_TOML_DEPTH} levels)")
    if sections is not None:
        for key, value in doc.items():
            if key not in sections:
                raise SchedcpError(f"{path}: unknown table [{key}]", hint="this command reads: "
                                   + ", ".join(f"[{s}]" for s in sections))
            if not isinstance(value, dict):
                raise SchedcpError(f"{path}: '{key}' must be a table [{key}], got {type(value).__name__}")
    return doc


# --------------------------------------------------------------------------------------------------------------------
# Units
# --------------------------------------------------------------------------------------------------------------------
_FREQ_UNITS = {"hz": 1e-3, "khz": 1.0, "mhz": 1e3, "ghz": 1e6}
_TIME_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}
MAX_BANDWIDTHS = 200  # bandwidths one command evaluates (checked before the list is built)
MAX_INTERVAL_MS = 2000.0  # 400 slots: ten times the paper's 200 ms (checked before anything is allocated)
DEFAULT_BANDWIDTHS = "25,50,100,200-600kHz"  # the regime map: log-spaced where bandwidth binds, then the paper's range


def parse_bandwidths_khz(text: str, step_khz: float = 100.0, *, option: str = "--bandwidth", count: int | None = None,
                         expected: str = "") -> list[float]:
    """Parse ``200-600kHz`` (with ``step_khz``), ``300kHz``, ``0.2-0.6MHz``, ``200,300,600kHz`` or a mix such as
    ``25,50,100,200-600kHz`` (one unit, at the end) into kHz values, in the order given (at most
    ``MAX_BANDWIDTHS``, checked before the list is built). Errors name ``option``; with ``count``, any other number of
    bandwidths is an error saying ``expected``."""
    s = text.strip().lower().replace(" ", "")
    m = re.fullmatch(r"([0-9.,\-]+)(hz|khz|mhz|ghz)?", s)
    if not m:
        raise SchedcpError(f"{option} '{text}': expected e.g. 200-600kHz, 300kHz, 0.2-0.6MHz or 200,300,600kHz")
    body, unit = m.group(1), m.group(2) or "khz"
    scale = _FREQ_UNITS[unit]
    vals: list[float] = []
    for item in body.split(","):
        if item == "":
            continue
        if item.startswith("-"):
            raise SchedcpError(f"{option} '{text}': bandwidths must be positive")
        try:
            if "-" in item:
                lo_s, hi_s = item.split("-", 1)
                lo, hi = float(lo_s) * scale, float(hi_s) * scale
                if hi < lo:
                    raise SchedcpError(f"{option} '{text}': the range is reversed (write low-high, e.g. 200-600kHz)")
                if step_khz <= 0 or not math.isfinite(step_khz):
                    raise SchedcpError(f"--step {step_khz:g}: must be a positive number")
                n = int(round((hi - lo) / step_khz)) if math.isfinite(hi - lo) else MAX_BANDWIDTHS
                if len(vals) + n + 1 > MAX_BANDWIDTHS:
                    raise SchedcpError(f"{option} '{text}': {len(vals) + n + 1:.3g} bandwidths, at most "
                                       f"{MAX_BANDWIDTHS}", hint="use a larger --step or a shorter range")
                part = [lo + i * step_khz for i in range(n + 1)]
                if abs(part[-1] - hi) > 1e-6:
                    part.append(hi)
                vals += part
            else:
                vals.append(float(item) * scale)
        except ValueError:
            raise SchedcpError(f"{option} '{text}': could not parse the numbers") from None
        if len(vals) > MAX_BANDWIDTHS:
            raise SchedcpError(f"{option} '{text[:40]}': {len(vals)} bandwidths, at most {MAX_BANDWIDTHS}")
    if not vals or any(not math.isfinite(v) or v <= 0 for v in vals):
        raise SchedcpError(f"{option} '{text}': bandwidths must be positive")
    if count is not None and len(vals) != count:
        raise SchedcpError(f"{option} {text}: {expected or f'expected {count} bandwidth(s)'}")
    return [round(v, 6) for v in vals]


def parse_duration_ms(text: str, option: str = "--interval") -> float:
    """Parse ``5ms``, ``200ms``, ``0.2s`` or a bare number (ms); errors name ``option``."""
    s = text.strip().lower().replace(" ", "")
    m = re.fullmatch(r"([0-9.]+)(us|ms|s)?", s)
    try:
        if not m:
            raise ValueError
        return float(m.group(1)) * _TIME_UNITS[m.group(2) or "ms"]
    except ValueError:
        raise SchedcpError(f"{option} '{text}': expected a duration, e.g. 200ms or 0.2s") from None
