"""The V2X-Sim 2.0 reader and the frames cache on a hand-made scene with known geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest
from handmade import handmade_scene

from schedcp_cli.config import PreprocessConfig
from schedcp_cli.data.frames import FramesCache
from schedcp_cli.data.preprocess import run_preprocess
from schedcp_cli.data.transforms import points_in_boxes, quaternion_to_matrix, quaternion_yaw
from schedcp_cli.data.v2xsim import V2XSimDataset, official_split
from schedcp_cli.errors import DataError
from schedcp_cli.world.v2xsim_writer import write_v2xsim, yaw_to_quaternion


@pytest.fixture()
def dataroot(tmp_path):
    root = tmp_path / "v2xsim"
    write_v2xsim(root, "v2.0-mini", [handmade_scene(1, "train"), handmade_scene(2, "test", seed=1, ego_yaw=-2.0)])
    return root


def test_layout_matches_v2xsim(dataroot):
    meta = dataroot / "v2.0-mini"
    for table in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
                  "instance", "category", "attribute", "log", "map", "visibility"):
        assert (meta / f"{table}.json").is_file(), table
    files = sorted(p.name for p in (dataroot / "sweeps" / "LIDAR_TOP_id_1").iterdir())
    assert files == ["scene_1_000000.pcd.bin", "scene_1_000001.pcd.bin", "scene_2_000000.pcd.bin",
                     "scene_2_000001.pcd.bin"]
    assert (dataroot / "sweeps/LIDAR_TOP_id_0/scene_1_000000.pcd.bin").stat().st_size % 20 == 0
    channels = {s["channel"] for s in json.loads((meta / "sensor.json").read_text())}
    assert channels == {"LIDAR_TOP_id_0", "LIDAR_TOP_id_1", "LIDAR_TOP_id_2"}


def test_quaternion_round_trip():
    for yaw in (-3.0, -0.5, 0.0, 1.2, 3.1):
        q = yaw_to_quaternion(yaw)
        assert quaternion_yaw(q) == pytest.approx(yaw, abs=1e-9)
        r = quaternion_to_matrix(q)
        assert np.allclose(r @ r.T, np.eye(3))


def test_points_land_inside_their_box_in_the_ego_frame(dataroot, tmp_path):
    cfg = PreprocessConfig(dataset="hand", dataroot=str(dataroot), max_collaborators=4)
    res = run_preprocess(cfg, tmp_path / "cache")
    fc = FramesCache(res.frames_path)
    assert fc.agent_names == ["id_1", "id_2", "id_0"]  # ego, other vehicles, then the RSU
    assert fc.agent_kinds == ["vehicle", "vehicle", "rsu"]
    assert len(fc) == 4
    for f in range(len(fc)):
        fr = fc.frame(f)
        # the ego's own box is dropped; the pedestrian is not a vehicle; CAV + target remain
        assert len(fr.boxes) == 2
        target = fr.boxes[np.argmin(np.abs(fr.boxes[:, 0]))]
        assert target[:2] == pytest.approx([0.0, 10.0], abs=1e-3)  # 10 m to the ego's left
        assert target[6] == pytest.approx(0.0, abs=1e-5)  # same heading as the ego
        counts = [points_in_boxes(fr.points[a][:, :3], target[None])[0] for a in range(3)]
        assert counts == [40, 25, 0]
        cav = fr.pose[1]
        assert cav[:2] == pytest.approx([15.0, 0.0], abs=1e-3) and cav[3] == pytest.approx(0.0, abs=1e-5)
        assert list(fr.box_agent) .count(1) == 1  # the CAV's own box is recognised
        # velocity by finite differences: 1 m per 200 ms
        assert np.linalg.norm(fr.velocity[0, :2]) == pytest.approx(5.0, rel=1e-3)
        assert np.linalg.norm(fr.velocity[2]) == pytest.approx(0.0, abs=1e-6)
    assert list(fc.split_indices("test")) == [2, 3]
    s = res.summary
    assert s["frames"] == {"train": 2, "val": 0, "test": 2, "select": 0}
    # the target is seen by the ego (40 pts); the CAV's box holds no ego points: hidden, and nobody else sees it
    assert s["ego_occluded_fraction"] == pytest.approx(0.5)
    assert s["collaborator_recovered_fraction"] == pytest.approx(0.0)


def test_official_split_without_split_json(dataroot):
    (dataroot / "v2.0-mini" / "split.json").unlink()
    ds = V2XSimDataset(dataroot, "v2.0-mini")
    assert ds.split_map == {"scene_1": "val", "scene_2": "train"}
    assert official_split(5) == "test" and official_split(63) == "val" and official_split(2) == "train"


def test_rerun_reuses_and_change_rebuilds(dataroot, tmp_path):
    cfg = PreprocessConfig(dataset="hand", dataroot=str(dataroot))
    first = run_preprocess(cfg, tmp_path / "c")
    assert not first.reused
    assert run_preprocess(cfg, tmp_path / "c").reused
    cfg.bev_range_m = 20.0
    assert not run_preprocess(cfg, tmp_path / "c").reused
    # a changed input file rebuilds too
    f = dataroot / "sweeps/LIDAR_TOP_id_2/scene_1_000000.pcd.bin"
    np.concatenate([np.fromfile(f, np.float32), np.zeros(5, np.float32)]).tofile(f)
    assert not run_preprocess(cfg, tmp_path / "c").reused


def test_missing_version_lists_available(dataroot):
    with pytest.raises(DataError, match="v2.0-mini"):
        V2XSimDataset(dataroot, "v2.0-trainval")
