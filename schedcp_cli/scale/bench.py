"""Benchmarks measured side by side in one run: ``schedcp bench env``, ``train``, ``sweep`` and ``pretrain``."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..data.frames import FramesCache
from ..errors import SchedcpError
from ..paths import DatasetDir
from ..perception.config import pretrain_preset
from ..scheduling.channel import ChannelConfig
from ..scheduling.env import EnvConfig, SchedulingEnv
from ..study.detections import BatchFrameMatcher, FrameMatcher
from .sweep import SweepConfig, require_ray, run_sweep


def _load(cache_root: Path, dataset: str, split: str, frames_cap: int | None, seed: int = 0):
    """The frames cache, the (open) features cache and the scheduling data of ``split``."""
    from ..scheduling.data import load_scheduling_data, open_dataset_caches

    frames, features = open_dataset_caches(DatasetDir(cache_root, dataset))
    data = load_scheduling_data(features, frames, split, ChannelConfig(), seed=seed, max_frames=frames_cap)
    return frames, features, data


def round_robin_actions(env: SchedulingEnv, frames: np.ndarray, steps: int) -> list[np.ndarray]:
    """The actions of ``steps`` slots of round robin on ``frames``: collaborator t mod N in slot t; with K > 1
    subchannels, subchannel s of slot t to collaborator (tK + s) mod N."""
    k = env.subchannels
    out = []
    for t in range(steps):
        if k == 1:
            out.append(np.full(len(frames), t % env.n))
            continue
        counts = np.bincount((t * k + np.arange(k)) % env.n, minlength=env.n)
        out.append(np.broadcast_to(env.action_of(counts[None]), (len(frames),)).copy())
    return out


def _time_steps(env: SchedulingEnv, frames: np.ndarray, steps: int) -> float:
    """Seconds for ``steps`` slots of round-robin scheduling on ``frames`` (one episode each), reset excluded."""
    actions = round_robin_actions(env, frames, steps)
    env.reset(frames)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return time.perf_counter() - t0


def bench_env(cache_root: Path, dataset: str = "synthetic-quick", frames: int = 8, steps: int = 40,
              repeats: int = 5, batch: int = 512, subchannels: tuple[int, ...] = ()) -> dict[str, Any]:
    """Table-driven vs direct environment on the same frames, side by side; env-steps/s, median of ``repeats``.

    Each repeat times the direct mode on ``frames`` episodes and the table mode on ``batch`` episodes (its natural
    batched use), both for ``steps`` slots. It also checks that the two give the same tau_e^t (max |difference|).
    ``subchannels``: the table mode also at each of these K > 1 (round robin K at a time), in the same run, with its
    steps/s relative to K = 1's."""
    from ..perception.checkpoint import load_detector
    from ..scheduling.direct import DirectSchedulingEnv

    fc, features, data = _load(cache_root, dataset, "test", None)
    if data.num_frames == 0:
        raise SchedcpError(f"{dataset}: the test split has no frames")
    rows_by_frame = {int(fid): int(r) for r, fid in enumerate(features.index)}
    bundle = load_detector(DatasetDir(cache_root, dataset).detector)
    cfg = EnvConfig()
    table = SchedulingEnv(data, cfg)
    direct = DirectSchedulingEnv(data, cfg, bundle.model, features, rows_by_frame)
    f_direct = np.arange(min(frames, data.num_frames))
    f_table = np.arange(batch) % data.num_frames
    steps = min(steps, cfg.slots)
    # correctness on the same episodes, after warming the direct mode's per-frame inputs
    table.reset(f_direct)
    direct.reset(f_direct)
    max_diff = 0.0
    for k in range(steps):
        a = np.full(len(f_direct), k % table.n)
        table.step(a)
        direct.step(a)
        max_diff = max(max_diff, float(np.abs(table.tau_e - direct.tau_e).max()),
                       float(np.abs(table.l_det - direct.l_det).max() / max(np.abs(table.l_det).max(), 1e-9)))
    # all table repeats, then all direct repeats: torch's worker threads keep spinning for a while after the
    # network ran, which would slow a numpy run placed right after it
    ks = [k for k in subchannels if k != 1]
    envs = {k: SchedulingEnv(data, dataclasses.replace(cfg, subchannels=k)) for k in ks}
    t_tab, t_k = [], {k: [] for k in ks}  # type: ignore[var-annotated]
    for _ in range(repeats):  # K = 1 and every K > 1 in turn within each repeat: the same machine load for each
        t_tab.append(len(f_table) * steps / _time_steps(table, f_table, steps))
        for k in ks:
            t_k[k].append(len(f_table) * steps / _time_steps(envs[k], f_table, steps))
    t_dir = [len(f_direct) * steps / _time_steps(direct, f_direct, steps) for _ in range(repeats)]
    features.close()
    tab, dirr = float(np.median(t_tab)), float(np.median(t_dir))
    out: dict[str, Any] = {"table_steps_per_s": tab, "direct_steps_per_s": dirr, "ratio": tab / dirr,
                           "table_batch": int(len(f_table)), "direct_episodes": int(len(f_direct)), "steps": steps,
                           "repeats": repeats, "max_abs_difference": max_diff, "frames": int(data.num_frames)}
    if ks:
        out["subchannels"] = {str(k): {"table_steps_per_s": float(np.median(t_k[k])),
                                       "slowdown_vs_k1": tab / float(np.median(t_k[k])),
                                       "actions": envs[k].num_actions} for k in ks}
    return out


def bench_train(cache_root: Path, dataset: str = "synthetic-quick", episodes: int = 3000, reward: str = "label-free",
                parallel: int | None = None, threads: int = 1, fused: bool = False,
                val_every: int | None = None) -> dict[str, Any]:
    """Training throughput at the paper's settings (one update per episode, batch 64, 40 slots) on ``dataset``
    (validation every ``val_every`` episodes, default ``schedcp train``'s)."""
    from ..rl.ddqn import DDQNConfig, TrainConfig, train_ddqn
    from ..scheduling.data import load_scheduling_data, open_scheduling_caches

    with open_scheduling_caches(cache_root, dataset) as (frames, features):
        train = load_scheduling_data(features, frames, "train", ChannelConfig())
        val = load_scheduling_data(features, frames, "val" if len(features.rows(1)) else "train", ChannelConfig(),
                                   max_frames=15)
    cfg = EnvConfig(reward=reward)
    tc = TrainConfig(episodes=episodes, torch_threads=threads, ddqn=DDQNConfig(fused=fused))
    if val_every is not None:
        tc.val_every = val_every
    if parallel:
        tc.parallel_episodes = parallel
    env, venv = SchedulingEnv(train, cfg), SchedulingEnv(val, cfg)
    t0 = time.perf_counter()
    agent, state = train_ddqn(env, venv, np.arange(val.num_frames), tc)
    el = time.perf_counter() - t0
    return {"episodes": episodes, "elapsed_s": el, "episodes_per_s": episodes / el, "updates_per_s": agent.updates / el,
            "env_steps_per_s": episodes * cfg.slots / el, "parallel_episodes": tc.parallel_episodes,
            "projected_30000_s": 30000 / (episodes / el), "projected_20000_s": 20000 / (episodes / el),
            "reward": reward, "torch_threads": threads, "update": "fused" if fused else "autograd"}


VALIDATIONS = ("batched", "per-bandwidth")  # how a run validates at several bandwidths (rl/ddqn.py AtBandwidths)


def bench_train_run(cache_root: Path, run: Any, episodes: int, threads: int = 1, fused: bool = False,
                    validation: str = "batched") -> dict[str, Any]:
    """One training of ``run`` (a :class:`~schedcp_cli.rl.train_config.TrainStageConfig`, e.g. a ``--config`` file's)
    as ``schedcp train`` runs it, nothing written: its environment, schedule, validation frames and bandwidths, for
    ``episodes`` episodes; ``validation`` "per-bandwidth" validates on one environment per bandwidth (the plain
    form) instead of one batch."""
    from ..rl.agents import run_data
    from ..rl.ddqn import train_ddqn
    from ..rl.validation import one_env_per_bandwidth
    from ..scheduling.data import open_scheduling_caches

    with open_scheduling_caches(cache_root, run.dataset) as (frames, features):
        train, val, vframes, _ = run_data(features, frames, run)
    if validation == "per-bandwidth" and not isinstance(val, SchedulingEnv):
        val = one_env_per_bandwidth(val)
    tc = dataclasses.replace(run.train, episodes=episodes, torch_threads=threads,
                             ddqn=dataclasses.replace(run.train.ddqn, fused=fused))
    env = SchedulingEnv(train, run.env)
    t0 = time.perf_counter()
    agent, state = train_ddqn(env, val, vframes, tc, seed=run.seed)
    el = time.perf_counter() - t0
    return {"episodes": episodes, "elapsed_s": el, "episodes_per_s": episodes / el, "updates_per_s": agent.updates / el,
            "env_steps_per_s": episodes * run.env.slots / el, "parallel_episodes": tc.parallel_episodes,
            "projected_30000_s": 30000 / (episodes / el), "projected_20000_s": 20000 / (episodes / el),
            f"projected_{run.train.episodes}_s": run.train.episodes / (episodes / el),
            "reward": run.env.reward, "torch_threads": threads, "update": "fused" if fused else "autograd",
            "validation": validation, "best_validation_return": float(state.best_return)}


def bench_train_variants(cache_root: Path, dataset: str = "synthetic-quick", episodes: int = 3000,
                         reward: str = "label-free", threads: Sequence[int] = (1,), updates: Sequence[str] = ("autograd",),
                         repeats: int = 1, run: Any = None, validations: Sequence[str] = ("batched",)
                         ) -> dict[str, Any]:
    """:func:`bench_train` for every (update, threads) variant, the variants interleaved ``repeats`` times in this
    process; each figure is the median over the repeats, ratios are to the first variant. With ``run`` (a
    ``--config`` file's training), :func:`bench_train_run` of it instead, for every (update, threads,
    validation) variant."""
    variants = [(u, c, v) for u in updates for c in threads for v in (validations if run is not None else ("",))]
    runs: dict[tuple[str, int, str], list[dict[str, Any]]] = {v: [] for v in variants}
    for _ in range(repeats):
        for u, c, v in variants:
            if run is not None:
                runs[(u, c, v)].append(bench_train_run(cache_root, run, episodes, threads=c, fused=(u == "fused"),
                                                       validation=v))
            else:
                runs[(u, c, v)].append(bench_train(cache_root, dataset, episodes=episodes, reward=reward, threads=c,
                                                   fused=(u == "fused")))
    med = []
    for variant in variants:
        rs = runs[variant]
        m = dict(rs[0])
        for k in ("elapsed_s", "episodes_per_s", "updates_per_s", "env_steps_per_s",
                  *(k for k in m if k.startswith("projected_"))):
            m[k] = float(np.median([r[k] for r in rs]))
        m["repeats_elapsed_s"] = [r["elapsed_s"] for r in rs]
        med.append(m)
    res = dict(med[0])
    res["runs"] = med
    res["repeats"] = repeats
    res["ratios_to_first"] = [r["episodes_per_s"] / med[0]["episodes_per_s"] for r in med]
    return res


def bench_sweep(cache_root: Path, dataset: str = "synthetic-quick", trials: int = 4, episodes: int = 3000,
                reward: str = "label-free") -> dict[str, Any]:
    """The same ``trials`` trainings (seeds 0..trials-1) as a Ray sweep and one after another in this process, in
    one run: wall times, their ratio, and whether every trial's weights and AP are identical."""
    import shutil

    require_ray()
    root = Path(cache_root).resolve()
    out: dict[str, Any] = {"trials": trials, "episodes": episodes, "reward": reward}
    results: dict[str, dict[int, tuple[Any, Any, Any]]] = {}  # (weights sha256, AP@0.5, AP@0.7) per seed, from JSON
    for backend in ("ray", "sequential"):
        name = f"bench-{backend}"
        shutil.rmtree(DatasetDir(root, dataset).sweep(name), ignore_errors=True)
        for d in DatasetDir(root, dataset).agents.glob(f"sweep-{name}-*"):
            shutil.rmtree(d, ignore_errors=True)
        cfg = SweepConfig(name=name, dataset=dataset, grid={"train.seed": list(range(trials))},
                          base={"train": {"reward": reward, "episodes": episodes},
                                "eval": {"bandwidths_khz": [300.0], "seeds": 1}})
        t0 = time.perf_counter()
        s = run_sweep(cfg, root, backend=backend)
        out[f"{backend}_s"] = time.perf_counter() - t0
        results[backend] = {}
        for t in s["ran"]:
            r = json.loads(DatasetDir(root, dataset).sweep_trial(name, t).read_text())
            seed = r["train_point"]["train.seed"]
            results[backend][seed] = (r["weights_sha256"], r["evals"][0]["metrics"]["ap50"],
                                      r["evals"][0]["metrics"]["ap70"])
    out["speedup"] = out["sequential_s"] / out["ray_s"]
    out["identical"] = results["ray"] == results["sequential"] and len(results["ray"]) == trials
    out["per_trial"] = {str(k): {"ray": results["ray"].get(k), "sequential": results["sequential"].get(k)}
                        for k in range(trials)}
    return out


RL_SCHEDULE_EPISODES = 30_000  # bench rl explores as the first episodes of a full label-free run would
RL_LIBRARIES = ("sb3", "torchrl", "tianshou")


def _library_trainer(library: str, algo: str):
    """The package's training loop of ``library`` (the one its example runs), or a one-line error if missing."""
    if library == "sb3":
        from ..rl.sb3 import require_sb3, train_sb3_dqn

        require_sb3()
        if algo == "qrdqn":
            try:
                import sb3_contrib  # noqa: F401
            except ImportError:
                raise SchedcpError("--algo qrdqn needs sb3-contrib", hint='pip install -e ".[sb3]"') from None
        elif algo != "dqn":
            raise SchedcpError(f"--algo {algo}: expected dqn or qrdqn")

        def run(data, cfg, **kw):
            return train_sb3_dqn(data, cfg, algo=algo, schedule_episodes=max(kw["episodes"], RL_SCHEDULE_EPISODES),
                                 **kw)[1]
        return run
    if library == "torchrl":
        from ..rl.torchrl import require_torchrl, train_torchrl_dqn

        require_torchrl()
        return train_torchrl_dqn
    if library == "tianshou":
        from ..rl.tianshou import require_tianshou, train_tianshou_dqn

        require_tianshou()
        return train_tianshou_dqn
    raise SchedcpError(f"--libraries: unknown library {library!r}; expected {', '.join(RL_LIBRARIES)}")


def bench_rl(cache_root: Path, dataset: str = "synthetic-quick", libraries: tuple[str, ...] = RL_LIBRARIES,
             episodes: int = 1000, envs: int = 100, algo: str = "dqn", reward: str = "label-free", repeats: int = 1,
             seed: int = 0, on_run: Any = None) -> dict[str, Any]:
    """Each RL library's DQN at ``schedcp train``'s settings on its own single-env path and on the batched path
    (``envs`` episodes per step), and ``schedcp train`` on the same number of episodes, side by side in this process,
    runs interleaved (library by library, single then batched, then ``schedcp train``; ``repeats`` rounds): episodes/s
    (median over rounds) and the batched / single ratio of each library. No run validates except ``schedcp train``
    at its first and last episode (a timed run measures training alone). One gradient step per finished episode on
    every path, so the paths differ in how episodes are stepped and collected only. ``on_run(name, run)`` is called
    after each timed run (progress)."""
    if episodes < 1 or envs < 1 or repeats < 1:
        raise SchedcpError("--episodes, --envs and --repeats must be at least 1")
    trainers = {lib: _library_trainer(lib, algo) for lib in dict.fromkeys(libraries)}
    _, features, data = _load(cache_root, dataset, "train", None)
    features.close()
    if data.num_frames == 0:
        raise SchedcpError(f"{dataset}: the training split has no frames")
    cfg = EnvConfig(reward=reward)
    runs: dict[str, list[dict[str, Any]]] = {f"{lib}_{path}": [] for lib in trainers for path in ("single", "batched")}
    runs["schedcp_train"] = []
    for _ in range(repeats):
        for lib, train in trainers.items():
            for path in ("single", "batched"):
                r = train(data, cfg, episodes=episodes, seed=seed, envs=envs, single=path == "single")
                runs[f"{lib}_{path}"].append(r)
                if on_run is not None:
                    on_run(f"{lib}_{path}", r)
        runs["schedcp_train"].append(bench_train(cache_root, dataset, episodes=episodes, reward=reward, threads=1,
                                                 val_every=episodes))
        if on_run is not None:
            on_run("schedcp_train", runs["schedcp_train"][-1])
    med = {k: float(np.median([r["episodes_per_s"] for r in v])) for k, v in runs.items()}
    libs = {lib: {"single_episodes_per_s": med[f"{lib}_single"], "batched_episodes_per_s": med[f"{lib}_batched"],
                  "ratio_batched_to_single": med[f"{lib}_batched"] / med[f"{lib}_single"],
                  "gradient_steps": {p: runs[f"{lib}_{p}"][0]["gradient_steps"] for p in ("single", "batched")}}
            for lib in trainers}
    return {"libraries": libs, "schedcp_train_episodes_per_s": med["schedcp_train"], "algo": algo,
            "reward": reward, "episodes": episodes, "envs": envs, "repeats": repeats, "seed": seed,
            "frames": int(data.num_frames), "runs": runs}


def bench_pretrain(cache_root: Path, dataset: str = "synthetic-quick", preset: str = "quick",
                   threads: Sequence[int] = (2, 1), precisions: Sequence[str] = ("float32", "bfloat16"),
                   data: Sequence[str] = ("inline", "prefetch"), tables: Sequence[str] = ("plain", "fast"),
                   train_frames: int = 32, steps: int = 3, feature_frames: int = 6, repeats: int = 5,
                   loads: Sequence[int] = (0,), compiles: Sequence[str] = ("eager",)) -> dict[str, Any]:
    """``schedcp pretrain``'s training step and feature extraction, frames/s per variant side by side in one run
    (medians of ``repeats``, variants interleaved), ratios to the first variant (float32, inline data, plain tables,
    ``threads[0]`` threads: the code path before the optimisations), and a profile of a training step's stages.
    ``loads``: each variant also beside that many CPU-bound ``nice -n 19`` processes (0: idle), in the same run;
    ``compiles``: the training step eager and with its backbone under ``torch.compile`` (its warm-up holds the
    compile), from the same weights on the same batches, so the last losses compare."""
    from ..perception.throughput import FeatureVariant, TrainVariant
    from ..perception.throughput import bench_pretrain as run

    path = DatasetDir(cache_root, dataset).frames
    if not path.is_file():
        raise SchedcpError(f"{path}: frames cache not found", hint=f"run `schedcp preprocess --preset {preset}` first")
    cfg = pretrain_preset(preset, dataset=dataset)
    tv = [TrainVariant(t, p, d, n, c) for n in loads for c in compiles for p in precisions for d in data
          for t in threads]
    fv = [FeatureVariant(t, p, tb, n) for n in loads for p in precisions for tb in tables for t in threads]
    with FramesCache(path) as frames:
        res = run(frames, cfg, tv, fv, train_frames=train_frames, steps=steps, feature_frames=feature_frames,
                  repeats=repeats)
    res["dataset"] = dataset
    res["load_ratios"] = {key: load_ratios(res[key]) for key in ("train", "features")}
    return res


def load_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each loaded variant's median frames/s over the same variant's idle one (measured in the same run)."""
    keys = ("threads", "precision", "data", "tables", "compile")
    idle = {tuple((k, r[k]) for k in sorted(r) if k in keys): r for r in rows if r["load"] == 0}
    out = []
    for r in rows:
        twin = idle.get(tuple((k, r[k]) for k in sorted(r) if k in keys))
        if r["load"] and twin is not None:
            out.append({"variant": r["variant"], "load": r["load"], "idle_frames_per_s": twin["frames_per_s"],
                        "loaded_frames_per_s": r["frames_per_s"], "ratio": r["frames_per_s"] / twin["frames_per_s"]})
    return out


DECODE_POLICIES = ("round_robin", "max_rate", "greedy")


def bench_decode(cache_root: Path, dataset: str = "synthetic-quick", frames: int = 100,
                 bandwidths_khz: tuple[float, ...] = (25.0, 100.0, 600.0), repeats: int = 3) -> dict[str, Any]:
    """Decoding and AP matching of evaluation's final received sets: the per-frame path
    (:meth:`FrameMatcher.matches`) vs the batched one (:meth:`BatchFrameMatcher.matches_many`) on the same masks
    (three heuristics at three bandwidths on ``frames`` test frames, seed 0), side by side, each repeat with an
    empty memo and the head-output tables already read; the matches are checked equal."""
    from ..scheduling.policies import load_policy
    from ..scheduling.rollout import rollout

    _, features, data = _load(cache_root, dataset, "test", frames)
    if data.num_frames == 0:
        raise SchedcpError(f"{dataset}: the test split has no frames")
    rows = {int(fid): int(r) for r, fid in enumerate(features.index)}
    ep = np.arange(data.num_frames)
    runs = []
    for bw in bandwidths_khz:
        env = SchedulingEnv(data, EnvConfig(bandwidth_khz=bw))
        runs += [rollout(env, load_policy(p), ep).masks for p in DECODE_POLICIES]
    plain, batch = FrameMatcher(features, rows), BatchFrameMatcher(features, rows)
    for r in rows.values():  # the tables read once, outside the timings
        if r in {rows[int(f)] for f in data.frame_ids}:
            batch._frame(r)
            plain._tables, plain._gt = batch._tables, batch._gt
    times: dict[str, list[float]] = {"per_frame": [], "batched": []}
    equal = True
    for _ in range(repeats):
        plain._memo, batch._memo = {}, {}
        t0 = time.perf_counter()
        want = [[plain.matches(f, m) for f, m in zip(data.frame_ids, masks, strict=True)] for masks in runs]
        times["per_frame"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        got = [batch.matches_many(data.frame_ids, masks) for masks in runs]
        times["batched"].append(time.perf_counter() - t0)
        equal &= all(np.array_equal(w[t][0], g[t][0]) and np.array_equal(w[t][1], g[t][1]) and w[t][2] == g[t][2]
                     for ws, gs in zip(want, got, strict=True) for w, g in zip(ws, gs, strict=True) for t in w)
    features.close()
    med = {k: float(np.median(v)) for k, v in times.items()}
    lookups = len(runs) * data.num_frames
    return {"frames": int(data.num_frames), "bandwidths_khz": list(bandwidths_khz), "policies": list(DECODE_POLICIES),
            "lookups": lookups, "decodes": int(plain.decodes // repeats), "repeats": repeats,
            "per_frame_s": med["per_frame"], "batched_s": med["batched"],
            "runs_s": {k: [round(x, 4) for x in v] for k, v in times.items()},
            "per_frame_ms_per_decode": 1000 * med["per_frame"] / max(plain.decodes // repeats, 1),
            "batched_ms_per_decode": 1000 * med["batched"] / max(plain.decodes // repeats, 1),
            "ratio": med["per_frame"] / max(med["batched"], 1e-12), "identical": bool(equal)}


PREPROCESS_LAYOUTS = ("v2xsim", "opencood-binary", "opencood-ascii")


def same_points(a: np.ndarray, b: np.ndarray) -> tuple[bool, float]:
    """Whether two frames caches' points agree to their float16 storage (at most one float16 step apart, as the same
    point transformed through a quaternion or through Euler angles may round), and the largest difference."""
    if a.shape != b.shape:
        return False, float("inf")
    x, y = a.astype(np.float64), b.astype(np.float64)
    diff = np.abs(x - y)
    step = np.spacing(np.maximum(np.abs(x), np.abs(y)).astype(np.float16)).astype(np.float64)
    return bool((diff <= step).all()), float(diff.max()) if diff.size else 0.0


def bench_preprocess(cache_root: Path, dataset: str = "bench-preprocess", preset: str = "quick", scenes: int = 4,
                     layouts: Sequence[str] = PREPROCESS_LAYOUTS, repeats: int = 3) -> dict[str, Any]:
    """Reading a dataset into frames.h5 per layout, side by side in one run: the same synthetic scenes (``scenes``
    of the preset's world) written once in the V2X-Sim layout and in the OpenCOOD one (binary and ASCII PCD), then
    ``schedcp preprocess`` timed on each (``--force``, repeats interleaved, medians); seconds per million points and
    each layout's ratio to the first. The frames caches are checked to hold the same points."""
    import shutil

    from ..config import preprocess_preset
    from ..data.opencood_writer import OpenCOODWriter
    from ..data.preprocess import open_dataset, run_preprocess
    from ..world import generate_world
    from ..world.v2xsim_writer import V2XSimWriter

    base = preprocess_preset(preset)
    world = dataclasses.replace(base.world, train_scenes=scenes, val_scenes=0, test_scenes=0, select_scenes=0)
    work = DatasetDir(cache_root, dataset).path / "layouts"
    shutil.rmtree(work, ignore_errors=True)
    writers: dict[str, V2XSimWriter | OpenCOODWriter] = {
               "v2xsim": V2XSimWriter(work / "v2xsim", world.version),
               "opencood-binary": OpenCOODWriter(work / "opencood-binary", "binary"),
               "opencood-ascii": OpenCOODWriter(work / "opencood-ascii", "ascii")}
    writers = {k: w for k, w in writers.items() if k in layouts}
    for scene in generate_world(world):
        for w in writers.values():
            w.add_scene(scene)
    for w in writers.values():
        w.close()
    times: dict[str, list[float]] = {k: [] for k in writers}
    reads: dict[str, list[float]] = {k: [] for k in writers}
    points: dict[str, int] = {}
    pts: dict[str, np.ndarray] = {}
    for _ in range(repeats):
        for name in writers:
            cfg = dataclasses.replace(base, dataset=f"{dataset}-{name}", dataroot=str(work / name), world=world,
                                      format="v2xsim" if name == "v2xsim" else "opencood")
            t0 = time.perf_counter()  # the reader alone: the layout's index, then every keyframe's files
            ds = open_dataset(cfg, work / name, world.version)[0]
            for _kf in ds.keyframes():
                pass
            reads[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            res = run_preprocess(cfg, cache_root, force=True)
            times[name].append(time.perf_counter() - t0)
            with FramesCache(res.frames_path) as fc:
                pts[name] = np.concatenate([p for i in range(len(fc)) for p in fc.frame(i).points])
            points[name] = len(pts[name])
    first = next(iter(writers))
    same = {k: same_points(pts[first], v) for k, v in pts.items()}
    med = {k: float(np.median(v)) for k, v in times.items()}
    rmed = {k: float(np.median(v)) for k, v in reads.items()}
    rows = [{"layout": k, "points": points[k], "same_points_as_first": same[k][0],
             "max_abs_difference_to_first": same[k][1],
             "read_median_s": rmed[k], "read_runs_s": [round(x, 3) for x in reads[k]],
             "read_s_per_million_points": rmed[k] / max(points[k], 1) * 1e6, "read_ratio_to_first": rmed[k] / rmed[first],
             "preprocess_median_s": med[k], "preprocess_runs_s": [round(x, 3) for x in times[k]],
             "preprocess_s_per_million_points": med[k] / max(points[k], 1) * 1e6,
             "preprocess_ratio_to_first": med[k] / med[first]} for k in writers]
    shutil.rmtree(work, ignore_errors=True)
    return {"preset": preset, "scenes": scenes, "frames": scenes * world.frames_per_scene, "repeats": repeats,
            "layouts": rows}
