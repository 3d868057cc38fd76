"""``schedcp sweep``: a grid over any train / DDQN / reward / channel / eval field, run as Ray Tune trials.

A *trial* is one training configuration: Ray runs it on a worker (one CPU by default), the worker opens the HDF5
caches itself, trains with the same :func:`run_train` as ``schedcp train`` (resuming a partial checkpoint), then
evaluates the agent with the same :func:`evaluate_methods` as ``schedcp eval`` for every eval variant of the grid. Its
artifacts land in the cache under a name derived from its configuration: the agent in
``agents/sweep-<sweep>-<trial>/``, the result in ``sweeps/<sweep>/trials/<trial>.json`` (written last,
atomically). A rerun submits only the trials without a result, so a killed sweep finishes what is missing.

Grid keys are ``section.field``: ``train.<run or TrainConfig field>`` (``train.seed``,
``train.reward``, ``train.episodes``, ...), ``ddqn.<DDQNConfig field>``, ``reward.<RewardConfig field>``,
``channel.<ChannelConfig field>``, ``eval.<EvalConfig field>`` (``eval.interval_ms``, ``eval.bandwidths_khz``).
Results are merged into ``results/sweep_<sweep>.json`` + ``.csv`` with the mean and 95 % interval over
``train.seed`` per group (every other grid key), and ``figures/sweep_<sweep>.png``.

Which split: the test split by default, for the study's sensitivity figures (Fig. 10, the training bandwidth). A
sweep that *chooses* between settings sets ``[eval] split = "select"`` (the selection split; docs/training.md, "Which
split decides"); each trial's result records the split it was evaluated on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, Field

from ..config import load_toml
from ..errors import SchedcpError
from ..io import atomic_path, sha256_json, write_json
from ..paths import AGENT_CHECKPOINT, DatasetDir
from ..scheduling.rewards import RewardConfig
from ..settings import Int, Name, NonNegative, Positive, Str, assign, build, settings
from ..study.provenance import cache_inputs

SECTIONS = ("train", "ddqn", "reward", "channel", "eval")
RAY_HINT = 'pip install -e ".[ray]"  (Ray Tune is an optional extra)'
RESULT_SCHEMA = 1
RAY_TEMP_BASE_MAX = 40  # a longer temporary folder (macOS's /var/folders/...) leaves Ray's socket paths too long


def require_ray():
    """Import Ray Tune, or a one-line error saying how to install it."""
    try:
        import ray
        import ray.tune  # noqa: F401  (the extra must bring Tune, not only Ray core)
    except ImportError:
        raise SchedcpError("this command needs Ray Tune, which is not installed", hint=RAY_HINT) from None
    return ray


SWEEP_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def run_name(name: str) -> str:
    """A sweep's or a search's name: letters, digits, `_`, `-` and `.` (it names folders and Ray trials)."""
    if not SWEEP_NAME.fullmatch(name):
        raise ValueError("may hold letters, digits, '_', '-', '.' only")
    return name


@settings
class SweepConfig:
    name: Annotated[Name, AfterValidator(run_name)] = "sweep"
    dataset: Name = "synthetic-quick"
    base: dict[Str, dict[Str, Any]] = field(default_factory=dict)  # section -> {field: value}
    grid: dict[Str, Annotated[list[Any], Field(min_length=1)]] = field(default_factory=dict)  # "section.field" -> values
    cpus_per_trial: Positive = 1.0
    gpus_per_trial: NonNegative = 0.0
    address: Str | None = None  # None: a local Ray on this machine; "auto" or "ray://host:10001": a cluster
    max_concurrent: Annotated[Int, Field(ge=1)] | None = None


# --------------------------------------------------------------------------------------------------------------------
# Config assembly
# --------------------------------------------------------------------------------------------------------------------
def _fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def _check_key(key: str, where: str) -> tuple[str, str]:
    from ..rl.ddqn import DDQNConfig
    from ..rl.train_config import train_section_keys
    from ..scheduling.channel import ChannelConfig
    from ..study.evaluate import EvalConfig

    if "." not in key:
        raise SchedcpError(f"{where}: '{key}' is not of the form section.field",
                           hint=f"sections: {', '.join(SECTIONS)}")
    section, name = key.split(".", 1)
    known = {"train": train_section_keys(),
             "ddqn": _fields(DDQNConfig), "reward": _fields(RewardConfig), "channel": _fields(ChannelConfig),
             "eval": _fields(EvalConfig) - {"dataset", "channel", "split", "first_seed"}}
    if section not in known:
        raise SchedcpError(f"{where}: unknown section '{section}' in '{key}'", hint=f"sections: {', '.join(SECTIONS)}")
    if name not in known[section]:
        raise SchedcpError(f"{where}: unknown field '{name}' in '{key}'",
                           hint=f"{section} fields: {', '.join(sorted(known[section]))}")
    return section, name


def load_sweep_toml(path: Path) -> SweepConfig:
    """``[sweep]`` (name, dataset, cpus_per_trial, gpus_per_trial, max_concurrent), ``[sweep.grid]`` and the base
    sections ``[train]``, ``[ddqn]``, ``[reward]``, ``[channel]``, ``[eval]``."""
    doc = load_toml(path)
    if "sweep" not in doc:
        raise SchedcpError(f"{path}: no [sweep] table")
    for section in ("sweep", *SECTIONS):
        if section in doc and not isinstance(doc[section], dict):
            raise SchedcpError(f"{path} [{section}]: expected a table, got {type(doc[section]).__name__}")
    sw = dict(doc["sweep"])
    grid = sw.pop("grid", {})
    if not isinstance(grid, dict):
        raise SchedcpError(f"{path} [sweep.grid]: expected a table, got {type(grid).__name__}")
    for k in ("base", "grid"):
        if k in sw:
            raise SchedcpError(f"{path} [sweep]: unknown key '{k}'")
    cfg = build(SweepConfig, sw, f"{path} [sweep]")
    if not isinstance(grid, dict) or not grid:
        raise SchedcpError(f"{path}: [sweep.grid] is empty", hint='e.g. "train.seed" = [0, 1, 2]')
    for k, v in grid.items():
        _check_key(k, f"{path} [sweep.grid]")
        if not isinstance(v, list) or not v:
            raise SchedcpError(f"{path} [sweep.grid]: '{k}' must be a non-empty list")
    assign(cfg, "grid", grid, f"{path} [sweep.grid]")
    for section in SECTIONS:
        table = doc.get(section, {})
        for k in table:
            _check_key(f"{section}.{k}", f"{path} [{section}]")
        cfg.base[section] = dict(table)
    for k in doc:
        if k not in SECTIONS and k != "sweep":
            raise SchedcpError(f"{path}: unknown table [{k}]", hint=f"tables: sweep, {', '.join(SECTIONS)}")
    seeds = [cfg.base.get("eval", {}).get("seeds", 1), *grid.get("eval.seeds", [])]
    if any(v != 1 for v in seeds):
        raise SchedcpError(f"{path}: eval.seeds must be 1 in a sweep (a trial holds one training seed k and is "
                           "evaluated on channel seed k)", hint='vary "train.seed" for more seeds')
    return cfg


def grid_points(cfg: SweepConfig) -> list[dict[str, Any]]:
    """Every combination of the grid, as {"section.field": value}."""
    keys = list(cfg.grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(cfg.grid[k] for k in keys))]


def _sections(cfg: SweepConfig, point: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out = {s: dict(cfg.base.get(s, {})) for s in SECTIONS}
    for k, v in point.items():
        s, f = k.split(".", 1)
        out[s][f] = v
    return out


def _validate_trial(cfg: SweepConfig, trial: Trial) -> None:
    """The trial's training and every eval variant, checked as ``schedcp train`` / ``eval`` check their options."""
    from ..rl.train_config import build_train_config
    from ..study.evaluate import EvalConfig

    tcfg = build_train_config(cfg.dataset, trial.sections, name=trial.agent, where="{section}")
    for ev in trial.evals:
        build(EvalConfig, {"seeds": 1, **ev["eval"], "dataset": cfg.dataset, "channel": tcfg.env.channel}, "eval")


def _slug(point: dict[str, Any]) -> str:
    """The readable part of a trial's name: ``field-value`` per grid key, a list's items joined by ``+``; only the
    characters an agent's name may hold (no ``,`` or ``=``: they separate ``--methods`` entries and aliases)."""
    parts = []
    for k, v in point.items():
        v = "+".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) if isinstance(v, list) else v
        v = f"{v:g}" if isinstance(v, float) else str(v)
        parts.append(f"{k.split('.', 1)[1]}-{v}")
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", "_".join(parts))[:80]


@dataclass
class Trial:
    """One training configuration and the eval variants that share its agent."""

    name: str
    agent: str
    sweep: str
    train_point: dict[str, Any]  # the grid values that shape the training
    sections: dict[str, dict[str, Any]]  # train / ddqn / reward / channel of this trial
    evals: list[dict[str, Any]]  # [{"point": {eval grid values}, "eval": {EvalConfig fields}}]
    signature: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def plan_trials(cfg: SweepConfig) -> list[Trial]:
    """Group the grid by its training part: each group is one trial (one agent) with its eval variants."""
    groups: dict[str, Trial] = {}
    for point in grid_points(cfg):
        train_point = {k: v for k, v in point.items() if not k.startswith("eval.")}
        eval_point = {k: v for k, v in point.items() if k.startswith("eval.")}
        sections = _sections(cfg, point)
        train_sections = {s: sections[s] for s in SECTIONS if s != "eval"}
        sig = sha256_json({"dataset": cfg.dataset, "train": train_sections})[:8]
        slug = _slug(train_point) or "base"
        name = f"{slug}-{sig}"
        if name not in groups:
            groups[name] = Trial(name, f"sweep-{cfg.name}-{name}", cfg.name, train_point, train_sections, [], sig)
        groups[name].evals.append({"point": eval_point, "eval": sections["eval"]})
    return list(groups.values())


def trial_result_path(root: Path, cfg: SweepConfig, trial: Trial) -> Path:
    return DatasetDir(root, cfg.dataset).sweep_trial(cfg.name, trial.name)


def _finished(path: Path, trial: Trial, inputs: dict[str, Any]) -> bool:
    """Whether the trial's result is on disk for this configuration and for the dataset's frames, features and
    detector as they are now (``inputs``: :func:`~schedcp_cli.study.provenance.cache_inputs`); a result computed
    before ``preprocess`` or ``pretrain`` ran again is not finished, and the trial runs again."""
    if not path.is_file():
        return False
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return d.get("schema_version") == RESULT_SCHEMA and d.get("signature") == trial.signature and \
        [e["point"] for e in d.get("evals", [])] == [e["point"] for e in trial.evals] and d.get("inputs") == inputs


# --------------------------------------------------------------------------------------------------------------------
# One trial (the same on a Ray worker and in this process)
# --------------------------------------------------------------------------------------------------------------------
def run_trial(trial: dict[str, Any], dataset: str, root: str, report: Callable[[dict], None] | None = None
              ) -> dict[str, Any]:
    """Train (or resume) the trial's agent, evaluate every eval variant, write the trial's result atomically."""
    from ..rl.agents import agent_status, run_train
    from ..rl.train_config import build_train_config
    from ..study.evaluate import EvalConfig, evaluate_methods

    t0 = time.perf_counter()
    tr = Trial(**trial)
    root_p = Path(root)
    inputs = cache_inputs(DatasetDir(root_p, dataset))  # what the result is computed from, taken before any work
    tcfg = build_train_config(dataset, tr.sections, name=tr.agent, where="{section}")
    status = agent_status(tcfg, root_p)
    if status != "current":
        run_train(tcfg, root_p, resume=status == "partial")
    train_s = time.perf_counter() - t0
    evals = []
    for ev in tr.evals:
        # the trial's agent (training seed k) meets channel seed k
        ecfg = build(EvalConfig, {"seeds": 1, **ev["eval"], "dataset": dataset, "methods": [tr.agent],
                                  "channel": tcfg.env.channel, "first_seed": tcfg.seed}, "eval")
        s = evaluate_methods(ecfg, root_p).summary
        evals.append({"point": ev["point"], "bandwidths_khz": s["bandwidths_khz"], "interval_ms": s["interval_ms"],
                      "seeds": s["seeds"], "frames": s["frames"], "split": s.get("split", "test"),
                      "metrics": s["methods"][tr.agent]})
    ckpt = DatasetDir(root_p, dataset).agent(tr.agent, tcfg.seed) / AGENT_CHECKPOINT

    result = {"schema_version": RESULT_SCHEMA, "trial": tr.name, "agent": tr.agent, "signature": tr.signature,
              "train_point": tr.train_point, "evals": evals, "train_s": round(train_s, 2),
              "elapsed_s": round(time.perf_counter() - t0, 2), "trained": status != "current",
              "weights_sha256": weights_sha256(ckpt), "inputs": inputs, "pid": os.getpid()}
    write_json(DatasetDir(root_p, dataset).sweep_trial(tr.sweep, tr.name), result)
    if report is not None:
        first = evals[0]["metrics"] if evals else {}
        report({"ap50": (first.get("ap50") or [None])[0], "ap70": (first.get("ap70") or [None])[0],
                "elapsed_s": result["elapsed_s"]})
    return result


def weights_sha256(checkpoint: Path) -> str:
    """SHA-256 of the online Q-network's weights in a checkpoint (names and bytes, in order)."""
    import hashlib

    from ..rl.agents import _load_checkpoint

    sd = _load_checkpoint(checkpoint)["agent"]["online"]  # tensors and plain data only (weights_only=True)
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _ray_trainable(config: dict[str, Any]) -> None:
    """The Ray Tune function trainable: one sweep trial."""
    import torch
    from ray import tune

    torch.set_num_threads(1)
    run_trial(config["trial"], config["dataset"], config["root"], report=tune.report)


# --------------------------------------------------------------------------------------------------------------------
def run_sweep(cfg: SweepConfig, cache_root: str | Path = "cache", *, backend: str = "ray", wait: bool = False,
              on_wait=None, ray_log: bool = False) -> dict[str, Any]:
    """Run the missing trials (Ray Tune, or ``backend="sequential"`` in this process), then merge every trial's
    result into ``results/sweep_<name>.json`` / ``.csv`` and the figure. Returns the merged summary. The sweep is
    locked while it runs (a second run of it fails at once, or waits with ``wait``). ``ray_log``: show Ray Tune's
    own log (a failed trial's traceback); otherwise a failure is one line."""
    root = Path(cache_root).resolve()
    d = DatasetDir(root, cfg.dataset)
    d.require_frames()
    with d.lock(f"sweep-{cfg.name}", d.sweep(cfg.name), wait=wait, on_wait=on_wait):
        return _run_sweep(cfg, root, d.path, backend, ray_log)


def _run_sweep(cfg: SweepConfig, root: Path, ddir: Path, backend: str, ray_log: bool = False) -> dict[str, Any]:
    DatasetDir(root, cfg.dataset).features()  # one-line error when pretrain has not run
    trials = plan_trials(cfg)
    for t in trials:  # validate every config before anything runs
        _validate_trial(cfg, t)
    inputs = cache_inputs(DatasetDir(root, cfg.dataset))
    pending = [t for t in trials if not _finished(trial_result_path(root, cfg, t), t, inputs)]
    t0 = time.perf_counter()
    if pending and backend == "ray":
        _run_with_ray(cfg, root, pending, ray_log)
    elif pending and backend == "sequential":
        for t in pending:
            run_trial(t.to_dict(), cfg.dataset, str(root))
    elif pending:
        raise SchedcpError(f"unknown backend '{backend}'", hint="ray or sequential")
    elapsed = time.perf_counter() - t0
    summary = merge_results(cfg, root, trials, inputs)
    summary.update(ran=[t.name for t in pending], skipped=[t.name for t in trials if t not in pending],
                   elapsed_s=round(elapsed, 2), backend=backend)
    write_sweep_outputs(summary, DatasetDir(root, cfg.dataset))
    return summary


RAY_CONNECT_TIMEOUT_S = 10.0


def check_ray_address_reachable(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """A one-line error unless the head at ``address`` (``host:port`` or ``ray://host:port``) accepts a connection
    within ``timeout_s`` (Ray itself retries a dead head for many minutes). ``auto`` is left to Ray."""
    import socket

    if address in ("auto", "local"):
        return
    target = address.split("://", 1)[-1]
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise SchedcpError(f"--address {address}: expected host:port (or ray://host:port, auto)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise SchedcpError(f"--address {address}: no Ray head answers there within {timeout_s:g} s "
                           f"({exc.strerror or type(exc).__name__})",
                           hint="start the cluster (ray start --head) or leave --address out for a local Ray") from None


@contextlib.contextmanager
def ray_session(address: str | None, ray_log: bool = False):
    """A local Ray on this machine (``address`` None) or a connection to a cluster, shut down afterwards unless it
    was already running; an unreachable cluster is a one-line error. Ray Tune's own log (a failed trial's traceback,
    50 lines) is muted unless ``ray_log`` (``--debug``): the caller says what failed in one line."""
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's classic reporter honours verbose=0: our table speaks
    ray = require_ray()
    with contextlib.ExitStack() as stack:
        if not ray_log:
            stack.enter_context(_muted_loggers(RAY_LOGGERS))
        if ray.is_initialized():
            yield ray
            return
        yield from _started_ray(ray, address, stack)


RAY_LOGGERS = ("ray.tune", "ray.air", "ray.train")  # where Ray Tune logs a failed trial and its traceback


@contextlib.contextmanager
def _muted_loggers(names: tuple[str, ...]):
    """The loggers ``names`` (and their children) silent below CRITICAL for the block, restored afterwards."""
    import logging

    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _started_ray(ray: Any, address: str | None, stack: contextlib.ExitStack):
    """Start a local Ray (its files in a folder of this run's own, on ``stack``) or connect to ``address``; yield
    it and shut it down."""
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address:
        check_ray_address_reachable(address)
        kw["address"] = address
    else:
        kw["address"] = "local"  # a new Ray on this machine, never a cluster a bare ray.init() would join
        kw["_temp_dir"] = str(stack.enter_context(local_ray_files()))
    try:
        ray.init(**kw)
    except Exception as exc:  # Ray raises many types for an unreachable cluster
        raise SchedcpError(f"--address {address or '(local)'}: Ray could not start or connect "
                           f"({type(exc).__name__}: {str(exc).splitlines()[0][:160] if str(exc) else ''})"
                           ) from None
    try:
        yield ray
    finally:
        ray.shutdown()


_LOCAL_RAY_TOKEN: list[str] = []


@contextlib.contextmanager
def local_ray_files():
    """A folder of this run's own for a local Ray's session files and its authentication token (Ray keeps token
    authentication on; its token goes to ``RAY_AUTH_TOKEN_PATH`` here instead of ``~/.ray/auth_token``), removed
    afterwards, with the environment restored: nothing of the run is left in the system's temporary folder or the
    home folder."""
    import secrets
    import shutil
    import tempfile

    # Ray's socket paths (<folder>/session_<date>_<pid>/sockets/plasma_store) must fit 107 characters
    base = tempfile.gettempdir()
    if len(base) > RAY_TEMP_BASE_MAX and os.access("/tmp", os.W_OK):
        base = "/tmp"
    folder = Path(tempfile.mkdtemp(prefix="schedcp-ray-", dir=base))
    token = folder / "auth_token"
    if not _LOCAL_RAY_TOKEN:  # one token per process: Ray keeps the first one it read for the process's lifetime
        _LOCAL_RAY_TOKEN.append(secrets.token_hex(32))
    token.write_text(_LOCAL_RAY_TOKEN[0])
    token.chmod(0o600)
    before = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    try:
        yield folder
    finally:
        if before is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = before
        shutil.rmtree(folder, ignore_errors=True)


def trial_error_line(error: BaseException) -> str:
    """A failed Ray trial's error as one line: the last line of its text (Ray wraps the trial's own exception in
    its traceback), without quotes and the exception's module path (``schedcp_cli.errors.SchedcpError: ...``
    becomes ``...``; another type keeps its name), at most 300 characters."""
    lines = [ln.strip() for ln in str(error).strip().splitlines() if ln.strip()]
    last = (lines[-1] if lines else repr(error)).strip("'\"")
    last = re.sub(r"^schedcp_cli\.errors\.\w+: ", "", last)
    last = re.sub(r"^(?:[A-Za-z_][\w]*\.)+([A-Za-z_]\w*: )", r"\1", last)
    return last[:300]


def _run_with_ray(cfg: SweepConfig, root: Path, pending: list[Trial], ray_log: bool = False) -> None:
    from ray import tune

    with ray_session(cfg.address, ray_log):
        resources = {"cpu": cfg.cpus_per_trial, "gpu": cfg.gpus_per_trial}
        trainable = tune.with_resources(_ray_trainable, resources)
        storage = DatasetDir(root, cfg.dataset).sweep(cfg.name) / "ray"
        tuner = tune.Tuner(
            trainable,
            param_space={"trial": tune.grid_search([t.to_dict() for t in pending]), "dataset": cfg.dataset,
                         "root": str(root)},
            tune_config=tune.TuneConfig(max_concurrent_trials=cfg.max_concurrent or 0),
            run_config=tune.RunConfig(name=f"run-{int(time.time())}", storage_path=str(storage), verbose=0),
        )
        results = tuner.fit()
        # a ResultGrid iterates by __getitem__, which mypy does not follow
        errors = [r.error for r in results if r.error is not None]  # type: ignore[attr-defined]
        if errors:
            raise SchedcpError(f"{len(errors)} of {len(pending)} sweep trial(s) failed; first: "
                               f"{trial_error_line(errors[0])}",
                               hint="rerun to retry only the failed trials; --debug shows Ray's log")


# --------------------------------------------------------------------------------------------------------------------
# Merging
# --------------------------------------------------------------------------------------------------------------------
METRICS = ("ap50", "ap70", "rate_mbps", "loss_det", "utility")


def merge_results(cfg: SweepConfig, root: Path, trials: list[Trial], inputs: dict[str, Any]) -> dict[str, Any]:
    """Rows per (trial, eval variant, bandwidth) and groups (every grid key but ``train.seed``) with mean and 95 %
    interval over the seeds."""
    from ..study.eval_outputs import mean_ci95

    rows = []
    for t in trials:
        p = trial_result_path(root, cfg, t)
        if not _finished(p, t, inputs):
            continue
        res = json.loads(p.read_text())
        for ev in res["evals"]:
            point = {**res["train_point"], **ev["point"]}
            for b, bw in enumerate(ev["bandwidths_khz"]):
                row = {"trial": res["trial"], **point, "bandwidth_khz": bw, "interval_ms": ev["interval_ms"]}
                for m in METRICS:
                    row[m] = (ev["metrics"].get(m) or [None] * (b + 1))[b]
                rows.append(row)
    group_keys = [k for k in cfg.grid if k != "train.seed"]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = tuple(json.dumps(r.get(k)) for k in group_keys) + (r["bandwidth_khz"], r["interval_ms"])
        groups.setdefault(key, []).append(r)
    out_groups = []
    for members in groups.values():
        g = {k: members[0].get(k) for k in group_keys}
        g.update(bandwidth_khz=members[0]["bandwidth_khz"], interval_ms=members[0]["interval_ms"],
                 n=len(members), trials=sorted({m["trial"] for m in members}))
        for m in METRICS:
            vals = np.array([x[m] for x in members if x[m] is not None], dtype=np.float64)
            mean, ci = mean_ci95(vals) if len(vals) else (float("nan"), float("nan"))
            g[m] = None if not np.isfinite(mean) else round(mean, 6)
            g[f"{m}_ci95"] = None if not np.isfinite(ci) else round(ci, 6)
        out_groups.append(g)
    return {"sweep": cfg.name, "dataset": cfg.dataset, "grid": cfg.grid, "group_by": group_keys,
            "trials": len(trials), "finished": len({r["trial"] for r in rows}), "rows": rows, "groups": out_groups}


def write_sweep_outputs(summary: dict[str, Any], d: DatasetDir) -> list[Path]:
    """``results/sweep_<name>.json`` + ``.csv`` and ``figures/sweep_<name>.png``; returns the paths written."""
    import csv
    import io

    from ..study.plots import plot_sweep

    name = summary["sweep"]
    paths = [write_json(d.result(f"sweep_{name}"), summary)]
    buf = io.StringIO()
    keys = summary["group_by"] + ["bandwidth_khz", "interval_ms", "n"] + \
        [x for m in METRICS for x in (m, f"{m}_ci95")]
    w = csv.writer(buf)
    w.writerow(keys)
    for g in summary["groups"]:
        w.writerow([json.dumps(g[k]) if isinstance(g[k], (list, dict)) else g[k] for k in keys])
    with atomic_path(d.result(f"sweep_{name}", ".csv")) as tmp:
        tmp.write_text(buf.getvalue())
    paths.append(d.result(f"sweep_{name}", ".csv"))
    if summary["groups"]:
        paths.append(plot_sweep(summary, d.figure(f"sweep_{name}")))
    return paths
