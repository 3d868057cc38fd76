"""``schedcp demo``: the whole study on one preset, end to end, skipping every stage whose artifacts are current.

Stages: preprocess -> pretrain -> train SchedCP and SchedCP-wl (K seeds each) and, beside them, Table I (plus a small
5-collaborator test world, scored with the same detector, for Table I's fifth column) -> eval over the regime grid
(25 kHz to 600 kHz, K seeds, with the oracle) and at short sensor intervals (Fig. 10), beside the case study ->
report. Each stage is the same plain function the CLI command calls; work that does not depend on each other runs
side by side in worker processes (``jobs``), which changes no result; the breakdown of seconds per stage goes to
``results/demo.json`` and into the report.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field

from ..config import DEFAULT_BANDWIDTHS, MAX_BANDWIDTHS, PRESETS, parse_bandwidths_khz, preprocess_preset
from ..data.preprocess import run_preprocess
from ..io import write_json
from ..paths import AGENT_CHECKPOINT, DatasetDir
from ..perception.config import pretrain_preset
from ..progress import NullProgress
from ..scheduling.rewards import REWARD_KINDS
from ..settings import Bool, Int, Positive, Str, one_of, settings
from ..workers import exit_with_parent, worker_result
from .observations import ObservationConfig, run_observations
from .report import write_report


@settings
class DemoConfig:
    preset: Annotated[Str, one_of(PRESETS)] = "quick"
    # training seeds per agent; eval pairs seed k's channel with seed k's agents
    seeds: Annotated[Int, Field(ge=1, le=1000)] = 3
    bandwidths_khz: Annotated[list[Positive], Field(min_length=1, max_length=MAX_BANDWIDTHS)] = field(
        default_factory=lambda: parse_bandwidths_khz(DEFAULT_BANDWIDTHS))  # eval's
    train_bandwidth_khz: Positive = 300.0
    intervals_ms: list[Positive] = field(default_factory=lambda: [20.0, 50.0, 100.0])
    # Fig. 10: binding, paper
    interval_bandwidths_khz: list[Positive] = field(default_factory=lambda: [50.0, 300.0])
    five_collaborators: Bool = True  # the extra world for Table I's 5-collaborator column
    # per reward; None: the paper's 30,000 / 20,000
    episodes: dict[Str, Annotated[Int, Field(ge=1)]] | None = None
    threads: Annotated[Int, Field(ge=0, le=1024)] = 1  # torch threads for training (0: torch's default)
    # trainings / evaluations run at once in worker processes; 0: one per CPU core (at most 4)
    jobs: Annotated[Int, Field(ge=0, le=64)] = 0

    @property
    def dataset(self) -> str:
        return f"synthetic-{self.preset}"


@dataclass
class StageRecord:
    stage: str
    seconds: float
    status: str  # "ran" | "cached"
    detail: str = ""
    computed_s: float | None = None  # when cached: what the run that computed it took (from the last demo.json)

    def __post_init__(self) -> None:
        if self.status == "ran":
            self.computed_s = self.seconds


def _newer(output: Path, inputs: list[Path]) -> bool:
    """``output`` exists and is newer than every existing input."""
    if not output.is_file():
        return False
    t = output.stat().st_mtime
    return all(not p.exists() or p.stat().st_mtime < t for p in inputs)


def five_collaborator_config(preset: str):
    """A test-only world with 4 CAVs + the RSU: frames for Table I's 5-collaborator column (no training)."""
    cfg = preprocess_preset(preset)
    cfg.dataset = f"synthetic-{preset}-n5"
    cfg.max_collaborators = 5
    cfg.world.num_cavs = 4
    cfg.world.seed = cfg.world.seed + 1000
    cfg.world.train_scenes = 0
    cfg.world.val_scenes = 0
    cfg.world.select_scenes = 0  # a test-only world
    cfg.world.test_scenes = min(cfg.world.test_scenes, 4)
    return cfg


def _jobs(cfg: DemoConfig) -> int:
    import os

    return cfg.jobs if cfg.jobs > 0 else max(1, min(4, os.cpu_count() or 1))


def _train_job(tcfg, root: Path, resume: bool) -> float:
    from ..rl.agents import run_train

    t0 = time.perf_counter()
    run_train(tcfg, root, resume=resume)
    return time.perf_counter() - t0


def _observations_job(ocfg, root: Path, five=None) -> float:
    """Table I on the dataset's test frames, or (``five``: a preprocess config) on a 5-collaborator world built
    first; the stage writes its own results."""
    t0 = time.perf_counter()
    if five is not None:
        run_preprocess(five, root)
    run_observations(ocfg, root)
    return time.perf_counter() - t0


def _case_job(ccfg, root: Path) -> float:
    from .case_study import run_case_study

    t0 = time.perf_counter()
    run_case_study(ccfg, root)  # writes its own results (under the lock of its result file)
    return time.perf_counter() - t0


def _eval_job(ecfg, root: Path) -> float:
    from .evaluate import run_eval

    t0 = time.perf_counter()
    run_eval(ecfg, root)  # writes its own results (under the lock of its result file)
    return time.perf_counter() - t0


def _run_jobs(jobs: list[tuple[str, Callable, tuple]], workers: int, progress, label: str
              ) -> dict[str, Any]:
    """Run ``(name, fn, args)`` jobs in ``workers`` spawned processes (in this one when workers == 1); each worker
    opens the caches itself. Returns name -> fn's result, as they finish."""
    out: dict[str, Any] = {}
    if not jobs:
        return out
    task = progress.add(label, len(jobs))
    if workers <= 1 or len(jobs) == 1:
        for name, fn, args in jobs:
            out[name] = fn(*args)
            progress.advance(task, 1, job=name)
        return out
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn"),
                                initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(fn, *args): name for name, fn, args in jobs}
        try:
            for fut in cf.as_completed(futures):
                out[futures[fut]] = worker_result(fut, f"demo, {futures[fut]}")
                progress.advance(task, 1, job=futures[fut])
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    return out


def run_demo(cfg: DemoConfig, cache_root: str | Path = "cache", progress=None,
             on_stage: Callable[[StageRecord], None] | None = None, console=None, *,
             wait: bool = False) -> list[StageRecord]:
    """Run (or skip) every stage; returns the per-stage records (also written to ``results/demo.json``). The demo
    holds its dataset's lock throughout (a second demo on it fails at once, or waits with ``wait``), and each stage
    takes the lock of what it writes."""
    d = DatasetDir(cache_root, cfg.dataset)
    on_wait = (lambda m: console.print(m, highlight=False)) if console is not None else None
    with d.lock("demo", f"the demo of {d.path}", wait=wait, on_wait=on_wait, create=True):
        return _run_demo(cfg, cache_root, progress, on_stage, console)


class _StageLog:
    """The demo's stage records as they happen (``on_stage`` sees each), with a cached stage's earlier computed time."""

    def __init__(self, d: DatasetDir, on_stage):
        self.records: list[StageRecord] = []
        self.on_stage = on_stage
        self.previous: dict[str, dict] = {}
        try:
            self.previous = {s["stage"]: s for s in json.loads(d.result("demo").read_text())["stages"]}
        except (OSError, ValueError, KeyError, TypeError):
            pass

    def emit(self, stage: str, seconds: float, status: str, detail: str = "") -> None:
        prev = self.previous.get(stage)
        computed = prev.get("computed_s") if status == "cached" and prev is not None else None
        rec = StageRecord(stage, seconds, status, detail, computed)
        self.records.append(rec)
        if self.on_stage is not None:
            self.on_stage(rec)

    def record(self, stage: str, t0: float, status: str, detail: str = "") -> None:
        self.emit(stage, time.perf_counter() - t0, status, detail)


def _run_demo(cfg: DemoConfig, cache_root: str | Path, progress, on_stage, console) -> list[StageRecord]:
    from ..perception.pretrain import pretrained_is_current, run_pretrain

    progress = progress or NullProgress()
    root = Path(cache_root)
    d = DatasetDir(root, cfg.dataset)
    log = _StageLog(d, on_stage)
    t_start = time.perf_counter()

    # 1. preprocess
    t0 = time.perf_counter()
    pre = run_preprocess(preprocess_preset(cfg.preset), root, progress=progress)
    log.record("preprocess", t0, "cached" if pre.reused else "ran", f"{pre.summary['frames_total']} frames")

    # 2. pretrain
    t0 = time.perf_counter()
    pcfg = pretrain_preset(cfg.preset)
    pcfg.cache_root = str(root)
    if pretrained_is_current(pcfg):
        log.record("pretrain", t0, "cached")
    else:
        res = run_pretrain(pcfg, console=console, progress=console is not None)
        log.record("pretrain", t0, "ran", f"AP@0.7 full {res.ap['ap70'].get('full_collab', float('nan')):.3f}")

    workers = _jobs(cfg)
    inputs = _train_stage(cfg, root, d, log, progress, workers)  # 3. both agents, K seeds each, and Table I
    _eval_stage(cfg, root, d, log, progress, workers, inputs)  # 4. the grid, 5. short intervals, 6. case study

    # 8. report (always: it only reads)
    write_json(d.result("demo"), _demo_summary(cfg, log.records, time.perf_counter() - t_start, workers))
    t0 = time.perf_counter()
    with d.lock("report", d.path / "report.md"):
        md, page = write_report(d.path)
        log.record("report", t0, "ran", md.name)
        write_json(d.result("demo"), _demo_summary(cfg, log.records, time.perf_counter() - t_start, workers))
        write_report(d.path)  # once more, so the report's stage table has the report's own line
    return log.records


def _train_stage(cfg: DemoConfig, root: Path, d: DatasetDir, log: _StageLog, progress, workers: int) -> list[Path]:
    """Train both agents, K seeds each (the longest first), and Table I beside them (it needs only the features),
    ``workers`` at a time; returns what the evaluations depend on (the features and every agent's checkpoint)."""
    from ..rl.agents import agent_status
    from ..rl.train_config import build_train_config

    features = d.features()
    checkpoints, states = [], {}
    pending: list[tuple[str, Callable[..., float], tuple]] = []  # (name, job, its arguments)
    for reward in REWARD_KINDS:  # every reward kind's default agent
        episodes = cfg.episodes[reward] if cfg.episodes else REWARD_KINDS[reward].default_episodes
        for seed in range(cfg.seeds):
            tcfg = build_train_config(cfg.dataset, {"train": {
                "reward": reward, "bandwidth_khz": cfg.train_bandwidth_khz, "seed": seed,
                "episodes": episodes, "torch_threads": cfg.threads}},
                where="demo [{section}]")
            name = f"train {tcfg.agent_name} seed {seed}"
            states[name] = (agent_status(tcfg, root), tcfg)
            if states[name][0] != "current":
                pending.append((name, _train_job, (tcfg, root, states[name][0] == "partial")))
            checkpoints.append(d.agent(tcfg.agent_name, seed) / AGENT_CHECKPOINT)
    pending.sort(key=lambda j: -j[2][0].train.episodes)
    tables = [("Table I", "observations.json", ObservationConfig(dataset=cfg.dataset), None)]
    if cfg.five_collaborators:
        fcfg = five_collaborator_config(cfg.preset)
        tables.append(("Table I, 5 collaborators", f"observations_{fcfg.dataset}.json",
                       ObservationConfig(dataset=cfg.dataset, frames_from=fcfg.dataset), fcfg))
    table_jobs = []
    for stage, fname, ocfg, five in tables:
        out = d.results / fname
        five_frames = DatasetDir(root, five.dataset).frames if five is not None else None
        if _newer(out, [features] + ([five_frames] if five_frames is not None else [])) and \
                (five_frames is None or five_frames.is_file()):
            log.record(stage, time.perf_counter(), "cached")
        else:
            table_jobs.append(stage)
            pending.append((stage, _observations_job, (ocfg, root, five)))
    done = _run_jobs(pending, workers, progress, f"training {len(states)} agent(s) and Table I, {workers} at a time")
    for name, (status, tcfg) in states.items():
        why = {"stale": ", retrained: the features changed since it was trained",
               "partial": ", resumed"}.get(status, "") if name in done else ""
        log.emit(name, done.get(name, 0.0), "ran" if name in done else "cached",
                 f"{tcfg.train.episodes} episodes{why}")
    for stage in table_jobs:
        log.emit(stage, done[stage], "ran")
    return [features, *checkpoints]


def _eval_stage(cfg: DemoConfig, root: Path, d: DatasetDir, log: _StageLog, progress, workers: int,
                inputs: list[Path]) -> None:
    """The evaluation over the regime grid, at the short sensor intervals, and the case study (``workers`` at a
    time, the 200 ms grid first); each skipped while its results are newer than ``inputs``."""
    from ..scheduling.rewards import default_agents
    from .case_study import CaseStudyConfig
    from .evaluate import EvalConfig
    from .evaluate_names import DEFAULT_METHODS, eval_suffix

    pending: list[tuple[str, Callable[..., float], tuple]] = []  # (name, job, its arguments)
    for interval in [200.0, *cfg.intervals_ms]:
        suffix = eval_suffix(interval)
        bws = list(cfg.bandwidths_khz) if interval == 200 else list(cfg.interval_bandwidths_khz)
        out = d.result(f"eval{suffix}")
        cached = False
        if _newer(out, inputs):
            s = json.loads(out.read_text())
            cached = (s.get("seeds") == cfg.seeds and s.get("bandwidths_khz") == bws
                      and {*DEFAULT_METHODS, *default_agents()} <= set(s.get("methods", {})))
        if not cached:
            ecfg = EvalConfig(dataset=cfg.dataset, bandwidths_khz=bws, interval_ms=interval, seeds=cfg.seeds,
                              workers=1)  # the evaluations themselves run side by side
            pending.append((f"eval {interval:g} ms", _eval_job, (ecfg, root)))
        else:
            log.record(f"eval {interval:g} ms", time.perf_counter(), "cached")
    case_out = d.result("case_study")
    if _newer(case_out, inputs):
        log.record("case study", time.perf_counter(), "cached")
    else:
        pending.append(("case study", _case_job, (CaseStudyConfig(dataset=cfg.dataset), root)))
    pending.sort(key=lambda j: j[0] != "eval 200 ms")  # the longest first
    done = _run_jobs(pending, workers, progress, f"evaluating {len(pending)} setting(s), {workers} at a time")
    for name, seconds in done.items():
        log.emit(name, seconds, "ran")


DEMO_BUDGET_S = 600.0  # the quick preset's study on a 2-core laptop: the goal the demo's times are held against


def _demo_summary(cfg: DemoConfig, records: list[StageRecord], wall_s: float, workers: int) -> dict[str, Any]:
    computed = round(sum(r.computed_s or 0.0 for r in records), 2)
    return {"preset": cfg.preset, "dataset": cfg.dataset, "seeds": cfg.seeds, "jobs": workers,
            "total_s": round(wall_s, 2),  # wall clock: trainings and evaluations overlap when jobs > 1
            "computed_total_s": computed, "budget_s": DEMO_BUDGET_S,
            "within_budget": bool(computed <= DEMO_BUDGET_S),
            "stages": [{"stage": r.stage, "seconds": round(r.seconds, 2), "status": r.status, "detail": r.detail,
                        "computed_s": None if r.computed_s is None else round(r.computed_s, 2)} for r in records]}
