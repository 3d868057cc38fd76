"""``schedcp eval``: every method on every test frame at every bandwidth, paired channel draws, AP@0.5/0.7.

Per method, bandwidth and seed it measures AP@0.5 and AP@0.7 (pooled over the test frames), the average rate of the
scheduled links (Table IV), the final L_det and L_cls (Fig. 8) and the label-free utility summed over the interval
(Fig. 9); over K seeds it reports the mean and a 95% Student-t confidence interval.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import validate_name
from ..data.frames import FramesCache
from ..errors import SchedcpError
from ..locks import LockedError, busy_holder
from ..paths import DatasetDir
from ..perception.ap import ap_from_frame_matches
from ..progress import NullProgress
from ..scheduling.env import EnvConfig, SchedulingEnv
from ..scheduling.oracle import oracle_rollout
from ..scheduling.policies import (
    BOUNDS,
    BUILTIN,
    load_policy,
    method_label,
    names_agent,
    split_alias,
    validate_method_name,
)
from ..scheduling.rewards import default_agents, reward_kind_of_agent
from ..scheduling.rollout import RolloutResult, bound_result, cells_delivered, rollout
from ..scheduling.subchannels import subchannel_agent_name
from ..workers import end_pool, exit_with_parent, worker_result
from .comparisons import label_free_share, paired_comparisons, reference_exceeded
from .detections import BatchFrameMatcher
from .eval_config import EvalConfig
from .eval_outputs import eval_summary, write_eval_outputs
from .evaluate_names import (
    AP_METRICS,
    DEFAULT_METHODS,
    METRICS,
    ORACLE,
    REFERENCES,
    SEARCHES,
    TEACHER,
    eval_suffix,
)
from .provenance import evaluation_inputs
from .significance import BOOTSTRAP_SEED, PooledMatches, Workspace, draw_resamples, replicate_aps


def to_plain(cfg: Any) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(cfg)


def resolve_methods(requested: list[str] | None, agents_dir: Path, subchannels: int = 1) -> list[str]:
    """The methods to run; learned agents need their checkpoint (one-line error naming the command otherwise). With
    K > 1 subchannels the default agents are those trained at K (``schedcp_k2``, ...)."""
    learned = tuple(subchannel_agent_name(a, subchannels) for a in default_agents())  # every reward kind's default
    trained = [m for m in learned if (agents_dir / m).is_dir()]
    if requested is None:
        return [*DEFAULT_METHODS, *trained]
    out = []
    for m in requested:
        alias, target = split_alias(m)
        if ":" in target:
            method_label(m)  # imports the class: a bad import path fails here, before any work
        if alias is not None:
            validate_method_name(alias, "--methods")  # an alias may not shadow a built-in method
        elif ":" in m:  # a plug-in's results go under its class's name: neither a built-in's nor unsafe in a report
            validate_method_name(method_label(m), f"--methods {m}: the class's name")
        else:
            validate_name(m, "--methods")
        if m in learned and m not in trained:
            k_option = "" if subchannels == 1 else f" --subchannels {subchannels}"
            raise SchedcpError(f"--methods {m}: no trained agent in {agents_dir / m}",
                               hint=f"run `schedcp train --reward {reward_kind_of_agent(m, subchannels)}{k_option}` "
                                    "first")
        if m not in BUILTIN and m not in REFERENCES and m not in learned and ":" not in m and split_alias(m)[0] is None:
            if names_agent(m, agents_dir):
                out.append(m)
                continue
            load_policy(m)  # raises the one-line unknown-method error
        out.append(m)
    return out


def check_method_options(methods: list[str], options: dict[str, dict[str, Any]]) -> None:
    """Methods have distinct names, and every ``--method-option NAME.key`` names a method that is run and that takes
    options."""
    labels: dict[str, str] = {}
    for m in methods:
        label = method_label(m)
        if label in labels:
            raise SchedcpError(f"--methods: {labels[label]} and {m} are both named '{label}'",
                               hint="name one of them: NAME=module:Class")
        labels[label] = m
    for name in options:
        if name not in labels:
            raise SchedcpError(f"--method-option {name}.{next(iter(options[name]))}: no method named '{name}' "
                               f"in --methods", hint=f"methods: {', '.join(labels)}")
        target = split_alias(labels[name])[1]
        if not (target in BUILTIN or ":" in target):
            raise SchedcpError(f"--method-option {name}.{next(iter(options[name]))}: '{name}' takes no options")


@dataclass
class EvalResult:
    summary: dict[str, Any]
    per_seed: dict[str, dict[str, np.ndarray]]
    timings_s: dict[str, float]
    paths: list[Path] = field(default_factory=list)  # what :func:`run_eval` wrote (eval.json first)
    # per (method, seed index, bandwidth index): per test frame, {IoU threshold: (scores, is_tp, num_gt)}, what
    # significance.compare_methods takes; and the scene of each test frame (not written to the cache)
    frame_matches: dict[tuple[str, int, int], list] = field(default_factory=dict)
    scene_of_frame: np.ndarray | None = None
    # per (method name, AP metric, bandwidth index): (B, seeds) each seed's AP under the scene resamples
    replicates: dict[tuple[str, str, int], np.ndarray] = field(default_factory=dict)


@dataclass
class SeedResults:
    """What evaluating some (channel seed, bandwidth) cells produced (picklable: it comes back from worker
    processes)."""

    cells: list[tuple[int, int]]  # (seed index into 0..K-1, bandwidth index)
    per_seed: dict[str, dict[str, np.ndarray]]  # method -> metric -> (K, B), NaN outside ``cells``
    frame_matches: dict[tuple[str, int, int], list]  # (method, seed index, bandwidth index) -> per-frame matches
    frame_ids: np.ndarray
    oracle_exact: bool | None
    decodes: tuple[int, int]  # (lookups, decoded)
    # (method, AP metric, bandwidth index, seed index) -> (B,) the seed's AP under each scene resample, computed
    # where the seed was evaluated (the workers share the work; the resamples are the same everywhere)
    replicates: dict[tuple[str, str, int, int], np.ndarray] = field(default_factory=dict)


def evaluation_cells(seeds: int, bandwidths: int, workers: int) -> list[list[tuple[int, int]]]:
    """The (seed index, bandwidth index) cells of an evaluation dealt to ``workers`` processes: whole seeds first
    (each seed's data is loaded once per process that has a cell of it), then the bandwidths of the seeds left over
    round-robin, so that every process gets the same number of cells give or take one (5 seeds of 8 bandwidths on
    2 processes: 20 cells each, not 24 and 16)."""
    workers = max(1, min(int(workers), seeds * bandwidths))
    whole, _ = divmod(seeds, workers)
    parts: list[list[tuple[int, int]]] = [[] for _ in range(workers)]
    for w in range(workers):
        for si in range(w * whole, (w + 1) * whole):
            parts[w].extend((si, b) for b in range(bandwidths))
    rest = [(si, b) for si in range(whole * workers, seeds) for b in range(bandwidths)]
    for i, cell in enumerate(rest):
        parts[i % workers].append(cell)
    return [sorted(p) for p in parts if p]


def evaluate_seeds(cfg: EvalConfig, cache_root: str | Path, methods: list[str], cells: list[tuple[int, int]],
                   progress=None, task=None) -> SeedResults:
    """Every method at the (seed index i, bandwidth index b) ``cells`` (channel seed ``cfg.first_seed + i``,
    bandwidth ``cfg.bandwidths_khz[b]``); each call opens the caches itself, so it runs the same in this process or
    in a worker, and a cell's results do not depend on which other cells the call has."""
    import torch

    progress = progress or NullProgress()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # agents' Q-values on one thread wherever this runs: the same floats in every process
    try:
        return _evaluate_seeds(cfg, Path(cache_root), methods, cells, progress, task)
    finally:
        torch.set_num_threads(threads)


def _record_metrics(ps: dict[str, np.ndarray], row: int, b: int, res: RolloutResult, env: SchedulingEnv,
                    matches: list, bound: bool) -> None:
    """One (seed, bandwidth) cell of every metric of a method's run: AP@0.5 / AP@0.7 from its frame matches, the
    scheduled links' rate (none for a bound), the final losses, the utility, the objects detected, the cells."""
    ap = ap_from_frame_matches(matches, (0.5, 0.7))
    ps["ap50"][row, b] = ap[0.5]
    ps["ap70"][row, b] = ap[0.7]
    ps["rate_mbps"][row, b] = float(np.nanmean(res.rates_mbps)) if not bound else np.nan
    ps["loss_det"][row, b] = float(res.loss_det.mean())
    ps["loss_cls"][row, b] = float(res.loss_cls.mean())
    ps["utility"][row, b] = float(res.utility.mean())
    ps["objects_detected"][row, b] = float(env.objects_detected().mean())
    ps["cells_delivered"][row, b] = float(cells_delivered(res.masks, env.n).mean())


def _evaluate_seeds(cfg: EvalConfig, root: Path, methods: list[str], cells: list[tuple[int, int]], progress, task
                    ) -> SeedResults:
    from ..perception.features import FeaturesCache
    from ..scheduling.data import (
        check_features_match,
        load_scheduling_data,
        teacher_box_tables,
        vehicle_box_tables,
        with_channel_seed,
    )

    d = DatasetDir(root, cfg.dataset)
    frames = FramesCache(d.require_frames())
    fpath = d.features()
    features = FeaturesCache(fpath)
    check_features_match(features, frames, d.detector)  # again in each worker: preprocess or pretrain may have run
    agents_dir = d.agents
    rows_by_frame = {int(fid): int(r) for r, fid in enumerate(features.index)}
    per_seed: dict[str, dict[str, np.ndarray]] = {
        m: {k: np.full((cfg.seeds, len(cfg.bandwidths_khz)), np.nan) for k in METRICS} for m in methods}
    seed_indices = sorted({si for si, _ in cells})
    matcher = BatchFrameMatcher(features, rows_by_frame)  # per test frame: about 2 MB of tables (cls, reg, dir of 2^N)
    frame_matches: dict[tuple[str, int, int], list] = {}
    frame_ids = np.zeros(0, np.int64)
    oracle_exact = None
    vehicles = None
    teacher = None
    loaded = None
    for si in seed_indices:
        seed = cfg.first_seed + si
        if loaded is None:
            loaded = data = load_scheduling_data(features, frames, cfg.split, cfg.channel, seed=seed,
                                                 max_frames=cfg.frames)
        else:  # another seed draws only the links' shadowing again
            data = with_channel_seed(loaded, frames, cfg.channel, seed)
        if data.num_frames == 0:
            raise SchedcpError(f"the {cfg.split} split of {cfg.dataset} has no frames")
        frame_ids = data.frame_ids
        ep_frames = np.arange(data.num_frames)
        rows = np.array([rows_by_frame[int(f)] for f in frame_ids])
        if ORACLE in methods:
            if vehicles is None:  # labels and boxes only: the same for every seed
                vehicles = vehicle_box_tables(features, rows)
            data.vehicle_of_cell, data.box_iou = vehicles
        if TEACHER in methods and teacher is None:  # full collaboration's detections: the same for every seed
            teacher = teacher_box_tables(features, rows)
        # the searches run last: every scheduler's schedule at the same seed and bandwidth is among their candidates
        # (and the label-free reference's among the label-aware one's)
        order = [m for m in methods if m not in SEARCHES] + [m for m in SEARCHES if m in methods]
        for b in sorted(b for s_, b in cells if s_ == si):
            bw = cfg.bandwidths_khz[b]
            # a fresh scheduler per cell: what it computes cannot depend on the cells a process was dealt
            policies = {m: _make_policy(m, agents_dir, seed, data.num_collaborators, cfg.agent_weights, fpath.name,
                                        cfg.method_options) for m in methods if m not in REFERENCES}
            env = SchedulingEnv(data, EnvConfig(interval_ms=cfg.interval_ms, bandwidth_khz=bw, seed=seed,
                                                channel=cfg.channel, subchannels=cfg.subchannels))
            method_runs: dict[str, RolloutResult] = {}  # every scheduler's run: the reference's candidates
            for m in order:
                res = _run_method(m, env, ep_frames, cfg, policies, method_runs, teacher)
                if m == ORACLE:
                    oracle_exact = bool(res.exact)
                matches = matcher.matches_many(data.frame_ids, res.masks)
                frame_matches[(m, si, b)] = matches
                _record_metrics(per_seed[m], si, b, res, env, matches, bound=m in BOUNDS)
                if task is not None:
                    progress.advance(task, 1, seed=seed, bw=f"{bw:g}kHz", method=m)
    features.close()
    resamples = draw_eval_resamples(frames.scene[frame_ids], cfg)
    reps = seed_replicates(frame_matches, methods, cells, resamples)
    return SeedResults(list(cells), per_seed, frame_matches, frame_ids, oracle_exact,
                       (matcher.lookups, matcher.decodes), reps)


def _run_method(m: str, env: SchedulingEnv, ep_frames: np.ndarray, cfg: EvalConfig, policies: dict[str, Any],
                method_runs: dict[str, RolloutResult], teacher: Any) -> Any:
    """Method ``m``'s run at one (seed, bandwidth): a bound from the tables, a reference's search over the schedules
    in ``method_runs`` (Greedy's run first added if missing; a search's result also says whether it was ``exact``),
    or a scheduler's rollout. Every run but the label-aware reference's is added to ``method_runs``, the later
    searches' candidates."""
    if m in BOUNDS:
        return bound_result(env, ep_frames, m)
    if m in SEARCHES:
        if "greedy" not in method_runs:
            method_runs["greedy"] = rollout(env, load_policy("greedy"), ep_frames)
        res = oracle_rollout(env, ep_frames, cfg.oracle, list(method_runs.values()),
                             vehicles=teacher if m == TEACHER else None)
    else:
        res = rollout(env, policies[m], ep_frames)
    if m != ORACLE:
        method_runs[m] = res
    return res


def draw_eval_resamples(scene_of_frame: np.ndarray, cfg: EvalConfig):
    """The scene resamples of an evaluation: the same in every process (a fixed generator)."""
    return draw_resamples(scene_of_frame, cfg.replicates, BOOTSTRAP_SEED)


def seed_replicates(frame_matches: dict[tuple[str, int, int], list], methods: list[str],
                    cells: list[tuple[int, int]], resamples) -> dict[tuple[str, str, int, int], np.ndarray]:
    """The AP under every scene resample of each (seed index, bandwidth index) cell, per method and AP metric;
    identical pools (a bound at every bandwidth, a schedule that no longer matters) are computed once."""
    out: dict[tuple[str, str, int, int], np.ndarray] = {}
    memo: dict[bytes, np.ndarray] = {}
    workspace = Workspace()
    for m in methods:
        for k, thr in AP_METRICS.items():
            for si, b in cells:
                pool = PooledMatches.from_frame_matches([fm[thr] for fm in frame_matches[(m, si, b)]])
                key = b"|".join(a.tobytes() for a in (pool.tp, pool.frame, pool.group_end, pool.num_gt))
                if key not in memo:
                    memo[key] = replicate_aps([pool], resamples, workspace)[:, 0]
                out[(m, k, b, si)] = memo[key]
    return out


def eval_workers(cfg: EvalConfig) -> int:
    """Processes for the seeds: ``cfg.workers``, or one per CPU core (at most 4) when 0; never more than the cores
    or the seeds (the result does not depend on it)."""
    import os

    cores = os.cpu_count() or 1
    n = cfg.workers if cfg.workers > 0 else min(4, cores)
    return max(1, min(n, cfg.seeds, cores))


def run_eval(cfg: EvalConfig, cache_root: str | Path = "cache", progress=None, *, wait: bool = False,
             on_wait=None) -> EvalResult:
    """The eval stage: :func:`evaluate_methods`, then ``results/eval[_<interval>].json`` + ``.csv``, the figures and
    the interval table (:func:`write_eval_outputs`). The result file is locked while the stage runs (a second run
    fails at once, or waits with ``wait``); an unknown method fails before anything is locked or computed."""
    d = DatasetDir(cache_root, cfg.dataset)
    methods = resolve_methods(cfg.methods, d.agents, cfg.subchannels)
    out = d.result(f"eval{eval_suffix(cfg.interval_ms, cfg.split, cfg.subchannels)}")
    from ..scheduling.data import check_inputs_unchanged, inputs_fingerprint

    with d.lock(out.stem, out, wait=wait, on_wait=on_wait):
        inputs = inputs_fingerprint(d)
        result = _evaluate_resolved(cfg, d, methods, progress or NullProgress())
        check_inputs_unchanged(d, inputs, "the evaluation")  # never results that mix two caches
        result.paths = write_eval_outputs(result.summary, d)
    return result


def evaluate_methods(cfg: EvalConfig, cache_root: str | Path = "cache", progress=None) -> EvalResult:
    """Evaluate every method at every bandwidth over ``cfg.seeds`` channel seeds on the test frames (nothing is
    written); the seeds run in worker processes (``cfg.workers``), the result is the same as one after another."""
    d = DatasetDir(cache_root, cfg.dataset)
    return _evaluate_resolved(cfg, d, resolve_methods(cfg.methods, d.agents, cfg.subchannels),
                              progress or NullProgress())


def check_agent_seeds(cfg: EvalConfig, methods: list[str], names: dict[str, str], agents_dir: Path,
                      num_collaborators: int, features_file: str) -> list[dict[str, Any]]:
    """Every evaluated agent seed loaded before any work starts: a missing seed, or one trained at another K, is a
    one-line error; returns the seeds whose training stopped before its planned episodes (evaluated as they are,
    and said so in ``eval.json``'s ``unfinished_agents``)."""
    unfinished = []
    for m in methods:
        if not names_agent(m, agents_dir):
            continue
        for si in range(cfg.seeds):
            holder = busy_holder(agents_dir.parent, f"agent-{m}-seed_{cfg.first_seed + si}")
            if holder:  # its checkpoints are being rewritten: an evaluation would read some weights of a moving run
                raise LockedError(f"--methods {m}: seed {cfg.first_seed + si} is being trained right now by another "
                                  f"schedcp run ({holder})", hint="evaluate it when that training has finished")
            pol = _make_policy(m, agents_dir, cfg.first_seed + si, num_collaborators, cfg.agent_weights, features_file)
            if pol.subchannels != cfg.subchannels:
                raise SchedcpError(f"--methods {m}: trained with {pol.subchannels} subchannel(s) per slot, "
                                   f"evaluated with {cfg.subchannels}",
                                   hint=f"evaluate it with --subchannels {pol.subchannels}")
            done, planned = getattr(pol, "training_episodes", (0, 0))
            if done < planned:
                unfinished.append({"method": names[m], "seed": cfg.first_seed + si, "episodes": done,
                                   "planned_episodes": planned})
    return unfinished


def _evaluate_resolved(cfg: EvalConfig, d: DatasetDir, methods: list[str], progress) -> EvalResult:
    """:func:`evaluate_methods` of a validated config and its resolved methods."""
    from ..perception.features import FeaturesCache
    from ..scheduling.data import check_features_match

    root = d.root
    frames = FramesCache(d.require_frames())
    fpath = d.features()
    features = FeaturesCache(fpath)
    check_features_match(features, frames, d.detector)
    agents_dir = d.agents
    check_method_options(methods, cfg.method_options)  # distinct names, options only for methods that take them
    names = {m: m if m in REFERENCES else method_label(m) for m in methods}  # results go by each method's name
    unfinished = check_agent_seeds(cfg, methods, names, agents_dir, features.num_collaborators, fpath.name)
    seeds = list(range(cfg.first_seed, cfg.first_seed + cfg.seeds))
    inputs = evaluation_inputs(d, frames, fpath.name, {m: seeds for m in methods if names_agent(m, agents_dir)})
    t0 = time.perf_counter()
    n_bw = len(cfg.bandwidths_khz)
    workers = eval_workers(cfg)
    parts = evaluate_seed_groups(cfg, root, methods, workers, progress)
    per_seed = {m: {k: np.full((cfg.seeds, n_bw), np.nan) for k in METRICS} for m in methods}
    frame_matches: dict[tuple[str, int, int], list] = {}
    seed_reps: dict[tuple[str, str, int, int], np.ndarray] = {}
    for part in parts:
        at = tuple(np.array([c[i] for c in part.cells], np.int64) for i in range(2))  # the part's (seed, bandwidth)s
        for m in methods:
            for k in METRICS:
                per_seed[m][k][at] = part.per_seed[m][k][at]
        frame_matches.update(part.frame_matches)
        seed_reps.update(part.replicates)
    frame_ids = parts[0].frame_ids
    n_frames = len(frame_ids)
    oracle_exact = parts[0].oracle_exact
    lookups, decoded = (sum(p.decodes[i] for p in parts) for i in range(2))
    # from here on every method goes by its name
    per_seed = {names[m]: v for m, v in per_seed.items()}
    frame_matches = {(names[m], si, b): v for (m, si, b), v in frame_matches.items()}
    reps = {(names[m], k, b): np.stack([seed_reps[(m, k, b, si)] for si in range(cfg.seeds)], axis=1)
            for m in names for k in AP_METRICS for b in range(n_bw)}
    methods = [names[m] for m in methods]
    scene_of_frame = frames.scene[frame_ids]
    trained = {names[m]: varies_by_seed(m, agents_dir, cfg.method_options.get(names[m])) for m in names}
    t_paired = time.perf_counter()
    paired, scene_intervals = paired_comparisons(per_seed, reps, int(len(np.unique(scene_of_frame))), methods,
                                                 list(cfg.bandwidths_khz), cfg.seeds, trained, cfg.interval_ms)
    paired_s = time.perf_counter() - t_paired
    elapsed = time.perf_counter() - t0
    summary = eval_summary(cfg, methods, per_seed, paired, scene_intervals, n_frames,
                           int(len(np.unique(scene_of_frame))), fpath.name)
    summary["cells_per_collaborator"] = int(features.h5["features/tau0"].shape[-1] ** 2)
    summary["inputs"] = inputs  # what it was computed from, checked by the report (study/provenance.py)
    if unfinished:
        summary["unfinished_agents"] = unfinished
    if ORACLE in methods:
        summary["oracle"] = {**to_plain(cfg.oracle), "exact": oracle_exact,
                             "description": "the label-aware reference: a schedule search on a label-aware proxy of AP, "
                                            "with every evaluated method's schedule among its candidates "
                                            "(docs/scheduling.md); not a deployable scheduler, and a bound on its "
                                            "proxy only, not on AP"}
        summary["headroom"] = {k: paired["methods"][ORACLE][k]["best_heuristic"] for k in AP_METRICS}
        summary["reference_exceeded"] = reference_exceeded(per_seed, methods, list(cfg.bandwidths_khz))
    if TEACHER in methods:
        summary["teacher"] = {
            "description": "the label-free reference: the label-aware reference's search with full collaboration's "
                           "detections in place of the labels (docs/scheduling.md); it knows the channel in advance, "
                           "so it is not deployable either",
            "headroom": {k: paired["methods"][TEACHER][k]["best_heuristic"] for k in AP_METRICS},
            "share_of_headroom": label_free_share(per_seed, reps, list(cfg.bandwidths_khz),
                                                  int(len(np.unique(scene_of_frame))))}
    summary["decodes"] = {"lookups": lookups, "decoded": decoded, "workers": workers}
    summary["elapsed_s"] = elapsed
    summary["paired_s"] = paired_s  # of which the paired comparisons
    features.close()
    return EvalResult(summary, per_seed, {"eval_s": elapsed, "paired_s": paired_s}, frame_matches=frame_matches,
                      scene_of_frame=scene_of_frame, replicates=reps)


def evaluate_seed_groups(cfg: EvalConfig, root: Path, methods: list[str], workers: int, progress) -> list:
    """:func:`evaluate_seeds` of all ``cfg.seeds`` seeds at every bandwidth: in this process, or the cells dealt to
    ``workers`` spawned processes (:func:`evaluation_cells`; the same results; the first part's error is the one
    reported, whichever ends first)."""
    n_bw = len(cfg.bandwidths_khz)
    task = progress.add("evaluating", cfg.seeds * n_bw * len(methods))
    groups = evaluation_cells(cfg.seeds, n_bw, workers)
    plugins = [] if cfg.plugins_in_process else [
        m for m in methods if ":" in split_alias(m)[1]
        and not split_alias(m)[1].startswith(f"{__package__.split('.')[0]}.")]  # not this package's own
    if len(groups) == 1 and not plugins:
        return [evaluate_seeds(cfg, root, methods, groups[0], progress, task)]
    import concurrent.futures as cf
    import multiprocessing as mp

    # a plug-in always runs in a spawned worker, even with one worker: its threads, forks or os._exit cannot hang
    # this process, hold its locks (a spawned worker inherits none of its descriptors) or end it unseen
    shown = ", ".join(plugins[:3]) + (f" and {len(plugins) - 3} more" if len(plugins) > 3 else "")
    hint = (f"a plug-in ({shown}) may have ended its process: evaluate it alone to see (a script that evaluates "
            "plug-ins needs `if __name__ == \"__main__\":`, as every spawned process does)" if plugins else None)
    parts = []
    pool = cf.ProcessPoolExecutor(max_workers=len(groups), mp_context=mp.get_context("spawn"),
                                  initializer=exit_with_parent, initargs=(os.getpid(),))
    try:
        futures = [pool.submit(evaluate_seeds, cfg, str(root), methods, g) for g in groups]
        for i, fut in enumerate(futures):  # in order
            part = worker_result(fut, f"eval worker {i + 1} of {len(groups)}", hint=hint)
            progress.advance(task, len(part.cells) * len(methods))
            parts.append(part)
    finally:
        end_pool(pool)
    return parts


def varies_by_seed(spec: str, agents_dir: Path, options: dict[str, Any] | None = None) -> bool:
    """Whether a method's output varies by training seed (an agent, or a plug-in with a per-seed model), so that its
    comparisons add the between-seed variance (``docs/scheduling.md``, "Paired verdicts"). Built-in schedulers and
    the references are fixed given the channel draw (Random's coin flips are per frame, resampled with the scenes).
    A plug-in is taken as trained where an option holds ``{seed}`` or its class takes ``seed``, unless the class says
    otherwise with a ``trained_per_seed`` attribute."""
    alias, target = split_alias(spec)
    if target in BUILTIN or target in REFERENCES:
        return False
    if ":" not in target:
        return names_agent(target, agents_dir)
    from ..scheduling.policies import _accepts, _import_class

    cls = _import_class(target)
    declared = getattr(cls, "trained_per_seed", None)
    if isinstance(declared, bool):
        return declared
    seeded = any(isinstance(v, str) and "{seed}" in v for v in (options or {}).values())
    return seeded or _accepts(cls, "seed")


def _make_policy(name: str, agents_dir: Path, seed: int, num_collaborators: int, weights: str = "best",
                 features_file: str | None = None, options: dict[str, dict[str, Any]] | None = None):
    """A built-in or imported scheduler (with its ``options``, the evaluation seed passed on), or a trained agent
    (its ``weights``; refused when trained on another features cache than ``features_file``)."""
    if names_agent(name, agents_dir):
        from ..rl.agents import load_agent_policy

        return load_agent_policy(agents_dir / name, seed=seed, num_collaborators=num_collaborators, weights=weights,
                                 features_file=features_file)
    return load_policy(name, seed=seed, options=(options or {}).get(method_label(name), {}))
