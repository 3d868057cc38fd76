"""``schedcp train``: SchedCP (label-free reward) and SchedCP-wl (label reward) on the table-driven environment.

Artifacts in ``cache/<dataset>/agents/<name>/seed_<k>/``, all written atomically every ``checkpoint_every`` episodes
(500 by default), on SIGINT / SIGTERM and at the end: ``checkpoint.pt`` (the agent: weights, optimiser, config and
plain metadata; what eval loads), ``resume.pt`` (the same plus the replay memory and every RNG state, so that
``--resume`` continues the run bit for bit), ``curve.json`` (the validation return every 100 episodes, Fig. 6),
``config.json``; the return curve as PNG in ``cache/<dataset>/agents/<name>/figures/``.

Both ``.pt`` files hold tensors and plain data only and are read with ``torch.load(weights_only=True)``: a cache
never runs code. The features cache an agent was trained on is recorded by its file name (which carries the hash of
the detector and frames cache); paths are never stored, so a copied or moved cache keeps its agents.
"""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..data.frames import FramesCache
from ..errors import CacheError, SchedcpError
from ..io import atomic_path, read_checked_zip, sha256_json, write_json
from ..paths import AGENT_CHECKPOINT, AGENT_CONFIG, AGENT_CURVE, AGENT_RESUME, DatasetDir
from ..progress import NullProgress
from ..scheduling.env import SchedulingEnv, reads_teacher_tables, state_options_of
from ..scheduling.policies import masked_argmax
from ..scheduling.subchannels import num_assignments, stored_subchannels
from ..workers import exit_with_parent, worker_result
from .ddqn import DDQNAgent, DDQNConfig, ReplayMemory, TrainingInterrupted, TrainState, train_ddqn
from .train_config import TrainStageConfig, config_signature, stored_config
from .validation import at_bandwidths, validation_data

AGENT_FORMAT = "schedcp-agent"
RESUME_FORMAT = "schedcp-agent-resume"
AGENT_SCHEMA_VERSION = 2
LEGACY_SCHEMA_VERSIONS = (1,)  # earlier checkpoints: evaluated as they are (they load safely), never resumed


@dataclass
class TrainResult:
    name: str
    seed: int
    agent_dir: Path
    curve: dict[str, Any]
    episodes_per_s: float
    updates_per_s: float
    elapsed_s: float


def agent_dir(cache_root: Path, dataset: str, name: str, seed: int) -> Path:
    """``<cache>/<dataset>/agents/<name>/seed_<seed>/``."""
    return DatasetDir(cache_root, dataset).agent(name, seed)


def run_train(cfg: TrainStageConfig, cache_root: str | Path = "cache", *, resume: bool = False, progress=None,
              on_progress=None, wait: bool = False, on_wait=None, tensorboard: str | Path | None = None) -> TrainResult:
    """Train one DDQN agent; returns where it landed and its curve. ``on_progress(state, metrics)`` is called after
    every block of parallel episodes (metrics: episodes/s, epsilon, loss, the latest validation return);
    ``tensorboard``: a folder that also gets them as TensorBoard events (``<DIR>/<name>/seed_<k>``; the agent is the
    same bytes either way).

    The seed folder is locked while the run writes it: a second run of the same agent and seed fails at once
    (``wait``: waits for the first). ``resume`` continues from ``resume.pt`` exactly where the run stopped."""
    d = DatasetDir(cache_root, cfg.dataset)
    out = d.agent(cfg.agent_name, cfg.seed)
    with d.lock(f"agent-{cfg.agent_name}-seed_{cfg.seed}", out, wait=wait, on_wait=on_wait):
        return _run_train(cfg, d.root, out, resume=resume, progress=progress, on_progress=on_progress,
                          tensorboard=tensorboard)


def train_workers(seeds: int, workers: int) -> int:
    """Processes for ``seeds`` trainings: ``workers``, or one per CPU core when 0; never more than the cores (a
    training is CPU-bound: more processes than cores only share them, each holding its own memory) or the seeds.
    The agents are the same whatever the count."""
    cores = os.cpu_count() or 1
    if workers <= 0:
        workers = cores
    return max(1, min(int(workers), int(seeds), cores))


def _train_in_worker(cfg: TrainStageConfig, cache_root: str, resume: bool, wait: bool,
                     tensorboard: str | None) -> TrainResult:
    return run_train(cfg, cache_root, resume=resume, wait=wait, tensorboard=tensorboard)


def run_train_seeds(cfgs: list[TrainStageConfig], cache_root: str | Path, resume: list[bool], workers: int,
                    *, wait: bool = False, on_done: Callable[[TrainResult], None] | None = None,
                    tensorboard: str | Path | None = None) -> list[TrainResult]:
    """:func:`run_train` of each config (the seeds of one agent), ``workers`` at a time in spawned processes. Each
    training is the same computation as on its own (one torch thread, its own generators): the agents are the same
    bytes as one after another (tested). Results in the order of ``cfgs``; the first failure in that order is raised
    once every started training has stopped (an interrupted one has written its checkpoint)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    results: list[TrainResult] = []
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        tb = None if tensorboard is None else str(tensorboard)
        futures = [pool.submit(_train_in_worker, c, str(cache_root), r, wait, tb)
                   for c, r in zip(cfgs, resume, strict=True)]
        for fut in futures:
            res = worker_result(fut, "train")
            results.append(res)
            if on_done is not None:
                on_done(res)
    return results


def run_data(features, frames, cfg: TrainStageConfig) -> tuple[Any, Any, np.ndarray, str]:
    """What a run of ``cfg`` trains and validates on, as ``schedcp train`` builds it (and ``schedcp bench train
    --config``): the training split's data (with the teacher tables where its reward or its demonstrations read
    them), the validation environment (at its validation bandwidths, scored with its validation weights), the
    validation frames and the split they come from."""
    from ..scheduling.data import load_scheduling_data

    train_data = load_scheduling_data(features, frames, "train", cfg.env.channel, seed=cfg.seed,
                                      teacher=reads_teacher_tables(cfg.env) or cfg.train.demo_episodes > 0)
    val_env, val_frames, val_split = validation_data(features, frames, cfg.env, cfg.train.val_frames)
    return (train_data, at_bandwidths(val_env, cfg.train.val_bandwidths_khz, cfg.train.val_reward_weights),
            val_frames, val_split)


def _run_train(cfg: TrainStageConfig, root: Path, out: Path, *, resume: bool, progress, on_progress,
               tensorboard: str | Path | None = None) -> TrainResult:
    from ..perception.features import FeaturesCache
    from ..scheduling.data import check_features_match

    progress = progress or NullProgress()
    d = DatasetDir(root, cfg.dataset)
    frames = FramesCache(d.require_frames())
    fpath = d.features()
    sig_hash = sha256_json(config_signature(cfg))
    resume_payload = _resume_payload(out, sig_hash, fpath.name) if resume else None  # refused before any work
    features = FeaturesCache(fpath)
    try:
        check_features_match(features, frames, d.detector)  # features of this frames cache and detector only
    except BaseException:
        features.close()
        raise
    train_data, val_env, val_frames, val_split = run_data(features, frames, cfg)
    features.close()
    if train_data.num_frames == 0:
        raise SchedcpError(f"the training split of {cfg.dataset} has no frames",
                           hint="run `schedcp preprocess` with a world that has training scenes")
    env = SchedulingEnv(train_data, cfg.env)

    agent = state = None
    if resume_payload is not None:
        agent = DDQNAgent(env.obs_dim, env.num_actions, cfg.train.ddqn, seed=cfg.seed)
        state = _restore(resume_payload, agent, env.obs_dim, cfg.train.ddqn, out / AGENT_RESUME)

    def save(agent: DDQNAgent, st: TrainState) -> None:
        save_agent(out, cfg, sig_hash, fpath.name, env.obs_dim, env.num_actions, agent, st, val_split, len(val_frames))

    on_demonstrations = _demonstrations_bar(progress, cfg)
    task = progress.add(f"training {cfg.agent_name} (seed {cfg.seed})", cfg.train.episodes)
    if state is not None:
        progress.advance(task, state.episode)
    last = [state.episode if state else 0]
    events = None
    if tensorboard is not None:
        from .tensorboard import TrainingEvents, run_log_dir

        events = TrainingEvents(run_log_dir(tensorboard, cfg.agent_name, cfg.seed),
                                resumed_at=state.episode if state else None)

    def on_block(st: TrainState, m: dict[str, float]) -> None:
        progress.advance(task, st.episode - last[0], eps_s=m["eps_per_s"], eps=m["epsilon"], loss=m["loss"],
                         val=m["val_return"])
        last[0] = st.episode
        if events is not None:
            events(st, m)
        if on_progress is not None:
            on_progress(st, m)

    t0 = time.perf_counter()
    updates0 = agent.updates if agent else 0
    start_episode = state.episode if state else 0
    with _stop_on_signals() as stop:
        try:
            agent, state = train_ddqn(env, val_env, val_frames, cfg.train, seed=cfg.seed, agent=agent, state=state,
                                      on_progress=on_block, on_checkpoint=save, should_stop=stop,
                                      on_demonstrations=on_demonstrations)
        except TrainingInterrupted as exc:
            exc.hint = (f"checkpoint in {out}; continue it exactly with the same command and --resume")
            raise
        finally:
            if events is not None:
                events.close()
    elapsed = time.perf_counter() - t0
    done_eps = state.episode - start_episode
    curve = _curve(cfg, state, val_split, len(val_frames))
    from .plots import plot_training_curves

    plot_training_curves(out.parent)
    return TrainResult(cfg.agent_name, cfg.seed, out, curve,
                       episodes_per_s=done_eps / max(elapsed, 1e-9),
                       updates_per_s=(agent.updates - updates0) / max(elapsed, 1e-9), elapsed_s=elapsed)


def _demonstrations_bar(progress, cfg: TrainStageConfig) -> Callable[[int], None] | None:
    """A progress bar over the run's demonstration episodes (``[train] demo_episodes``), and its callback; None
    without demonstrations."""
    if not cfg.train.demo_episodes:
        return None
    task = progress.add(f"demonstrations of the label-free reference (seed {cfg.seed})", cfg.train.demo_episodes)
    done_before = [0]

    def advance(done: int) -> None:
        progress.advance(task, done - done_before[0])
        done_before[0] = done

    return advance


def _curve(cfg: TrainStageConfig, st: TrainState, val_split: str, val_frames: int) -> dict[str, Any]:
    kept = (f"the mean of the last {cfg.train.average_last} snapshots, every {cfg.train.average_every} episodes"
            if cfg.train.average_last else "the best validation return")
    return {"episodes": list(st.curve_episodes), "val_return": list(st.curve_returns), "reward": cfg.reward,
            "name": cfg.agent_name, "seed": cfg.seed, "val_frames": int(val_frames), "val_split": val_split,
            "bandwidth_khz": cfg.env.bandwidth_khz,
            "kept": {"weights": kept, "episode": int(st.best_episode), "val_return": float(st.best_return)}}


def _save_torch(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` through a buffer, then atomically into place: torch names the archive's folder after the file
    it writes, so saving to the temporary file would put its random name into the bytes."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(buf.getvalue())


def save_agent(out: Path, cfg: TrainStageConfig, sig_hash: str, features_file: str, obs_dim: int, num_actions: int,
               agent: DDQNAgent, st: TrainState, val_split: str, val_frames: int) -> None:
    """Write ``resume.pt``, then ``checkpoint.pt``, ``curve.json`` and ``config.json`` (each atomically). A run
    killed between two of them resumes from ``resume.pt``, which is never older than the checkpoint."""
    meta = {"schema_version": AGENT_SCHEMA_VERSION, "package_version": __version__, "signature_hash": sig_hash,
            "config": stored_config(cfg), "obs_dim": int(obs_dim), "num_actions": int(num_actions),
            "features_file": features_file}
    curve_state = {"episode": int(st.episode), "curve_episodes": [int(e) for e in st.curve_episodes],
                   "curve_returns": [float(v) for v in st.curve_returns], "best_episode": int(st.best_episode),
                   "best_return": float(st.best_return)}
    agent_sd = agent.state_dict()
    meta["best_online"] = st.best_online  # the online weights of the best validation return (tensors)
    resume_payload = {"format": RESUME_FORMAT, **meta, "agent": agent_sd,
                      "state": {**curve_state, "losses": torch.tensor(st.losses, dtype=torch.float64),
                                **({"average_sum": st.average_sum, "average_count": int(st.average_count),
                                    "average_for": int(st.average_for)} if st.average_count else {})},
                      "rng": {"numpy": _pcg64_to_tensor(st.rng_state), "torch": torch.get_rng_state()},
                      "memory": st.memory.state_dict() if st.memory is not None else None}
    _save_torch(out / AGENT_RESUME, resume_payload)
    _save_torch(out / AGENT_CHECKPOINT, {"format": AGENT_FORMAT, **meta, "agent": agent_sd, "state": curve_state})
    write_json(out / AGENT_CURVE, _curve(cfg, st, val_split, val_frames))
    write_json(out / AGENT_CONFIG, {"config": stored_config(cfg), "signature_hash": sig_hash,
                                     "features_file": features_file, "episode": int(st.episode),
                                     "package_version": __version__})


_MASK64 = (1 << 64) - 1


def _pcg64_to_tensor(state: Mapping[str, Any] | None) -> torch.Tensor:
    """numpy's PCG64 state (two 128-bit integers and the buffered 32 bits) as 6 int64 words; empty for none."""
    if state is None:
        return torch.zeros(0, dtype=torch.int64)
    if state.get("bit_generator") != "PCG64":  # pragma: no cover - the generator is always PCG64
        raise TypeError(f"cannot checkpoint the {state.get('bit_generator')} generator")
    s, inc = int(state["state"]["state"]), int(state["state"]["inc"])
    words = np.array([s >> 64, s & _MASK64, inc >> 64, inc & _MASK64, int(state["has_uint32"]),
                      int(state["uinteger"])], dtype=np.uint64)
    return torch.from_numpy(words.view(np.int64).copy())


def _pcg64_from_tensor(t: torch.Tensor) -> dict | None:
    if t.numel() == 0:
        return None
    w = [int(x) for x in t.numpy().astype(np.int64).view(np.uint64)]
    if len(w) != 6:
        raise ValueError("a PCG64 state has 6 words")
    return {"bit_generator": "PCG64", "state": {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]},
            "has_uint32": w[4], "uinteger": w[5]}


def safe_load(path: Path, what: str, fix: str) -> dict[str, Any]:
    """``torch.load(weights_only=True)``: tensors and plain data only. A file holding anything else (a pickled object
    that would run code) is refused without running it; a corrupt one is a one-line error too."""
    data = read_checked_zip(path, what, fix)  # torch checks no CRC: a changed bit is refused here, not loaded
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Weights only load failed" in str(exc) or "weights_only" in str(exc):
            raise CacheError(f"{path}: refused to load the {what}: it holds pickled objects other than tensors and "
                             "plain data (a cache file never runs code)", hint=fix) from None
        raise CacheError(f"{path}: unreadable {what} ({type(exc).__name__})", hint=fix) from None
    except Exception as exc:  # corrupt or truncated file: zip, EOF, runtime errors
        raise CacheError(f"{path}: unreadable {what} ({type(exc).__name__})", hint=fix) from None
    if not isinstance(payload, dict):
        raise CacheError(f"{path}: not a schedcp {what}", hint=fix)
    return payload


def _load_checkpoint(path: Path) -> dict[str, Any]:
    """An agent checkpoint (this schema, or an earlier one that loads safely), validated."""
    fix = "delete it and rerun `schedcp train`"
    payload = safe_load(path, "agent checkpoint", fix)
    version = payload.get("schema_version")
    if version == AGENT_SCHEMA_VERSION and payload.get("format") != AGENT_FORMAT:
        raise CacheError(f"{path}: not a schedcp agent checkpoint", hint=fix)
    if version != AGENT_SCHEMA_VERSION and version not in LEGACY_SCHEMA_VERSIONS:
        raise CacheError(f"{path}: not a schedcp agent checkpoint of schema {AGENT_SCHEMA_VERSION}",
                         hint="rerun `schedcp train`")
    try:
        _check_fields(payload, {"config": dict, "obs_dim": int, "num_actions": int, "agent": dict, "state": dict})
        _check_fields(payload["agent"], {"online": dict})
        _check_fields(payload["config"], {"train": dict})
        _check_fields(payload["config"]["train"], {"ddqn": dict})
    except (KeyError, TypeError) as exc:
        raise CacheError(f"{path}: malformed agent checkpoint ({exc})", hint=fix) from None
    return payload


def _check_fields(d: dict, fields: dict[str, type]) -> None:
    for k, t in fields.items():
        if k not in d:
            raise KeyError(f"no '{k}'")
        if not isinstance(d[k], t) or isinstance(d[k], bool):
            raise TypeError(f"'{k}' is a {type(d[k]).__name__}")


def trained_features(payload: dict[str, Any]) -> str | None:
    """The file name of the features cache an agent was trained on (older checkpoints stored its full path)."""
    name = payload.get("features_file")
    if name is None and payload.get("features_path"):
        name = Path(str(payload["features_path"])).name
    return None if name is None else str(name)


def check_trained_on(payload: dict[str, Any], where: Path, features_file: str, name: str) -> None:
    """Refuse an agent trained on another features cache than the current one (another detector or frames)."""
    trained = trained_features(payload)
    if trained != features_file:
        raise CacheError(f"{where}: agent '{name}' was trained on the features cache {trained}, the current one is "
                         f"{features_file} (`schedcp pretrain` has run since)",
                         hint="retrain it with `schedcp train` (the same options), or `schedcp demo` retrains its "
                              "own agents")


def _resume_payload(out: Path, sig_hash: str, features_file: str) -> dict[str, Any]:
    """The resume state of ``out``, refused (one line) when missing, of another config or of other features."""
    path = out / AGENT_RESUME
    if not path.is_file():
        if (out / AGENT_CHECKPOINT).is_file():
            raise CacheError(f"{out}: the checkpoint holds no resume state (an earlier schedcp wrote it without its "
                             "replay memory)", hint="train afresh without --resume")
        raise CacheError(f"{out / 'checkpoint.pt'}: no checkpoint to resume", hint="run without --resume")
    fix = "train afresh without --resume"
    payload = safe_load(path, "resume state", fix)
    if payload.get("format") != RESUME_FORMAT or payload.get("schema_version") != AGENT_SCHEMA_VERSION:
        raise CacheError(f"{path}: not a schedcp resume state of schema {AGENT_SCHEMA_VERSION}", hint=fix)
    if payload.get("signature_hash") != sig_hash:
        raise SchedcpError(f"--resume: {path} was trained with another config",
                           hint="use the same options, or train afresh without --resume")
    check_trained_on(payload, path, features_file, str(out.parent.name))
    return payload


def _restore(payload: dict[str, Any], agent: DDQNAgent, obs_dim: int, dq: DDQNConfig, path: Path) -> TrainState:
    """Agent, replay memory and RNG states from a resume payload (a malformed one is a one-line error)."""
    try:
        agent.load_state_dict(payload["agent"])
        st = payload["state"]
        memory = ReplayMemory(dq.memory_size, obs_dim)
        if payload.get("memory") is not None:
            memory.load_state_dict(payload["memory"])
        state = TrainState(episode=int(st["episode"]), curve_episodes=[int(e) for e in st["curve_episodes"]],
                           curve_returns=[float(v) for v in st["curve_returns"]],
                           losses=[float(v) for v in st["losses"].tolist()],
                           rng_state=_pcg64_from_tensor(payload["rng"]["numpy"]), memory=memory,
                           best_episode=int(st.get("best_episode", -1)),
                           best_return=float(st.get("best_return", float("-inf"))),
                           best_online=payload.get("best_online"), average_sum=st.get("average_sum"),
                           average_count=int(st.get("average_count", 0)),
                           average_for=int(st.get("average_for", 0)))
        torch.set_rng_state(payload["rng"]["torch"])
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        raise CacheError(f"{path}: malformed resume state ({type(exc).__name__}: {str(exc)[:120]})",
                         hint="train afresh without --resume") from None
    return state


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[Callable[[], str | None]]:
    """While training: SIGINT / SIGTERM ask the loop to checkpoint and stop at the end of its block of episodes (a
    second signal stops at once). Yields the loop's ``should_stop``. Only in the main thread (signals go there)."""
    received: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return

    def handler(signum: int, frame: FrameType | None) -> None:  # frame: unused, the signal API passes it
        if received:
            raise KeyboardInterrupt
        received.append(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: received[0] if received else None
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


class DDQNPolicy:
    """A trained agent as a scheduler: argmax_a Q(s, a) over the open actions (the present collaborators; with K > 1
    subchannels, the assignments to present collaborators)."""

    def __init__(self, agent: DDQNAgent, name: str, subchannels: int = 1, **state_options: bool):
        self.agent = agent
        self.name = name
        self.subchannels = int(subchannels)  # the K it was trained at: its actions are that K's assignments
        self.state_options = state_options_of(state_options)  # the state it was trained on (env.STATE_OPTIONS)
        self.training_episodes = (0, 0)  # (trained, planned): set from its checkpoint by load_agent_policy

    def reset(self, env: Any) -> None:
        if getattr(env, "subchannels", 1) != self.subchannels:
            raise SchedcpError(f"agent '{self.name}' was trained with {self.subchannels} subchannel(s) per slot, the "
                               f"environment has {env.subchannels}",
                               hint=f"evaluate it with --subchannels {self.subchannels}, or train one at that K")
        self.env = env

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        if state_options_of(self.env.cfg) != self.state_options:
            # the environment serves several methods: build this agent's own state from it
            obs = self.env.observation(**self.state_options)
        return masked_argmax(self.agent.q_values(obs), info["action_mask"])





AGENT_WEIGHTS = ("best", "final")  # which weights of a trained agent schedule: best validation return, or the last


def load_agent_policy(name_dir: Path, seed: int = 0, num_collaborators: int | None = None,
                      weights: str = "best", features_file: str | None = None) -> DDQNPolicy:
    """The agent of training seed ``seed`` under ``agents/<name>/``; evaluation pairs agent seed k with channel seed
    k, so a seed that was not trained is an error (never silently another seed's agent). ``features_file``: the
    current features cache's file name, which the agent must have been trained on."""
    d = name_dir / f"seed_{seed}"
    if not (d / AGENT_CHECKPOINT).is_file():
        trained = sorted(int(p.parent.name.split("_", 1)[1]) for p in name_dir.glob("seed_*/checkpoint.pt")
                         if p.parent.name.split("_", 1)[1].isdigit())
        if not trained:
            raise CacheError(f"{name_dir}: no trained checkpoint", hint="run `schedcp train` first")
        have = ", ".join(str(k) for k in trained)
        raise CacheError(f"agent '{name_dir.name}' has no seed {seed} (trained seeds: {have}); evaluation pairs agent "
                         f"seed k with channel seed k",
                         hint=f"train it with `schedcp train --name {name_dir.name} --seeds {seed + 1}` (with the same "
                              f"options), or evaluate with fewer --seeds")
    payload = _load_checkpoint(d / AGENT_CHECKPOINT)
    if features_file is not None:
        check_trained_on(payload, d / AGENT_CHECKPOINT, features_file, name_dir.name)
    cfg = payload["config"]
    k = stored_subchannels(cfg)
    n = collaborators_of(payload["num_actions"], k)
    if n is None:
        raise CacheError(f"{d / AGENT_CHECKPOINT}: {payload['num_actions']} actions fit no number of collaborators at "
                         f"{k} subchannels", hint="delete it and rerun `schedcp train`")
    if num_collaborators is not None and n != num_collaborators:
        raise CacheError(f"{d}: agent trained for {n} collaborators, data has "
                         f"{num_collaborators}", hint="retrain with `schedcp train`")
    if weights not in AGENT_WEIGHTS:
        raise SchedcpError(f"--agent-weights '{weights}': expected {' or '.join(AGENT_WEIGHTS)}")
    try:
        dq = DDQNConfig(**{**cfg["train"]["ddqn"], "hidden": tuple(cfg["train"]["ddqn"]["hidden"])})
        agent = DDQNAgent(payload["obs_dim"], payload["num_actions"], dq)
        agent.load_state_dict(payload["agent"])
        best = payload.get("best_online") or (payload.get("state") or {}).get("best_online")
        if weights == "best" and best:
            # the weights of the highest validation return (validation frames, never the test split)
            agent.online.load_state_dict(best)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CacheError(f"{d / 'checkpoint.pt'}: malformed agent checkpoint ({type(exc).__name__})",
                         hint="delete it and rerun `schedcp train`") from None
    bad = [k for k, v in agent.online.state_dict().items() if not bool(v.isfinite().all())]
    if bad:
        raise CacheError(f"{d / 'checkpoint.pt'}: the agent's {weights} weights are not finite ({bad[0]} holds NaN "
                         "or inf); they are not evaluated", hint="delete the agent and rerun `schedcp train`")
    # stored_config: the run's fields at the top level (an "env" table also read)
    options = state_options_of(cfg.get("env", cfg))
    from ..scheduling.env import state_dim

    want = state_dim(n, **options)
    if want != payload["obs_dim"]:
        on = ", ".join(f"{k}={v}" for k, v in options.items())
        raise CacheError(f"{d / 'checkpoint.pt'}: its network reads {payload['obs_dim']} observations, but its config "
                         f"({on}) gives {want}",
                         hint="the checkpoint does not match its config: delete it and rerun `schedcp train`")
    policy = DDQNPolicy(agent, name_dir.name, subchannels=k, **options)
    policy.training_episodes = training_episodes(payload)
    return policy


def training_episodes(payload: dict[str, Any]) -> tuple[int, int]:
    """(episodes trained, episodes the run was configured for) of an agent checkpoint: fewer trained means a run
    that stopped early (killed, interrupted) and was not resumed."""
    try:
        return int(payload["state"]["episode"]), int(payload["config"]["train"]["episodes"])
    except (KeyError, TypeError, ValueError):
        return 0, 0


def collaborators_of(num_actions: int, subchannels: int) -> int | None:
    """N from a Q-network's A = C(N + K - 1, K) outputs at K subchannels (None when no N gives A)."""
    if subchannels == 1:
        return int(num_actions)
    for n in range(1, int(num_actions) + 1):
        if num_assignments(n, subchannels) == num_actions:
            return n
    return None


def agent_status(cfg: TrainStageConfig, cache_root: str | Path = "cache") -> str:
    """``current``: a checkpoint of this config trained for ``cfg.train.episodes`` on the current features cache;
    ``partial``: the same, fewer episodes, with its resume state (resume it); ``stale``: this config trained on
    another features cache (`schedcp pretrain` has run since: train afresh); ``missing``: anything else."""
    root = Path(cache_root)
    out = agent_dir(root, cfg.dataset, cfg.agent_name, cfg.seed)
    ckpt = out / AGENT_CHECKPOINT
    if not ckpt.is_file():
        return "missing"
    try:
        payload = _load_checkpoint(ckpt)
        features_file = DatasetDir(root, cfg.dataset).features().name
    except CacheError:
        return "missing"
    if payload.get("signature_hash") != sha256_json(config_signature(cfg)):
        return "missing"
    if trained_features(payload) != features_file:
        return "stale"
    done = int(payload.get("state", {}).get("episode", 0))
    if done >= cfg.train.episodes:
        return "current"
    return "partial" if (out / AGENT_RESUME).is_file() else "missing"
