"""Dataclass configs for every stage, the presets (``quick``, ``paper``), TOML loading and unit parsing."""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from .errors import SchedcpError

DEFAULT_CACHE = Path("cache")
CACHE_ENV = "SCHEDCP_CACHE"


def resolve_cache_root(cache: str | os.PathLike | None = None) -> Path:
    """The artifact root: the ``--cache`` option, else ``$SCHEDCP_CACHE``, else ``./cache``."""
    if cache is not None and str(cache) != "":
        return Path(cache)
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else DEFAULT_CACHE


# --------------------------------------------------------------------------------------------------------------------
# The synthetic V2X world
# --------------------------------------------------------------------------------------------------------------------
@dataclass
class LidarConfig:
    """A 32-beam spinning LiDAR (V2X-Sim uses 32 channels, 70 m range)."""

    beams: int = 32
    fov_up_deg: float = 10.0
    fov_down_deg: float = -25.0
    azimuth_step_deg: float = 0.4
    max_range_m: float = 70.0
    range_noise_m: float = 0.02  # std of Gaussian range noise
    dropout: float = 0.02  # probability a return is lost


@dataclass
class WorldConfig:
    """The built-in synthetic V2X world (DESIGN.md section 2); everything is deterministic from ``seed``."""

    seed: int = 0
    version: str = "v2.0-mini"  # metadata folder name, as in V2X-Sim 2.0
    train_scenes: int = 24
    val_scenes: int = 2
    test_scenes: int = 40  # 400 test frames from 40 scenes: enough scenes for intervals that resample scenes
    frames_per_scene: int = 10  # keyframes at 5 Hz (quick: many short scenes, 660 frames, for layout diversity)
    max_train_frames: int | None = None  # cap (the paper preset uses 2,574 training frames)
    max_test_frames: int | None = None
    num_cavs: int = 3  # collaborating vehicles besides the ego (V2X-Sim has up to 5 vehicles)
    rsu: bool = True  # one roadside unit, agent id_0
    moving_vehicles: tuple[int, int] = (20, 30)  # min, max other moving vehicles per scene (a busy town centre)
    parked_vehicles: tuple[int, int] = (14, 24)  # min, max parked vehicles (only on roads with parking strips)
    speed_kmh: tuple[float, float] = (0.0, 25.0)  # the paper's Table II
    lanes_per_direction: tuple[int, int] = (1, 2)  # min, max lanes each way, drawn per road and scene
    parking_lane_prob: float = 0.5  # chance that a road has parking strips along its curbs
    keyframe_hz: float = 5.0
    lidar: LidarConfig = field(default_factory=LidarConfig)


# --------------------------------------------------------------------------------------------------------------------
# Preprocessing into frames.h5
# --------------------------------------------------------------------------------------------------------------------
@dataclass
class PreprocessConfig:
    """Read a V2X-Sim 2.0 layout (real or synthetic) into ``cache/<dataset>/frames.h5``."""

    dataset: str = "synthetic-quick"
    dataroot: str | None = None  # None: generate the synthetic world under cache/<dataset>/raw
    version: str = "v2.0-mini"
    ego_agent: str = "id_1"  # documented choice: the first vehicle is the ego
    max_collaborators: int = 4  # N; collaborators are the other vehicles then the RSU, in id order
    bev_range_m: float = 32.0  # x, y in [-32, 32] m around the ego (V2X-Sim convention)
    z_range_m: tuple[float, float] = (-1.0, 4.0)  # ego body frame, ground at z = 0
    min_points_visible: int = 5  # a GT box holding fewer of an agent's points is hidden from that agent
    world: WorldConfig = field(default_factory=WorldConfig)


# --------------------------------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------------------------------
def world_preset(name: str) -> WorldConfig:
    """``quick``: a few hundred frames for the demo and tests; ``paper``: 2,574 training + 500 test frames (Table III)."""
    if name == "quick":
        return WorldConfig()
    if name == "paper":
        return WorldConfig(
            train_scenes=26, val_scenes=1, test_scenes=5, frames_per_scene=100,
            max_train_frames=2574, max_test_frames=500,
        )
    if name == "tiny":  # for tests: seconds, not minutes
        return WorldConfig(train_scenes=2, val_scenes=1, test_scenes=1, frames_per_scene=3,
                           moving_vehicles=(4, 6), parked_vehicles=(2, 4),
                           lidar=LidarConfig(beams=16, azimuth_step_deg=1.0))
    raise SchedcpError(f"unknown preset '{name}'", hint="choose one of: quick, paper, tiny")


PRESETS = ("quick", "paper", "tiny")


def preprocess_preset(name: str) -> PreprocessConfig:
    world = world_preset(name)
    return PreprocessConfig(dataset=f"synthetic-{name}", version=world.version, world=world)


# --------------------------------------------------------------------------------------------------------------------
# TOML and dict round trips
# --------------------------------------------------------------------------------------------------------------------
T = TypeVar("T")


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(cls: type[T], data: dict[str, Any], *, where: str = "config") -> T:
    """Build dataclass ``cls`` from a (nested) dict, rejecting unknown keys with a message naming them."""
    if not isinstance(data, dict):
        raise SchedcpError(f"{where}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise SchedcpError(f"{where}: unknown key(s) {', '.join(unknown)}", hint=f"known: {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        default = getattr(cls(), name) if _has_default(f) else None
        if dataclasses.is_dataclass(default):
            kwargs[name] = from_dict(type(default), value, where=f"{where}.{name}")
        elif isinstance(default, tuple) and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _has_default(f: dataclasses.Field) -> bool:
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING  # type: ignore[misc]


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise SchedcpError(f"{path}: config file not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SchedcpError(f"{path}: invalid TOML: {exc}") from None


# --------------------------------------------------------------------------------------------------------------------
# Units
# --------------------------------------------------------------------------------------------------------------------
_FREQ_UNITS = {"hz": 1e-3, "khz": 1.0, "mhz": 1e3, "ghz": 1e6}
_TIME_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


MAX_BANDWIDTHS = 1000  # values one --bandwidth may expand to
DEFAULT_BANDWIDTHS = "25,50,100,200-600kHz"  # the regime map: log-spaced where bandwidth binds, then the paper's range


def parse_bandwidths_khz(text: str, step_khz: float = 100.0) -> list[float]:
    """Parse ``200-600kHz`` (with ``step_khz``), ``300kHz``, ``0.2-0.6MHz``, ``200,300,600kHz`` or a mix such as
    ``25,50,100,200-600kHz`` (one unit, at the end) into kHz values, in the order given."""
    s = text.strip().lower().replace(" ", "")
    m = re.fullmatch(r"([0-9.,\-]+)(hz|khz|mhz|ghz)?", s)
    if not m:
        raise SchedcpError(f"--bandwidth '{text}': expected e.g. 200-600kHz, 300kHz, 0.2-0.6MHz or 200,300,600kHz")
    body, unit = m.group(1), m.group(2) or "khz"
    scale = _FREQ_UNITS[unit]
    vals: list[float] = []
    for item in body.split(","):
        if item == "":
            continue
        if item.startswith("-"):
            raise SchedcpError(f"--bandwidth '{text}': bandwidths must be positive")
        try:
            if "-" in item:
                lo_s, hi_s = item.split("-", 1)
                lo, hi = float(lo_s) * scale, float(hi_s) * scale
                if hi < lo:
                    raise SchedcpError(f"--bandwidth '{text}': the range is reversed (write low-high, e.g. 200-600kHz)")
                if step_khz <= 0 or not np.isfinite(step_khz):
                    raise SchedcpError(f"--step {step_khz:g}: must be a positive number")
                n = int(round((hi - lo) / step_khz)) if np.isfinite(hi - lo) else MAX_BANDWIDTHS
                if len(vals) + n + 1 > MAX_BANDWIDTHS:
                    raise SchedcpError(f"--bandwidth '{text}': more than {MAX_BANDWIDTHS} bandwidths",
                                       hint="use a larger --step or a shorter range")
                part = [lo + i * step_khz for i in range(n + 1)]
                if abs(part[-1] - hi) > 1e-6:
                    part.append(hi)
                vals += part
            else:
                vals.append(float(item) * scale)
        except ValueError:
            raise SchedcpError(f"--bandwidth '{text}': could not parse the numbers") from None
        if len(vals) > MAX_BANDWIDTHS:
            raise SchedcpError(f"--bandwidth '{text}': more than {MAX_BANDWIDTHS} bandwidths")
    if not vals or any(not np.isfinite(v) or v <= 0 for v in vals):
        raise SchedcpError(f"--bandwidth '{text}': bandwidths must be positive")
    return [round(v, 6) for v in vals]


def parse_duration_ms(text: str) -> float:
    """Parse ``5ms``, ``200ms``, ``0.2s`` or a bare number (ms)."""
    s = text.strip().lower().replace(" ", "")
    m = re.fullmatch(r"([0-9.]+)(us|ms|s)?", s)
    if not m:
        raise SchedcpError(f"duration '{text}': expected e.g. 200ms or 0.2s")
    return float(m.group(1)) * _TIME_UNITS[m.group(2) or "ms"]
