"""A cache is data and stays inside itself: a crafted file runs no code, a copied or moved cache stands on
its own, names stay one path component, nothing is written or embedded through a link out of the cache, a raw
dataset is read only from inside itself.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls, and `schedcp`
as a real subprocess where a test kills, limits or races it."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import h5py
import pytest
import torch
from _helpers import one_line_error
from robust import DS, cli, features_file, ok


class Evil:
    """Unpickling it opens (creates) a file: what a crafted cache file would do with any code."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def write_evil(path: Path, marker: Path, raw: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if raw:  # a bare pickle (torch.load reads the legacy format too)
        path.write_bytes(pickle.dumps({"schema_version": 2, "x": Evil(marker)}))
    else:
        torch.save({"format": "schedcp-agent", "schema_version": 2, "x": Evil(marker)}, path)


def _stored_strings(ddir: Path):
    """Every string stored in the cache's JSON files, HDF5 attributes and checkpoints."""
    def walk(x):
        if isinstance(x, str):
            yield x
        elif isinstance(x, dict):
            for k, v in x.items():
                yield from walk(k)
                yield from walk(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                yield from walk(v)

    for p in ddir.rglob("*"):
        if not p.is_file() or "raw" in p.relative_to(ddir).parts[:-1]:
            continue
        if p.suffix == ".json":
            yield p, list(walk(json.loads(p.read_text())))
        elif p.suffix == ".h5":
            with h5py.File(p, "r") as f:
                yield p, [v.decode() if isinstance(v, bytes) else str(v) for v in f.attrs.values()]
        elif p.suffix == ".pt":
            yield p, list(walk(torch.load(p, weights_only=True)))


def _link_lock(root: Path, outside: Path) -> Path:
    (root / DS / ".locks").mkdir(exist_ok=True)
    link = root / DS / ".locks" / "eval.lock"
    link.unlink(missing_ok=True)
    link.symlink_to(outside / "precious.txt")
    return link


def _link_results(root: Path, outside: Path) -> Path:
    shutil.rmtree(root / DS / "results")
    (root / DS / "results").symlink_to(outside, target_is_directory=True)
    return root / DS / "results"


def _link_agent(root: Path, outside: Path) -> Path:
    shutil.rmtree(root / DS / "agents" / "a")
    (root / DS / "agents" / "a").symlink_to(outside, target_is_directory=True)
    return root / DS / "agents" / "a"


def test_the_crafted_pickle_is_real(tmp_path):
    """The payload used below does run code when unpickled without weights_only (so the tests below mean it)."""
    marker = tmp_path / "pwned"
    write_evil(tmp_path / "x.pt", marker)
    torch.load(tmp_path / "x.pt", weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("target, raw, args", [
    ("agents/schedcp/seed_0/checkpoint.pt", False, ["eval", "--bandwidth", "300kHz", "--dataset", DS]),
    ("agents/a/seed_0/checkpoint.pt", True, ["eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS]),
    ("agents/a/seed_0/checkpoint.pt", False, ["case-study", "--frame", "0", "--methods", "a", "--dataset", DS]),
    ("agents/a/seed_0/checkpoint.pt", False, ["case-study", "--methods", "a", "--dataset", DS]),
    ("agents/a/seed_0/resume.pt", False, ["train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS]),
    ("detector/checkpoint.pt", False, ["pretrain", "--preset", "tiny", "--resume"]),
    ("detector/detector.pt", True, ["case-study", "--methods", "round_robin", "--dataset", DS]),
])
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_crafted_pickle_in_a_cache_runs_no_code(cache, tmp_path, target, raw, args):
    marker = tmp_path / "pwned"
    write_evil(cache / DS / target, marker, raw=raw)
    r = cli(cache, *args)
    assert not marker.exists(), "code from the cache ran"
    if r.exit_code != 0:
        one_line_error(r)
    if target.startswith("agents"):
        one_line_error(r, target.split("/")[-1], "refused", "never runs code")


def test_info_over_crafted_pickles_everywhere_runs_no_code(cache, tmp_path):
    """Every checkpoint of the cache replaced by a crafted pickle: `schedcp info` still lists the cache and runs
    none of them."""
    marker = tmp_path / "pwned"
    files = sorted((cache / DS).rglob("*.pt"))
    assert len(files) >= 4
    for p in files:
        write_evil(p, marker)
    r = ok(cli(cache, "info"))
    assert DS in r.output and not marker.exists(), "code from the cache ran"


def test_crafted_pickle_in_sweep_and_demo_paths_runs_no_code(cache, tmp_path):
    """agent_status (demo, sweep) and the sweep's weight hash read checkpoints safely."""
    from schedcp_cli.errors import CacheError
    from schedcp_cli.rl.agents import agent_status
    from schedcp_cli.rl.train_config import TrainStageConfig
    from schedcp_cli.scale.sweep import weights_sha256

    marker = tmp_path / "pwned"
    ckpt = cache / DS / "agents" / "a" / "seed_0" / "checkpoint.pt"
    write_evil(ckpt, marker)
    assert agent_status(TrainStageConfig(dataset=DS, name="a"), cache) == "missing"
    with pytest.raises(CacheError, match="refused"):
        weights_sha256(ckpt)
    assert not marker.exists()


def test_checkpoints_hold_tensors_and_plain_data_only(base):
    """Every .pt file of a cache loads with weights_only=True (the agent's, its resume state, the detector's)."""
    files = sorted((base / DS).rglob("*.pt"))
    assert {p.name for p in files} >= {"checkpoint.pt", "resume.pt", "detector.pt"}
    for p in files:
        torch.load(p, weights_only=True)


def test_a_checkpoint_of_the_previous_schema_is_still_evaluated(cache):
    """Checkpoints written before this schema (absolute features path, no resume state) load safely and evaluate;
    they cannot resume exactly, which --resume says in one line."""
    d = cache / DS / "agents" / "a" / "seed_0"
    p = torch.load(d / "checkpoint.pt", weights_only=True)
    old = {k: v for k, v in p.items() if k not in ("format", "features_file")}
    old.update(schema_version=1, features_path=f"/elsewhere/cache/{DS}/{features_file(cache).name}",
               state={**p["state"], "rng_state": {"bit_generator": "PCG64", "state": {"state": 1 << 100, "inc": 3},
                                                  "has_uint32": 0, "uinteger": 0}, "losses": [0.5]})
    torch.save(old, d / "checkpoint.pt")
    (d / "resume.pt").unlink()
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    r = cli(cache, "train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS)
    one_line_error(r, "no resume state", "without --resume")


def test_no_path_of_the_cache_is_stored_in_it(cache):
    ok(cli(cache, "observations", "--dataset", DS))  # every stage has written into it
    root = str(cache.resolve())
    for p, strings in _stored_strings(cache / DS):
        bad = [s for s in strings if root in s or s.startswith(str(cache))]
        assert not bad, (p, bad[:3])


@pytest.mark.parametrize("how", ["cp", "mv"])
def test_a_copied_or_moved_cache_works_and_never_reads_the_other(base, tmp_path, how):
    from schedcp_cli.rl.agents import agent_status
    from schedcp_cli.rl.train_config import TrainStageConfig

    a = tmp_path / "A"
    shutil.copytree(base, a)
    b = tmp_path / "B"
    if how == "cp":
        shutil.copytree(a, b)
    else:
        shutil.move(a, b)
    shutil.rmtree(a, ignore_errors=True)  # whatever B would read from A is gone
    tcfg = TrainStageConfig(dataset=DS, name="a")
    tcfg.train.episodes = 100
    assert agent_status(tcfg, b) == "current"  # not "missing": the demo would not retrain it
    ok(cli(b, "eval", "--bandwidth", "300kHz", "--methods", "a,max_rate", "--dataset", DS))
    ok(cli(b, "case-study", "--frame", "0", "--methods", "a", "--dataset", DS))
    ok(cli(b, "case-study", "--methods", "a", "--dataset", DS))
    ok(cli(b, "train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS))
    if how == "cp":
        ok(cli(b, "observations", "--dataset", DS))
    ok(cli(b, "info"))
    assert not a.exists()
    assert json.loads((b / DS / "results" / "eval.json").read_text())["features_path"] == features_file(b).name


@pytest.mark.parametrize("args, option", [
    (["train", "--episodes", "10", "--name", "../../x", "--dataset", DS], "--name"),
    (["train", "--episodes", "10", "--name", "/abs/x", "--dataset", DS], "--name"),
    (["train", "--episodes", "10", "--name", "", "--dataset", DS], "--name"),
    (["train", "--episodes", "10", "--dataset", "../../x"], "--dataset"),
    (["eval", "--dataset", "../../x"], "--dataset"),
    (["eval", "--methods", "../../a", "--dataset", DS], "--methods"),
    (["preprocess", "--preset", "tiny", "--dataset", "../../x"], "--dataset"),
    (["preprocess", "--preset", "tiny", "--dataset", ""], "--dataset"),
    (["pretrain", "--preset", "tiny", "--dataset", "/abs"], "--dataset"),
    (["case-study", "--dataset", "../x"], "--dataset"),
    (["observations", "--dataset", "a/b"], "--dataset"),
    (["report", "--dataset", ".."], "--dataset"),
])
def test_names_stay_one_path_component(cache, tmp_path, args, option):
    before = sorted(p.name for p in tmp_path.iterdir())
    r = cli(cache, *args)
    one_line_error(r, option, "not a valid name")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert not (cache / "x").exists() and not Path("/abs").exists()


def test_raw_is_not_private(tmp_path):
    ok(cli(tmp_path, "preprocess", "--preset", "tiny"))
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / DS / "raw").stat().st_mode & 0o777 == 0o777 & ~mask


@pytest.mark.parametrize("make_link, args", [
    (_link_lock, ["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS]),
    (_link_results, ["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS]),
    (_link_agent, ["train", "--episodes", "20", "--name", "a", "--dataset", DS]),
], ids=["lock-file", "results-folder", "agent-folder"])
def test_no_stage_writes_through_a_link_out_of_the_cache(cache, tmp_path, make_link, args):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.txt").write_text("precious")
    link = make_link(cache, outside)
    one_line_error(cli(cache, *args), str(link), "symbolic link")
    assert sorted(p.name for p in outside.iterdir()) == ["precious.txt"]
    assert (outside / "precious.txt").read_text() == "precious"


def test_the_report_never_embeds_a_file_through_a_link(cache, tmp_path):
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"\x89PNG not the cache's figure: SECRET")
    fig = cache / DS / "figures" / "case_study_scene.png"
    fig.unlink()
    fig.symlink_to(secret)
    one_line_error(cli(cache, "report", "--dataset", DS), str(fig), "symbolic link")
    page = cache / DS / "report.html"
    assert not page.exists() or b"SECRET" not in page.read_bytes()


@pytest.mark.parametrize("version", ["ABS", "../outside", "v/../../outside"])
def test_a_world_version_is_a_folder_inside_raw_never_a_path_out(tmp_path, version):
    """The version names the metadata folder below raw/: an absolute path or one climbing out wrote the world's 14
    tables there (exit 0)."""
    outside = tmp_path / "outside"
    text = str(outside) if version == "ABS" else version
    cfg = tmp_path / "w.toml"
    cfg.write_text(f'[preprocess.world]\nversion = "{text}"\n')
    root = tmp_path / "cache"
    one_line_error(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)), "version",
                   "not a relative path below")
    assert not outside.exists() and not (root / DS / "frames.h5").exists() and not (root / DS / "raw").exists()
    assert not (root / "outside").exists()


def test_a_point_cloud_filename_outside_the_dataset_is_refused(tmp_path):
    """sample_data.filename is read below the dataroot only: an absolute path was read from anywhere."""
    from handmade import handmade_scene

    from schedcp_cli.world.v2xsim_writer import write_v2xsim

    data = tmp_path / "v2xsim"
    write_v2xsim(data, "v2.0-mini", [handmade_scene(1, "train"), handmade_scene(2, "test", seed=1)])
    table = data / "v2.0-mini" / "sample_data.json"
    rows = json.loads(table.read_text())
    elsewhere = tmp_path / "elsewhere.bin"
    elsewhere.write_bytes((data / rows[0]["filename"]).read_bytes())
    rows[0]["filename"] = str(elsewhere)
    table.write_text(json.dumps(rows))
    one_line_error(cli(tmp_path / "c", "preprocess", "--dataroot", str(data)), "sample_data.json",
                   "filename", "not a relative path below")
