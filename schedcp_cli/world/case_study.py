"""The hand-built occlusion scene of the paper's case study (Section IV-D, Fig. 11).

The ego (``id_1``) waits at a red light on the south approach, second in its lane behind a bus, with a parked truck
on each curb a few metres ahead. The crossing (EW) road has green. Six vehicles are on it, three on the ego's front
left (the west arm) and three on its front right (the east arm); the bus, the parked trucks and the corner buildings
hide all six from the ego. The collaborators:
- CAV1 (``id_2``) crosses the intersection westbound: from the middle of the crossing it sees all six;
- CAV2 (``id_3``) waits at the stop line of the north approach; the van beside it hides the west arm, so it sees the
  three on the east arm only;
- CAV3 (``id_4``) comes in on the west arm and sees the car right behind it with hundreds of points, while the others
  see that car poorly or not at all (the paper: "other collaborators except for CAV3 cannot perceive it effectively");
- the RSU (``id_0``) on its pole at the south-east corner sees part of them: the car behind CAV3 stays hidden behind
  CAV3 and a truck waiting to turn.
The claims are checked numerically by ``tests/test_world.py`` (points inside the boxes, :func:`case_study_visibility`).
"""

from __future__ import annotations

import numpy as np

from ..config import LidarConfig
from .generate import RSU_SENSOR_HEIGHT_M, TIMESTAMP_ORIGIN_US, VEHICLE_SENSOR_HEIGHT_M, scan_agents
from .geometry import agent_points_global, boxes_to_array, points_in_boxes_count
from .layout import RoadGeometry, make_lanes, world_map
from .records import AgentSpec, KeyframeRecord, SceneRecord
from .traffic import VEHICLE_TYPES, Traffic, TrafficLight, Vehicle, instance_token

CASE_STUDY_INDEX = 0  # scene_0: outside the generated world's 1..S
TARGETS = ("target_1", "target_2", "target_3", "target_4", "target_5", "target_6")  # 1-3 front left, 4-6 front right
CASE_AGENT_NAMES = {"id_1": "ego", "id_2": "CAV1", "id_3": "CAV2", "id_4": "CAV3", "id_0": "RSU"}

_MEAN_SIZE: dict[str, np.ndarray] = {}
for _name, _p, _mean, _std in VEHICLE_TYPES:
    _MEAN_SIZE.setdefault(_name, np.array(_mean, dtype=np.float64))
SUV = np.array([1.95, 4.75, 1.75])

# The buildings of the four corner blocks (xmin, ymin, xmax, ymax, height); the NS road has parking strips
# (curbs at |x| = 9.5, sidewalk to 12.5), the EW road has none (curbs at |y| = 7, sidewalk to 10).
_BUILDINGS = [
    # south-west block
    (-34.0, -30.0, -12.5, -10.0, 18.0), (-60.0, -28.0, -36.0, -10.0, 12.0), (-30.0, -60.0, -12.5, -33.0, 15.0),
    # south-east block
    (12.5, -28.0, 30.0, -10.0, 22.0), (33.0, -26.0, 58.0, -10.0, 10.0), (12.5, -55.0, 28.0, -31.0, 14.0),
    # north-west block
    (-30.0, 10.0, -12.5, 30.0, 16.0), (-58.0, 10.0, -33.0, 24.0, 9.0), (-28.0, 33.0, -12.5, 60.0, 20.0),
    # north-east block
    (12.5, 10.0, 32.0, 26.0, 25.0), (35.0, 10.0, 60.0, 27.0, 12.0), (12.5, 29.0, 27.0, 58.0, 11.0),
]


def _vehicle(token: str, category: str, size, lane, s: float, speed: float = 0.0, parked: bool = False,
             agent: str | None = None, reflectivity: float = 0.6) -> Vehicle:
    return Vehicle(instance_token("case-study", token), category, np.asarray(size, dtype=np.float64), lane, s,
                   desired_speed=speed, speed=speed, parked=parked, reflectivity=reflectivity, agent=agent)


def build_case_study_scene(seed: int = 0, lidar: LidarConfig | None = None, frames: int = 3) -> SceneRecord:
    """The case-study scene (paper Fig. 11) with ``frames`` keyframes at 5 Hz; ``seed`` drives only the LiDAR noise.

    Agents: ``id_1`` ego, ``id_2``..``id_4`` CAV1..CAV3, ``id_0`` the RSU. The six occluded vehicles have instance
    tokens ``instance_token("case-study", "target_k")`` and are listed first-left-then-right in :data:`TARGETS`.
    """
    lidar = lidar or LidarConfig()
    road = RoadGeometry(lanes_ns=2, lanes_ew=2, parking_ns=True, parking_ew=False)
    lanes, parking = make_lanes(road)
    lane = {(ln.approach, i % 2): ln for i, ln in enumerate(lanes)}  # (approach, 0 inner / 1 outer)
    strip = {p.approach: p for p in parking}
    car = _MEAN_SIZE["vehicle.car"]
    kmh = 1 / 3.6
    # The NS road is red (the ego waits), the EW road green for the whole scene.
    light = TrafficLight(green_s=1e6, all_red_s=0.0, offset_s=1e6 + 1.0)
    vehicles = [
        # --- agents ---
        _vehicle("ego", "vehicle.car", car, lane["south", 0], -23.5, agent="id_1"),
        _vehicle("cav1", "vehicle.car", car, lane["east", 0], -2.0, 18 * kmh, agent="id_2"),
        _vehicle("cav2", "vehicle.car", SUV, lane["north", 0], -10.5, agent="id_3"),
        _vehicle("cav3", "vehicle.car", car, lane["west", 0], -17.0, 15 * kmh, agent="id_4"),
        # --- the six occluded vehicles: front left (west arm), front right (east arm) ---
        _vehicle("target_1", "vehicle.car", car, lane["east", 0], 19.0, 20 * kmh),  # leaving westwards
        _vehicle("target_2", "vehicle.car", SUV, lane["west", 1], -27.0, 15 * kmh),  # coming in, outer lane
        _vehicle("target_3", "vehicle.car", car, lane["west", 0], -23.5, 15 * kmh),  # right behind CAV3
        _vehicle("target_4", "vehicle.van", _MEAN_SIZE["vehicle.van"], lane["east", 0], -17.0, 18 * kmh),
        _vehicle("target_5", "vehicle.car", car, lane["east", 1], -26.0, 20 * kmh),
        _vehicle("target_6", "vehicle.car", SUV, lane["west", 1], 18.0, 22 * kmh),  # leaving eastwards
        # --- occluders ---
        _vehicle("bus", "vehicle.bus.rigid", _MEAN_SIZE["vehicle.bus.rigid"], lane["south", 0], -13.95),
        _vehicle("van_north", "vehicle.van", _MEAN_SIZE["vehicle.van"], lane["north", 1], -10.6),
        _vehicle("truck_west_curb", "vehicle.truck", _MEAN_SIZE["vehicle.truck"], strip["north"], 14.0, parked=True),
        _vehicle("truck_east_curb", "vehicle.truck", _MEAN_SIZE["vehicle.truck"], strip["south"], -14.5,
                 parked=True),
        # a truck waiting to turn, just before the NS road's curb
        _vehicle("truck_waiting", "vehicle.truck", _MEAN_SIZE["vehicle.truck"], lane["west", 1], -13.5),
        # --- other traffic ---
        _vehicle("car_s_out", "vehicle.car", car, lane["north", 1], 30.0, 20 * kmh),
        _vehicle("car_s_queue", "vehicle.car", car, lane["south", 1], -11.5),
        _vehicle("parked_1", "vehicle.car", car, strip["south"], -24.0, parked=True),
        _vehicle("parked_2", "vehicle.car", car, strip["north"], 24.0, parked=True),
        _vehicle("parked_3", "vehicle.car", car, strip["south"], 22.0, parked=True),
    ]
    traffic = Traffic(road, lanes, light, vehicles=vehicles, token_prefix="case-study")
    agents = [AgentSpec("id_0", "rsu", (0.0, 0.0, RSU_SENSOR_HEIGHT_M))] + [
        AgentSpec(agent, "vehicle", (0.0, 0.0, VEHICLE_SENSOR_HEIGHT_M), instance_token=v.token)
        for agent, v in sorted(((v.agent, v) for v in vehicles if v.agent), key=lambda av: av[0])]
    rsu_xy = np.array([road.half_widths[0] + 1.5, -(road.half_widths[1] + 1.5)])  # south-east corner
    rsu_yaw = float(np.arctan2(-rsu_xy[1], -rsu_xy[0]))
    bld = np.asarray(_BUILDINGS, dtype=np.float64)
    dt = 0.2
    keyframes = []
    for k in range(frames):
        for v in traffic.vehicles:  # fixed speeds (no car following needed: every lane is clear ahead)
            if not v.parked:
                v.speed = v.desired_speed
        boxes, _, _ = traffic.boxes()
        scans = scan_agents(traffic, agents, rsu_xy, rsu_yaw, bld, lidar, road, seed, CASE_STUDY_INDEX, k)
        keyframes.append(KeyframeRecord(timestamp_us=TIMESTAMP_ORIGIN_US + int(round(k * dt * 1e6)), agents=scans,
                                        boxes=boxes))
        for v in traffic.vehicles:
            if not v.parked:
                v.s += v.speed * dt
    desc = ("case study (paper Fig. 11): the ego waits behind a bus at a red light; six vehicles on the crossing road, "
            "front left and front right, are hidden from it by the bus, parked trucks and the corner buildings; "
            "CAV1 (id_2) crossing sees all six, CAV3 (id_4) sees the car right behind it, the RSU (id_0) part of them")
    return SceneRecord(name=f"scene_{CASE_STUDY_INDEX}", index=CASE_STUDY_INDEX, description=desc, split="test",
                       agents=agents, keyframes=keyframes, world_map=world_map("case-study-intersection", road,
                                                                               _BUILDINGS))


def case_study_visibility(scene: SceneRecord, frame_index: int = 0,
                          inflate_m: float = 0.1) -> dict[str, dict[str, int]]:
    """Per agent, the number of its points inside each of the six target boxes at one keyframe (global frame)."""
    kf = scene.keyframes[frame_index]
    by_token = {b.instance_token: b for b in kf.boxes}
    arr = boxes_to_array([by_token[instance_token("case-study", t)] for t in TARGETS])
    specs = {a.name: a for a in scene.agents}
    out = {}
    for name, fr in kf.agents.items():
        counts = points_in_boxes_count(agent_points_global(fr, specs[name]), arr, inflate_m=inflate_m)
        out[name] = dict(zip(TARGETS, map(int, counts), strict=True))
    return out
