"""Bad input to `schedcp preprocess`: one-line errors naming the file, non-zero exit, no traceback, nothing lost."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import one_line_error
from handmade import handmade_scene
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.world.v2xsim_writer import write_v2xsim

runner = CliRunner()


@pytest.fixture()
def dataroot(tmp_path):
    root = tmp_path / "v2xsim"
    write_v2xsim(root, "v2.0-mini", [handmade_scene(1, "train"), handmade_scene(2, "test", seed=1)])
    return root


def run(args, cache):
    return runner.invoke(app, ["preprocess", *args, "--cache", str(cache)])


def test_missing_dataroot(tmp_path):
    r = run(["--dataroot", str(tmp_path / "nope")], tmp_path / "c")
    one_line_error(r, "nope", "not found")


def test_unknown_version(dataroot, tmp_path):
    r = run(["--dataroot", str(dataroot), "--version", "v2.0-full"], tmp_path / "c")
    one_line_error(r, "v2.0-full", "versions found: v2.0-mini")


def test_missing_table(dataroot, tmp_path):
    (dataroot / "v2.0-mini" / "sample_data.json").unlink()
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "sample_data.json", "missing")


def test_malformed_json(dataroot, tmp_path):
    p = dataroot / "v2.0-mini" / "ego_pose.json"
    p.write_text(p.read_text()[:-20])
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "ego_pose.json", "malformed JSON")


def test_truncated_point_cloud(dataroot, tmp_path):
    f = dataroot / "sweeps/LIDAR_TOP_id_2/scene_2_000001.pcd.bin"
    f.write_bytes(f.read_bytes()[:-6])
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "scene_2_000001.pcd.bin", "not a multiple of 20")


def test_gaps_are_counted_and_skipped(dataroot, tmp_path):
    meta = dataroot / "v2.0-mini"
    # NaN / inf points
    f = dataroot / "sweeps/LIDAR_TOP_id_1/scene_1_000000.pcd.bin"
    pts = np.fromfile(f, np.float32).reshape(-1, 5)
    pts[:3, 0] = [np.nan, np.inf, -np.inf]
    pts.tofile(f)
    # an empty point cloud
    (dataroot / "sweeps/LIDAR_TOP_id_0/scene_1_000001.pcd.bin").write_bytes(b"")
    # an agent missing in one frame, and a frame without annotations
    sd = json.loads((meta / "sample_data.json").read_text())
    sd = [r for r in sd if r["filename"] != "sweeps/LIDAR_TOP_id_2/scene_2_000000.pcd.bin"]
    (meta / "sample_data.json").write_text(json.dumps(sd))
    samples = json.loads((meta / "sample.json").read_text())
    last = samples[-1]["token"]
    anns = [a for a in json.loads((meta / "sample_annotation.json").read_text()) if a["sample_token"] != last]
    (meta / "sample_annotation.json").write_text(json.dumps(anns))

    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "c" / "v2xsim" / "results" / "preprocess.json").read_text())
    assert summary["warnings"] == {"missing_agent_sweeps": 1, "frames_without_ego": 0, "empty_point_clouds": 1,
                                   "nonfinite_points": 3, "frames_without_boxes": 1}
    assert summary["frames_total"] == 4
    from schedcp_cli.data.frames import FramesCache

    fc = FramesCache(tmp_path / "c" / "v2xsim" / "frames.h5")
    assert fc.present[2].tolist() == [True, False, True]
    assert np.isfinite(fc.points(0, 0)).all()


def test_failed_rebuild_keeps_the_old_cache(dataroot, tmp_path):
    assert run(["--dataroot", str(dataroot)], tmp_path / "c").exit_code == 0
    frames = tmp_path / "c" / "v2xsim" / "frames.h5"
    before = frames.read_bytes()
    f = dataroot / "sweeps/LIDAR_TOP_id_1/scene_2_000001.pcd.bin"
    f.write_bytes(f.read_bytes()[:-4])
    r = run(["--dataroot", str(dataroot), "--force"], tmp_path / "c")
    assert r.exit_code != 0
    assert frames.read_bytes() == before
    assert not [p for p in frames.parent.iterdir() if p.name.endswith(".tmp")]


def test_debug_shows_traceback(tmp_path):
    r = runner.invoke(app, ["--debug", "preprocess", "--dataroot", str(tmp_path / "nope"), "--cache", str(tmp_path)])
    assert r.exit_code != 0
    assert r.exception is not None and "not found" in str(r.exception)


def test_bad_preset(tmp_path):
    r = run(["--preset", "huge"], tmp_path / "c")
    one_line_error(r, "unknown preset 'huge'")


@pytest.mark.parametrize("table", ["sample", "scene", "ego_pose"])
def test_duplicate_tokens_are_refused_naming_the_table_and_records(dataroot, tmp_path, table):
    """A second record with a token already used replaced the first silently (a sample: a frame dropped)."""
    path = dataroot / "v2.0-mini" / f"{table}.json"
    rows = json.loads(path.read_text())
    rows[1]["token"] = rows[0]["token"]
    path.write_text(json.dumps(rows))
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, f"{table}.json", "records 0 and 1 share the token")
    assert not (tmp_path / "c" / "v2xsim" / "frames.h5").exists()


@pytest.mark.parametrize("size", [[0.0, 1.8, 1.5], [4.5, -1.8, 1.5]])
def test_a_box_without_extent_is_refused(dataroot, tmp_path, size):
    """Zero or negative box sizes were stored, and pretraining then trained with no positive anchors."""
    path = dataroot / "v2.0-mini" / "sample_annotation.json"
    rows = json.loads(path.read_text())
    rows[0]["size"] = size
    path.write_text(json.dumps(rows))
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "sample_annotation.json", rows[0]["token"], "every side must be > 0 m")
    assert not (tmp_path / "c" / "v2xsim" / "frames.h5").exists()


def test_an_intensity_beyond_what_frames_h5_holds_is_refused(dataroot, tmp_path):
    """frames.h5 holds points as float16: an intensity of 1e6 became inf (and pretraining then advised a lower
    learning rate)."""
    f = dataroot / "sweeps/LIDAR_TOP_id_1/scene_1_000000.pcd.bin"
    pts = np.fromfile(f, np.float32).reshape(-1, 5)
    pts[2, 3] = 1e6
    pts.tofile(f)
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "scene_1_000000.pcd.bin", "point 2 has intensity 1e+06", "float16")
    assert not (tmp_path / "c" / "v2xsim" / "frames.h5").exists()


@pytest.mark.parametrize("second", ["scene_1 ", "scene_01"])
def test_two_scenes_of_one_number_are_refused(dataroot, tmp_path, second):
    """'scene_1' and 'scene_1 ' (or 'scene_01') shared a number: their frames became one scene, the unit the
    evaluation's intervals resample."""
    path = dataroot / "v2.0-mini" / "scene.json"
    rows = json.loads(path.read_text())
    rows[0]["name"], rows[1]["name"] = "scene_1", second
    path.write_text(json.dumps(rows))
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "scene.json", "share the scene number 1")


def test_a_scene_number_too_long_to_store_is_refused(dataroot, tmp_path):
    path = dataroot / "v2.0-mini" / "scene.json"
    rows = json.loads(path.read_text())
    rows[0]["name"] = "scene_" + "9" * 30
    path.write_text(json.dumps(rows))
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "more than 9 digits")


def test_a_next_link_into_another_scene_is_refused(dataroot, tmp_path):
    """Scene 1's last sample linking on into scene 2's chain read scene 2's frames twice (once as scene 1's)."""
    meta = dataroot / "v2.0-mini"
    scenes = json.loads((meta / "scene.json").read_text())
    samples = json.loads((meta / "sample.json").read_text())
    last_of_1 = next(s for s in samples if s["token"] == scenes[0]["last_sample_token"])
    last_of_1["next"] = scenes[1]["first_sample_token"]
    (meta / "sample.json").write_text(json.dumps(samples))
    r = run(["--dataroot", str(dataroot)], tmp_path / "c")
    one_line_error(r, "sample.json", scenes[1]["first_sample_token"], "reached from scene scene_1")
    for s in samples:  # without scene tokens to tell: the second chain to reach a sample is refused
        s.pop("scene_token")
    (meta / "sample.json").write_text(json.dumps(samples))
    r = run(["--dataroot", str(dataroot)], tmp_path / "c2")
    one_line_error(r, "sample.json", "is in the chains of scenes scene_1 and scene_2")
