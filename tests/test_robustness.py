"""Reliability and security, one case per failure mode: a cache never runs code, stands on its own when copied or
moved, one writer per artifact, names that stay inside the cache, one line for every bad input, exact resume.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls; the concurrency and
kill tests run `schedcp` as real subprocesses.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pickle
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from schedcp_cli.cli import app

REPO = Path(__file__).resolve().parents[1]
DS = "synthetic-tiny"
runner = CliRunner()
# a lock held by another process until the test lets it go (a line on its stdin), never for a guessed time
HOLD_LOCK = ("import sys\nfrom schedcp_cli.locks import artifact_lock\n"
             "with artifact_lock(sys.argv[1], sys.argv[2], 'x', create=True):\n"
             "    print('held', flush=True)\n    sys.stdin.readline()\n")


# --------------------------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------------------------
def cli(root: Path, *args: str):
    return runner.invoke(app, [*args, "--cache", str(root)])


def one_line_error(r, *needles: str, code: int = 2) -> str:
    """Exit code ``code``, no traceback, exactly one `error:` line holding every needle; returns the line."""
    assert r.exit_code == code, (r.exit_code, r.output)
    assert "Traceback" not in r.output, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    lines = [ln for ln in r.output.splitlines() if "error:" in ln]
    assert len(lines) == 1, r.output
    text = " ".join(r.output.split())
    for n in needles:
        assert n in text, (n, r.output)
    return lines[0]


def ok(r):
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    return r


def env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONHASHSEED="0", COLUMNS="200")


SCHEDCP = [sys.executable, "-c", "from schedcp_cli.cli import main; main()"]

TRAIN_TOML = """[train]
parallel_episodes = 10
checkpoint_every = 20
val_every = 50
val_frames = 2

[ddqn]
memory_size = 4000
warmup_transitions = 200
batch_size = 16
eps_decay_episodes = 300
"""


@pytest.fixture(scope="module")
def base(tiny_pipeline_pristine, tmp_path_factory):
    """The tiny pipeline plus one trained agent ``a`` (seed 0), in a cache of this module's own (built from the
    pipeline as it was made, whatever other modules did with their copies); tests break copies of it (``cache``)."""
    from _helpers import copy_pipeline

    root = copy_pipeline(tiny_pipeline_pristine, tmp_path_factory.mktemp("robust") / "cache")
    ok(cli(root, "train", "--episodes", "100", "--name", "a", "--dataset", DS))
    ok(cli(root, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    ok(cli(root, "case-study", "--methods", "a,round_robin", "--dataset", DS))  # the occlusion scene's caches
    return root


@pytest.fixture()
def cache(base, tmp_path):
    """A private copy of ``base`` to break."""
    root = tmp_path / "cache"
    shutil.copytree(base, root)
    return root


@contextlib.contextmanager
def lock_held_elsewhere(ddir: Path, artifact: str):
    """Another process holding the lock of ``artifact`` until the block ends; yields the process."""
    p = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(ddir), artifact], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, cwd=REPO, env=env())
    try:
        assert p.stdout.readline().strip() == b"held"  # blocks until it holds the lock (or ends: b"")
        yield p
    finally:
        p.kill()
        p.wait()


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


def chunk_offset(path: Path, name: str) -> int:
    with h5py.File(path, "r") as f:
        return int(f[name].id.get_chunk_info(0).byte_offset)


def flip_bytes(path: Path, offset: int, n: int = 16) -> None:
    with open(path, "r+b") as f:
        f.seek(offset + 8)
        old = f.read(n)
        f.seek(offset + 8)
        f.write(bytes((b ^ 0x5A) for b in old))


def features_file(root: Path) -> Path:
    return next((root / DS).glob("features-*.h5"))


def artifacts(root: Path) -> dict[str, tuple[int, int]]:
    """Size and modification time of every artifact under ``root`` (lock files and temporaries aside): what a
    command that failed must leave as it was."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))
            if p.is_file() and not any(x.startswith(".") for x in p.relative_to(root).parts)}


# --------------------------------------------------------------------------------------------------------------------
# A crafted cache file runs code
# --------------------------------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------------------------------
# A cache is not self-contained
# --------------------------------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------------------------------
# Two runs of one name mix
# --------------------------------------------------------------------------------------------------------------------
def test_two_concurrent_trainings_of_one_agent_exactly_one_proceeds(cache, tmp_path):
    """Two `train` of one agent started together race for its lock: the one that takes it stops before its first
    block of episodes until the other has ended, so the other always finds the lock held (not, by chance, already
    released); it fails at once naming the winner's pid, and the winner, let go, writes the agent alone."""
    from _helpers import PausedRun

    cfgf = cache / "train.toml"
    cfgf.write_text(TRAIN_TOML)
    args = ["train", "--episodes", "300", "--config", str(cfgf), "--name", "twin", "--dataset", DS,
            "--cache", str(cache)]
    runs = [PausedRun(args, "schedcp_cli.rl.ddqn:roll_out_block", 1, workdir=tmp_path / "logs", tag=f"twin{k}")
            for k in range(2)]
    try:
        paused = [run.wait_paused() for run in runs]  # the winner stops there; the loser ends first
        assert sorted(paused) == [False, True], paused
        winner, loser = runs[paused.index(True)], runs[paused.index(False)]
        code, _, err = loser.finish()
        assert code == 2, (code, err)
        assert "another schedcp run" in err and f"pid {winner.pid}" in err and "--wait" in err, err
        assert "Traceback" not in err and len([ln for ln in err.splitlines() if "error:" in ln]) == 1
        winner.release()
        code, _, err = winner.finish()
        assert code == 0, err
    finally:
        for run in runs:
            run.kill()
    d = cache / DS / "agents" / "twin" / "seed_0"  # one run's files only: checkpoint, config and curve agree
    ck = torch.load(d / "checkpoint.pt", weights_only=True)
    assert ck["state"]["episode"] == 300
    assert json.loads((d / "config.json").read_text())["episode"] == 300
    assert json.loads((d / "curve.json").read_text())["episodes"] == ck["state"]["curve_episodes"]


@pytest.mark.parametrize("artifact, args", [
    ("agent-a-seed_0", ["train", "--episodes", "100", "--name", "a", "--dataset", DS]),
    ("pretrain", ["pretrain", "--preset", "tiny"]),
    ("preprocess", ["preprocess", "--preset", "tiny"]),
    ("eval", ["eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS]),
    ("eval_50ms", ["eval", "--bandwidth", "300kHz", "--interval", "50ms", "--methods", "max_rate", "--dataset", DS]),
    ("case_study", ["case-study", "--frame", "0", "--methods", "max_rate", "--dataset", DS]),
    ("observations", ["observations", "--dataset", DS]),
    ("report", ["report", "--dataset", DS]),
])
def test_a_second_run_of_a_target_fails_at_once_naming_the_other(cache, artifact, args):
    before = {p: p.stat().st_mtime_ns for p in (cache / DS).rglob("*") if p.is_file() and ".locks" not in p.parts}
    with lock_held_elsewhere(cache / DS, artifact) as holder:
        t0 = time.perf_counter()
        r = cli(cache, *args)
        one_line_error(r, "another schedcp run", f"pid {holder.pid}", "--wait")
        assert time.perf_counter() - t0 < 30
    after = {p: p.stat().st_mtime_ns for p in before if p.exists()}
    assert after == before  # nothing was touched


def test_wait_waits_for_the_other_run(cache):
    """`eval --wait` while another run holds the evaluation's lock: it says it waits, writes nothing meanwhile, and
    completes once the other run lets go (which the test does only after seeing the waiting line)."""
    from _helpers import wait_for_line

    out = cache / DS / "results" / "eval.json"
    before = out.read_bytes()
    with lock_held_elsewhere(cache / DS, "eval") as holder:
        p = subprocess.Popen([*SCHEDCP, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS,
                              "--wait", "--cache", str(cache)], cwd=REPO, env=env(), stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
        try:
            lines = wait_for_line(p, "waiting for the schedcp run", timeout=120)
            assert f"pid {holder.pid}" in lines[-1], lines
            assert p.poll() is None and out.read_bytes() == before  # it waits: nothing written yet
            holder.stdin.write(b"\n")  # the other run ends
            holder.stdin.flush()
            assert p.wait(timeout=300) == 0, "".join(lines)
            assert holder.wait(timeout=60) == 0  # the other run ended on its own
        finally:
            p.kill()
    assert out.read_bytes() != before and "max_rate" in json.loads(out.read_text())["methods"]


# --------------------------------------------------------------------------------------------------------------------
# --name and --dataset escape the cache
# --------------------------------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------------------------------
# About 20 tracebacks where one line is promised
# --------------------------------------------------------------------------------------------------------------------
FRAME_COMMANDS = [
    ["train", "--episodes", "10", "--dataset", DS],
    ["eval", "--bandwidth", "300kHz", "--dataset", DS],
    ["pretrain", "--preset", "tiny", "--resume"],
    ["case-study", "--frame", "0", "--dataset", DS],
    ["case-study", "--dataset", DS],
    ["observations", "--dataset", DS],
]


def _set_attr(path: Path, name: str, value) -> None:
    with h5py.File(path, "a") as f:
        if value is None:
            del f.attrs[name]
        else:
            f.attrs[name] = value


@pytest.mark.parametrize("attr, value", [("agent_names", None), ("agent_names", "["), ("bev_range_m", "wide"),
                                         ("schema_version", "one"), ("config", None), ("z_range_m", "[1]"),
                                         ("bev_range_m", 64.0), ("agent_names", '["id_1", "id_0", "id_2"]')])
def test_frames_h5_with_a_missing_or_malformed_attribute(cache, attr, value):
    frames = cache / DS / "frames.h5"
    _set_attr(frames, attr, value)
    for args in FRAME_COMMANDS:
        one_line_error(cli(cache, *args), "frames.h5")
    r = ok(cli(cache, "info"))  # info lists the problem instead of failing
    assert "frames.h5" in r.output and ("attribute" in r.output or "schema" in r.output)
    if attr == "agent_names":
        ok(cli(cache, "report", "--dataset", DS))  # the report reads the results only
    ok(cli(cache, "preprocess", "--preset", "tiny"))  # preprocess rebuilds it (the input did not change)
    ok(cli(cache, "train", "--episodes", "10", "--name", "after", "--dataset", DS))


@pytest.mark.parametrize("dataset, commands", [
    ("agents/pose", (["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS],
                     ["case-study", "--frame", "0", "--dataset", DS])),
    ("points/data", (["pretrain", "--preset", "tiny", "--seed", "9"],)),
])
def test_corruption_inside_frames_h5_is_detected(cache, dataset, commands):
    """frames.h5 carries fletcher32 checksums: a flipped chunk is a one-line error, not wrong numbers, and the
    cache is left as it was."""
    frames = cache / DS / "frames.h5"
    with h5py.File(frames, "r") as f:
        offsets = [f[dataset].id.get_chunk_info(i).byte_offset for i in range(f[dataset].id.get_num_chunks())]
    for off in offsets:
        flip_bytes(frames, int(off))
    before = artifacts(cache)
    for args in commands:
        one_line_error(cli(cache, *args), "frames.h5", "corrupt")
    assert artifacts(cache) == before


def flip_one_bit_in_a_tensor(path: Path) -> str:
    """Flip one bit in the middle of the largest member of a torch archive (a tensor's bytes); returns its name."""
    import struct
    import zipfile

    with zipfile.ZipFile(path) as zf:
        info = max(zf.infolist(), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    off = info.header_offset
    name_len, extra_len = struct.unpack("<HH", data[off + 26:off + 30])
    data[off + 30 + name_len + extra_len + info.file_size // 2] ^= 0x10
    path.write_bytes(bytes(data))
    return info.filename


@pytest.mark.parametrize("artifact, commands", [
    ("agents/a/seed_0/checkpoint.pt", (["eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS],
                                       ["case-study", "--methods", "a", "--dataset", DS])),
    ("agents/a/seed_0/resume.pt", (["train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS],)),
    ("detector/detector.pt", (["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS],
                              ["case-study", "--methods", "round_robin", "--dataset", DS])),
])
def test_one_flipped_bit_in_a_checkpoint_is_refused(cache, artifact, commands):
    """torch checks no CRC: a changed bit in a .pt loaded as other weights, silently. Every reader checks the
    archive's CRC-32s first: a one-line error naming the file, and nothing written."""
    path = cache / DS / artifact
    member = flip_one_bit_in_a_tensor(path)
    before = artifacts(cache)
    for args in commands:
        r = cli(cache, *args)
        if artifact.startswith("detector") and args[0] == "eval":  # eval already checks the features' detector hash
            one_line_error(r, path.name, "rebuild the features")
        else:
            one_line_error(r, path.name, "CRC-32", member.rsplit("/", 1)[-1])
    assert artifacts(cache) == before


@pytest.mark.parametrize("attr, value", [("num_collaborators", 1), ("detector_config", '{"fusion": "max"}')])
def test_a_changed_attribute_of_the_features_cache_is_refused(cache, attr, value):
    """A valid-looking value (the frames' bev_range_m 32 -> 64 read as current before): the attributes' SHA-256,
    written with them, no longer matches; every reader refuses in one line, nothing written."""
    _set_attr(features_file(cache), attr, value)
    before = artifacts(cache)
    for args in (["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS]):
        one_line_error(cli(cache, *args), features_file(cache).name, "attributes were changed")
    assert artifacts(cache) == before


@pytest.mark.parametrize("dataset", ["tables/tau_e", "features/tau0", "selection/order", "gt/boxes"])
def test_random_bytes_inside_features_h5(cache, dataset):
    f = features_file(cache)
    with h5py.File(f, "r") as h5:
        offsets = [h5[dataset].id.get_chunk_info(i).byte_offset for i in range(h5[dataset].id.get_num_chunks())]
    for off in offsets:  # every row's chunk
        flip_bytes(f, int(off))
    commands = [["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS]]
    if dataset == "tables/tau_e":
        commands += [["case-study", "--frame", "0", "--dataset", DS], ["observations", "--dataset", DS]]
    for args in commands:
        r = cli(cache, *args)
        if dataset == "gt/boxes" and args[0] == "train":
            ok(r)  # training does not read the ground truth
        else:
            one_line_error(r, f.name, "corrupt")


def test_random_bytes_anywhere_in_features_h5_never_give_a_traceback(cache):
    f = features_file(cache)
    data = bytearray(f.read_bytes())
    rng = np.random.default_rng(0)
    for off in rng.integers(512, len(data) - 64, size=24):
        data[off:off + 32] = rng.integers(0, 256, 32, dtype=np.uint8).tobytes()
    f.write_bytes(bytes(data))
    for args in (["train", "--episodes", "10", "--dataset", DS], ["eval", "--bandwidth", "300kHz", "--dataset", DS]):
        r = cli(cache, *args)
        if r.exit_code != 0:
            one_line_error(r, f.name)


def _dataroot(tmp_path: Path, ego_only: bool = False) -> Path:
    sys.path.insert(0, str(Path(__file__).parent))
    from handmade import handmade_scene

    from schedcp_cli.world.v2xsim_writer import write_v2xsim

    scenes = [handmade_scene(1, "train"), handmade_scene(2, "test", seed=1)]
    if ego_only:
        for sc in scenes:
            sc.agents = [a for a in sc.agents if a.name == "id_1"]
            for kf in sc.keyframes:
                kf.agents = {"id_1": kf.agents["id_1"]}
    root = tmp_path / "v2xsim"
    write_v2xsim(root, "v2.0-mini", scenes)
    return root


def _edit_table(root: Path, table: str, fn) -> None:
    p = root / "v2.0-mini" / f"{table}.json"
    recs = json.loads(p.read_text())
    fn(recs)
    p.write_text(json.dumps(recs))


@pytest.mark.parametrize("table, edit, needle", [
    ("sample_data", lambda r: r[0].pop("filename"), "has no 'filename'"),
    ("sample_data", lambda r: r[0].update(filename=7), "'filename' = 7"),
    ("sample_data", lambda r: r[0].pop("ego_pose_token"), "has no 'ego_pose_token'"),
    ("ego_pose", lambda r: r[0].update(translation="abc"), "'translation' = abc"),
    ("ego_pose", lambda r: r[0].update(rotation=[1, 0, 0]), "list of 4 finite numbers"),
    ("calibrated_sensor", lambda r: r[0].update(sensor_token=None), "'sensor_token' = None"),
    ("sample", lambda r: r[0].update(timestamp="soon"), "'timestamp' = soon"),
    ("scene", lambda r: r[0].update(name=5), "'name' = 5"),
    ("sample_annotation", lambda r: [x.update(size=[1, 2]) for x in r], "list of 3 finite numbers"),
    ("sample_annotation", lambda r: [x.pop("instance_token") for x in r], "has no 'instance_token'"),
    ("instance", lambda r: [x.pop("category_token") for x in r], "has no 'category_token'"),
    ("sample_data", lambda r: r[0].update(token=["x"]), "'token' = ['x']"),
    ("sample", lambda r: r[0].update(token=3), "'token' of type int"),
])
def test_table_records_with_missing_keys_or_wrong_types(tmp_path, table, edit, needle):
    root = _dataroot(tmp_path)
    _edit_table(root, table, edit)
    r = cli(tmp_path / "c", "preprocess", "--dataroot", str(root))
    one_line_error(r, f"{table}.json", needle)


@pytest.mark.parametrize("toml, cmd, needles", [
    ('[train]\nepisodes = "many"\n', "train", ["[train].episodes", "expected int"]),
    ('[ddqn]\nlr = "fast"\n', "train", ["[ddqn].lr", "expected float"]),
    ('[ddqn]\nhidden = [10, 20]\n', "train", ["[ddqn].hidden", "3 values"]),
    ("[ddqn]\nlr = -0.001\n", "train", ["ddqn.lr", "must be > 0"]),
    ("[ddqn]\nlr = nan\n", "train", ["ddqn.lr", "finite"]),
    ("[train]\nparallel_episodes = 0\n", "train", ["train.parallel_episodes", ">= 1"]),
    ("[ddqn]\nbatch_size = 0\n", "train", ["ddqn.batch_size", ">= 1"]),
    ("[ddqn]\ngamma = 1.5\n", "train", ["ddqn.gamma", "<= 1"]),
    ("[trian]\nepisodes = 10\n", "train", ["unknown table [trian]", "[train]"]),
    ('[preprocess]\nmax_collaborators = "4"\n', "preprocess", ["max_collaborators", "expected int"]),
    ("[preprocess]\n[preprocessing]\n", "preprocess", ["unknown table [preprocessing]"]),
    ("[tune]\nepisodes = 1000\n[tune.spaces]\n", "tune", ["unknown key 'spaces'"]),
    ("[tunes]\n", "tune", ["unknown table [tunes]"]),
    ('[tune]\nnum_samples = "8"\n', "tune", ["num_samples", "expected int"]),
    ('[sweep]\n[sweep.grid]\n"train.seed" = [0]\n[reward]\nlambda_u = nan\n', "sweep", ["reward.lambda_u", "finite"]),
    ('[sweep]\n[sweep.grid]\n"train.seed" = [0]\n[reward]\nlambda_det = -1\n', "sweep",
     ["reward.lambda_det", ">= 0"]),
    ('[sweep]\n[sweep.grid]\n"ddqn.lr" = [0.001, "x"]\n', "sweep", ["ddqn.lr", "expected float"]),
    ('[sweep]\ndataset = "../x"\n[sweep.grid]\n"train.seed" = [0]\n', "sweep", ["dataset", "not a valid name"]),
    ('[sweep]\nname = "../../x"\n[sweep.grid]\n"train.seed" = [0]\n', "sweep",
     ["[sweep]: name '../../x'", "letters, digits"]),
    ('[sweep]\n[sweep.grid]\n"train.seed" = [0]\n[eval]\ninterval_ms = 99999000\n', "sweep", ["at most 2000 ms"]),
])
def test_toml_values_of_the_wrong_type_or_range(cache, tmp_path, toml, cmd, needles):
    p = tmp_path / "c.toml"
    p.write_text(toml)
    args = {"train": ["train", "--episodes", "10", "--dataset", DS], "preprocess": ["preprocess", "--preset", "tiny"],
            "tune": ["tune", "--dataset", DS], "sweep": ["sweep", "--sequential", "--dataset", DS]}[cmd]
    before = artifacts(cache)
    r = cli(cache, *args, "--config", str(p))
    one_line_error(r, *needles)
    if "lr" not in toml:
        assert "--lr" not in r.output, r.output  # the hint names what is wrong, not the learning rate
    assert artifacts(cache) == before


def test_a_toml_file_that_is_not_utf8(cache, tmp_path):
    p = tmp_path / "c.toml"
    p.write_bytes(b"[train]\nepisodes = 10 # \xff\xfe caf\xe9\n")
    one_line_error(cli(cache, "train", "--dataset", DS, "--config", str(p)), "c.toml", "not UTF-8")
    one_line_error(cli(cache, "preprocess", "--config", str(p)), "c.toml", "not UTF-8")


@pytest.mark.parametrize("args, needles", [
    (["pretrain", "--preset", "tiny", "--lr", "nan"], ["--lr", "finite"]),
    (["pretrain", "--preset", "tiny", "--lr", "-1"], ["--lr", "> 0"]),
    (["train", "--seeds", "0", "--dataset", DS], ["--seeds", ">= 1"]),
    (["train", "--episodes", "0", "--dataset", DS], ["--episodes", ">= 1"]),
    (["train", "--lambda-u", "nan", "--dataset", DS], ["--lambda-u", "finite"]),
    (["train", "--lambda-u", "-0.3", "--dataset", DS], ["--lambda-u", ">= 0"]),
    (["train", "--reward", "label", "--lambda-det", "inf", "--dataset", DS], ["--lambda-det", "finite"]),
    (["train", "--reward", "label", "--lambda-det", "-8", "--dataset", DS], ["--lambda-det", ">= 0"]),
    (["eval", "--methods", ":X", "--dataset", DS], ["--methods :X", "module:Class"]),
    (["eval", "--methods", ".x:X", "--dataset", DS], ["--methods .x:X", "no leading dot"]),
    (["eval", "--methods", "json:loads", "--dataset", DS], ["json:loads", "not a class"]),
    (["eval", "--methods", "os.path:sep", "--dataset", DS], ["not a class"]),
    (["eval", "--methods", "nosuchmodule_xyz:X", "--dataset", DS], ["cannot import"]),
    (["eval", "--methods", ",", "--dataset", DS], ["no method given"]),
    (["eval", "--bandwidth", "1-100000000000000kHz", "--dataset", DS], ["--bandwidth", "at most 200"]),
    (["eval", "--bandwidth", "1,2,3", "--step", "0", "--dataset", DS], ["outside the channel model's range"]),
    (["eval", "--interval", "99999s", "--dataset", DS], ["--interval", "at most 2000 ms"]),
    (["eval", "--interval", "fast", "--dataset", DS], ["--interval 'fast'", "expected a duration"]),
    (["eval", "--interval", "50 milliseconds", "--dataset", DS], ["--interval '50 milliseconds'"]),
    (["case-study", "--interval", "1.2.3ms", "--dataset", DS], ["--interval '1.2.3ms'"]),
    (["eval", "--frames", "-1", "--dataset", DS], ["--frames", ">= 1"]),
    (["eval", "--frames", "0", "--dataset", DS], ["--frames", ">= 1"]),
    (["eval", "--seeds", "0", "--dataset", DS], ["--seeds", ">= 1"]),
    (["eval", "--bits-per-cell", "nan", "--dataset", DS], ["bits_per_cell", "finite"]),
    (["observations", "--xi", "nan", "--dataset", DS], ["--xi", "finite"]),
])
def test_bad_options_get_one_line(cache, args, needles):
    before = artifacts(cache)
    one_line_error(cli(cache, *args), *needles)
    assert artifacts(cache) == before


def test_eval_frames_caps_the_test_frames(cache):
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--frames", "2", "--dataset", DS))
    assert json.loads((cache / DS / "results" / "eval.json").read_text())["frames"] == 2


def test_a_dataset_whose_only_lidar_is_the_egos(tmp_path):
    root = _dataroot(tmp_path, ego_only=True)
    c = tmp_path / "c"
    ok(cli(c, "preprocess", "--dataroot", str(root), "--dataset", "egoonly"))
    ok(cli(c, "pretrain", "--preset", "tiny", "--dataset", "egoonly"))
    for args in (["train", "--episodes", "10", "--dataset", "egoonly"],
                 ["eval", "--bandwidth", "300kHz", "--dataset", "egoonly"],
                 ["case-study", "--frame", "0", "--dataset", "egoonly"]):
        one_line_error(cli(c, *args), "no collaborators", "ego")


def _enospc(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("stage", ["preprocess", "train", "eval", "case_study", "h5py", "features"])
def test_disk_full_is_one_line_and_loses_nothing(cache, monkeypatch, stage):
    """A full disk while a stage writes: one line, the previous artifact intact, no temporary left; once there is
    space again, the same command completes (eval, pretrain)."""
    ddir = cache / DS
    if stage == "features":  # HDF5 does not survive a full disk: the writer stops while there is room to close
        import schedcp_cli.io as io_mod

        usage = shutil.disk_usage(cache)
        monkeypatch.setattr(io_mod.shutil, "disk_usage", lambda p: usage._replace(free=4 << 20))
        args, keep = ["pretrain", "--preset", "tiny", "--seed", "4", "--epochs", "1", "--max-steps", "2"], \
            features_file(cache)
    elif stage == "preprocess":
        from schedcp_cli.data import frames as frames_mod

        monkeypatch.setattr(frames_mod.FramesWriter, "add_frame", _enospc)
        args, keep = ["preprocess", "--preset", "tiny", "--force"], ddir / "frames.h5"
    elif stage == "h5py":  # the HDF5 library's own message of a full disk (no errno)
        from schedcp_cli.data import frames as frames_mod

        def h5_full(*a, **k):
            raise OSError("Can't write data (file write failed: time = x, errno = 28, error message = "
                          "'No space left on device')")

        monkeypatch.setattr(frames_mod.FramesWriter, "add_frame", h5_full)
        args, keep = ["preprocess", "--preset", "tiny", "--force"], ddir / "frames.h5"
    elif stage == "train":
        monkeypatch.setattr(torch, "save", _enospc)
        args, keep = ["train", "--episodes", "200", "--name", "a", "--dataset", DS], \
            ddir / "agents" / "a" / "seed_0" / "checkpoint.pt"
    else:  # eval, case study: their results (JSON) meet a full disk
        if stage == "eval":
            ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS))
        import schedcp_cli.io as io_mod

        real = io_mod.atomic_path

        @contextlib.contextmanager
        def full(path):
            with real(path) as tmp:
                yield tmp
                if str(path).endswith(".json"):
                    raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(io_mod, "atomic_path", full)
        if stage == "eval":
            args, keep = ["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS], \
                ddir / "results" / "eval.json"
        else:
            args, keep = ["case-study", "--methods", "round_robin", "--dataset", DS], \
                ddir / "results" / "case_study.json"
    before = keep.read_bytes()
    detector = (ddir / "detector" / "detector.pt").read_bytes()
    r = cli(cache, *args)
    one_line_error(r, "no space left on device")
    assert keep.read_bytes() == before  # the previous artifact is intact
    # and the working detector with it (pretrain replaced detector.pt before its features failed)
    assert (ddir / "detector" / "detector.pt").read_bytes() == detector
    assert not (ddir / "detector" / ".detector.next.pt").exists()
    assert not list(ddir.rglob(".*.tmp"))  # and no temporary is left
    if stage in ("eval", "features"):  # space again: the same command completes
        monkeypatch.undo()
        ok(cli(cache, *args))
        assert not list(ddir.rglob(".*.tmp"))
        if stage == "eval":
            assert keep.read_bytes() != before
        else:  # the new detector's features in place of the earlier ones
            assert features_file(cache).name != keep.name and not keep.exists()


def test_an_agent_trained_on_other_features_is_refused(cache):
    from schedcp_cli.rl.agents import agent_status
    from schedcp_cli.rl.train_config import TrainStageConfig

    d = cache / DS / "agents" / "a" / "seed_0"
    for name in ("checkpoint.pt", "resume.pt"):
        p = torch.load(d / name, weights_only=True)
        p["features_file"] = "features-000000000000.h5"  # as if `schedcp pretrain` had run since
        torch.save(p, d / name)
    r = cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS)
    one_line_error(r, "trained on the features cache features-000000000000.h5", features_file(cache).name,
                   "retrain")
    tcfg = TrainStageConfig(dataset=DS, name="a")
    tcfg.train.episodes = 100
    assert agent_status(tcfg, cache) == "stale"  # the demo and sweeps retrain it
    r = cli(cache, "train", "--episodes", "200", "--name", "a", "--resume", "--dataset", DS)
    one_line_error(r, "trained on the features cache")


def test_nan_never_reaches_a_json_file(tmp_path):
    from schedcp_cli.io import write_json

    p = write_json(tmp_path / "x.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32("nan")})
    assert json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(c)) == {"a": None, "b": [1.0, None],
                                                                                 "c": None}


# --------------------------------------------------------------------------------------------------------------------
# A killed training cannot resume
# --------------------------------------------------------------------------------------------------------------------
def _online(d: Path) -> dict[str, torch.Tensor]:
    return torch.load(d / "checkpoint.pt", weights_only=True)["agent"]


def _episode(d: Path) -> int:
    try:
        return int(json.loads((d / "config.json").read_text())["episode"])
    except (OSError, ValueError, KeyError):
        return 0


def _saved_episode(path: Path) -> int:
    return int(torch.load(path, weights_only=True)["state"]["episode"])


def test_killed_training_resumes_bit_identical(cache, tmp_path):
    """Kill `schedcp train` four times, each at a call it was stopped at (not after a guessed delay), and resume:
    SIGKILL while its first checkpoint file is written (nothing to resume: --resume says so in one line, a fresh
    run starts over); SIGKILL while it writes its w-th checkpoint file, w from a seeded generator (the file written
    first, resume.pt, never older than checkpoint.pt); SIGTERM and SIGINT before a block of episodes drawn the same
    way (it stops at the end of that block with a checkpoint, exit 143 / 130). The final weights, optimiser state
    and curve equal an uninterrupted run's bit for bit."""
    from _helpers import PausedRun

    episodes, block, every = 400, 10, 20  # TRAIN_TOML: 10 parallel episodes, a checkpoint every 20
    cfgf = cache / "train.toml"
    cfgf.write_text(TRAIN_TOML)
    common = ["train", "--episodes", str(episodes), "--config", str(cfgf), "--dataset", DS]
    whole = subprocess.Popen(SCHEDCP + common + ["--name", "whole", "--cache", str(cache)], cwd=REPO, env=env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # the uninterrupted run, alongside
    d = cache / DS / "agents" / "killed" / "seed_0"
    rng = random.Random(14)
    writes = "schedcp_cli.rl.agents:atomic_path"  # at every checkpoint: resume.pt, then checkpoint.pt

    def run_until(tag: str, resume: bool, target: str, nth: int, mode: str) -> PausedRun:
        run = PausedRun([*common, "--name", "killed", "--cache", str(cache), *(["--resume"] if resume else [])],
                        target, nth, mode, workdir=tmp_path / "logs", tag=tag)
        assert run.wait_paused(), (tag, run.finish())
        return run

    def temporaries() -> list[str]:
        return sorted(".".join(p.name.split(".")[1:3]) for p in d.glob(".*.tmp"))

    run = None
    try:
        # 1. SIGKILL while resume.pt of the first checkpoint is written (its temporary full, not yet renamed)
        run = run_until("first-write", False, writes, 1, "inside")
        assert temporaries() == ["resume.pt"]
        run.send_signal(signal.SIGKILL)
        assert run.finish()[0] == -signal.SIGKILL
        assert not any((d / f).exists() for f in ("resume.pt", "checkpoint.pt", "config.json", "curve.json"))
        one_line_error(cli(cache, *common, "--name", "killed", "--resume"), "no checkpoint to resume",
                       "without --resume")

        # 2. SIGKILL while the w-th checkpoint file is written: checkpoint (w + 1) // 2, resume.pt when w is odd
        w = rng.randint(3, 30)
        run = run_until("write", False, writes, w, "inside")
        assert temporaries() == ["resume.pt" if w % 2 else "checkpoint.pt"]
        run.send_signal(signal.SIGKILL)
        assert run.finish()[0] == -signal.SIGKILL
        assert _saved_episode(d / "resume.pt") == every * (w // 2)
        assert _saved_episode(d / "checkpoint.pt") == _episode(d) == every * ((w - 1) // 2)
        at = [_saved_episode(d / "resume.pt")]

        # 3., 4. SIGTERM / SIGINT before the b-th block of episodes of a resumed run
        for sig, code in ((signal.SIGTERM, 143), (signal.SIGINT, 130)):
            left = (episodes - at[-1]) // block
            b = rng.randint(1, left // 2 if sig == signal.SIGTERM else left - 1)
            run = run_until(sig.name, True, "schedcp_cli.rl.ddqn:roll_out_block", b, "before")
            run.send_signal(sig)
            run.release()
            rc, _, err = run.finish()
            stop = at[-1] + block * b
            assert rc == code, (rc, err)
            assert f"training stopped by {sig.name} at episode {stop} of {episodes}" in " ".join(err.split()), err
            assert "a checkpoint was written" in err and "--resume" in err and "Traceback" not in err, err
            assert _saved_episode(d / "resume.pt") == _saved_episode(d / "checkpoint.pt") == _episode(d) == stop
            assert temporaries() == []
            at.append(stop)
    finally:
        if run is not None:
            run.kill()
    print(f"stopped at episodes {at}")
    ok(cli(cache, *common, "--name", "killed", "--resume"))
    _, err = whole.communicate(timeout=600)
    assert whole.returncode == 0, err.decode()
    assert temporaries() == []
    a, b = _online(cache / DS / "agents" / "whole" / "seed_0"), _online(d)
    for net in ("online", "target"):
        assert a[net].keys() == b[net].keys()
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), (net, k)
    sa, sb = a["opt"]["state"][0], b["opt"]["state"][0]
    assert all(torch.equal(sa[k], sb[k]) for k in sa) and a["updates"] == b["updates"]
    ca = json.loads((cache / DS / "agents" / "whole" / "seed_0" / "curve.json").read_text())
    cb = json.loads((d / "curve.json").read_text())
    assert ca["episodes"] == cb["episodes"] and ca["val_return"] == cb["val_return"]


def test_resume_in_process_equals_uninterrupted(cache, tmp_path):
    """--resume from any checkpoint (here: after 200 of 400 episodes) continues the very same run."""
    cfgf = tmp_path / "t.toml"
    cfgf.write_text(TRAIN_TOML)
    base = ["train", "--config", str(cfgf), "--dataset", DS]
    ok(cli(cache, *base, "--episodes", "400", "--name", "u"))
    ok(cli(cache, *base, "--episodes", "200", "--name", "r"))
    ok(cli(cache, *base, "--episodes", "400", "--name", "r", "--resume"))
    a, b = _online(cache / DS / "agents" / "u" / "seed_0"), _online(cache / DS / "agents" / "r" / "seed_0")
    assert all(torch.equal(a["online"][k], b["online"][k]) for k in a["online"])


# --------------------------------------------------------------------------------------------------------------------
# Small
# --------------------------------------------------------------------------------------------------------------------
def test_stale_temporaries_are_cleaned_live_ones_kept(cache):
    """What a killed run left (named as the toolkit names its temporaries, its writer gone) is removed by the next
    stage; a live run's is kept; and nothing the toolkit did not name, however old, nor anything inside ``raw/``
    (input data) is ever touched."""
    from schedcp_cli.io import _host

    res = cache / DS / "results"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = res / f".eval.json.{_host()}-{dead}.abc123de.tmp"
    stale.write_text("half")
    day_old = time.time() - 3 * 24 * 3600
    users = [res / ".my-notes.tmp", cache / DS / ".draft.old", cache / DS / f".x.{_host()}-{dead}.short.tmp"]
    for f in users:
        f.write_text("a user's file")
        os.utime(f, (day_old, day_old))
    in_raw = cache / DS / "raw" / f".scene.{_host()}-{dead}.abc123de.tmp"
    in_raw.parent.mkdir(exist_ok=True)
    in_raw.write_text("input data")
    os.utime(in_raw, (day_old, day_old))
    sleeper = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        live = res / f".eval.json.{_host()}-{sleeper.pid}.def456gh.tmp"
        live.write_text("being written")
        old_dir = cache / DS / f".raw.{_host()}-{dead}.xyz_1234.old"
        old_dir.mkdir()
        (old_dir / "inside").write_text("the old copy")
        ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS))
        assert not stale.exists() and not old_dir.exists()
        assert live.exists() and in_raw.exists() and all(f.exists() for f in users)
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_cache_path_that_looks_like_markup_is_printed_as_it_is(tmp_path):
    """Rich reads "[/]" in a printed f-string as a closing tag: a cache under a folder named so made preprocess end
    in a MarkupError traceback after its work was done. Paths are shown as text."""
    root = tmp_path / "C[/]x [bold]"
    r = ok(cli(root, "preprocess", "--preset", "tiny"))
    assert f"{root}/{DS}/frames.h5" in " ".join(r.output.split()).replace(" /", "/")


def test_a_terminal_that_cannot_show_a_character_gets_a_replacement_not_a_traceback(tmp_path):
    """PYTHONIOENCODING=ascii (or LANG=C): a cache path with "é" printed on stdout was a UnicodeEncodeError."""
    root = tmp_path / "café"
    ok(cli(root, "preprocess", "--preset", "tiny"))
    r = subprocess.run([*SCHEDCP, "info", "--cache", str(root)], capture_output=True, text=True,
                       env=dict(env(), PYTHONIOENCODING="ascii"), timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "caf\\xe9" in r.stdout and "frames.h5" in r.stdout


def test_raw_is_not_private(tmp_path):
    ok(cli(tmp_path, "preprocess", "--preset", "tiny"))
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / DS / "raw").stat().st_mode & 0o777 == 0o777 & ~mask


@pytest.mark.parametrize("cmd, table", [("train", "[train]"), ("train", "[ddqn]"), ("preprocess", "[preprocess]"),
                                        ("sweep", "[sweep]"), ("sweep", "[sweep.grid]"), ("sweep", "[eval]"),
                                        ("tune", "[tune]"), ("tune", "[tune.space]")])
def test_help_keeps_the_toml_table_names(cmd, table):
    r = runner.invoke(app, [cmd, "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and table in r.output.replace("│", " "), r.output


# --------------------------------------------------------------------------------------------------------------------
# Links out of the cache: nothing is written or embedded through a symbolic link below the dataset folder
# --------------------------------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------------------------------
# Silently wrong comparisons
# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, needle", [("max_rate", "the name of a built-in method"),
                                          ("oracle", "the name of a built-in method"),
                                          ("teacher", "the name of a built-in method"),
                                          ("a,b", "may not hold ',' or '='")])
def test_an_agent_cannot_take_a_name_that_eval_would_confuse(cache, name, needle):
    one_line_error(cli(cache, "train", "--episodes", "10", "--name", name, "--dataset", DS), "--name", needle)
    assert not (cache / DS / "agents" / name).exists()


def test_an_agent_folder_named_like_a_builtin_never_replaces_it(cache):
    args = ["eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS]
    ok(cli(cache, *args))
    clean = json.loads((cache / DS / "results" / "eval.json").read_text())["methods"]["max_rate"]
    shutil.copytree(cache / DS / "agents" / "a", cache / DS / "agents" / "max_rate")  # made by hand
    ok(cli(cache, *args))
    again = json.loads((cache / DS / "results" / "eval.json").read_text())["methods"]["max_rate"]
    assert again == clean


def test_an_agent_with_weights_that_are_not_finite_is_refused(cache):
    ckpt = cache / DS / "agents" / "a" / "seed_0" / "checkpoint.pt"
    payload = torch.load(ckpt, weights_only=True)
    best = payload.get("best_online") or payload["state"]["best_online"]
    first = next(iter(best))
    best[first] = torch.full_like(best[first], float("nan"))
    torch.save(payload, ckpt)
    one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS),
                   str(ckpt), "not finite")


@pytest.mark.parametrize("option, needle", [("proportional_fair.beta=nan", "must be a finite number"),
                                            ("proportional_fair.beta=-5", "must be > 0"),
                                            ("proportional_fair.beta=2", "must be <= 1"),
                                            ("proportional_fair.beta='x'", "expected a number"),
                                            ("random.seed=1.5", "expected an integer")])
def test_method_options_out_of_range_or_of_the_wrong_type(cache, option, needle):
    name = option.split(".")[0]
    one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", name, "--method-option", option,
                       "--dataset", DS), f"{name}.", needle)


PLUGIN = '''
import sys
import numpy as np


class Bad:
    name = "bad"

    def __init__(self, how="float"):
        self.how = how

    def reset(self, env):
        self.n = env.n
        if self.how == "reset-raises":
            raise RuntimeError("boom in reset")

    def act(self, obs, info):
        e = len(obs)
        if self.how == "float":
            return np.full(e, 0.9)
        if self.how == "raises":
            raise ValueError("boom in act")
        if self.how == "exit":
            sys.exit(0)
        if self.how == "text":
            return "zero"
        if self.how == "short":
            return np.zeros(e - 1, dtype=int) if e > 1 else np.zeros(2, dtype=int)
        if self.how == "range":
            return np.full(e, self.n)
        return np.zeros(e, dtype=int)
'''


@pytest.mark.parametrize("how, needle", [("float", "non-integer action 0.9"), ("raises", "ValueError: boom in act"),
                                         ("exit", "called sys.exit(0)"), ("text", "not integers"),
                                         ("short", "returned shape"), ("range", "outside [0,"),
                                         ("reset-raises", "RuntimeError: boom in reset")])
def test_a_failing_plugin_is_one_line_naming_it(cache, tmp_path, monkeypatch, how, needle):
    (tmp_path / "badplug.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("badplug", None)
    r = cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "round_robin,badplug:Bad", "--method-option",
            f"bad.how={how}", "--workers", "1", "--dataset", DS)
    one_line_error(r, "method 'bad'", needle)


# --------------------------------------------------------------------------------------------------------------------
# Settings refused before any work: the world, sizes without a bound, nesting, the preset a config applies to
# --------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("line, needle", [
    ("lidar = { beams = 0 }", "lidar.beams = 0: must be >= 1"),
    ("lidar = { max_range_m = nan }", "lidar.max_range_m = nan: must be a finite number"),
    ("lidar = { dropout = 1.5 }", "lidar.dropout = 1.5: must be <= 0.99"),
    ("lidar = { azimuth_step_deg = 0.0 }", "lidar.azimuth_step_deg = 0: must be >= 0.01"),
    ("lidar = { fov_up_deg = -30.0 }", "the low end must be below the high end"),
    ("train_scenes = -3", "train_scenes = -3: must be >= 0"),
    ("train_scenes = 0\nval_scenes = 0\ntest_scenes = 0\nselect_scenes = 0", "no scenes"),
    ("keyframe_hz = 0.0", "keyframe_hz = 0: must be > 0"),
    ("speed_kmh = [30.0, 10.0]", "speed_kmh = [30, 10]: the low end must be at most the high end"),
    ("speed_kmh = [0.0, inf]", "speed_kmh[1] = inf: must be a finite number"),
    ("num_cavs = 0\nrsu = false", "no collaborator"),
    ("seed = 100000000000000000000", "seed = 100000000000000000000: must be <= 4294967295"),
])
def test_world_settings_out_of_range_are_refused_before_anything_is_written(tmp_path, line, needle):
    cfg = tmp_path / "w.toml"
    cfg.write_text(f"[preprocess.world]\n{line}\n")
    root = tmp_path / "cache"
    one_line_error(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)), needle)
    assert not (root / DS / "frames.h5").exists() and not (root / DS / "raw").exists()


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


def test_reversed_z_range_is_refused(tmp_path):
    cfg = tmp_path / "z.toml"
    cfg.write_text("[preprocess]\nz_range_m = [4.0, -1.0]\n")
    one_line_error(cli(tmp_path / "cache", "preprocess", "--preset", "tiny", "--config", str(cfg)),
                   "z_range_m = [4, -1]: the low end must be below the high end")


def test_a_config_changes_only_what_it_names_on_the_chosen_preset(tmp_path):
    cfg = tmp_path / "seed.toml"
    cfg.write_text("[preprocess.world]\nseed = 3\n")
    root = tmp_path / "cache"
    ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    frames = json.loads((root / DS / "results" / "preprocess.json").read_text())["frames"]
    assert frames == {"train": 6, "val": 3, "test": 3, "select": 3}  # the tiny world (2 + 1 + 1 + 1 scenes of 3)


@pytest.mark.parametrize("text", ["[train]\nx = " + "[" * 3000 + "]" * 3000,
                                  "[train]\nx = " + "{a=" * 3000 + "1" + "}" * 3000,
                                  "[train]\nx = " + "[" * 40 + "]" * 40])
def test_toml_nested_too_deeply_is_one_line(cache, tmp_path, text):
    cfg = tmp_path / "deep.toml"
    cfg.write_text(text)
    one_line_error(cli(cache, "train", "--config", str(cfg), "--dataset", DS), str(cfg), "nested too deeply")


@pytest.mark.parametrize("args, needle", [
    (["train", "--episodes", "10", "--seed", "100000000000000000000000"], "--seed = 100000000000000000000000"),
    (["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--oracle-beam", "100000000"],
     "--oracle-beam = 100000000: must be <= 4096"),
    (["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--bits-per-cell", "1e-300"],
     "channel.bits_per_cell = 1e-300: must be >= 1"),
])
def test_sizes_without_an_upper_bound_are_refused(cache, args, needle):
    one_line_error(cli(cache, *args, "--dataset", DS), needle)


def test_an_enormous_q_network_is_refused_before_it_is_allocated(cache, tmp_path):
    cfg = tmp_path / "wide.toml"
    cfg.write_text("[ddqn]\nhidden = [100000000, 1, 1]\n")
    one_line_error(cli(cache, "train", "--config", str(cfg), "--episodes", "10", "--dataset", DS),
                   "ddqn.hidden[0] = 100000000: must be <= 65536")


def _file_size_limit(kib: int):
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, resource.RLIM_INFINITY))
    return limit


@pytest.mark.parametrize("stage, kib", [("preprocess", 200), ("pretrain", 150), ("pretrain", 1000)])
def test_a_file_size_limit_is_one_line_and_keeps_the_old_artifacts(cache, tmp_path, stage, kib):
    """``ulimit -f``: the write that meets it stops with one line, nothing half-written is left, and the previous
    frames cache (or features cache) is still there (150 KiB stops pretrain at its checkpoint, 1 MiB at its
    features)."""
    if stage == "preprocess":
        root = tmp_path / "fresh"
        args = ["preprocess", "--preset", "tiny"]
    else:
        root = cache
        args = ["pretrain", "--preset", "tiny", "--dataset", DS, "--seed", "5", "--epochs", "1", "--max-steps", "2"]
    before = sorted(p.name for p in (root / DS).glob("*.h5")) if root.exists() else []
    p = subprocess.run([*SCHEDCP, *args, "--cache", str(root)], cwd=REPO, env=env(), capture_output=True, text=True,
                       preexec_fn=_file_size_limit(kib), timeout=600)
    out = p.stdout + p.stderr
    assert p.returncode == 2, out
    assert "Traceback" not in out and "the file-size limit" in out and "(ulimit -f)" in out, out
    assert not list((root / DS).rglob("*.tmp")), list((root / DS).rglob("*.tmp"))
    assert sorted(p.name for p in (root / DS).glob("*.h5")) == before


@pytest.mark.parametrize("args", [["train", "--episodes", "10", "--name", "b"],
                                  ["case-study", "--frame", "0", "--methods", "round_robin"],
                                  ["eval", "--bandwidth", "300kHz", "--methods", "round_robin"],
                                  ["bench", "env", "--frames", "2", "--steps", "2", "--repeats", "1"]])
def test_every_reader_refuses_features_of_another_frames_cache(cache, args):
    ok(cli(cache, "preprocess", "--preset", "tiny", "--seed", "7", "--force"))  # a new world; the old features stay
    one_line_error(cli(cache, *args, "--dataset", DS), "features were built from another frames cache")


def test_an_evaluation_never_writes_results_of_caches_replaced_while_it_ran(cache, monkeypatch):
    import schedcp_cli.study.evaluate as ev

    out = cache / DS / "results" / "eval.json"
    before = out.read_bytes()
    real = ev.evaluate_seed_groups

    def evaluate_then_replace(*a, **kw):  # a `preprocess --force` lands while the evaluation computes
        result = real(*a, **kw)
        ok(cli(cache, "preprocess", "--preset", "tiny", "--seed", "7", "--force"))
        return result

    monkeypatch.setattr(ev, "evaluate_seed_groups", evaluate_then_replace)
    r = cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS)
    one_line_error(r, "frames.h5", "changed while the evaluation ran", "nothing was written")
    assert out.read_bytes() == before


@pytest.mark.parametrize("stage, module, target, args", [
    ("the case study", "schedcp_cli.study.case_study", "replay_case_study",
     ["case-study", "--methods", "round_robin"]),
    ("the observations", "schedcp_cli.study.observations", "observation_statistics", ["observations"]),
])
def test_case_study_and_observations_never_write_results_of_caches_replaced_while_they_ran(cache, monkeypatch, stage,
                                                                                          module, target, args):
    """As eval: a `pretrain` landing while the stage computes (here: its detector and features replaced) is a
    one-line error, and the earlier result stays."""
    import importlib

    mod = importlib.import_module(module)
    real = getattr(mod, target)
    res = cache / DS / "results"
    before = {p.name: p.read_bytes() for p in res.glob("*.json")}

    def compute_then_replace(*a, **kw):
        out = real(*a, **kw)
        ok(cli(cache, "pretrain", "--preset", "tiny", "--seed", "5"))
        return out

    monkeypatch.setattr(mod, target, compute_then_replace)
    r = cli(cache, *args, "--dataset", DS)
    one_line_error(r, f"changed while {stage} ran", "nothing was written")
    after = {p.name: p.read_bytes() for p in res.glob("*.json")}
    assert {k: v for k, v in after.items() if k != "pretrain.json"} == \
        {k: v for k, v in before.items() if k != "pretrain.json"}


def test_a_frames_cache_beside_an_older_summary_is_never_up_to_date(tmp_path):
    """preprocess killed between its two writes: the new frames.h5 is in place, preprocess.json is the earlier
    run's. The next run must rebuild (or at least not report the old summary as this cache's)."""
    root = tmp_path / "cache"
    ok(cli(root, "preprocess", "--preset", "tiny"))
    summary = root / DS / "results" / "preprocess.json"
    old = summary.read_bytes()
    cfg = tmp_path / "b.toml"
    cfg.write_text("[preprocess]\nmin_points_visible = 3\n")
    ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    summary.write_bytes(old)  # as if killed before the summary of the second run was written
    r = ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    assert "up to date, reused" not in r.output
    assert summary.read_bytes() != old
    r = ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    assert "up to date, reused" in r.output  # and a complete pair is reused


@pytest.mark.parametrize("name, text, needle", [
    ("eval.json", "[1, 2]", "not a schedcp record"),
    ("eval.json", '{"methods": 3, "bandwidths_khz": "x"}', "a record of an unexpected shape"),
    ("preprocess.json", '{"frames": 3}', "a record of an unexpected shape"),
    ("pretrain.json", '"a string"', "not a schedcp record"),
    ("case_study.json", '{"methods": [1]}', "a record of an unexpected shape"),
])
def test_report_over_records_of_the_wrong_shape_is_one_line(cache, name, text, needle):
    path = cache / DS / "results" / name
    path.write_text(text)
    one_line_error(cli(cache, "report", "--dataset", DS), str(path), needle)


def test_the_report_never_shows_the_ap_of_a_detector_that_is_gone(cache):
    """pretrain stopped after replacing the detector and before writing its record: the record's AP is another
    detector's, and the report says so instead of showing it."""
    rec = cache / DS / "results" / "pretrain.json"
    d = json.loads(rec.read_text())
    d["detector"]["sha256"] = "0" * 64
    rec.write_text(json.dumps(d))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/pretrain.json` describes another detector" in md
    assert "| reception | AP@0.5 | AP@0.7 |" not in md


def test_resume_is_one_rule_for_the_first_seed_and_the_others(cache, tmp_path):
    """Only seed 1 has a checkpoint: `--seeds 2 --resume` starts seed 0 from the start (it refused before, while a
    later seed with nothing was started), and resumes seed 1; a seed holding another config's checkpoint is refused,
    never overwritten; with nothing anywhere, --resume refuses in one line."""
    cfgf = tmp_path / "train.toml"
    cfgf.write_text(TRAIN_TOML)
    common = ["train", "--episodes", "60", "--config", str(cfgf), "--dataset", DS]
    ok(cli(cache, *common, "--name", "rule", "--seed", "1"))
    r = ok(cli(cache, *common, "--name", "rule", "--seeds", "2", "--resume"))
    assert "seed 0: nothing to resume, trained from the start" in r.output
    assert "seed 1: nothing to resume" not in r.output
    agents = cache / DS / "agents" / "rule"
    assert (agents / "seed_0" / "checkpoint.pt").is_file()
    one_line_error(cli(cache, *common, "--name", "nothing", "--seeds", "2", "--resume"), "no checkpoint to resume")
    ok(cli(cache, *common, "--name", "other", "--seed", "1", "--bandwidth", "400kHz"))
    ok(cli(cache, *common, "--name", "other", "--seed", "0"))
    before = (agents.parent / "other" / "seed_1" / "checkpoint.pt").read_bytes()
    one_line_error(cli(cache, *common, "--name", "other", "--seeds", "2", "--resume"), "another config")
    assert (agents.parent / "other" / "seed_1" / "checkpoint.pt").read_bytes() == before


def test_seeds_resume_in_one_command_after_a_run_that_stopped_between_them(cache, tmp_path):
    """`train --seeds 3` stopped after seed 0: `train --seeds 3 --resume` finishes seed 0's state as it is and trains
    the seeds it never reached from the start, each equal to a run of that seed alone."""
    cfgf = tmp_path / "train.toml"
    cfgf.write_text(TRAIN_TOML)
    common = ["train", "--episodes", "60", "--config", str(cfgf), "--dataset", DS]
    ok(cli(cache, *common, "--name", "multi"))  # seed 0 only: as if the 3-seed run stopped there
    r = ok(cli(cache, *common, "--name", "multi", "--seeds", "3", "--resume"))
    assert "seed 1: nothing to resume, trained from the start" in r.output
    ok(cli(cache, *common, "--name", "alone", "--seed", "2"))
    a, b = _online(cache / DS / "agents" / "multi" / "seed_2"), _online(cache / DS / "agents" / "alone" / "seed_2")
    assert all(torch.equal(a["online"][k], b["online"][k]) for k in a["online"])


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
    except OSError:  # it has ended since
        return ""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()


@pytest.mark.skipif(not Path("/proc").is_dir() or shutil.which("pgrep") is None, reason="needs /proc and pgrep")
def test_eval_workers_end_when_the_command_is_killed(cache, tmp_path):
    """`eval --workers 2` stopped right after it has handed its seeds to its two worker processes (not after a
    guessed delay, by which it might have finished), then SIGKILLed: the workers end too."""
    from _helpers import PausedRun

    run = PausedRun(["eval", "--seeds", "4", "--workers", "2", "--methods", "round_robin,greedy,oracle", "--dataset",
                     DS, "--cache", str(cache)], "concurrent.futures.process:ProcessPoolExecutor.submit", 2, "after",
                    workdir=tmp_path / "logs")
    try:
        assert run.wait_paused(), run.finish()
        deadline = time.perf_counter() + 60
        workers: list[int] = []
        while len(workers) < 2 and time.perf_counter() < deadline:  # started: until they have exec'd
            workers = [c for c in _children(run.pid) if "spawn" in _cmdline(c)]
            time.sleep(0.05)
        assert len(workers) == 2, "the evaluation's two workers were not seen"
        run.send_signal(signal.SIGKILL)
        assert run.finish()[0] == -signal.SIGKILL
    finally:
        run.kill()
    deadline = time.perf_counter() + 20
    while any(_alive(w) for w in workers) and time.perf_counter() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "a worker outlived the killed evaluation"


def test_a_hard_linked_copy_of_the_cache_does_not_share_its_locks(base, tmp_path):
    """`cp -al` links every file, lock files included: a run in the copy must not wait for (or block) a run in the
    original."""
    copy = tmp_path / "linked"
    subprocess.run(["cp", "-al", str(base), str(copy)], check=True)
    lock = next((copy / DS / ".locks").glob("*.lock"))
    assert lock.stat().st_nlink > 1
    with lock_held_elsewhere(base / DS, lock.stem):
        from schedcp_cli.locks import artifact_lock

        with artifact_lock(copy / DS, lock.stem, "the copy's artifact"):  # not held by the original's holder
            pass
    assert lock.stat().st_nlink == 1 and (base / DS / ".locks" / lock.name).is_file()


def test_a_checkpoint_that_does_not_match_its_features_is_one_line(cache):
    ckpt = cache / DS / "agents" / "a" / "seed_0" / "checkpoint.pt"
    payload = torch.load(ckpt, weights_only=True)
    payload["config"]["time_feature"] = not payload["config"]["time_feature"]
    torch.save(payload, ckpt)
    one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a", "--dataset", DS), str(ckpt),
                   "observations, but its config (time_feature=True")


def test_the_report_shows_no_figure_of_another_evaluation_beside_its_tables(cache):
    """eval stopped after drawing its figures and before writing eval.json: the figures are another run's. The
    report names them instead of showing them beside the older tables."""
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    fig = cache / DS / "figures"
    shutil.copy(fig / "losses_vs_bandwidth.png", fig / "ap_vs_bandwidth.png")  # not what eval.json's run drew
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "figure not shown: ap_vs_bandwidth.png was drawn by another run" in md
    assert "figures/losses_vs_bandwidth.png" in md  # the figures of this run are shown


def test_the_report_never_shows_an_evaluation_of_features_that_are_gone(cache):
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    rec = cache / DS / "results" / "eval.json"
    d = json.loads(rec.read_text())
    d["features_path"] = "features-000000000000.h5"  # as if pretrain had run since
    rec.write_text(json.dumps(d))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert md.count("**Stale:** `results/eval.json` was computed on `features-000000000000.h5`") == 2
    assert "Fig. 7: AP@0.5 and AP@0.7 vs bandwidth" not in md


def test_the_report_marks_an_evaluation_stale_when_an_input_changed_since(cache):
    """eval.json records what it was computed from (frames, detector, each agent's weights per seed); the report
    compares with the cache as it is: an agent trained again, or a world preprocessed again, makes it stale (the
    features cache's name alone caught neither)."""
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    inputs = json.loads((cache / DS / "results" / "eval.json").read_text())["inputs"]
    assert set(inputs["agents"]) == {"a"} and set(inputs["agents"]["a"]) == {"0"}
    ok(cli(cache, "report", "--dataset", DS))
    assert "**Stale:**" not in (cache / DS / "report.md").read_text()
    ok(cli(cache, "train", "--episodes", "120", "--name", "a", "--dataset", DS))  # another config: trained anew
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/eval.json` evaluated agent `a` seed 0, which has been trained again since" in md
    assert "Fig. 7: AP@0.5 and AP@0.7 vs bandwidth" not in md
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    ok(cli(cache, "preprocess", "--preset", "tiny", "--seed", "9"))
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "**Stale:** `results/eval.json` was computed on another frames cache" in md


def test_the_report_shows_no_case_study_figure_of_another_run(cache):
    fig = cache / DS / "figures"
    shutil.copy(fig / "case_study_scene.png", fig / "case_study_detections.png")
    ok(cli(cache, "report", "--dataset", DS))
    md = (cache / DS / "report.md").read_text()
    assert "figure not shown: case_study_detections.png was drawn by another run" in md
    assert "figures/case_study_scene.png" in md


def test_one_flipped_bit_in_a_q_network_file_is_refused(tmp_path):
    import torch

    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.rl.plugins import load_q_network, save_q_network
    from schedcp_cli.scheduling.env import state_dim

    g = torch.Generator().manual_seed(0)
    layers = [(torch.randn(8, state_dim(3, False, False), generator=g), torch.zeros(8)),
              (torch.randn(3, 8, generator=g), torch.zeros(3))]
    path = save_q_network(tmp_path / "m.qnet.pt", layers, collaborators=3)
    load_q_network(path)  # whole: loads
    flip_one_bit_in_a_tensor(path)
    with pytest.raises(SchedcpError, match="CRC-32"):
        load_q_network(path)


@pytest.mark.parametrize("toml, needles", [
    ("[ddqn]\nhidden = [65536, 65536, 65536]\n", ["Q-network", "GiB", "narrower [ddqn] hidden"]),
    ("[ddqn]\nmemory_size = 50000000\nhidden = [8, 8, 8]\n", ["replay memory", "GiB", "memory_size"]),
])
def test_documented_bounds_that_do_not_fit_this_machine_fail_before_allocating(cache, monkeypatch, toml, needles):
    """Within the documented bounds but beyond this machine's memory (a 17 GB network, a 7 GB replay memory with
    2 GiB available, as on a small laptop): a one-line error before any allocation, nothing written."""
    import schedcp_cli.io as sio

    monkeypatch.setattr(sio, "available_memory_bytes", lambda: 2 * 2 ** 30)
    cfgf = cache / "big.toml"
    cfgf.write_text(toml)
    before = artifacts(cache)
    one_line_error(cli(cache, "train", "--episodes", "10", "--name", "big", "--config", str(cfgf), "--dataset", DS),
                   *needles)
    assert artifacts(cache) == before


def test_worker_counts_never_exceed_the_cores(monkeypatch):
    import os

    from schedcp_cli.rl.agents import train_workers
    from schedcp_cli.study.evaluate import EvalConfig, eval_workers

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert train_workers(40, 256) == 2 and train_workers(40, 0) == 2 and train_workers(1, 256) == 1
    assert eval_workers(EvalConfig(seeds=5, workers=64)) == 2 and eval_workers(EvalConfig(seeds=1, workers=0)) == 1


@pytest.mark.parametrize("stage, fails, kept", [
    ("eval", ".json", ["eval.json", "eval.csv"]),
    ("observations", ".png", ["observations.json"]),
])
def test_a_stage_whose_record_cannot_be_written_leaves_its_other_results_as_they_were(cache, monkeypatch, stage,
                                                                                     fails, kept):
    """The record is the commit: eval writes eval.json before the table derived from it, observations its figure
    before its JSON, so a write that fails there (a full disk) leaves every earlier result file as it was."""
    import schedcp_cli.io as io_mod

    args = {"eval": ["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS],
            "observations": ["observations", "--dataset", DS]}[stage]
    ok(cli(cache, *args))
    res = cache / DS / "results"
    before = {name: (res / name).read_bytes() for name in kept}
    real = io_mod.atomic_path

    @contextlib.contextmanager
    def full(path):
        with real(path) as tmp:
            yield tmp
            if str(path).endswith(fails):
                raise OSError(errno.ENOSPC, "No space left on device")

    import schedcp_cli.figures as figures_mod

    monkeypatch.setattr(io_mod, "atomic_path", full)
    monkeypatch.setattr(figures_mod, "atomic_path", full)  # (bound at its import)
    other = {"eval": ["--bandwidth", "200kHz"], "observations": ["--xi", "0.002"]}[stage]  # results that differ
    one_line_error(cli(cache, *args, *other), "no space left on device")
    assert {name: (res / name).read_bytes() for name in kept} == before


def test_an_agent_being_trained_is_not_evaluated(cache):
    """Another run holds the lock of agent a's seed 0 (a training rewriting its checkpoints): eval refuses it in
    one line naming the seed, and evaluates it once the training is done; the check takes no lock itself."""
    with lock_held_elsewhere(cache / DS, "agent-a-seed_0"):
        one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS),
                       "--methods a", "seed 0 is being trained right now")
        ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS))
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))


def test_a_lidar_read_from_the_world_manifest_is_held_to_the_config_bounds(cache):
    """world_manifest.json with a million beams made the case study allocate terabytes; a value read from a cache
    is checked as a config value is: a one-line error naming the file and the field, nothing written."""
    manifest = cache / DS / "raw" / "world_manifest.json"
    doc = json.loads(manifest.read_text())
    doc["world"]["lidar"]["beams"] = 1_000_000
    manifest.write_text(json.dumps(doc))
    before = artifacts(cache)
    one_line_error(cli(cache, "case-study", "--methods", "round_robin", "--dataset", DS), "world_manifest.json",
                   "lidar.beams")
    assert artifacts(cache) == before


def test_a_detector_checkpoint_whose_pseudo_image_cannot_fit_is_refused_before_allocating(cache):
    """A detector.pt (tensors and plain data, so it loads) with 0.0005 m pillars: a 128,000-cell pseudo-image a side
    ran out of memory; the values read from it are checked first, in one line."""
    import torch

    path = cache / DS / "detector" / "detector.pt"
    payload = torch.load(path, weights_only=True)
    payload["detector_config"]["pillar_size_m"] = 0.0005
    torch.save(payload, path)
    one_line_error(cli(cache, "case-study", "--methods", "round_robin", "--dataset", DS), "detector.pt",
                   "pseudo-image", "pillar_size_m 0.0005")
