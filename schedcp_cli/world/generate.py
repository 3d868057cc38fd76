"""Scene generation: layout, agents and traffic per scene, LiDAR scans per agent and keyframe.

Every scene is drawn from its own generators seeded by ``(cfg.seed, scene index)`` (and, for each LiDAR scan, by
``(cfg.seed, scene index, keyframe, agent)``), so scenes are independent of each other and of how many scenes or frames
are generated: a truncated scene is exactly a prefix of the full one, and the same seed gives byte-identical points.

Agents (V2X-Sim naming): ``id_1`` the ego vehicle, ``id_2 .. id_{1+num_cavs}`` the CAVs, ``id_0`` the RSU. The ego
waits on or drives along a random approach 16-34 m before the crossing; the first three CAVs take the three other
approaches (inbound or outbound), further ones any approach, each 10-40 m from the ego; the RSU stands on a pole at a
corner within 40 m of the ego. So each collaborator looks down a road the ego cannot see into past the corner
buildings, and their views overlap in the intersection (docs/world.md; the paper's Fig. 2 setting).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..config import LidarConfig, WorldConfig
from .layout import APPROACHES, RoadGeometry, make_buildings, make_lanes, world_map
from .lidar import cast_lidar
from .records import AgentFrame, AgentSpec, KeyframeRecord, SceneRecord
from .traffic import Traffic, TrafficLight, Vehicle, draw_vehicle_type, in_crossing, instance_token, overlaps_lane

VEHICLE_SENSOR_HEIGHT_M = 1.9  # roof-mounted LiDAR (V2X-Sim / CARLA: about 1.8-2.0 m above the ground)
RSU_SENSOR_HEIGHT_M = 5.5  # pole-mounted LiDAR at the corner
TIMESTAMP_ORIGIN_US = 1_600_000_000_000_000  # 2020-09-13; scenes are 1 hour apart
MIN_AGENT_DIST_M, MAX_AGENT_DIST_M = 10.0, 40.0
MIN_DESIRED_SPEED_KMH = 5.0  # desired speeds are drawn in [max(lo, 5), hi] km/h; queues give the 0 km/h end
EGO_S_RANGE_M = (-34.0, -16.0)  # ego's initial lane coordinate: on an approach, before the stop line
QUEUE_PROB, QUEUE_LENGTH = 0.8, (1, 4)  # chance that a red approach lane holds a queue, and its length
FREE_FLOW_RANGE_M = 55.0  # free-flowing vehicles start within this distance of the centre (the agents look here)


@dataclass(frozen=True)
class ScenePlan:
    """One scene to generate: its index S (``scene_S``), split and number of keyframes."""

    index: int
    split: str
    frames: int


def scene_plan(cfg: WorldConfig) -> list[ScenePlan]:
    """Scenes 1..S in split order train, val, test, select, with ``max_train_frames`` / ``max_test_frames`` applied
    (the selection scenes come last, so adding them changes no other scene).

    A cap truncates the last scenes of its split (the paper preset: 26 x 100 train frames capped at 2,574 gives a last
    scene of 74 frames); scenes left with no frames are omitted, the indices of the others are unchanged.
    """
    caps = {"train": cfg.max_train_frames, "val": None, "test": cfg.max_test_frames, "select": None}
    plans, index = [], 0
    for split, count in (("train", cfg.train_scenes), ("val", cfg.val_scenes), ("test", cfg.test_scenes),
                         ("select", cfg.select_scenes)):
        left = caps[split]
        for _ in range(count):
            index += 1
            n = cfg.frames_per_scene if left is None else max(0, min(cfg.frames_per_scene, left))
            if left is not None:
                left -= n
            if n > 0:
                plans.append(ScenePlan(index, split, n))
    return plans


def count_scenes(cfg: WorldConfig) -> int:
    """How many scenes :func:`generate_world` yields (for a progress bar)."""
    return len(scene_plan(cfg))


def count_frames(cfg: WorldConfig) -> int:
    """How many keyframes :func:`generate_world` yields in total."""
    return sum(p.frames for p in scene_plan(cfg))


def generate_world(cfg: WorldConfig) -> Iterator[SceneRecord]:
    """Yield the synthetic world's scenes one at a time (bounded memory), in index order."""
    for plan in scene_plan(cfg):
        yield generate_scene(cfg, plan.index, plan.split, plan.frames)


def _scene_rngs(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent generators for the layout, the initial traffic and the traffic's evolution of one scene."""
    layout, traffic, evolution = (np.random.default_rng(np.random.SeedSequence([int(seed), int(index), k]))
                                  for k in range(3))
    return layout, traffic, evolution


def lidar_rng(seed: int, index: int, frame: int, agent_number: int) -> np.random.Generator:
    """The generator of one LiDAR scan's noise and dropout."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 1000 + int(frame), int(agent_number)]))


def _desired_speed(rng: np.random.Generator, cfg: WorldConfig) -> float:
    lo, hi = cfg.speed_kmh
    return float(rng.uniform(max(lo, min(MIN_DESIRED_SPEED_KMH, hi)), hi)) / 3.6


def _place_agents(rng: np.random.Generator, cfg: WorldConfig, road: RoadGeometry, lanes, traffic: Traffic,
                  prefix: str) -> tuple[list[AgentSpec], str]:
    """Ego and CAVs as vehicles on different approaches, all within 10-40 m of the ego; returns specs, description."""
    by_approach = {a: [ln for ln in lanes if ln.approach == a] for a in APPROACHES}
    exit_of = {"south": "north", "north": "south", "west": "east", "east": "west"}  # outbound lanes leave there
    ego_app = APPROACHES[int(rng.integers(4))]
    ego_lane = by_approach[ego_app][int(rng.integers(len(by_approach[ego_app])))]
    cat, size = draw_vehicle_type(rng, "vehicle.car")
    ego = Vehicle(instance_token(prefix, "agent", 1), cat, size, ego_lane, float(rng.uniform(*EGO_S_RANGE_M)),
                  desired_speed=_desired_speed(rng, cfg), reflectivity=float(rng.uniform(0.3, 0.9)), agent="id_1")
    ego.speed = ego.desired_speed
    traffic.vehicles.append(ego)
    specs = [AgentSpec("id_1", "vehicle", (0.0, 0.0, VEHICLE_SENSOR_HEIGHT_M), instance_token=ego.token)]
    others = [a for a in APPROACHES if a != ego_app]
    rng.shuffle(others)
    where = [f"ego on the {ego_app} approach"]
    for i in range(cfg.num_cavs):
        name = f"id_{i + 2}"
        preferred = others[i] if i < len(others) else APPROACHES[int(rng.integers(4))]
        cat, size = draw_vehicle_type(rng, "vehicle.car")
        placed = None
        # the preferred arm first; if no spot there is within 10-40 m of the ego, any other arm
        for app in [preferred] + [a for a in APPROACHES if a != preferred]:
            for _ in range(60):
                inbound = rng.random() < 0.7
                # an outbound vehicle on arm `app` drives in the lanes of the approach opposite to it
                lane_set = by_approach[app] if inbound else by_approach[exit_of[app]]
                lane = lane_set[int(rng.integers(len(lane_set)))]
                lo = road.crossing_half_width(lane.road) + 4.0
                s = float(rng.uniform(-30.0, -(lo + 2.0)) if inbound else rng.uniform(lo, 30.0))
                d = np.hypot(*(lane.point(s) - ego.xy))
                if not (MIN_AGENT_DIST_M <= d <= MAX_AGENT_DIST_M):
                    continue
                if overlaps_lane(traffic.vehicles, lane, s, size[1] / 2, 3.0):
                    continue
                placed = (lane, s, inbound, app)
                break
            if placed is not None:
                break
        if placed is None:  # last resort: the ego's own lane, behind it
            placed = (ego_lane, ego.s - 12.0 - 7.0 * i, True, ego_app)
        lane, s, inbound, app = placed
        v = Vehicle(instance_token(prefix, "agent", i + 2), cat, size, lane, s, desired_speed=_desired_speed(rng, cfg),
                    reflectivity=float(rng.uniform(0.3, 0.9)), agent=name)
        v.speed = v.desired_speed
        traffic.vehicles.append(v)
        specs.append(AgentSpec(name, "vehicle", (0.0, 0.0, VEHICLE_SENSOR_HEIGHT_M), instance_token=v.token))
        where.append(f"{name} {'in on' if inbound else 'out on'} the {app} arm")
    return specs, ", ".join(where)


def _place_traffic(rng: np.random.Generator, cfg: WorldConfig, road: RoadGeometry, lanes, parking,
                   traffic: Traffic, prefix: str) -> tuple[int, int]:
    """Other moving vehicles (queues at the red approaches first, then free flow) and parked vehicles."""
    n_moving = int(rng.integers(cfg.moving_vehicles[0], cfg.moving_vehicles[1] + 1))
    n_parked = int(rng.integers(cfg.parked_vehicles[0], cfg.parked_vehicles[1] + 1))
    k = 0
    placed_moving = 0
    # queues waiting at the red light, grown backwards from the stop line
    red_road = "EW" if traffic.light.green("NS", 0.0) else ("NS" if traffic.light.green("EW", 0.0) else None)
    if red_road is not None:
        for lane in (ln for ln in lanes if ln.road == red_road):
            if placed_moving >= n_moving or rng.random() > QUEUE_PROB:
                continue
            front = road.stop_s(lane.road) - rng.uniform(0.0, 1.0)
            for _ in range(int(rng.integers(QUEUE_LENGTH[0], QUEUE_LENGTH[1] + 1))):
                if placed_moving >= n_moving:
                    break
                cat, size = draw_vehicle_type(rng)
                s = front - size[1] / 2
                if overlaps_lane(traffic.vehicles, lane, s, size[1] / 2, 1.0):
                    break
                k += 1
                traffic.vehicles.append(Vehicle(instance_token(prefix, "veh", k), cat, size, lane, s,
                                                desired_speed=_desired_speed(rng, cfg), speed=0.0,
                                                reflectivity=float(rng.uniform(0.3, 0.9))))
                placed_moving += 1
                front = s - size[1] / 2 - rng.uniform(1.5, 3.5)
    tries = 0
    while placed_moving < n_moving and tries < 500:
        tries += 1
        lane = lanes[int(rng.integers(len(lanes)))]
        cat, size = draw_vehicle_type(rng)
        s = float(rng.uniform(-FREE_FLOW_RANGE_M, FREE_FLOW_RANGE_M))
        probe = Vehicle("", cat, size, lane, s)
        # not in the crossing, and not between a stop line and the crossing (nobody waits or starts there)
        if in_crossing(probe, road) or (s < 0 and s + size[1] / 2 > road.stop_s(lane.road)):
            continue
        if overlaps_lane(traffic.vehicles, lane, s, size[1] / 2, 4.0):
            continue
        k += 1
        speed = _desired_speed(rng, cfg)
        traffic.vehicles.append(Vehicle(instance_token(prefix, "veh", k), cat, size, lane, s, desired_speed=speed,
                                        speed=speed, reflectivity=float(rng.uniform(0.3, 0.9))))
        placed_moving += 1
    # parked vehicles in rows along the curbs (bumper to bumper, as on a city street), starting a few metres from the
    # corner; 8 curb segments (4 strips, each on both sides of the crossing), visited in random order
    placed_parked = 0
    segments = [(strip, side) for strip in parking for side in (-1.0, 1.0)]
    order = rng.permutation(len(segments))
    for pass_ in range(2):
        for j in order:
            if placed_parked >= n_parked:
                break
            strip, side = segments[j]
            start = road.crossing_half_width(strip.road) + rng.uniform(4.0, 12.0) + 12.0 * pass_
            row = int(rng.integers(2, 7))
            cursor = start
            for _ in range(row):
                if placed_parked >= n_parked or cursor > 62.0:
                    break
                cat, size = draw_vehicle_type(rng)
                if cat == "vehicle.bus.rigid":
                    cat, size = draw_vehicle_type(rng, "vehicle.car")
                s = side * (cursor + size[1] / 2)
                cursor += size[1] + rng.uniform(0.8, 2.5)
                if overlaps_lane(traffic.vehicles, strip, s, size[1] / 2, 0.5):
                    continue
                k += 1
                traffic.vehicles.append(Vehicle(instance_token(prefix, "veh", k), cat, size, strip, s, parked=True,
                                                reflectivity=float(rng.uniform(0.3, 0.9))))
                placed_parked += 1
    return placed_moving, placed_parked


def scan_agents(traffic: Traffic, agents: list[AgentSpec], rsu_xy: np.ndarray | None, rsu_yaw: float,
                buildings: np.ndarray, lidar: LidarConfig, road: RoadGeometry, seed: int, index: int,
                frame: int) -> dict[str, AgentFrame]:
    """One LiDAR scan per agent at the current traffic state (the agent's own box excluded from its cast)."""
    _, box_arr, refl = traffic.boxes()
    out: dict[str, AgentFrame] = {}
    pos = {v.agent: i for i, v in enumerate(traffic.vehicles) if v.agent is not None}
    for spec in agents:
        number = int(spec.name.split("_")[1])
        exclude: tuple[int, ...]
        if spec.kind == "rsu":
            assert rsu_xy is not None  # the callers place an "rsu" agent only with its position
            translation, yaw, exclude = np.array([rsu_xy[0], rsu_xy[1], 0.0]), rsu_yaw, ()
        else:
            i = pos[spec.name]
            v = traffic.vehicles[i]
            translation, yaw, exclude = np.array([*v.xy, 0.0]), v.yaw, (i,)
        origin = translation + np.asarray(spec.sensor_translation)
        pts = cast_lidar(origin, yaw, box_arr, buildings, lidar, lidar_rng(seed, index, frame, number),
                         exclude=exclude, road_half_width=road.half_widths, box_reflectivity=refl)
        out[spec.name] = AgentFrame(translation=translation, yaw=float(yaw), points=pts)
    return out


def part_time_windows(cfg: WorldConfig, index: int, agents: list[AgentSpec], frames: int) -> dict[str, tuple[int, int]]:
    """Which collaborating vehicles are in range for only part of a scene: agent -> keyframes [enter, leave).

    Each CAV (never the ego or the RSU) is part-time with probability ``cfg.part_time``; it then enters after the first
    keyframe, leaves before the last, or both, and is present for at least one keyframe. Drawn from a generator of its
    own, so a world with ``part_time = 0`` is the same as one written before the option existed."""
    if cfg.part_time <= 0 or frames < 2:
        return {}
    rng = np.random.default_rng(np.random.SeedSequence([int(cfg.seed), int(index), 3]))
    out = {}
    for spec in agents:
        if spec.kind != "vehicle" or spec.name == "id_1":
            continue
        if rng.random() >= cfg.part_time:
            continue
        kind = int(rng.integers(3))  # 0: enters, 1: leaves, 2: both
        enter = int(rng.integers(1, frames)) if kind != 1 else 0
        leave = int(rng.integers(enter + 1, frames)) if kind != 0 and enter + 1 < frames else frames
        out[spec.name] = (enter, leave)
    return out


def generate_scene(cfg: WorldConfig, index: int, split: str = "train", frames: int | None = None) -> SceneRecord:
    """Generate scene ``index`` (1-based) with ``frames`` keyframes (default ``cfg.frames_per_scene``)."""
    frames = cfg.frames_per_scene if frames is None else int(frames)
    layout_rng, init_rng, evo_rng = _scene_rngs(cfg.seed, index)
    lo, hi = cfg.lanes_per_direction
    road = RoadGeometry(lanes_ns=int(layout_rng.integers(lo, hi + 1)), lanes_ew=int(layout_rng.integers(lo, hi + 1)),
                        parking_ns=bool(layout_rng.random() < cfg.parking_lane_prob),
                        parking_ew=bool(layout_rng.random() < cfg.parking_lane_prob))
    lanes, parking = make_lanes(road)
    buildings = make_buildings(layout_rng, road)
    light = TrafficLight(offset_s=float(layout_rng.uniform(0.0, 24.0)))
    prefix = f"{cfg.seed}/scene_{index}"
    traffic = Traffic(road, lanes, light, token_prefix=prefix,
                      speed_range=(max(cfg.speed_kmh[0], min(MIN_DESIRED_SPEED_KMH, cfg.speed_kmh[1])) / 3.6,
                                   cfg.speed_kmh[1] / 3.6))
    agents, where = _place_agents(init_rng, cfg, road, lanes, traffic, prefix)
    n_mov, n_park = _place_traffic(init_rng, cfg, road, lanes, parking, traffic, prefix)

    rsu_xy, rsu_yaw = None, 0.0
    if cfg.rsu:
        cx, cy = road.half_widths[0] + 1.5, road.half_widths[1] + 1.5  # on the sidewalk at the corner
        corners = [np.array([sx * cx, sy * cy]) for sx in (1, -1) for sy in (1, -1)]
        ego_xy = traffic.vehicles[0].xy
        near = [p for p in corners if MIN_AGENT_DIST_M <= np.hypot(*(p - ego_xy)) <= MAX_AGENT_DIST_M] or corners
        rsu_xy = near[int(init_rng.integers(len(near)))]
        rsu_yaw = float(np.arctan2(-rsu_xy[1], -rsu_xy[0]))  # facing the centre of the intersection
        agents = [AgentSpec("id_0", "rsu", (0.0, 0.0, RSU_SENSOR_HEIGHT_M))] + agents
        where += f", RSU at the {'north' if rsu_xy[1] > 0 else 'south'}{'east' if rsu_xy[0] > 0 else 'west'} corner"

    bld = np.asarray(buildings, dtype=np.float64).reshape(-1, 5)
    windows = part_time_windows(cfg, index, agents, frames)
    if windows:
        where += "; " + ", ".join(f"{n} present in keyframes {a}-{b - 1}" for n, (a, b) in sorted(windows.items()))
    dt = 1.0 / cfg.keyframe_hz
    keyframes = []
    for k in range(frames):
        t = k * dt
        traffic.plan_speeds(t, dt)  # velocities over [t, t + dt] are the ones annotated at t
        boxes, _, _ = traffic.boxes()
        present = [s for s in agents if s.name not in windows or windows[s.name][0] <= k < windows[s.name][1]]
        scans = scan_agents(traffic, present, rsu_xy, rsu_yaw, bld, cfg.lidar, road, cfg.seed, index, k)
        ts = TIMESTAMP_ORIGIN_US + index * 3_600_000_000 + int(round(k * 1e6 / cfg.keyframe_hz))
        keyframes.append(KeyframeRecord(timestamp_us=ts, agents=scans, boxes=boxes))
        traffic.advance(dt, evo_rng)

    green = "NS" if light.green("NS", 0.0) else ("EW" if light.green("EW", 0.0) else "none")
    desc = (f"synthetic intersection (seed {cfg.seed}): {where}; {n_mov} other moving and {n_park} parked vehicles, "
            f"{len(buildings)} buildings, {road.lanes_ns}+{road.lanes_ns} lanes NS{' with parking' * road.parking_ns}, "
            f"{road.lanes_ew}+{road.lanes_ew} EW{' with parking' * road.parking_ew}, "
            f"{green} green at the start")
    return SceneRecord(name=f"scene_{index}", index=index, description=desc, split=split, agents=agents,
                       keyframes=keyframes, world_map=world_map(f"synthetic-intersection-{cfg.seed}-{index}", road,
                                                                buildings))
