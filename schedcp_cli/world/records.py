"""In-memory records of a generated world: what the V2X-Sim-layout writer turns into tables and .pcd.bin files.

Frames and conventions (the same as V2X-Sim 2.0 / nuScenes):
- global frame: x east, y north, z up, metres; yaw counter-clockwise from +x, radians;
- an agent's body ("ego") frame: origin on the ground under the vehicle centre (or the RSU pole foot), x forward;
- the LiDAR sensor frame: the body frame shifted by ``AgentSpec.sensor_translation`` (no rotation);
- boxes: centre (x, y, z) at the box's geometric centre, size (w, l, h) = (width across, length along heading, height).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class AgentSpec:
    """One LiDAR-carrying agent. ``name`` is the V2X-Sim agent id: ``id_0`` is the RSU, ``id_1``.. the vehicles."""

    name: str
    kind: str  # "vehicle" | "rsu"
    sensor_translation: tuple[float, float, float]  # sensor position in the agent's body frame (m)
    instance_token: str | None = None  # the annotation instance of the agent's own vehicle (None for the RSU)


@dataclass
class ObjectBox:
    """One annotated object in the global frame."""

    instance_token: str
    category: str  # e.g. "vehicle.car"
    center: np.ndarray  # (3,) float64, box centre
    size: np.ndarray  # (3,) float64, (w, l, h)
    yaw: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) m/s, global frame
    parked: bool = False


@dataclass
class AgentFrame:
    """One agent at one keyframe."""

    translation: np.ndarray  # (3,) body origin in the global frame
    yaw: float  # body heading in the global frame
    points: np.ndarray  # (P, 5) float32: x, y, z, intensity, ring, in the *sensor* frame


@dataclass
class KeyframeRecord:
    timestamp_us: int
    agents: dict[str, AgentFrame]  # by agent name; an agent may be missing in some frames
    boxes: list[ObjectBox]  # every annotated object (agents' own vehicles included)


@dataclass
class WorldMap:
    """Static layout, for plots (Fig. 11) and the map table: axis-aligned buildings and lane centre lines."""

    name: str
    buildings: list[tuple[float, float, float, float, float]]  # (xmin, ymin, xmax, ymax, height) global frame
    lanes: list[list[tuple[float, float]]]  # polylines of lane centres
    road_half_width: float
    # optional: (half width of the road along y, measured in x; of the road along x, measured in y) when they differ
    road_half_widths: tuple[float, float] | None = None


@dataclass
class SceneRecord:
    name: str  # "scene_<S>"
    index: int  # S
    description: str
    split: str  # "train" | "val" | "test"
    agents: list[AgentSpec]
    keyframes: list[KeyframeRecord]
    world_map: WorldMap
