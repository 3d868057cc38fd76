"""The reliability and security sweep: 62 cases, each a few `schedcp` invocations, as a new user and as an attacker
would try them. Every invocation must end in a correct result or one line `error: ...` with exit code 2 (130 / 143
for a signal), never a traceback, and a failed one must leave the cache's existing artifacts as they were.

    python tests/robustness_sweep.py [--work DIR] [--out sweep.json] [--only 12,13]

Single-process cases run the CLI in-process (Typer's CliRunner: the same code path as the `schedcp` script);
concurrency, kill and full-disk cases run `schedcp` as real subprocesses. A full disk is a real 2 MiB tmpfs when
the script runs as root (else a monkeypatched writer raising ENOSPC). Not collected by pytest (no ``test_``
prefix): the table-driven tests of the same behaviour are in ``tests/test_robustness.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import hashlib
import json
import os
import pickle
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from schedcp_cli.cli import app  # noqa: E402

DS = "synthetic-tiny"
runner = CliRunner()
ENV = dict(os.environ, PYTHONPATH=str(REPO), PYTHONHASHSEED="0", COLUMNS="200")
SCHEDCP = [sys.executable, "-c", "from schedcp_cli.cli import main; main()"]
TRAIN_TOML = ("[train]\nparallel_episodes = 10\ncheckpoint_every = 20\nval_every = 50\nval_frames = 2\n\n"
              "[ddqn]\nmemory_size = 4000\nwarmup_transitions = 200\nbatch_size = 16\neps_decay_episodes = 300\n")


# --------------------------------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    args: list[str]
    code: int
    output: str
    traceback: bool


@dataclass
class Case:
    cid: int
    title: str
    outcomes: list[Outcome] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def check(self, cond: bool, what: str) -> None:
        if not cond:
            self.problems.append(what)


def snapshot(root: Path) -> dict[str, str]:
    """SHA-256 of every artifact (locks and temporaries aside)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and not any(x.startswith(".") for x in rel.parts):
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def readable(p: Path) -> bool:
    """A complete artifact: JSON parses, HDF5 opens, a checkpoint loads (tensors and plain data), a PNG is one."""
    try:
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".h5":
            h5py.File(p, "r").close()
        elif p.suffix == ".pt":
            torch.load(p, weights_only=True)
        elif p.suffix == ".png":
            return p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        return True
    except Exception:
        return False


def invoke(case: Case, root: Path | None, *args: str, expect: str = "ok", needles: tuple[str, ...] = (),
           keep: Path | None = None, replaced_ok: bool = False) -> Outcome:
    """One in-process invocation; ``expect`` "ok" (exit 0), "err" (one line, exit 2) or "any" (either). When it
    fails, every artifact under ``keep`` must be as it was (``replaced_ok``: or replaced by a complete one)."""
    before = snapshot(keep) if keep is not None else None
    full = [*args] + (["--cache", str(root)] if root is not None else [])
    r = runner.invoke(app, full)
    tb = "Traceback" in r.output or (r.exception is not None and not isinstance(r.exception, SystemExit))
    o = Outcome(full, r.exit_code, r.output, tb)
    case.outcomes.append(o)
    _judge(case, o, expect, needles)
    if before is not None and r.exit_code != 0:
        after = snapshot(keep)
        lost = [k for k in before if after.get(k) != before[k]
                and not (replaced_ok and k in after and readable(keep / k))]
        case.check(not lost, f"{' '.join(args[:3])}: changed or lost {lost[:3]}")
    return o


def _judge(case: Case, o: Outcome, expect: str, needles: tuple[str, ...] = (), codes=(2,)) -> None:
    name = " ".join(o.args[:4])
    case.check(not o.traceback, f"{name}: traceback")
    errs = [ln for ln in o.output.splitlines() if "error:" in ln]
    if o.code < 0:  # killed by a signal (SIGKILL): nothing to print
        case.check(-o.code in codes or o.code in codes, f"{name}: killed by signal {-o.code}")
    elif o.code != 0:
        case.check(len(errs) == 1, f"{name}: {len(errs)} error lines")
        case.check(o.code in codes, f"{name}: exit code {o.code}")
    if expect == "ok":
        case.check(o.code == 0, f"{name}: expected success, got {o.code}: {o.output.strip()[-200:]}")
    elif expect == "err":
        case.check(o.code != 0, f"{name}: expected a one-line error, got success")
    text = " ".join(o.output.split())
    for n in needles:
        case.check(n in text, f"{name}: '{n}' not in: {text[-240:]}")


def run_proc(case: Case, *args: str, expect: str = "ok", needles=(), codes=(2,), timeout=600) -> Outcome:
    p = subprocess.run(SCHEDCP + list(args), cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout)
    o = Outcome(list(args), p.returncode, p.stdout + p.stderr, "Traceback" in p.stdout + p.stderr)
    case.outcomes.append(o)
    _judge(case, o, expect, needles, codes)
    return o


def spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen(SCHEDCP + list(args), cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def finish(case: Case, p: subprocess.Popen, expect="any", codes=(2,), needles=()) -> Outcome:
    out, err = p.communicate(timeout=600)
    o = Outcome(p.args[3:], p.returncode, out + err, "Traceback" in out + err)
    case.outcomes.append(o)
    _judge(case, o, expect, needles, codes)
    return o


class Evil:
    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def write_evil(path: Path, marker: Path, raw: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": "schedcp-agent", "schema_version": 2, "x": Evil(marker)}
    if raw:
        path.write_bytes(pickle.dumps(payload))
    else:
        torch.save(payload, path)


def flip_chunks(path: Path, dataset: str) -> None:
    with h5py.File(path, "r") as f:
        d = f[dataset]
        offs = [d.id.get_chunk_info(i).byte_offset for i in range(d.id.get_num_chunks())]
    with open(path, "r+b") as fh:
        for off in offs:
            fh.seek(off + 8)
            b = fh.read(16)
            fh.seek(off + 8)
            fh.write(bytes(x ^ 0x5A for x in b))


def features(root: Path) -> Path:
    return next((root / DS).glob("features-*.h5"))


def episode_of(d: Path) -> int:
    try:
        return int(json.loads((d / "config.json").read_text())["episode"])
    except (OSError, ValueError, KeyError):
        return 0


# --------------------------------------------------------------------------------------------------------------------
class Sweep:
    def __init__(self, work: Path):
        self.work = work
        self.base = work / "base"
        self.n = 0

    def fresh(self, name: str) -> Path:
        """A private copy of the base cache."""
        root = self.work / name
        if root.exists():
            shutil.rmtree(root)
        shutil.copytree(self.base, root)
        return root

    def build_base(self) -> None:
        c = Case(0, "setup")
        if (self.base / DS / "agents" / "schedcp_wl" / "seed_0" / "checkpoint.pt").is_file():
            return
        invoke(c, self.base, "preprocess", "--preset", "tiny")
        invoke(c, self.base, "pretrain", "--preset", "tiny")
        invoke(c, self.base, "train", "--episodes", "200", "--dataset", DS)
        invoke(c, self.base, "train", "--reward", "label", "--episodes", "200", "--dataset", DS)
        invoke(c, self.base, "eval", "--bandwidth", "300kHz", "--dataset", DS)
        if c.problems:
            raise SystemExit(f"setup failed: {c.problems}")
        (self.work / "train.toml").write_text(TRAIN_TOML)


def dataroot(work: Path, ego_only: bool = False) -> Path:
    from handmade import handmade_scene

    from schedcp_cli.world.v2xsim_writer import write_v2xsim

    scenes = [handmade_scene(1, "train"), handmade_scene(2, "test", seed=1)]
    if ego_only:
        for sc in scenes:
            sc.agents = [a for a in sc.agents if a.name == "id_1"]
            for kf in sc.keyframes:
                kf.agents = {"id_1": kf.agents["id_1"]}
    root = work / ("ego_only" if ego_only else "v2xsim")
    shutil.rmtree(root, ignore_errors=True)
    write_v2xsim(root, "v2.0-mini", scenes)
    return root


def edit_table(root: Path, table: str, fn: Callable) -> None:
    p = root / "v2.0-mini" / f"{table}.json"
    recs = json.loads(p.read_text())
    fn(recs)
    p.write_text(json.dumps(recs))


@contextlib.contextmanager
def tiny_tmpfs(work: Path, size_kib: int):
    """A real full disk: a tmpfs of ``size_kib`` (root only); yields its path or None."""
    mnt = work / "tmpfs"
    mnt.mkdir(exist_ok=True)
    ok = os.geteuid() == 0 and subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs",
                                                str(mnt)], capture_output=True).returncode == 0
    try:
        yield mnt if ok else None
    finally:
        if ok:
            if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
                subprocess.run(["umount", "-l", str(mnt)], capture_output=True)  # busy: detach it lazily


# --------------------------------------------------------------------------------------------------------------------
def cases(sw: Sweep) -> list[tuple[str, Callable[[Case], None]]]:
    w = sw.work
    toml = w / "train.toml"
    out: list[tuple[str, Callable[[Case], None]]] = []

    def case(title):
        def deco(fn):
            out.append((title, fn))
            return fn
        return deco

    # ---- a crafted cache file -----------------------------------------------------------------------------------
    def evil_case(target: str, args: list[str], raw: bool = False):
        def run(c: Case):
            root = sw.fresh("evil")
            marker = w / "pwned"
            marker.unlink(missing_ok=True)
            write_evil(root / DS / target, marker, raw)
            invoke(c, root, *args, expect="any")
            c.check(not marker.exists(), "CODE FROM THE CACHE RAN")
        return run

    for target, args, raw in [
        ("agents/schedcp/seed_0/checkpoint.pt", ["eval", "--bandwidth", "300kHz", "--dataset", DS], False),
        ("agents/schedcp/seed_0/checkpoint.pt", ["case-study", "--dataset", DS], False),
        ("agents/schedcp/seed_0/resume.pt", ["train", "--episodes", "300", "--resume", "--dataset", DS], False),
        ("agents/schedcp_wl/seed_0/checkpoint.pt", ["eval", "--bandwidth", "300kHz", "--methods", "schedcp_wl",
                                                    "--dataset", DS], True),
        ("detector/checkpoint.pt", ["pretrain", "--preset", "tiny", "--resume"], False),
        ("detector/detector.pt", ["case-study", "--methods", "round_robin", "--dataset", DS], True),
    ]:
        case(f"crafted pickle in {target}: `{' '.join(args[:2])}` runs no code")(evil_case(target, args, raw))

    @case("crafted pickle in an agent of a sweep: `sweep --sequential` runs no code (agent_status, weight hash)")
    def _(c):
        root = sw.fresh("evil")
        marker = w / "pwned"
        marker.unlink(missing_ok=True)
        t = w / "sweep.toml"
        t.write_text('[sweep]\nname = "ev"\n[sweep.grid]\n"train.seed" = [0]\n[train]\nepisodes = 100\n'
                     '[eval]\nbandwidths_khz = [300.0]\n')
        invoke(c, root, "sweep", "--sequential", "--dataset", DS, "--config", str(t))
        for p in (root / DS / "agents").glob("sweep-ev-*/seed_0/*.pt"):
            write_evil(p, marker)
        (root / DS / "sweeps" / "ev" / "trials").exists() and shutil.rmtree(root / DS / "sweeps" / "ev" / "trials")
        invoke(c, root, "sweep", "--sequential", "--dataset", DS, "--config", str(t), expect="any")
        c.check(not marker.exists(), "CODE FROM THE CACHE RAN")

    @case("crafted pickle anywhere: `info` lists the cache and runs nothing")
    def _(c):
        root = sw.fresh("evil")
        marker = w / "pwned"
        marker.unlink(missing_ok=True)
        for p in (root / DS).rglob("*.pt"):
            write_evil(p, marker)
        invoke(c, root, "info")
        c.check(not marker.exists(), "CODE FROM THE CACHE RAN")

    # ---- self-contained caches ----------------------------------------------------------------------------------
    @case("`cp -r` a cache, delete the original: eval, case study, resume and info work on the copy")
    def _(c):
        a = sw.fresh("A")
        b = w / "B"
        shutil.rmtree(b, ignore_errors=True)
        shutil.copytree(a, b)
        shutil.rmtree(a)
        invoke(c, b, "eval", "--bandwidth", "300kHz", "--dataset", DS)
        invoke(c, b, "case-study", "--frame", "0", "--dataset", DS)
        invoke(c, b, "train", "--episodes", "300", "--resume", "--dataset", DS)
        invoke(c, b, "info")

    @case("`mv` a cache: its agents are current (not retrained), eval works")
    def _(c):
        from schedcp_cli.rl.agents import agent_status
        from schedcp_cli.rl.train_config import build_train_config

        a = sw.fresh("A")
        b = w / "B"
        shutil.rmtree(b, ignore_errors=True)
        shutil.move(a, b)
        for reward, eps in (("label-free", 200), ("label", 200)):
            t = build_train_config(DS, {"train": {"reward": reward, "episodes": eps}})
            c.check(agent_status(t, b) == "current", f"{reward} agent not current after mv")
        invoke(c, b, "eval", "--bandwidth", "300kHz", "--dataset", DS)

    @case("no absolute path of the cache is stored in any JSON file, HDF5 attribute or checkpoint")
    def _(c):
        root = sw.fresh("paths")
        invoke(c, root, "case-study", "--dataset", DS)
        invoke(c, root, "observations", "--dataset", DS)
        needle = str(root.resolve())

        def strings(x):
            if isinstance(x, str):
                yield x
            elif isinstance(x, dict):
                for k, v in x.items():
                    yield from strings(k)
                    yield from strings(v)
            elif isinstance(x, (list, tuple)):
                for v in x:
                    yield from strings(v)

        for p in (root / DS).rglob("*"):
            if not p.is_file() or "raw" in p.relative_to(root / DS).parts[:-1]:
                continue
            vals = []
            if p.suffix == ".json":
                vals = list(strings(json.loads(p.read_text())))
            elif p.suffix == ".h5":
                with h5py.File(p, "r") as f:
                    vals = [str(v) for v in f.attrs.values()]
            elif p.suffix == ".pt":
                vals = list(strings(torch.load(p, weights_only=True)))
            bad = [v for v in vals if needle in v]
            c.check(not bad, f"{p.relative_to(root)} stores {bad[:1]}")

    @case("a copy never reads the original: the original's features deleted, the copy's case study still runs")
    def _(c):
        a = sw.fresh("A")
        b = w / "B"
        shutil.rmtree(b, ignore_errors=True)
        shutil.copytree(a, b)
        features(a).unlink()
        invoke(c, b, "case-study", "--frame", "0", "--dataset", DS)
        invoke(c, b, "observations", "--dataset", DS)

    # ---- concurrent runs ----------------------------------------------------------------------------------------
    def two_at_once(title: str, args: list[str], setup=None):
        @case(title)
        def _(c):
            root = sw.fresh("twin")
            if setup:
                setup(root)
            ps = [spawn(*args, "--cache", str(root)) for _ in range(2)]
            os_ = [finish(c, p) for p in ps]
            codes = sorted(o.code for o in os_)
            c.check(codes == [0, 2], f"exit codes {codes}: exactly one must proceed")
            loser = [o for o in os_ if o.code == 2]
            if loser:
                winner = ps[[o.code for o in os_].index(0)] if 0 in [o.code for o in os_] else None
                c.check(winner is not None and f"pid {winner.pid}" in loser[0].output,
                        "the error does not name the other run's pid")

    two_at_once("two `train --name X` at once: exactly one proceeds, the other names its pid",
                ["train", "--episodes", "300", "--config", str(toml), "--name", "X", "--dataset", DS])
    two_at_once("two `pretrain` at once on one dataset: exactly one proceeds",
                ["pretrain", "--preset", "tiny", "--seed", "3"])
    two_at_once("two `preprocess --force` at once: exactly one proceeds", ["preprocess", "--preset", "tiny",
                                                                           "--force"])
    two_at_once("two `eval` of one interval at once: exactly one proceeds",
                ["eval", "--bandwidth", "200-600kHz", "--seeds", "2", "--methods", "round_robin,greedy,oracle",
                 "--dataset", DS])

    @case("`eval --wait` while another eval runs: it waits, then both succeed")
    def _(c):
        root = sw.fresh("twin")
        p1 = spawn("eval", "--bandwidth", "200-600kHz", "--seeds", "2", "--methods", "round_robin,greedy,oracle",
                   "--dataset", DS, "--cache", str(root))
        time.sleep(4.0)
        p2 = spawn("eval", "--bandwidth", "300kHz", "--dataset", DS, "--wait", "--cache", str(root))
        finish(c, p1, expect="ok")
        o = finish(c, p2, expect="ok")
        c.check(p1.returncode == 0 and o.code == 0, "both must succeed")

    @case("a run killed with SIGKILL leaves no lock: the next run of the same agent proceeds")
    def _(c):
        root = sw.fresh("twin")
        d = root / DS / "agents" / "K" / "seed_0"
        p = spawn("train", "--episodes", "300", "--config", str(toml), "--name", "K", "--dataset", DS,
                  "--cache", str(root))
        while p.poll() is None and episode_of(d) == 0:
            time.sleep(0.05)
        p.kill()
        p.wait()
        run_proc(c, "train", "--episodes", "300", "--config", str(toml), "--name", "K", "--dataset", DS,
                 "--resume", "--cache", str(root))

    # ---- names --------------------------------------------------------------------------------------------------
    for args, opt in [(["train", "--episodes", "10", "--name", "../../x", "--dataset", DS], "--name"),
                      (["train", "--episodes", "10", "--name", "/tmp/abs_agent", "--dataset", DS], "--name"),
                      (["train", "--episodes", "10", "--name", "", "--dataset", DS], "--name"),
                      (["eval", "--dataset", "../../x"], "--dataset"),
                      (["preprocess", "--preset", "tiny", "--dataset", "../../x"], "--dataset")]:
        def run(c, args=args, opt=opt):
            root = sw.fresh("names")
            before = sorted(os.listdir(w))
            invoke(c, root, *args, expect="err", needles=(opt, "not a valid name"), keep=root)
            c.check(sorted(os.listdir(w)) == before and not Path("/tmp/abs_agent").exists(), "a path escaped")
        case(f"`{' '.join(a if a else repr(a) for a in args[:5])}` stays inside the cache")(run)

    @case("a sweep TOML whose name or dataset is a path: refused")
    def _(c):
        root = sw.fresh("names")
        for body in ('[sweep]\nname = "../../x"\n[sweep.grid]\n"train.seed" = [0]\n',
                     '[sweep]\ndataset = "../../x"\n[sweep.grid]\n"train.seed" = [0]\n'):
            t = w / "bad_sweep.toml"
            t.write_text(body)
            invoke(c, root, "sweep", "--sequential", "--config", str(t), expect="err", keep=root)

    # ---- one line, always ---------------------------------------------------------------------------------------
    every = [["info"], ["preprocess", "--preset", "tiny"], ["pretrain", "--preset", "tiny", "--resume"],
             ["train", "--episodes", "10", "--name", "n", "--dataset", DS], ["eval", "--bandwidth", "300kHz",
                                                                             "--dataset", DS],
             ["case-study", "--dataset", DS], ["observations", "--dataset", DS], ["report", "--dataset", DS]]

    for attr, value in (("agent_names", None), ("bev_range_m", "wide")):
        @case(f"frames.h5 with a {'missing' if value is None else 'malformed'} attribute ({attr}): all 8 commands")
        def _(c, attr=attr, value=value):
            for args in every:
                root = sw.fresh("attr")
                with h5py.File(root / DS / "frames.h5", "a") as f:
                    if value is None:
                        del f.attrs[attr]
                    else:
                        f.attrs[attr] = value
                # info lists the error, preprocess rebuilds, report reads only results: the others one line
                expect = "ok" if args[0] in ("info", "preprocess", "report") else "err"
                invoke(c, root, *args, expect=expect, keep=root if expect == "err" else None)

    @case("random bytes inside features.h5 (every chunk of its subset tables): train, eval, case study, Table I")
    def _(c):
        root = sw.fresh("corrupt")
        flip_chunks(features(root), "tables/tau_e")
        for args in (["train", "--episodes", "10", "--name", "n", "--dataset", DS],
                     ["eval", "--bandwidth", "300kHz", "--dataset", DS], ["case-study", "--frame", "0", "--dataset",
                                                                          DS],
                     ["observations", "--dataset", DS]):
            invoke(c, root, *args, expect="err", needles=("corrupt",), keep=root)

    @case("random bytes at 32 random places of features.h5: no traceback")
    def _(c):
        root = sw.fresh("corrupt")
        f = features(root)
        data = bytearray(f.read_bytes())
        rng = np.random.default_rng(1)
        for off in rng.integers(512, len(data) - 64, 32):
            data[off:off + 32] = rng.integers(0, 256, 32, dtype=np.uint8).tobytes()
        f.write_bytes(bytes(data))
        for args in (["train", "--episodes", "10", "--name", "n", "--dataset", DS],
                     ["eval", "--bandwidth", "300kHz", "--dataset", DS]):
            invoke(c, root, *args, expect="any")

    for table, fn, needle in (
            ("sample_data", lambda r: r[0].pop("filename"), "has no 'filename'"),
            ("ego_pose", lambda r: r[0].update(translation="abc"), "'translation' = abc"),
            ("sample", lambda r: r[0].update(timestamp="soon"), "'timestamp' = soon"),
            ("sample_annotation", lambda r: [x.update(size=[1, 2]) for x in r], "list of 3 finite numbers")):
        @case(f"{table}.json: a record with a missing key or a wrong type")
        def _(c, table=table, fn=fn, needle=needle):
            root = dataroot(w)
            edit_table(root, table, fn)
            invoke(c, w / "rec_cache", "preprocess", "--dataroot", str(root), expect="err",
                   needles=(f"{table}.json", needle))

    for body, needles, title in (
            ('[train]\nepisodes = "many"\n', ("[train].episodes", "expected int"), "a TOML value of the wrong type"),
            ("[ddqn]\nlr = -0.001\n", ("ddqn.lr", "> 0"), "TOML lr < 0"),
            ("[train]\nparallel_episodes = 0\n", ("parallel_episodes", ">= 1"), "TOML parallel_episodes = 0"),
            ("[trian]\nepisodes = 10\n", ("unknown table [trian]",), "an unknown TOML section [trian]"),
            ("[ddqn]\nbatch_size = 0\n", ("ddqn.batch_size", ">= 1"), "TOML batch_size = 0 (the hint is right)")):
        @case(f"`train --config`: {title}")
        def _(c, body=body, needles=needles):
            root = sw.fresh("toml")
            t = w / "bad.toml"
            t.write_text(body)
            o = invoke(c, root, "train", "--episodes", "10", "--dataset", DS, "--config", str(t), expect="err",
                       needles=needles, keep=root)
            c.check("lower --lr" not in o.output, "the hint says to lower --lr")

    @case("a TOML file that is not UTF-8")
    def _(c):
        root = sw.fresh("toml")
        t = w / "latin1.toml"
        t.write_bytes(b"[train]\nepisodes = 10 # caf\xe9\n")
        invoke(c, root, "train", "--dataset", DS, "--config", str(t), expect="err", needles=("not UTF-8",), keep=root)
        invoke(c, root, "preprocess", "--config", str(t), expect="err", needles=("not UTF-8",), keep=root)

    for args, needles in (
            (["pretrain", "--preset", "tiny", "--lr", "nan"], ("--lr", "finite")),
            (["train", "--seeds", "0", "--dataset", DS], ("--seeds", ">= 1")),
            (["eval", "--methods", ":X", "--dataset", DS], ("--methods :X",)),
            (["eval", "--methods", ".x:X", "--dataset", DS], ("--methods .x:X",)),
            (["eval", "--methods", "json:loads", "--dataset", DS], ("not a class",)),
            (["eval", "--bandwidth", "1-100000000000000kHz", "--dataset", DS], ("at most 200",)),
            (["eval", "--interval", "99999s", "--dataset", DS], ("at most 2000 ms",)),
            (["eval", "--frames", "-1", "--dataset", DS], ("--frames", ">= 1")),
            (["train", "--reward", "label", "--lambda-det", "-8", "--dataset", DS], ("--lambda-det", ">= 0")),
            (["eval", "--methods", "nosuchmodule:X", "--dataset", DS], ("cannot import",)),
            (["eval", "--bandwidth", "600-200kHz", "--dataset", DS], ("reversed",)),
            (["case-study", "--frame", "9999", "--dataset", DS], ("--frame 9999",))):
        def run(c, args=args, needles=needles):
            root = sw.fresh("opts")
            t0 = time.perf_counter()
            invoke(c, root, *args, expect="err", needles=needles, keep=root)
            c.check(time.perf_counter() - t0 < 60, "took over a minute (allocating before the check?)")
        case(f"`{' '.join(a for a in args if a not in ('--dataset', DS))}`: one line")(run)

    @case("a dataset whose only LiDAR is the ego's: preprocess and pretrain accept it, train, eval, case study say so")
    def _(c):
        root = dataroot(w, ego_only=True)
        cache = w / "ego_cache"
        shutil.rmtree(cache, ignore_errors=True)
        invoke(c, cache, "preprocess", "--dataroot", str(root), "--dataset", "egoonly")
        invoke(c, cache, "pretrain", "--preset", "tiny", "--dataset", "egoonly")
        for args in (["train", "--episodes", "10", "--dataset", "egoonly"],
                     ["eval", "--bandwidth", "300kHz", "--dataset", "egoonly"],
                     ["case-study", "--frame", "0", "--dataset", "egoonly"]):
            invoke(c, cache, *args, expect="err", needles=("no collaborators",))

    @case("disk full (a real tmpfs filled up, as root; else ENOSPC raised by the writer): one line, nothing lost")
    def _(c):
        src = sw.base / DS
        need_kib = sum(p.stat().st_size for p in src.rglob("*") if p.is_file()) // 1024 + 64 * 1024
        with tiny_tmpfs(w, need_kib) as mnt:
            if mnt is None:
                import schedcp_cli.data.frames as fm

                real = fm.FramesWriter.add_frame
                fm.FramesWriter.add_frame = lambda *a, **k: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full"))
                try:
                    root = sw.fresh("full")
                    invoke(c, root, "preprocess", "--preset", "tiny", "--force", expect="err",
                           needles=("no space left",), keep=root)
                finally:
                    fm.FramesWriter.add_frame = real
                return
            root = mnt / "cache"
            shutil.copytree(src, root / DS)
            st = os.statvfs(mnt)
            (mnt / "filler").write_bytes(b"\0" * max(st.f_bavail * st.f_frsize - 64 * 1024, 0))
            for args in (["train", "--episodes", "300", "--resume", "--dataset", DS],
                         ["eval", "--bandwidth", "200-600kHz", "--dataset", DS],
                         ["case-study", "--dataset", DS],
                         ["preprocess", "--preset", "tiny", "--force"]):
                invoke(c, root, *args, expect="err", needles=("no space left",), keep=root, replaced_ok=True)
            # (pretrain writes the new detector, then fails on the features: one line, no crash of HDF5)
            invoke(c, root, "pretrain", "--preset", "tiny", "--seed", "4", expect="err", needles=("no space left",))
            c.check(not list(root.rglob(".*.tmp")), "a temporary was left on the full disk")
            (mnt / "filler").unlink()
            invoke(c, root, "pretrain", "--preset", "tiny", "--seed", "4")  # space again: it completes
            invoke(c, root, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS)

    @case("silently wrong: `--lambda-u nan` refused, and curve.json is always valid JSON")
    def _(c):
        root = sw.fresh("nan")
        invoke(c, root, "train", "--lambda-u", "nan", "--dataset", DS, expect="err", keep=root)
        for p in (root / DS).rglob("*.json"):
            try:
                json.loads(p.read_text(), parse_constant=lambda x: (_ for _ in ()).throw(ValueError(x)))
            except ValueError as exc:
                c.problems.append(f"{p.name}: not strict JSON ({exc})")

    @case("after a pretrain rerun (another detector), eval refuses the old agents saying why")
    def _(c):
        from schedcp_cli.rl.agents import agent_status
        from schedcp_cli.rl.train_config import TrainStageConfig

        root = sw.fresh("rerun")
        invoke(c, root, "pretrain", "--preset", "tiny", "--seed", "5")
        invoke(c, root, "eval", "--bandwidth", "300kHz", "--dataset", DS, expect="err",
               needles=("was trained on the features cache", "retrain"), keep=root)
        t = TrainStageConfig(dataset=DS)
        t.train.episodes = 200
        c.check(agent_status(t, root) == "stale", "the demo would not retrain the agent")
        invoke(c, root, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--dataset", DS)

    @case("in-place corruption of frames.h5 (its agents/pose and points chunks): detected, one line")
    def _(c):
        root = sw.fresh("corrupt")
        flip_chunks(root / DS / "frames.h5", "agents/pose")
        flip_chunks(root / DS / "frames.h5", "points/data")
        for args in (["train", "--episodes", "10", "--name", "n", "--dataset", DS],
                     ["eval", "--bandwidth", "300kHz", "--dataset", DS],
                     ["pretrain", "--preset", "tiny", "--seed", "9"],
                     ["case-study", "--frame", "0", "--dataset", DS]):
            invoke(c, root, *args, expect="err", needles=("frames.h5", "corrupt"), keep=root)

    # ---- killed trainings ---------------------------------------------------------------------------------------
    @case("train killed before its first checkpoint: --resume says so in one line, a fresh run works")
    def _(c):
        root = sw.fresh("kill")
        p = spawn("train", "--episodes", "300", "--config", str(toml), "--name", "early", "--dataset", DS,
                  "--cache", str(root))
        time.sleep(0.5)
        p.kill()
        p.wait()
        run_proc(c, "train", "--episodes", "300", "--config", str(toml), "--name", "early", "--dataset", DS,
                 "--resume", "--cache", str(root), expect="err", needles=("no checkpoint to resume",))
        run_proc(c, "train", "--episodes", "300", "--config", str(toml), "--name", "early", "--dataset", DS,
                 "--cache", str(root))

    @case("train killed at 3 random moments (SIGKILL, SIGTERM, SIGINT) and resumed: bit-identical final weights")
    def _(c):
        root = sw.fresh("kill")
        common = ["train", "--episodes", "400", "--config", str(toml), "--dataset", DS, "--cache", str(root)]
        whole = root / DS / "agents" / "whole" / "seed_0"
        p = spawn(*common, "--name", "whole")
        seen = []
        while p.poll() is None:
            e = episode_of(whole)
            if e > (seen[-1][1] if seen else 0):
                seen.append((time.perf_counter(), e))
            time.sleep(0.01)
        finish(c, p, expect="ok")
        spe = (seen[-1][0] - seen[0][0]) / max(seen[-1][1] - seen[0][1], 1) if len(seen) > 1 else 0.01
        d = root / DS / "agents" / "killed" / "seed_0"
        rng = random.Random(62)
        for sig in (signal.SIGKILL, signal.SIGTERM, signal.SIGINT):
            before = episode_of(d)
            p = spawn(*common, "--name", "killed", *(["--resume"] if (d / "resume.pt").is_file() else []))
            while p.poll() is None and episode_of(d) <= before:
                time.sleep(0.02)
            time.sleep(rng.uniform(0, 0.6) * (400 - episode_of(d)) * spe)
            p.send_signal(sig) if p.poll() is None else None
            finish(c, p, codes=(2, 130, 143, 9, 15))
        run_proc(c, *common, "--name", "killed", "--resume")
        a = torch.load(whole / "checkpoint.pt", weights_only=True)["agent"]
        b = torch.load(d / "checkpoint.pt", weights_only=True)["agent"]
        same = all(torch.equal(a[n][k], b[n][k]) for n in ("online", "target") for k in a[n])
        c.check(same, "the resumed run's weights differ from the uninterrupted run's")

    @case("SIGTERM / SIGINT during training: a checkpoint, one line, exit 143 / 130, then --resume completes it")
    def _(c):
        for sig, code in ((signal.SIGTERM, 143), (signal.SIGINT, 130)):
            root = sw.fresh("kill")
            d = root / DS / "agents" / "sig" / "seed_0"
            p = spawn("train", "--episodes", "400", "--config", str(toml), "--name", "sig", "--dataset", DS,
                      "--cache", str(root))
            while p.poll() is None and episode_of(d) == 0:
                time.sleep(0.02)
            p.send_signal(sig)
            o = finish(c, p, codes=(code,), needles=("a checkpoint was written", "--resume"))
            c.check(o.code == code, f"exit code {o.code}")
            run_proc(c, "train", "--episodes", "400", "--config", str(toml), "--name", "sig", "--dataset", DS,
                     "--resume", "--cache", str(root))

    # ---- small --------------------------------------------------------------------------------------------------
    @case("stale temporaries of killed runs are cleaned, a live run's kept")
    def _(c):
        from schedcp_cli.io import _host

        root = sw.fresh("tmp")
        dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout.strip()
        stale = root / DS / "results" / f".eval.json.{_host()}-{dead}.abc.tmp"
        stale.write_text("x")
        live = root / DS / "results" / f".eval.json.{_host()}-{os.getpid()}.def.tmp"
        live.write_text("y")
        invoke(c, root, "eval", "--bandwidth", "300kHz", "--dataset", DS)
        c.check(not stale.exists(), "the stale temporary is still there")
        c.check(live.exists(), "a live run's temporary was removed")

    @case("raw/ is created with the usual permissions (not 0700)")
    def _(c):
        root = w / "perm"
        shutil.rmtree(root, ignore_errors=True)
        invoke(c, root, "preprocess", "--preset", "tiny")
        mode = (root / DS / "raw").stat().st_mode & 0o777
        mask = os.umask(0)
        os.umask(mask)
        c.check(mode == 0o777 & ~mask, f"raw/ has mode {oct(mode)}")

    @case("`--help` of train, preprocess, sweep and tune keeps [train], [ddqn], [preprocess], [sweep], [tune] ...")
    def _(c):
        for cmd, tables in (("train", ("[train]", "[ddqn]")), ("preprocess", ("[preprocess]",)),
                            ("sweep", ("[sweep]", "[sweep.grid]", "[eval]")), ("tune", ("[tune]", "[tune.space]"))):
            o = invoke(c, None, cmd, "--help")
            for t in tables:
                c.check(t in o.output, f"{t} missing from `{cmd} --help`")

    @case("a bad --interval is named as the option (eval and case-study)")
    def _(c):
        root = sw.fresh("opts")
        invoke(c, root, "eval", "--interval", "soon", "--dataset", DS, expect="err", needles=("--interval 'soon'",))
        invoke(c, root, "eval", "--interval", "50 milliseconds", "--dataset", DS, expect="err",
               needles=("--interval '50 milliseconds'",))
        invoke(c, root, "case-study", "--interval", "1.2.3", "--dataset", DS, expect="err",
               needles=("--interval '1.2.3'",))

    return out


# --------------------------------------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=None, help="write the outcome of every case as JSON here")
    ap.add_argument("--only", default=None, help="comma-separated case numbers")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="schedcp-sweep-"))
    work.mkdir(parents=True, exist_ok=True)
    sw = Sweep(work)
    t0 = time.perf_counter()
    sw.build_base()
    todo = cases(sw)
    only = {int(x) for x in a.only.split(",")} if a.only else None
    results = []
    for i, (title, fn) in enumerate(todo, 1):
        if only and i not in only:
            continue
        c = Case(i, title)
        t = time.perf_counter()
        try:
            fn(c)
        except Exception as exc:  # a broken case is reported, the sweep goes on
            c.problems.append(f"the case itself failed: {type(exc).__name__}: {exc}")
        status = "ok" if not c.problems else "FAIL"
        print(f"{i:2d} {status:4s} {len(c.outcomes):2d} inv {time.perf_counter() - t:6.1f}s  {title}", flush=True)
        for pr in c.problems:
            print(f"        - {pr}", flush=True)
        results.append({"case": i, "title": title, "ok": not c.problems, "problems": c.problems,
                        "invocations": [{"args": o.args, "exit": o.code, "traceback": o.traceback,
                                         "error": next((ln.strip() for ln in o.output.splitlines() if "error:" in ln),
                                                       None)} for o in c.outcomes]})
    n_inv = sum(len(r["invocations"]) for r in results)
    n_ok = sum(r["ok"] for r in results)
    tb = sum(i["traceback"] for r in results for i in r["invocations"])
    print(f"\n{n_ok}/{len(results)} cases ok, {n_inv} invocations, {tb} tracebacks, "
          f"{time.perf_counter() - t0:.0f} s (work folder {work})")
    if a.out:
        a.out.write_text(json.dumps({"cases": results, "ok": n_ok, "total": len(results), "invocations": n_inv,
                                     "tracebacks": tb}, indent=2))
    sys.exit(0 if n_ok == len(results) else 1)


if __name__ == "__main__":
    main()
