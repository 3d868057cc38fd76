"""One writer per artifact and exact resume: concurrent runs of one target, waiting for the other run, a killed
training resumed bit for bit, temporaries cleaned, workers that end with the command, locks of hard-linked copies.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls, and `schedcp`
as a real subprocess where a test kills, limits or races it."""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _helpers import one_line_error
from robust import DS, REPO, SCHEDCP, cli, env, ok

# a lock held by another process until the test lets it go (a line on its stdin), never for a guessed time
HOLD_LOCK = ("import sys\nfrom schedcp_cli.locks import artifact_lock\n"
             "with artifact_lock(sys.argv[1], sys.argv[2], 'x', create=True):\n"
             "    print('held', flush=True)\n    sys.stdin.readline()\n")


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


def _online(d: Path) -> dict[str, torch.Tensor]:
    return torch.load(d / "checkpoint.pt", weights_only=True)["agent"]


def _episode(d: Path) -> int:
    try:
        return int(json.loads((d / "config.json").read_text())["episode"])
    except (OSError, ValueError, KeyError):
        return 0


def _saved_episode(path: Path) -> int:
    return int(torch.load(path, weights_only=True)["state"]["episode"])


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


def test_an_agent_being_trained_is_not_evaluated(cache):
    """Another run holds the lock of agent a's seed 0 (a training rewriting its checkpoints): eval refuses it in
    one line naming the seed, and evaluates it once the training is done; the check takes no lock itself."""
    with lock_held_elsewhere(cache / DS, "agent-a-seed_0"):
        one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS),
                       "--methods a", "seed 0 is being trained right now")
        ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--dataset", DS))
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
