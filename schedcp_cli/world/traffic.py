"""Vehicles of the synthetic world: sizes, placement along lanes and curbs, and a simple car-following simulation.

Traffic model (enough for realistic occlusion patterns, not a traffic simulator):
- a fixed-time traffic light gives the NS and EW roads alternate green phases separated by an all-red interval;
- a vehicle drives straight along its lane towards its desired speed (drawn in the paper's 0-25 km/h, Table II) with
  a bounded acceleration, never closer than ``MIN_GAP_M`` to its leader, stops at the stop line on red, and does not
  enter the crossing while a vehicle of the other road is still in it; queues at red lights form by themselves;
- vehicles that leave the map are dropped and new ones enter at the lane ends (fresh instance tokens);
- parked vehicles stand in the parking strips with zero velocity (``ObjectBox.parked``).
Turning is not modelled: every vehicle goes straight through.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .layout import Lane, RoadGeometry
from .records import ObjectBox

MIN_GAP_M = 2.0  # bumper-to-bumper distance kept to the leader
ACCEL_MPS2 = 2.5  # bounded acceleration from a standstill
SPAWN_PROB_PER_STEP = 0.03  # per lane and keyframe, when the lane entry is free

# category, probability, mean (w, l, h) and std (w, l, h): dimensions of real vehicles. "vehicle.car" is drawn from two
# body types, saloons / hatchbacks and SUVs / crossovers (nearly half of today's urban fleet and of CARLA's blueprints);
# their height matters, a roof LiDAR at 1.9 m sees over a 1.45 m saloon but hardly over a 1.75 m SUV.
VEHICLE_TYPES = (
    ("vehicle.car", 0.40, (1.80, 4.45, 1.45), (0.07, 0.30, 0.05)),
    ("vehicle.car", 0.34, (1.95, 4.75, 1.75), (0.07, 0.25, 0.07)),
    ("vehicle.van", 0.13, (2.00, 5.20, 2.10), (0.08, 0.30, 0.15)),
    ("vehicle.truck", 0.08, (2.45, 7.50, 3.00), (0.08, 0.80, 0.25)),
    ("vehicle.bus.rigid", 0.05, (2.55, 11.5, 3.20), (0.03, 0.70, 0.10)),
)


def draw_vehicle_type(rng: np.random.Generator, category: str | None = None) -> tuple[str, np.ndarray]:
    """A category and its size (w, l, h), Gaussian around the type's mean (clipped to +-2 std)."""
    if category is None:
        probs = np.array([t[1] for t in VEHICLE_TYPES])
        k = int(rng.choice(len(VEHICLE_TYPES), p=probs / probs.sum()))
    else:
        ks = [i for i, t in enumerate(VEHICLE_TYPES) if t[0] == category]
        probs = np.array([VEHICLE_TYPES[i][1] for i in ks])
        k = ks[int(rng.choice(len(ks), p=probs / probs.sum()))] if len(ks) > 1 else ks[0]
    name, _, mean, std = VEHICLE_TYPES[k]
    size = np.asarray(mean) + np.clip(rng.standard_normal(3), -2.0, 2.0) * np.asarray(std)
    return name, size


def instance_token(*parts) -> str:
    """A deterministic 32-hex-digit token (nuScenes style) from the given parts."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


@dataclass
class Vehicle:
    """One vehicle's state; ``s`` is its centre's lane coordinate."""

    token: str
    category: str
    size: np.ndarray  # (w, l, h)
    lane: Lane
    s: float
    desired_speed: float = 0.0  # m/s
    speed: float = 0.0  # m/s, over the step to the next keyframe
    parked: bool = False
    reflectivity: float = 0.6
    agent: str | None = None  # the V2X-Sim agent name when this vehicle carries a LiDAR

    @property
    def half_length(self) -> float:
        return float(self.size[1]) / 2

    @property
    def xy(self) -> np.ndarray:
        return self.lane.point(self.s)

    @property
    def yaw(self) -> float:
        return self.lane.yaw

    def box_array(self) -> np.ndarray:
        """(7,) ``cx, cy, cz, w, l, h, yaw``."""
        x, y = self.xy
        w, l, h = self.size
        return np.array([x, y, h / 2, w, l, h, self.yaw])

    def object_box(self) -> ObjectBox:
        x, y = self.xy
        u = np.array([*self.lane.u, 0.0])
        return ObjectBox(instance_token=self.token, category=self.category,
                         center=np.array([x, y, self.size[2] / 2]), size=np.array(self.size, dtype=np.float64),
                         yaw=self.yaw, velocity=u * self.speed, parked=self.parked)


@dataclass
class TrafficLight:
    """Fixed-time signal: NS green, all red, EW green, all red; ``offset_s`` shifts the cycle."""

    green_s: float = 10.0
    all_red_s: float = 2.0
    offset_s: float = 0.0

    def green(self, road: str, t: float) -> bool:
        cycle = 2 * (self.green_s + self.all_red_s)
        phase = (t + self.offset_s) % cycle
        if road == "NS":
            return phase < self.green_s
        return self.green_s + self.all_red_s <= phase < 2 * self.green_s + self.all_red_s


def overlaps_lane(vehicles: list[Vehicle], lane: Lane, s: float, half_length: float, gap: float) -> bool:
    """Whether a vehicle centred at ``s`` in ``lane`` would come within ``gap`` of one already there."""
    for v in vehicles:
        if v.lane is lane and abs(v.s - s) < v.half_length + half_length + gap:
            return True
    return False


def in_crossing(v: Vehicle, road: RoadGeometry) -> bool:
    """Whether any part of the vehicle is inside the conflict area of the two roads."""
    return abs(v.s) < road.crossing_half_width(v.lane.road) + v.half_length


@dataclass
class Traffic:
    """All vehicles of a scene and the signal; :meth:`step` advances them by one keyframe interval."""

    road: RoadGeometry
    lanes: list[Lane]
    light: TrafficLight
    vehicles: list[Vehicle] = field(default_factory=list)
    token_prefix: str = ""
    spawned: int = 0
    speed_range: tuple[float, float] = (0.0, 25.0 / 3.6)

    def plan_speeds(self, t: float, dt: float) -> None:
        """Set every moving vehicle's ``speed`` for the interval [t, t + dt] (car following, signal, crossing)."""
        occupied = {"NS": False, "EW": False}
        for v in self.vehicles:
            if not v.parked and in_crossing(v, self.road):
                occupied[v.lane.road] = True
        for lane in self.lanes:
            stop_s = self.road.stop_s(lane.road)
            queue = sorted((v for v in self.vehicles if v.lane is lane and not v.parked), key=lambda v: -v.s)
            other = "EW" if lane.road == "NS" else "NS"
            may_enter = self.light.green(lane.road, t) and not occupied[other]
            leader_rear = np.inf
            for v in queue:
                target = min(v.desired_speed, v.speed + ACCEL_MPS2 * dt)
                advance = max(target, 0.0) * dt
                front = v.s + v.half_length
                if front <= stop_s + 1e-6 and not may_enter:
                    advance = min(advance, max(0.0, stop_s - front))
                advance = min(advance, max(0.0, leader_rear - MIN_GAP_M - front))
                v.speed = advance / dt
                leader_rear = v.s + advance - v.half_length

    def advance(self, dt: float, rng: np.random.Generator) -> None:
        """Move vehicles by ``speed * dt``; drop the ones that left the map; let new ones enter at lane ends."""
        for v in self.vehicles:
            if not v.parked:
                v.s += v.speed * dt
        self.vehicles = [v for v in self.vehicles
                         if v.parked or v.agent is not None or v.s - v.half_length < self.road.extent]
        for lane in self.lanes:
            if rng.random() >= SPAWN_PROB_PER_STEP:
                continue
            category, size = draw_vehicle_type(rng)
            s = -self.road.extent + size[1] / 2
            if overlaps_lane(self.vehicles, lane, s, size[1] / 2, 8.0):
                continue
            speed = float(rng.uniform(*self.speed_range))
            self.spawned += 1
            self.vehicles.append(Vehicle(instance_token(self.token_prefix, "spawn", self.spawned), category, size,
                                         lane, s, desired_speed=speed, speed=speed,
                                         reflectivity=float(rng.uniform(0.3, 0.9))))

    def boxes(self) -> tuple[list[ObjectBox], np.ndarray, np.ndarray]:
        """The annotations, the (M, 7) box array and the per-box reflectivities, in the same order."""
        if not self.vehicles:
            return [], np.zeros((0, 7)), np.zeros(0)
        return ([v.object_box() for v in self.vehicles], np.stack([v.box_array() for v in self.vehicles]),
                np.array([v.reflectivity for v in self.vehicles]))
