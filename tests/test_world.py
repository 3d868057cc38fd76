"""The synthetic V2X world: determinism, splits, ray-casting geometry, occlusion and the case-study scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from schedcp_cli.config import LidarConfig, WorldConfig, world_preset
from schedcp_cli.world import (
    CASE_STUDY_TARGETS,
    build_case_study_scene,
    case_study_visibility,
    cast_lidar,
    count_frames,
    count_scenes,
    generate_scene,
    generate_world,
    occlusion_stats,
    scene_plan,
)
from schedcp_cli.world.geometry import (
    agent_points_global,
    box_corners_xy,
    boxes_to_array,
    global_to_body,
    points_in_boxes_count,
)
from schedcp_cli.world.lidar import HIT_GROUND

EMPTY_BOXES = np.zeros((0, 7))
NO_BUILDINGS = np.zeros((0, 5))
EXACT = dict(range_noise_m=0.0, dropout=0.0)


@pytest.fixture(scope="module")
def tiny_scenes():
    return list(generate_world(world_preset("tiny")))


def _same_scene(a, b) -> bool:
    if len(a.keyframes) != len(b.keyframes):
        return False
    for ka, kb in zip(a.keyframes, b.keyframes, strict=True):
        if ka.timestamp_us != kb.timestamp_us or set(ka.agents) != set(kb.agents):
            return False
        for name in ka.agents:
            fa, fb = ka.agents[name], kb.agents[name]
            if fa.points.tobytes() != fb.points.tobytes() or not np.array_equal(fa.translation, fb.translation):
                return False
        if not np.array_equal(boxes_to_array(ka.boxes), boxes_to_array(kb.boxes)):
            return False
    return True


# ---------------------------------------------------------------------------------------------------------------------
# determinism, splits, truncation
# ---------------------------------------------------------------------------------------------------------------------
def test_same_seed_gives_identical_scenes(tiny_scenes):
    again = list(generate_world(world_preset("tiny")))
    assert len(again) == len(tiny_scenes)
    assert all(_same_scene(a, b) for a, b in zip(tiny_scenes, again, strict=True))


def test_different_seed_gives_different_scenes(tiny_scenes):
    other = generate_scene(dataclasses.replace(world_preset("tiny"), seed=1), 1, "train")
    assert not np.array_equal(other.keyframes[0].agents["id_1"].points[:100],
                              tiny_scenes[0].keyframes[0].agents["id_1"].points[:100])
    assert other.world_map.buildings != tiny_scenes[0].world_map.buildings


def test_scenes_are_independent_of_each_other(tiny_scenes):
    # scene 3 drawn alone equals scene 3 of the whole world; scenes differ from one another
    alone = generate_scene(world_preset("tiny"), 3, tiny_scenes[2].split)
    assert _same_scene(alone, tiny_scenes[2])
    assert tiny_scenes[0].world_map.buildings != tiny_scenes[1].world_map.buildings


def test_split_counts(tiny_scenes):
    cfg = world_preset("tiny")
    splits = [s.split for s in tiny_scenes]
    assert splits == (["train"] * cfg.train_scenes + ["val"] * cfg.val_scenes + ["test"] * cfg.test_scenes
                      + ["select"] * cfg.select_scenes)
    assert cfg.select_scenes == 1
    assert [s.index for s in tiny_scenes] == list(range(1, len(tiny_scenes) + 1))
    assert [s.name for s in tiny_scenes] == [f"scene_{i}" for i in range(1, len(tiny_scenes) + 1)]
    assert count_scenes(cfg) == len(tiny_scenes)
    assert all(len(s.keyframes) == cfg.frames_per_scene for s in tiny_scenes)


def test_selection_scenes_come_last_and_change_no_other_scene():
    """Adding a selection split leaves the train / val / test scenes as they were (their indices seed them)."""
    small = dataclasses.replace(world_preset("tiny"), train_scenes=1, val_scenes=1, test_scenes=1, select_scenes=0,
                                frames_per_scene=1, lidar=LidarConfig(beams=4, azimuth_step_deg=6.0))
    big = dataclasses.replace(small, select_scenes=2)
    assert [(p.index, p.split) for p in scene_plan(big)] == [(1, "train"), (2, "val"), (3, "test"), (4, "select"),
                                                             (5, "select")]
    before, after = list(generate_world(small)), list(generate_world(big))
    for a, b in zip(before, after, strict=False):
        assert a.split == b.split and _same_scene(a, b)
    assert len(after) == 5 and after[3].world_map.buildings != after[2].world_map.buildings


def test_max_frames_truncate_the_last_scenes_of_a_split():
    cfg = dataclasses.replace(world_preset("tiny"), train_scenes=3, val_scenes=1, test_scenes=2, select_scenes=0,
                              frames_per_scene=3,
                              max_train_frames=4, max_test_frames=5, lidar=LidarConfig(beams=4, azimuth_step_deg=6.0))
    scenes = list(generate_world(cfg))
    got = [(s.index, s.split, len(s.keyframes)) for s in scenes]
    # train: 3 + 1 (scene 3 dropped); val untouched; test: 3 + 2
    assert got == [(1, "train", 3), (2, "train", 1), (4, "val", 3), (5, "test", 3), (6, "test", 2)]
    assert count_scenes(cfg) == 5 and count_frames(cfg) == 12
    # a truncated scene is exactly the prefix of the full one
    full = generate_scene(cfg, 2, "train")
    assert len(full.keyframes) == 3
    assert full.keyframes[0].agents["id_1"].points.tobytes() == scenes[1].keyframes[0].agents["id_1"].points.tobytes()


def test_paper_preset_frame_counts():
    cfg = world_preset("paper")
    from schedcp_cli.world import scene_plan
    plan = scene_plan(cfg)
    assert sum(p.frames for p in plan if p.split == "train") == 2574
    assert sum(p.frames for p in plan if p.split == "test") == 500


# ---------------------------------------------------------------------------------------------------------------------
# records: agents, boxes, motion
# ---------------------------------------------------------------------------------------------------------------------
def test_records_follow_the_contract(tiny_scenes):
    cfg = world_preset("tiny")
    for scene in tiny_scenes:
        names = [a.name for a in scene.agents]
        assert names == ["id_0"] + [f"id_{k}" for k in range(1, cfg.num_cavs + 2)]
        specs = {a.name: a for a in scene.agents}
        assert specs["id_0"].kind == "rsu" and specs["id_0"].instance_token is None
        assert 5.0 <= specs["id_0"].sensor_translation[2] <= 6.0
        for kf in scene.keyframes:
            tokens = {b.instance_token: b for b in kf.boxes}
            assert all(b.category.startswith("vehicle.") for b in kf.boxes)
            ego = kf.agents["id_1"]
            for spec in scene.agents:
                fr = kf.agents[spec.name]
                assert fr.points.dtype == np.float32 and fr.points.ndim == 2 and fr.points.shape[1] == 5
                assert len(fr.points) > 1000
                ring = fr.points[:, 4]
                assert np.all(ring == np.round(ring)) and ring.min() >= 0 and ring.max() < cfg.lidar.beams
                assert fr.points[:, 3].min() >= 0.0 and fr.points[:, 3].max() <= 1.0
                if spec.kind == "vehicle":
                    assert 1.8 <= spec.sensor_translation[2] <= 2.0
                    box = tokens[spec.instance_token]  # own annotation box, under the body origin
                    assert np.allclose(box.center[:2], fr.translation[:2]) and np.isclose(box.yaw, fr.yaw)
                if spec.name != "id_1":
                    assert np.hypot(*(fr.translation - ego.translation)[:2]) <= 45.0
        # the RSU never moves and keeps its heading
        rsu = [kf.agents["id_0"] for kf in scene.keyframes]
        assert all(np.array_equal(r.translation, rsu[0].translation) and r.yaw == rsu[0].yaw for r in rsu)


def test_vehicles_move_by_their_velocity(tiny_scenes):
    dt = 1.0 / world_preset("tiny").keyframe_hz
    moved = 0
    for scene in tiny_scenes:
        for a, b in zip(scene.keyframes[:-1], scene.keyframes[1:], strict=True):
            nxt = {x.instance_token: x for x in b.boxes}
            for box in a.boxes:
                if box.instance_token in nxt:
                    step = nxt[box.instance_token].center - box.center
                    assert np.allclose(step, box.velocity * dt, atol=1e-9)
                    speed_kmh = np.linalg.norm(box.velocity) * 3.6
                    assert speed_kmh <= 25.0 + 1e-9
                    if box.parked:
                        assert speed_kmh == 0.0
                    moved += speed_kmh > 1.0
    assert moved > 0


def _footprints_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test on two convex quadrilaterals (4, 2)."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() + 1e-6 or pb.max() <= pa.min() + 1e-6:
                return False
    return True


def test_no_vehicle_overlaps_another_or_a_building(tiny_scenes):
    for scene in tiny_scenes:
        blds = [np.array([[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]]]) for b in scene.world_map.buildings]
        for kf in scene.keyframes:
            corners = box_corners_xy(boxes_to_array(kf.boxes))
            for i in range(len(corners)):
                for j in range(i):
                    assert not _footprints_overlap(corners[i], corners[j])
                for bq in blds:
                    assert not _footprints_overlap(corners[i], bq)


@pytest.mark.parametrize("cavs", [5, 7])
def test_num_cavs_beyond_v2xsims_five(cavs):
    """V2X-Sim has up to 5 vehicles; the OpenCOOD datasets up to 7 collaborators: every agent gets its own scan."""
    cfg = dataclasses.replace(world_preset("tiny"), num_cavs=cavs, frames_per_scene=1,
                              lidar=LidarConfig(beams=4, azimuth_step_deg=6.0))
    scene = generate_scene(cfg, 1)
    assert sorted(scene.keyframes[0].agents, key=lambda a: int(a[3:])) == [f"id_{k}" for k in range(cavs + 2)]
    own = [s.instance_token for s in scene.agents if s.instance_token]
    assert len(set(own)) == cavs + 1  # one vehicle per agent


def test_part_time_agents_enter_and_leave_and_change_nothing_else():
    base = dataclasses.replace(world_preset("tiny"), num_cavs=4, frames_per_scene=6,
                               lidar=LidarConfig(beams=4, azimuth_step_deg=6.0))
    full = generate_scene(base, 2)
    part = generate_scene(dataclasses.replace(base, part_time=1.0), 2)
    counts = {}
    for kf_full, kf_part in zip(full.keyframes, part.keyframes, strict=True):
        assert {"id_0", "id_1"} <= set(kf_part.agents)  # the ego and the RSU stay
        assert set(kf_part.agents) <= set(kf_full.agents)
        for name, af in kf_part.agents.items():  # a present agent's scan is the one it has in the full world
            assert np.array_equal(af.points, kf_full.agents[name].points)
            counts[name] = counts.get(name, 0) + 1
        assert [b.instance_token for b in kf_part.boxes] == [b.instance_token for b in kf_full.boxes]
    cavs = [f"id_{k}" for k in range(2, 6)]
    assert all(1 <= counts.get(c, 0) < 6 for c in cavs), counts  # every CAV present in some frames, absent in others
    assert generate_scene(dataclasses.replace(base, part_time=0.0), 2).description == full.description


# ---------------------------------------------------------------------------------------------------------------------
# ray casting
# ---------------------------------------------------------------------------------------------------------------------
def test_flat_ground_distance():
    h = 1.9
    cfg = LidarConfig(beams=3, fov_down_deg=-10.0, fov_up_deg=10.0, azimuth_step_deg=1.0, **EXACT)
    pts = cast_lidar([3.0, -2.0, h], 0.7, EMPTY_BOXES, NO_BUILDINGS, cfg, np.random.default_rng(0))
    assert set(np.unique(pts[:, 4])) == {0.0}  # the 0 and +10 deg beams see the sky
    assert len(pts) == 360
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), h / np.tan(np.deg2rad(10.0)), rtol=1e-5)
    np.testing.assert_allclose(pts[:, 2], -h, atol=1e-5)  # ground z = 0 is -h in the sensor frame


def test_points_stay_inside_max_range():
    cfg = LidarConfig(max_range_m=15.0, range_noise_m=0.05, dropout=0.0)
    rng = np.random.default_rng(0)
    pts = cast_lidar([0.0, 0.0, 1.9], 0.0, EMPTY_BOXES, NO_BUILDINGS, cfg, rng)
    assert len(pts) > 0 and np.linalg.norm(pts[:, :3], axis=1).max() <= 15.0
    # beams whose ground hit lies beyond range return nothing: -25 deg hits at 4.1 m, -5 deg would be at 21.7 m
    elev = np.rad2deg(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    assert elev.max() < -np.rad2deg(np.arctan(1.9 / 15.0)) + 0.5


def test_generated_points_within_range(tiny_scenes):
    rmax = world_preset("tiny").lidar.max_range_m
    for kf in tiny_scenes[0].keyframes:
        for fr in kf.agents.values():
            assert np.linalg.norm(fr.points[:, :3], axis=1).max() <= rmax


def test_vehicle_behind_a_building_gets_no_points():
    cfg = LidarConfig(**EXACT)
    car = np.array([[30.0, 0.0, 0.75, 1.8, 4.5, 1.5, 0.3]])
    building = np.array([[10.0, -10.0, 20.0, 10.0, 10.0]])
    rng = np.random.default_rng(0)
    _, hits = cast_lidar([0.0, 0.0, 1.9], 0.0, car, NO_BUILDINGS, cfg, rng, return_hits=True)
    assert (hits == 0).sum() > 20  # control: without the building the car is seen
    pts, hits = cast_lidar([0.0, 0.0, 1.9], 0.0, car, building, cfg, rng, return_hits=True)
    assert (hits == 0).sum() == 0 and (hits == 1).sum() > 100  # only the building's face
    glob = pts[:, :3] + np.array([0.0, 0.0, 1.9])
    assert points_in_boxes_count(glob, car).item() == 0
    # the building's face is at x = 10: nothing behind it
    wall = hits == 1
    np.testing.assert_allclose(pts[wall, 0], 10.0, atol=1e-6)


def test_nearest_hit_wins_between_vehicles():
    cfg = LidarConfig(**EXACT)
    truck = [12.0, 0.0, 1.6, 2.5, 8.0, 3.2, 0.0]  # a 3.2 m truck in front of a car, same bearing
    car = [25.0, 0.0, 0.75, 1.8, 4.5, 1.5, 0.0]
    _, hits = cast_lidar([0.0, 0.0, 1.9], 0.0, np.array([truck, car]), NO_BUILDINGS, cfg, np.random.default_rng(0),
                         return_hits=True)
    assert (hits == 0).sum() > 100 and (hits == 1).sum() == 0


def test_own_box_is_excluded_and_oriented_boxes_are_hit_on_their_faces():
    cfg = LidarConfig(**EXACT)
    yaw = 0.6
    own = [0.0, 0.0, 0.75, 1.8, 4.5, 1.5, yaw]
    other = [10.0 * np.cos(yaw), 10.0 * np.sin(yaw), 0.8, 2.0, 5.0, 1.6, yaw + 0.4]
    boxes = np.array([own, other])
    pts, hits = cast_lidar([0.0, 0.0, 1.9], yaw, boxes, NO_BUILDINGS, cfg, np.random.default_rng(0), exclude=(0,),
                           return_hits=True)
    assert (hits == 0).sum() == 0 and (hits == 1).sum() > 50 and (hits == HIT_GROUND).sum() > 1000
    # hits on the other box lie on its surface: inside the box inflated by 1 cm, outside it shrunk by 1 cm
    body = pts[hits == 1, :3] + np.array([0.0, 0.0, 1.9])
    c, s = np.cos(yaw), np.sin(yaw)
    glob = np.stack([c * body[:, 0] - s * body[:, 1], s * body[:, 0] + c * body[:, 1], body[:, 2]], 1)
    bigger = np.array(other) + np.array([0, 0, 0, 0.02, 0.02, 0.02, 0])
    smaller = np.array(other) - np.array([0, 0, 0, 0.02, 0.02, 0.02, 0])
    assert points_in_boxes_count(glob, bigger, inflate_m=0.0, ground_margin_m=-0.02)[0] == len(glob)
    assert points_in_boxes_count(glob, smaller, inflate_m=0.0, ground_margin_m=0.0)[0] == 0


def test_noise_and_dropout_use_the_generator():
    cfg = LidarConfig(range_noise_m=0.02, dropout=0.1, beams=8, azimuth_step_deg=2.0)
    a = cast_lidar([0, 0, 1.9], 0.0, EMPTY_BOXES, NO_BUILDINGS, cfg, np.random.default_rng(5))
    b = cast_lidar([0, 0, 1.9], 0.0, EMPTY_BOXES, NO_BUILDINGS, cfg, np.random.default_rng(5))
    c = cast_lidar([0, 0, 1.9], 0.0, EMPTY_BOXES, NO_BUILDINGS, cfg, np.random.default_rng(6))
    exact = cast_lidar([0, 0, 1.9], 0.0, EMPTY_BOXES, NO_BUILDINGS, dataclasses.replace(cfg, **EXACT),
                       np.random.default_rng(5))
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()
    assert 0.8 * len(exact) < len(a) < 0.97 * len(exact)


# ---------------------------------------------------------------------------------------------------------------------
# occlusion
# ---------------------------------------------------------------------------------------------------------------------
def test_occlusion_stats_on_tiny_world(tiny_scenes):
    st = occlusion_stats(tiny_scenes)
    assert st["frames"] == sum(len(s.keyframes) for s in tiny_scenes)
    assert st["boxes"] > 0
    for key in ("ego_occluded_fraction", "collaborator_recovered_fraction", "hidden_from_all_fraction"):
        assert 0.0 <= st[key] <= 1.0
    assert 0.0 < st["ego_occluded_fraction"] < 1.0
    assert st["collaborator_recovered_fraction"] > 0.0


def test_occlusion_stats_counts_in_the_ego_frame():
    # one ego points frame: check against a direct count of the points in a box in the global frame
    scene = build_case_study_scene(lidar=LidarConfig(beams=16, azimuth_step_deg=1.0), frames=1)
    kf = scene.keyframes[0]
    specs = {a.name: a for a in scene.agents}
    target = next(b for b in kf.boxes if b.instance_token == specs["id_2"].instance_token)  # CAV1's own box
    glob = agent_points_global(kf.agents["id_4"], specs["id_4"])
    direct = points_in_boxes_count(glob, boxes_to_array([target]))[0]
    ego = kf.agents["id_1"]
    pts_e = global_to_body(glob, ego.translation, ego.yaw)
    box_e = boxes_to_array([target])
    box_e[0, :3] = global_to_body(box_e[:, :3], ego.translation, ego.yaw)[0]
    box_e[0, 6] -= ego.yaw
    assert points_in_boxes_count(pts_e, box_e)[0] == direct


# ---------------------------------------------------------------------------------------------------------------------
# the case study (paper Section IV-D, Fig. 11)
# ---------------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def case_scene():
    return build_case_study_scene()


def test_case_study_agents(case_scene):
    assert [a.name for a in case_scene.agents] == ["id_0", "id_1", "id_2", "id_3", "id_4"]
    assert len(case_scene.keyframes) == 3
    kf = case_scene.keyframes[0]
    ego = kf.agents["id_1"].translation
    for name in ("id_0", "id_2", "id_3", "id_4"):
        assert 10.0 <= np.hypot(*(kf.agents[name].translation - ego)[:2]) <= 40.5


def test_case_study_visibility_claims(case_scene):
    k = 5  # a box is seen by an agent that has at least 5 points in it
    for f in range(len(case_scene.keyframes)):
        vis = case_study_visibility(case_scene, f)
        seen = {a: {t for t in CASE_STUDY_TARGETS if vis[a][t] >= k} for a in vis}
        assert seen["id_1"] == set(), vis["id_1"]  # the ego sees none of the six
        assert seen["id_2"] == set(CASE_STUDY_TARGETS), vis["id_2"]  # CAV1 sees all six
        assert "target_3" in seen["id_4"]  # CAV3 sees the vehicle right behind itself ...
        others = max(vis[a]["target_3"] for a in ("id_0", "id_2", "id_3"))
        assert vis["id_4"]["target_3"] > 10 * max(others, 1)  # ... far better than anyone else does
        assert 0 < len(seen["id_0"]) < 6  # the RSU sees part of them
        assert 0 < len(seen["id_3"]) < 6  # so does CAV2
        # all six are within the ego's BEV range
        ego = case_scene.keyframes[f].agents["id_1"]
        by_token = {b.instance_token: b for b in case_scene.keyframes[f].boxes}
        from schedcp_cli.world.traffic import instance_token
        centres = np.array([by_token[instance_token("case-study", t)].center for t in CASE_STUDY_TARGETS])
        ce = global_to_body(centres, ego.translation, ego.yaw)
        assert np.all(np.abs(ce[:, :2]) <= 32.0)
        left = ce[:3, 1] > 0
        assert left.all() and np.all(ce[3:, 1] < 0) and np.all(ce[:, 0] > 0)  # front left, front right


def test_case_study_is_deterministic(case_scene):
    again = build_case_study_scene()
    assert _same_scene(case_scene, again)
    assert not np.array_equal(build_case_study_scene(seed=1, frames=1).keyframes[0].agents["id_1"].points,
                              case_scene.keyframes[0].agents["id_1"].points)


def test_worldconfig_default_is_the_quick_preset():
    assert world_preset("quick") == WorldConfig()
    assert count_frames(WorldConfig()) >= 300
