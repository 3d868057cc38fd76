"""`schedcp preprocess` / `schedcp info` end to end on the tiny synthetic world, through Typer's CliRunner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.config import world_preset
from schedcp_cli.data.frames import FramesCache
from schedcp_cli.world import count_frames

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
    assert set(summary["frames"]) == {"train", "val", "test", "select"}
    assert summary["frames"]["select"] == 3  # the tiny preset's one selection scene, after the test scene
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


def _tree_sha(folder):
    """Every file under ``folder`` (relative path -> SHA-256): a whole world, byte for byte."""
    return {str(p.relative_to(folder)): _sha(p) for p in sorted(folder.rglob("*")) if p.is_file()}


# where `preprocess --seed 7 --force` is stopped and killed: (the call it stops at, what has been replaced by then)
KILL_MOMENTS = {
    # generating the new world, before its k-th scene (the world's temporary folder partly written)
    "world": ("schedcp_cli.world.v2xsim_writer:V2XSimWriter.add_scene", 4, ".raw.*.tmp"),
    # writing the new frames.h5, before its k-th frame (the new world in place, frames.h5's temporary partly written)
    "frames": ("schedcp_cli.data.frames:FramesWriter.add_frame", 12, ".frames.h5.*.tmp"),
    # between the two writes: the new frames.h5 in place, its summary (results/preprocess.json) not yet written
    "summary": ("schedcp_cli.data.preprocess:write_json", 1, None),
}


@pytest.mark.parametrize("earlier", [True, False], ids=["over-an-earlier-cache", "into-an-empty-cache"])
@pytest.mark.parametrize("moment", list(KILL_MOMENTS))
def test_killed_run_leaves_old_cache_or_none(tmp_path, tiny_cache, moment, earlier):
    """SIGKILL of `preprocess --seed 7 --force` stopped at a chosen call (the k-th scene of the new world, the k-th
    frame of the new frames.h5, k drawn from a seeded generator; or just before the summary is written), not after
    a guessed delay. Every artifact the run had not replaced is the earlier run's byte for byte, or, with no earlier
    run, absent; nothing half-written is at an artifact's path: what the kill left is the run's temporary (the
    proof that it was killed mid-write), recognised as stale, and the next run removes it and completes."""
    import random
    import shutil
    import signal

    from _helpers import PausedRun

    from schedcp_cli.io import is_stale_temporary

    target, calls, temporary = KILL_MOMENTS[moment]
    nth = random.Random(f"{moment}-{earlier}").randint(1, calls)
    root = tmp_path / "cache"
    ddir = root / "synthetic-tiny"
    frames, summary, world = ddir / "frames.h5", ddir / "results" / "preprocess.json", ddir / "raw"
    old = {}
    if earlier:  # the seed-0 cache of this module, copied (the module's own stays as it is)
        shutil.copytree(tiny_cache, root)
        old = {"frames": _sha(frames), "summary": _sha(summary), "world": _tree_sha(world)}
    run = PausedRun(["preprocess", "--preset", "tiny", "--seed", "7", "--force", "--cache", str(root)], target, nth,
                    workdir=tmp_path / "logs")
    try:
        assert run.wait_paused(), f"the run ended before call {nth} of {target}: {run.finish()}"
        if temporary is not None:  # the kill lands mid-write: the temporary is there
            assert len(list(ddir.glob(temporary))) == 1, sorted(p.name for p in ddir.iterdir())
        run.send_signal(signal.SIGKILL)
        code, _, err = run.finish()
    finally:
        run.kill()
    assert code == -signal.SIGKILL, (code, err)

    # the world: the earlier one (or none) until the new one was complete, then the new one
    if moment == "world":
        if earlier:
            assert _tree_sha(world) == old["world"]
        else:
            assert not world.exists()
    else:
        assert (world / "world_manifest.json").is_file()
        assert json.loads((world / "world_manifest.json").read_text())["world"]["seed"] == 7
        if earlier:
            assert _tree_sha(world) != old["world"]
    # frames.h5: the earlier one (or none) until the new one was complete, then the new one, complete
    if moment in ("world", "frames"):
        if earlier:
            assert _sha(frames) == old["frames"]
        else:
            assert not frames.exists()
    else:
        assert not earlier or _sha(frames) != old["frames"]
    if frames.exists():
        with FramesCache(frames) as fc:  # it opens: complete
            assert len(fc) == count_frames(world_preset("tiny")) == 15
            assert fc.point_offsets[-1] == fc._file()["points/data"].shape[0]
    # the summary is written last: always the earlier one (or none)
    if earlier:
        assert _sha(summary) == old["summary"]
    else:
        assert not summary.exists()
    # nothing else was left but the killed run's temporary, which is stale (its writer is gone)
    left = sorted(p for p in ddir.rglob(".*") if p.name.endswith((".tmp", ".old")))
    if temporary is None:
        assert left == []
    else:
        assert len(left) == 1 and left[0].match(temporary) and is_stale_temporary(left[0]), left

    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--seed", "7", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    assert "reused" not in r.output  # the new frames.h5 beside the earlier summary is not taken as up to date
    assert not [p for p in ddir.rglob(".*") if p.name.endswith((".tmp", ".old"))]
    assert json.loads(summary.read_text())["frames"] == {"train": 6, "val": 3, "test": 3, "select": 3}
    assert not earlier or (_sha(frames) != old["frames"] and _sha(summary) != old["summary"])
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--seed", "7", "--cache", str(root)])
    assert r.exit_code == 0 and "reused" in r.output, r.output  # and the completed pair is reused


@pytest.mark.parametrize("name", ["quick", "paper"])
def test_example_toml_equals_the_preset(name):
    from pathlib import Path

    from schedcp_cli.config import PreprocessConfig, load_toml, preprocess_preset
    from schedcp_cli.settings import build

    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.toml"
    cfg = build(PreprocessConfig, load_toml(path)["preprocess"], f"{path} [preprocess].")
    assert cfg == preprocess_preset(name)


def test_config_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[preprocess]\nbev_range = 30\n")
    r = runner.invoke(app, ["preprocess", "--config", str(bad), "--cache", str(tmp_path)])
    assert r.exit_code != 0 and "unknown key 'bev_range'" in " ".join(r.output.split())
    bad.write_text("[preprocess\n")
    r = runner.invoke(app, ["preprocess", "--config", str(bad), "--cache", str(tmp_path)])
    assert r.exit_code != 0 and "invalid TOML" in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("fmt", ["v2xsim", "opencood"])
def test_the_same_inputs_give_the_same_frames_cache_byte_for_byte(tmp_path, fmt):
    import hashlib

    def build(cache, *extra):
        r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--format", fmt, "--cache", str(cache), *extra])
        assert r.exit_code == 0, r.output
        return hashlib.sha256((cache / "synthetic-tiny" / "frames.h5").read_bytes()).hexdigest()

    first = build(tmp_path / "a")
    assert build(tmp_path / "b") == first  # another cache, another time
    assert build(tmp_path / "a", "--force") == first  # rebuilt in place
    assert build(tmp_path / "c", "--seed", "1") != first  # and another world is another file
