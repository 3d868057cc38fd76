"""`schedcp preprocess` / `schedcp info` end to end on the tiny synthetic world, through Typer's CliRunner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.data.frames import FramesCache

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    return root


def test_preprocess_writes_frames_and_summary(tiny_cache):
    ddir = tiny_cache / "synthetic-tiny"
    summary = json.loads((ddir / "results" / "preprocess.json").read_text())
    assert set(summary["frames"]) == {"train", "val", "test"}
    assert summary["frames"]["train"] > 0 and summary["frames"]["test"] > 0
    for key in ("ego_occluded_fraction", "collaborator_recovered_fraction"):
        assert 0.0 <= summary[key] <= 1.0
    fc = FramesCache(ddir / "frames.h5")
    assert fc.agent_names == ["id_1", "id_2", "id_3", "id_4", "id_0"]
    assert fc.attrs["schema_version"] == 1 and len(fc.attrs["input_hash"]) == 64
    fr = fc.frame(0)
    for pts in fr.points:
        assert (np.abs(pts[:, :2]) <= 32.0).all()
    # the reader read the synthetic world from its V2X-Sim layout on disk
    assert (ddir / "raw" / "v2.0-mini" / "sample_data.json").is_file()
    assert list((ddir / "raw" / "sweeps").iterdir())


def test_rerun_reuses(tiny_cache):
    before = (tiny_cache / "synthetic-tiny" / "frames.h5").stat().st_mtime_ns
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--cache", str(tiny_cache)])
    assert r.exit_code == 0 and "reused" in r.output
    assert (tiny_cache / "synthetic-tiny" / "frames.h5").stat().st_mtime_ns == before


def test_same_seed_same_bytes_other_seed_differs(tmp_path, tiny_cache):
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--cache", str(tmp_path)])
    assert r.exit_code == 0
    name = "sweeps/LIDAR_TOP_id_1/scene_1_000000.pcd.bin"
    a = (tiny_cache / "synthetic-tiny" / "raw" / name).read_bytes()
    b = (tmp_path / "synthetic-tiny" / "raw" / name).read_bytes()
    assert a == b
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--seed", "7", "--dataset", "other",
                            "--cache", str(tmp_path)])
    assert r.exit_code == 0
    c = (tmp_path / "other" / "raw" / name).read_bytes()
    assert c != a


def test_info_shows_the_cache(tiny_cache):
    r = runner.invoke(app, ["info", "--cache", str(tiny_cache)])
    assert r.exit_code == 0, r.output
    assert "synthetic-tiny" in r.output and "frames.h5" in r.output
    r = runner.invoke(app, ["info", "--json", "--cache", str(tiny_cache)])
    recs = json.loads(r.output)
    assert recs[0]["frames"]["train"] > 0


def test_info_on_empty_cache(tmp_path):
    r = runner.invoke(app, ["info", "--cache", str(tmp_path)])
    assert r.exit_code != 0 and "schedcp preprocess" in " ".join(r.output.split())


def test_cache_env_variable(tmp_path, monkeypatch, tiny_cache):
    monkeypatch.setenv("SCHEDCP_CACHE", str(tiny_cache))
    r = runner.invoke(app, ["info"])
    assert r.exit_code == 0 and "synthetic-tiny" in r.output


def _sha(path):
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("moment", ["world", "frames"])
def test_killed_run_leaves_old_cache_or_none(tmp_path, moment):
    """SIGKILL of `preprocess --force --seed 7` at a moment observed on disk, not after a guessed delay: while the new
    world's folder is being generated, or while the new frames.h5 is being written (its temporary exists). What the
    run had not finished is still the earlier run's, byte for byte (the world, frames.h5 and preprocess.json; in the
    second case the new world is complete), and a rerun succeeds."""
    import os
    import signal
    import subprocess
    import sys
    import time

    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--cache", str(tmp_path)])
    assert r.exit_code == 0, r.output
    ddir = tmp_path / "synthetic-tiny"
    old = {p: _sha(p) for p in (ddir / "frames.h5", ddir / "results" / "preprocess.json",
                                ddir / "raw" / "world_manifest.json")}
    cmd = [sys.executable, "-c", "from schedcp_cli.cli import main; main()", "preprocess", "--preset", "tiny",
           "--seed", "7", "--force", "--cache", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, PYTHONHASHSEED="0"))
    pattern = ".raw.*.tmp" if moment == "world" else ".frames.h5.*.tmp"
    deadline = time.perf_counter() + 300
    seen = False
    while proc.poll() is None and time.perf_counter() < deadline:
        if list(ddir.glob(pattern)):
            seen = True
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait()
    assert seen, f"the run ended before its {moment} temporary could be seen"
    if moment == "frames":  # the new world was complete and in place before the frames were written
        assert _sha(ddir / "raw" / "world_manifest.json") != old.pop(ddir / "raw" / "world_manifest.json")
    for path, sha in old.items():
        assert path.is_file() and _sha(path) == sha, path  # the earlier cache, untouched
    with FramesCache(ddir / "frames.h5") as fc:  # and it opens: complete
        assert len(fc) > 0 and fc.point_offsets[-1] == fc._file()["points/data"].shape[0]
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--seed", "7", "--cache", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert not list(ddir.glob(".*.tmp")) and _sha(ddir / "frames.h5") != old[ddir / "frames.h5"]


@pytest.mark.parametrize("name", ["quick", "paper"])
def test_example_toml_equals_the_preset(name):
    from pathlib import Path

    from schedcp_cli.config import PreprocessConfig, from_dict, load_toml, preprocess_preset

    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.toml"
    cfg = from_dict(PreprocessConfig, load_toml(path)["preprocess"])
    assert cfg == preprocess_preset(name)


def test_config_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[preprocess]\nbev_range = 30\n")
    r = runner.invoke(app, ["preprocess", "--config", str(bad), "--cache", str(tmp_path)])
    assert r.exit_code != 0 and "unknown key 'bev_range'" in " ".join(r.output.split())
    bad.write_text("[preprocess\n")
    r = runner.invoke(app, ["preprocess", "--config", str(bad), "--cache", str(tmp_path)])
    assert r.exit_code != 0 and "invalid TOML" in r.output and "Traceback" not in r.output
