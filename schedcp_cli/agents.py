"""``schedcp train``: SchedCP (label-free reward) and SchedCP-wl (label reward) on the table-driven environment.

Artifacts in ``cache/<dataset>/agents/<name>/seed_<k>/``: ``checkpoint.pt`` (atomic, every N episodes and at the
end), ``curve.json`` (the validation return every 100 episodes, Fig. 6), ``config.json``; the return curve as PNG in
``cache/<dataset>/agents/<name>/figures/``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import __version__
from .channel import ChannelConfig, validate_bandwidth
from .config import to_dict
from .ddqn import DDQNAgent, DDQNConfig, TrainConfig, TrainState, train_ddqn
from .env import EnvConfig, RewardConfig, SchedulingEnv
from .errors import CacheError, SchedcpError
from .io import atomic_path, sha256_json, write_json
from .progress import NullProgress

REWARDS = ("label-free", "label")
DEFAULT_NAMES = {"label-free": "schedcp", "label": "schedcp_wl"}
DEFAULT_EPISODES = {"label-free": 30_000, "label": 20_000}
AGENT_SCHEMA_VERSION = 1
ADDED_LATER = ((None, "lookahead_feature", False), ("rewards", "label_term", "det"), ("rewards", "lambda_obj", 4.0))


@dataclass
class TrainStageConfig:
    dataset: str = "synthetic-quick"
    reward: str = "label-free"
    name: str | None = None  # default: schedcp / schedcp_wl
    bandwidth_khz: float = 300.0
    interval_ms: float = 200.0
    seed: int = 0
    time_feature: bool = False
    lookahead_feature: bool = False  # Greedy's next-slot gain per link in the state (not in the paper)
    train: TrainConfig = field(default_factory=TrainConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)

    @property
    def agent_name(self) -> str:
        return self.name or DEFAULT_NAMES[self.reward]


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
    return Path(cache_root) / dataset / "agents" / name / f"seed_{seed}"


def config_signature(cfg: TrainStageConfig) -> dict[str, Any]:
    """What must match for ``--resume``: everything but the episode budget and how the arithmetic is run (threads,
    fused or autograd update: the same step up to float rounding)."""
    d = to_dict(cfg)
    d["train"].pop("episodes", None)
    d["train"].pop("checkpoint_every", None)
    d["train"].pop("torch_threads", None)
    d["train"].pop("fused_update", None)
    # options added later are left out at their defaults, so that agents trained before them stay current
    for section, key, default in ADDED_LATER:
        where = d if section is None else d[section]
        if where.get(key) == default:
            where.pop(key, None)
    return d


def run_train(cfg: TrainStageConfig, cache_root: str | Path = "cache", *, resume: bool = False, progress=None,
              on_progress=None) -> TrainResult:
    """Train one DDQN agent; returns where it landed and its curve. ``on_progress(state, metrics)`` is called after
    every block of parallel episodes (metrics: episodes/s, epsilon, loss, the latest validation return)."""
    from .data.frames import FramesCache
    from .perception.features import FeaturesCache
    from .scheduling_data import features_path_for, load_scheduling_data

    progress = progress or NullProgress()
    if cfg.reward not in REWARDS:
        raise SchedcpError(f"--reward '{cfg.reward}': expected one of {', '.join(REWARDS)}")
    validate_bandwidth(cfg.channel, cfg.bandwidth_khz)
    if cfg.train.episodes < 1:
        raise SchedcpError("--episodes must be at least 1")
    root = Path(cache_root)
    ddir = root / cfg.dataset
    if not (ddir / "frames.h5").is_file():
        raise CacheError(f"{ddir / 'frames.h5'}: frames cache not found", hint="run `schedcp preprocess` first")
    frames = FramesCache(ddir / "frames.h5")
    fpath = features_path_for(root, cfg.dataset)
    features = FeaturesCache(fpath)
    cfg.train.seed = cfg.seed
    train_data = load_scheduling_data(features, frames, "train", cfg.channel, seed=cfg.seed)
    val_split = "val" if len(features.rows(1)) else "train"
    val_data = load_scheduling_data(features, frames, val_split, cfg.channel, seed=10_000 + cfg.seed,
                                    max_frames=cfg.train.val_frames)
    features.close()
    if train_data.num_frames == 0:
        raise SchedcpError(f"the training split of {cfg.dataset} has no frames",
                           hint="run `schedcp preprocess` with a world that has training scenes")
    env_cfg = EnvConfig(interval_ms=cfg.interval_ms, bandwidth_khz=cfg.bandwidth_khz, reward=cfg.reward,
                        seed=cfg.seed, time_feature=cfg.time_feature, lookahead_feature=cfg.lookahead_feature,
                        channel=cfg.channel, rewards=cfg.rewards)
    env = SchedulingEnv(train_data, env_cfg)
    val_env = SchedulingEnv(val_data, dataclasses.replace(env_cfg, seed=10_000 + cfg.seed))
    val_frames = np.arange(val_data.num_frames)

    out = agent_dir(root, cfg.dataset, cfg.agent_name, cfg.seed)
    ckpt = out / "checkpoint.pt"
    signature = config_signature(cfg)
    sig_hash = sha256_json(signature)
    agent = state = None
    if resume:
        if not ckpt.is_file():
            raise CacheError(f"{ckpt}: no checkpoint to resume", hint="run without --resume")
        payload = _load_checkpoint(ckpt)
        if payload.get("signature_hash") != sig_hash:
            raise SchedcpError(f"--resume: {ckpt} was trained with another config",
                               hint="use the same options, or train afresh without --resume")
        agent = DDQNAgent(env.obs_dim, env.n, cfg.train.ddqn, seed=cfg.seed)
        agent.load_state_dict(payload["agent"])
        state = TrainState(**payload["state"])

    def save(agent: DDQNAgent, st: TrainState) -> None:
        payload = {"schema_version": AGENT_SCHEMA_VERSION, "package_version": __version__,
                   "signature_hash": sig_hash, "config": to_dict(cfg), "obs_dim": env.obs_dim,
                   "num_actions": env.n, "agent": agent.state_dict(), "state": dataclasses.asdict(st),
                   "features_path": str(fpath)}
        with atomic_path(ckpt) as tmp:
            torch.save(payload, tmp)

    task = progress.add(f"training {cfg.agent_name} (seed {cfg.seed})", cfg.train.episodes)
    if state is not None:
        progress.advance(task, state.episode)
    last = [state.episode if state else 0]

    def on_block(st: TrainState, m: dict[str, float]) -> None:
        progress.advance(task, st.episode - last[0], eps_s=m["eps_per_s"], eps=m["epsilon"], loss=m["loss"],
                         val=m["val_return"])
        last[0] = st.episode
        if on_progress is not None:
            on_progress(st, m)

    t0 = time.perf_counter()
    updates0 = agent.updates if agent else 0
    start_episode = state.episode if state else 0
    agent, state = train_ddqn(env, val_env, val_frames, cfg.train, agent=agent, state=state,
                              on_progress=on_block, on_checkpoint=save)
    elapsed = time.perf_counter() - t0
    done_eps = state.episode - start_episode
    curve = {"episodes": state.curve_episodes, "val_return": state.curve_returns, "reward": cfg.reward,
             "name": cfg.agent_name, "seed": cfg.seed, "val_frames": int(len(val_frames)), "val_split": val_split,
             "bandwidth_khz": cfg.bandwidth_khz}
    write_json(out / "curve.json", curve)
    write_json(out / "config.json", {"config": to_dict(cfg), "signature_hash": sig_hash, "features_path": str(fpath),
                                     "package_version": __version__})
    try:
        from .plots import plot_training_curves

        plot_training_curves(out.parent)
    except ImportError:  # pragma: no cover - matplotlib is a dependency
        pass
    return TrainResult(cfg.agent_name, cfg.seed, out, curve,
                       episodes_per_s=done_eps / max(elapsed, 1e-9),
                       updates_per_s=(agent.updates - updates0) / max(elapsed, 1e-9), elapsed_s=elapsed)


def _load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # corrupt or truncated file
        raise CacheError(f"{path}: unreadable agent checkpoint ({type(exc).__name__})",
                         hint="delete it and rerun `schedcp train`") from None
    if not isinstance(payload, dict) or payload.get("schema_version") != AGENT_SCHEMA_VERSION:
        raise CacheError(f"{path}: not a schedcp agent checkpoint of schema {AGENT_SCHEMA_VERSION}",
                         hint="rerun `schedcp train`")
    return payload


class DDQNPolicy:
    """A trained agent as a scheduler: argmax_a Q(s, a) over the present collaborators."""

    def __init__(self, agent: DDQNAgent, name: str, time_feature: bool, lookahead_feature: bool = False):
        self.agent = agent
        self.name = name
        self.time_feature = time_feature
        self.lookahead_feature = lookahead_feature

    def reset(self, env: Any) -> None:
        self.env = env

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        cfg = self.env.cfg
        if (cfg.time_feature, cfg.lookahead_feature) != (self.time_feature, self.lookahead_feature):
            # the environment serves several methods: build this agent's own state from it
            obs = self.env.observation(self.time_feature, self.lookahead_feature)
        q = self.agent.q_values(obs)
        q = np.where(info["present"], q, -np.inf)
        return np.argmax(q, axis=1)


AGENT_WEIGHTS = ("best", "final")  # which weights of a trained agent schedule: best validation return, or the last


def load_agent_policy(name_dir: Path, seed: int = 0, num_collaborators: int | None = None,
                      weights: str = "best") -> DDQNPolicy:
    """The agent of training seed ``seed`` under ``agents/<name>/``; evaluation pairs agent seed k with channel seed
    k, so a seed that was not trained is an error (never silently another seed's agent)."""
    d = name_dir / f"seed_{seed}"
    if not (d / "checkpoint.pt").is_file():
        trained = sorted(int(p.parent.name.split("_", 1)[1]) for p in name_dir.glob("seed_*/checkpoint.pt")
                         if p.parent.name.split("_", 1)[1].isdigit())
        if not trained:
            raise CacheError(f"{name_dir}: no trained checkpoint", hint="run `schedcp train` first")
        have = ", ".join(str(k) for k in trained)
        raise CacheError(f"agent '{name_dir.name}' has no seed {seed} (trained seeds: {have}); evaluation pairs agent "
                         f"seed k with channel seed k",
                         hint=f"train it with `schedcp train --name {name_dir.name} --seeds {seed + 1}` (with the same "
                              f"options), or evaluate with fewer --seeds")
    payload = _load_checkpoint(d / "checkpoint.pt")
    cfg = payload["config"]
    if num_collaborators is not None and payload["num_actions"] != num_collaborators:
        raise CacheError(f"{d}: agent trained for {payload['num_actions']} collaborators, data has "
                         f"{num_collaborators}", hint="retrain with `schedcp train`")
    if weights not in AGENT_WEIGHTS:
        raise SchedcpError(f"--agent-weights '{weights}': expected {' or '.join(AGENT_WEIGHTS)}")
    dq = DDQNConfig(**{**cfg["train"]["ddqn"], "hidden": tuple(cfg["train"]["ddqn"]["hidden"])})
    agent = DDQNAgent(payload["obs_dim"], payload["num_actions"], dq)
    agent.load_state_dict(payload["agent"])
    best = (payload.get("state") or {}).get("best_online")
    if weights == "best" and best is not None:
        # the weights of the highest validation return (validation frames, never the test split)
        agent.online.load_state_dict(best)
    return DDQNPolicy(agent, name_dir.name, bool(cfg.get("time_feature", False)),
                      bool(cfg.get("lookahead_feature", False)))


def agent_status(cfg: TrainStageConfig, cache_root: str | Path = "cache") -> str:
    """``current``: a checkpoint of this config trained for ``cfg.train.episodes`` on the current features cache;
    ``partial``: the same, fewer episodes (resume it); ``missing``: anything else (train afresh)."""
    from .scheduling_data import features_path_for

    root = Path(cache_root)
    ckpt = agent_dir(root, cfg.dataset, cfg.agent_name, cfg.seed) / "checkpoint.pt"
    if not ckpt.is_file():
        return "missing"
    try:
        payload = _load_checkpoint(ckpt)
        fpath = str(features_path_for(root, cfg.dataset))
    except CacheError:
        return "missing"
    cfg.train.seed = cfg.seed
    if payload.get("signature_hash") != sha256_json(config_signature(cfg)) or payload.get("features_path") != fpath:
        return "missing"
    done = int(payload.get("state", {}).get("episode", 0))
    return "current" if done >= cfg.train.episodes else "partial"
