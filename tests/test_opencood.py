"""The OpenCOOD layout (OPV2V, V2XSet, V2X-Real): PCD files, CARLA's left-handed poses, the synthetic world written in
that layout and read back, agents that enter and leave, 7 collaborators, and bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import yaml
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.config import LidarConfig, preprocess_preset
from schedcp_cli.data.carla import carla_pose_to_transform, transform_to_carla_pose
from schedcp_cli.data.frames import FramesCache
from schedcp_cli.data.opencood import OpenCOODDataset
from schedcp_cli.data.opencood_writer import OpenCOODWriter
from schedcp_cli.data.pcd import read_pcd, write_pcd
from schedcp_cli.data.preprocess import run_preprocess
from schedcp_cli.errors import DataError
from schedcp_cli.world import generate_world

runner = CliRunner()


# ---------------------------------------------------------------------------------------------------------------------
# PCD files
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_pcd_round_trip_is_exact(tmp_path, encoding):
    pts = np.random.default_rng(0).normal(0, 30, (500, 4)).astype(np.float32)
    write_pcd(tmp_path / "a.pcd", pts, encoding)
    assert np.array_equal(read_pcd(tmp_path / "a.pcd"), pts)
    write_pcd(tmp_path / "empty.pcd", np.zeros((0, 4)), encoding)
    assert read_pcd(tmp_path / "empty.pcd").shape == (0, 4)


def _pcd(fields: str, size: str, typ: str, n: int, encoding: str, body: bytes, width: int | None = None) -> bytes:
    k = len(fields.split())
    return (f"VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {typ}\nCOUNT {' '.join(['1'] * k)}\n"
            f"WIDTH {n if width is None else width}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
            f"DATA {encoding}\n").encode() + body


def test_pcd_other_fields_and_types_are_read_past(tmp_path):
    rec = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u1"), ("ring", "<u2"),
                             ("t", "<f8")])
    rec["x"], rec["y"], rec["z"], rec["intensity"], rec["ring"], rec["t"] = [1, 2, 3], [4, 5, 6], [7, 8, 9], \
        [10, 20, 30], [1, 2, 3], [0.5, 0.6, 0.7]
    (tmp_path / "b.pcd").write_bytes(_pcd("x y z intensity ring t", "4 4 4 1 2 8", "F F F U U F", 3, "binary",
                                          rec.tobytes()))
    assert read_pcd(tmp_path / "b.pcd").tolist() == [[1, 4, 7, 10], [2, 5, 8, 20], [3, 6, 9, 30]]
    (tmp_path / "c.pcd").write_bytes(_pcd("x y z", "4 4 4", "F F F", 2, "ascii", b"1 2 3\n4 5 6\n"))
    assert read_pcd(tmp_path / "c.pcd").tolist() == [[1, 2, 3, 0], [4, 5, 6, 0]]  # no intensity: 0


@pytest.mark.parametrize("body, n, width, encoding, needle", [
    (np.zeros(7, np.float32).tobytes(), 2, None, "binary", "holds 28 bytes"),  # 2 points need 32 bytes
    (b"1 2 3 4\n5 6 7\n", 2, None, "ascii", "holds 7 values"),
    (b"1 2 3 4\n", 1, 2, "ascii", "WIDTH x HEIGHT"),
    (b"1 2 x 4\n", 1, None, "ascii", "not a number"),
    (b"", 0, None, "binary_compressed", "binary_compressed"),
])
def test_pcd_whose_header_and_data_disagree_is_refused_naming_the_file(tmp_path, body, n, width, encoding, needle):
    path = tmp_path / "bad.pcd"
    path.write_bytes(_pcd("x y z intensity", "4 4 4 4", "F F F F", n, encoding, body, width))
    with pytest.raises(DataError, match=needle) as err:
        read_pcd(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


# ---------------------------------------------------------------------------------------------------------------------
# CARLA's left-handed degrees
# ---------------------------------------------------------------------------------------------------------------------
def _axis(t: np.ndarray, axis: int) -> list[float]:
    return np.round(t[:3, axis], 9).tolist()


def test_each_carla_rotation_axis_turns_the_way_carla_means_it():
    """Right-handed frame: x forward, y left, z up. CARLA: x forward, y right; a positive yaw turns the nose right,
    a positive pitch lifts it, a positive roll lowers the right side."""
    yaw = carla_pose_to_transform([0, 0, 0, 0, 90, 0])
    assert _axis(yaw, 0) == [0, -1, 0]  # forward now points right (-y)
    pitch = carla_pose_to_transform([0, 0, 0, 0, 0, 90])
    assert _axis(pitch, 0) == [0, 0, 1]  # forward now points up
    roll = carla_pose_to_transform([0, 0, 0, 90, 0, 0])
    assert _axis(roll, 1) == [0, 0, 1]  # left side up, the right side down
    moved = carla_pose_to_transform([1, 2, 3, 0, 0, 0])
    assert moved[:3, 3].tolist() == [1, -2, 3]  # CARLA's y (right) is -y here


def test_carla_pose_round_trip_and_composition():
    rng = np.random.default_rng(1)
    for _ in range(50):
        pose = [*rng.normal(0, 100, 3), *rng.uniform(-89, 89, 3)]
        t = carla_pose_to_transform(pose)
        assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3)) and np.linalg.det(t[:3, :3]) == pytest.approx(1)
        assert transform_to_carla_pose(t) == pytest.approx(pose, abs=1e-9)
    # yaw alone composes as headings do: 30 then 60 degrees is 90
    a, b = carla_pose_to_transform([0, 0, 0, 0, 30, 0]), carla_pose_to_transform([0, 0, 0, 0, 60, 0])
    assert np.allclose(a @ b, carla_pose_to_transform([0, 0, 0, 0, 90, 0]))


# ---------------------------------------------------------------------------------------------------------------------
# The synthetic world in the OpenCOOD layout, read back
# ---------------------------------------------------------------------------------------------------------------------
def _tiny(**world):
    cfg = preprocess_preset("tiny")
    return dataclasses.replace(cfg, world=dataclasses.replace(cfg.world, **world))


def _frames_equal(fa: FramesCache, fb: FramesCache) -> None:
    assert len(fa) == len(fb) and np.array_equal(fa.present, fb.present) and np.array_equal(fa.scene, fb.scene)
    assert np.array_equal(fa.split_code, fb.split_code)
    for i in range(len(fa)):
        x, y = fa.frame(i), fb.frame(i)
        np.testing.assert_allclose(y.pose, x.pose, atol=1e-5)
        np.testing.assert_allclose(y.velocity, x.velocity, atol=1e-5)
        for p, q in zip(x.points, y.points, strict=True):
            np.testing.assert_allclose(q, p, atol=1e-2)  # stored as float16
        assert len(x.boxes) == len(y.boxes)
        for box in x.boxes:  # the same boxes (in another order): every one has its twin to float32 tolerance
            d = np.abs(y.boxes - box)
            d[:, 6] = np.minimum(d[:, 6], 2 * np.pi - d[:, 6])
            assert d.max(axis=1).min() < 1e-5
        np.testing.assert_array_equal(np.sort(y.box_agent), np.sort(x.box_agent))


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_the_world_written_in_the_opencood_layout_reads_back_as_through_v2xsims(tmp_path, encoding):
    cfg = _tiny()
    v2x = run_preprocess(dataclasses.replace(cfg, dataset="v"), tmp_path)
    world = tmp_path / "oc"
    writer = OpenCOODWriter(world, encoding)
    for scene in generate_world(cfg.world):
        writer.add_scene(scene)
    writer.close()
    assert sorted(p.name for p in world.iterdir() if p.is_dir()) == ["select", "test", "train", "validate"]
    assert sorted(p.name for p in (world / "train" / "scene_1").iterdir()) == ["-1", "1", "2", "3", "4",
                                                                               "data_protocol.yaml"]
    oc = run_preprocess(dataclasses.replace(cfg, dataset="o", dataroot=str(world)), tmp_path)  # format detected
    fa, fb = FramesCache(v2x.frames_path), FramesCache(oc.frames_path)
    assert fb.agent_names == ["ego", "cav_1", "cav_2", "cav_3", "rsu_1"]
    assert fb.agent_kinds == fa.agent_kinds == ["vehicle"] * 4 + ["rsu"]
    _frames_equal(fa, fb)
    summary = oc.summary
    assert summary["format"] == "opencood" and summary["scenarios"][0] == {
        "scene": 1, "scenario": "train/scene_1", "split": "train", "frames": 3,
        "slots": {"ego": 1, "cav_1": 2, "cav_2": 3, "cav_3": 4, "rsu_1": -1}}


def test_seven_collaborators_entering_and_leaving(tmp_path):
    cfg = dataclasses.replace(_tiny(num_cavs=6, part_time=1.0, frames_per_scene=4,
                                    lidar=LidarConfig(beams=4, azimuth_step_deg=6.0)),
                              format="opencood", max_collaborators=7, dataset="o7")
    res = run_preprocess(cfg, tmp_path)
    fc = FramesCache(res.frames_path)
    assert fc.agent_names == ["ego", *(f"cav_{k}" for k in range(1, 7)), "rsu_1"] and fc.num_collaborators == 7
    present = fc.present
    assert present[:, 0].all() and present[:, 7].all()  # the ego and the RSU in every frame
    for scene in np.unique(fc.scene):  # every CAV absent in some frame of each scene and present in another
        p = present[fc.scene == scene][:, 1:7]
        assert p.any(axis=0).all() and (~p).any(axis=0).all()
    raw = tmp_path / "o7" / "raw"
    files = {p.stem for p in (raw / "train" / "scene_1" / "2").iterdir()}
    assert len(files) < 4  # the folder of a CAV that was not always there lacks some frames
    # the frames a CAV is absent from are absent from its folder, and read as absent
    ds = OpenCOODDataset(raw, "auto", 7)
    assert ds.num_keyframes() == len(fc)
    assert res.summary["warnings"]["missing_agent_sweeps"] == int((~present).sum())


# ---------------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("ocworld") / "oc"
    cfg = _tiny(lidar=LidarConfig(beams=4, azimuth_step_deg=6.0))
    writer = OpenCOODWriter(root, "mixed")
    for scene in generate_world(cfg.world):
        writer.add_scene(scene)
    return root


def _preprocess(root, cache, *extra):
    return runner.invoke(app, ["preprocess", "--dataroot", str(root), "--preset", "tiny", "--cache", str(cache),
                               "--dataset", "oc", *extra])


def _break(world, tmp_path, change):
    root = tmp_path / "copy"
    shutil.copytree(world, root)
    change(root)
    return root


def _drop_key(path, key):
    doc = yaml.safe_load(path.read_text())
    del doc[key]
    path.write_text(yaml.safe_dump(doc))


@pytest.mark.parametrize("change, needles", [
    (lambda r: (r / "train/scene_1/2/000004.yaml").unlink(), ["000004.yaml", "YAML file not found"]),
    (lambda r: (r / "train/scene_1/2/000004.pcd").unlink(), ["000004.pcd", "point cloud file not found"]),
    (lambda r: _drop_key(r / "test/scene_4/1/000000.yaml", "lidar_pose"), ["000000.yaml", "no 'lidar_pose'"]),
    (lambda r: (r / "train/scene_2/-1/000000.pcd").write_bytes(  # the last point's line lost
        (r / "train/scene_2/-1/000000.pcd").read_bytes().rsplit(b"\n", 2)[0] + b"\n"),
     ["000000.pcd", "ASCII data holds"]),
    (lambda r: (r / "train/scene_2/3/000000.pcd").write_bytes(
        (r / "train/scene_2/3/000000.pcd").read_bytes()[:-3]), ["000000.pcd", "binary data"]),
    (lambda r: (r / "validate/scene_3/1/000000.yaml").write_text("lidar_pose: [1, 2\n"), ["malformed YAML"]),
    (lambda r: (r / "validate/scene_3/1/000000.yaml").write_text("!!python/object/apply:os.system ['true']\n"),
     ["malformed YAML"]),  # a safe loader: no object is built from a file
])
def test_bad_files_are_one_line_errors_and_nothing_is_half_written(small_world, tmp_path, change, needles):
    cache = tmp_path / "cache"
    r = _preprocess(small_world, cache)
    assert r.exit_code == 0, r.output
    before = (cache / "oc" / "frames.h5").read_bytes()
    one_line_error(_preprocess(_break(small_world, tmp_path, change), cache, "--force"), *needles)
    assert (cache / "oc" / "frames.h5").read_bytes() == before  # the working cache is kept
    assert not [p for p in (cache / "oc").iterdir() if "tmp" in p.name]


def test_folders_that_are_not_agents_and_scenarios_of_one_agent_are_skipped_and_counted(small_world, tmp_path):
    def change(r):
        (r / "train/scene_1/cameras").mkdir()  # not an agent id
        (r / "maps").mkdir()  # not a split
        for a in ("2", "3", "4", "-1"):  # scene_2 keeps only its ego
            shutil.rmtree(r / "train/scene_2" / a)
    r = _preprocess(_break(small_world, tmp_path, change), tmp_path / "cache")
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "cache/oc/results/preprocess.json").read_text())
    assert summary["skipped"]["agent_folders_not_an_id"] == 1
    assert summary["skipped"]["folders_not_a_split"] == ["maps"]
    assert summary["skipped"]["scenarios_with_one_agent"] == ["train/scene_2"]
    assert summary["frames"]["train"] == 3


def test_format_detection_and_the_ego_option(small_world, tmp_path):
    (tmp_path / "empty" / "stuff").mkdir(parents=True)
    one_line_error(_preprocess(tmp_path / "empty", tmp_path / "c"), "neither layout found", "stuff/")
    one_line_error(_preprocess(small_world, tmp_path / "c", "--format", "v2xsim"), "--version v2.0-mini")
    one_line_error(_preprocess(small_world, tmp_path / "c", "--format", "kitti"), "--format", "kitti")
    one_line_error(_preprocess(small_world, tmp_path / "c", "--ego", "id_1"), "integer id")
    r = _preprocess(small_world, tmp_path / "c", "--ego", "2")
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "c/oc/results/preprocess.json").read_text())
    assert summary["scenarios"][0]["slots"] == {"ego": 2, "cav_1": 1, "cav_2": 3, "cav_3": 4, "rsu_1": -1}
    one_line_error(_preprocess(small_world, tmp_path / "c", "--ego", "99"), "no scenario")


# ---------------------------------------------------------------------------------------------------------------------
# The fast YAML and box paths equal the plain ones
# ---------------------------------------------------------------------------------------------------------------------
def _plain(path):
    from schedcp_cli.data.opencood import FRAME_KEYS, read_yaml
    return {k: v for k, v in read_yaml(path).items() if k in FRAME_KEYS}


def test_the_fast_yaml_reads_what_pyyaml_reads_and_leaves_the_rest_to_it(small_world, tmp_path):
    from schedcp_cli.data.opencood import frame_yaml_fast, vehicle_boxes, vehicle_boxes_fast

    files = sorted(small_world.rglob("*.yaml"))
    files = [f for f in files if f.name != "data_protocol.yaml"]
    assert len(files) > 20
    for f in files:
        fast = frame_yaml_fast(f.read_text())
        assert fast is not None and fast == _plain(f), f
        plain_boxes, plain_names = vehicle_boxes(f, fast, "s")
        boxes, names = vehicle_boxes_fast(fast, "s")
        assert names == plain_names and np.array_equal(boxes, np.asarray(plain_boxes).reshape(-1, 7))
    # what a dataset may hold besides: other top-level keys (cameras, nested matrices), numbers in every form
    doc = {"camera0": {"extrinsic": [[1.0, 0.0], [0.0, 1.0]], "name": "front"}, "RSU": True,
           "lidar_pose": [1, -2.5, 1e-05, 0.0, -0.0, 1.5e+20], "true_ego_pos": [0, 0, 0, 0, 90, 0], "ego_speed": 3,
           "vehicles": {-7: {"angle": [0, 1, 2], "center": [0.0, 0.0, 0.5], "extent": [2.0, 1.0, 0.7],
                             "location": [1.0, 2.0, 3.0], "speed": 0}, 12: {"angle": [0.1, 2.0, 3.0],
                             "extent": [1.0, 1.0, 1.0], "location": [0.0, 0.0, 0.0]}}}
    path = tmp_path / "f.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert frame_yaml_fast(path.read_text()) == _plain(path)
    path.write_text("lidar_pose: [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]\nvehicles: {}\n")  # flow style: PyYAML's
    assert frame_yaml_fast(path.read_text()) is None
    for text in ("lidar_pose: &a\n- 1.0\nvehicles:\n  3: *a\n", "lidar_pose:\n- 0777\n", "lidar_pose:\n- 1.0 # c\n",
                 "lidar_pose:\n- .inf\n", "lidar_pose:\n- '1.0'\n", "lidar_pose:\nvehicles:\n  1:\n", "- 1\n- 2\n"):
        assert frame_yaml_fast(text) is None, text


def test_a_malformed_vehicle_is_named_by_the_plain_path(small_world, tmp_path):
    root = _break(small_world, tmp_path, lambda r: None)
    path = root / "train/scene_1/1/000000.yaml"
    doc = yaml.safe_load(path.read_text())
    vid = next(iter(doc["vehicles"]))
    doc["vehicles"][vid]["extent"] = [1.0, 0.0, 1.0]
    path.write_text(yaml.safe_dump(doc))
    one_line_error(_preprocess(root, tmp_path / "c"), "000000.yaml", f"vehicle {vid}", "half size must be > 0")


# ---------------------------------------------------------------------------------------------------------------------
# The whole study on an OpenCOOD-layout world: 7 collaborators, CAVs entering and leaving, one RSU
# ---------------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_whole_pipeline_runs_on_an_opencood_world_of_seven_collaborators(tmp_path):
    config = tmp_path / "oc.toml"
    config.write_text('[preprocess]\nformat = "opencood"\nmax_collaborators = 7\n'
                      '[preprocess.world]\nnum_cavs = 6\npart_time = 0.5\n')
    cache, ds = tmp_path / "cache", ["--dataset", "oc7", "--cache", str(tmp_path / "cache")]
    for args in (["preprocess", "--preset", "tiny", "--config", str(config)], ["pretrain", "--preset", "tiny"],
                 ["train", "--reward", "label-free", "--episodes", "100"],
                 ["eval", "--bandwidth", "300kHz", "--methods", "schedcp,round_robin,max_rate"]):
        r = runner.invoke(app, [*args, *ds])
        assert r.exit_code == 0, (args, r.output)
    fc = FramesCache(cache / "oc7" / "frames.h5")
    assert fc.num_collaborators == 7 and fc.agent_kinds[-1] == "rsu" and not fc.present.all()
    assert (raw := cache / "oc7" / "raw" / "train").is_dir() and (raw / "scene_1" / "-1").is_dir()
    ev = json.loads((cache / "oc7" / "results" / "eval.json").read_text())
    assert {"schedcp", "round_robin", "max_rate"} <= set(ev["methods"])
    assert all(ev["methods"][m]["ap50"][0] is not None for m in ("schedcp", "round_robin", "max_rate"))
    test = [int(i) for i in np.flatnonzero((fc.split_code == 2) & ~fc.present[:, 1:].all(axis=1))]
    frame = test[0] if test else int(np.flatnonzero(fc.split_code == 2)[0])
    r = runner.invoke(app, ["case-study", "--frame", str(frame), *ds])
    assert r.exit_code == 0, r.output
    case = json.loads((cache / "oc7" / "results" / "case_study.json").read_text())
    assert case["agents"] == ["ego", *(f"CAV{k}" for k in range(1, 7)), "RSU"]
    absent = {a for a, p in zip(case["agents"][1:], case["present"], strict=True) if not p}
    for name, m in case["methods"].items():  # no slot is given to a collaborator absent from the frame
        assert not absent & set(m.get("scheduled", [])), name
    assert set(case["methods"]["round_robin"]["scheduled"]) == set(case["agents"][1:]) - absent
    for args in (["observations"], ["report"]):
        r = runner.invoke(app, [*args, *ds])
        assert r.exit_code == 0, (args, r.output)
    assert "oc7" in (cache / "oc7" / "report.md").read_text()


@pytest.mark.slow
def test_a_detector_trained_through_either_layout_is_the_same(tmp_path):
    """The same world read through the V2X-Sim and the OpenCOOD layouts trains the same detector: the same losses,
    the same features and subset tables, the same AP."""
    import h5py

    cfg = _tiny()
    run_preprocess(dataclasses.replace(cfg, dataset="v"), tmp_path)
    run_preprocess(dataclasses.replace(cfg, dataset="o", format="opencood"), tmp_path)
    res, arrays = {}, {}
    for name in ("v", "o"):
        r = runner.invoke(app, ["pretrain", "--preset", "tiny", "--max-steps", "4", "--dataset", name,
                                "--cache", str(tmp_path)])
        assert r.exit_code == 0, r.output
        res[name] = json.loads((tmp_path / name / "results" / "pretrain.json").read_text())
        with h5py.File(tmp_path / name / res[name]["features_path"], "r") as f:
            arrays[name] = {k: f[k][...] for k in ("features/F", "features/tau0", "tables/cls", "gt/boxes")}
    assert res["v"]["train"]["final"] == res["o"]["train"]["final"]
    assert (res["v"]["ap50"], res["v"]["ap70"]) == (res["o"]["ap50"], res["o"]["ap70"])
    for k, v in arrays["v"].items():
        if k == "gt/boxes":  # the same boxes, in the order each layout lists them
            v, w = (a[np.lexsort(a.T[::-1])] for a in (v, arrays["o"][k]))
            np.testing.assert_allclose(w, v, atol=1e-5)
        else:
            np.testing.assert_array_equal(arrays["o"][k], v, err_msg=k)


def test_bench_preprocess_times_each_layout_on_the_same_points(tmp_path):
    r = runner.invoke(app, ["bench", "preprocess", "--preset", "tiny", "--scenes", "1", "--repeats", "1", "--json",
                            "--cache", str(tmp_path)])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert [x["layout"] for x in res["layouts"]] == ["v2xsim", "opencood-binary", "opencood-ascii"]
    assert all(x["same_points_as_first"] and x["points"] > 0 for x in res["layouts"])
    assert res["layouts"][0]["read_ratio_to_first"] == 1.0
    assert json.loads((tmp_path / "bench-preprocess/results/bench_preprocess.json").read_text()) == res
    one_line_error(runner.invoke(app, ["bench", "preprocess", "--layouts", "kitti", "--cache", str(tmp_path)]),
                   "--layouts kitti")
