"""Validation as ``schedcp train`` does it, for every trainer: the greedy return on fixed validation frames.

``schedcp train`` validates every ``val_every`` episodes on the validation split (80 frames of the quick preset's 8
validation scenes, their paired channel draws under seed + 10,000, never the test split) and keeps the weights of the
best return; ``schedcp eval`` schedules with those. :func:`validation_data` builds exactly that split and channel for
any trainer (``schedcp train`` included: one home), :class:`Validator` scores any Q-function on it, and
:class:`BestNetwork` validates a trainer's own loop every N episodes and keeps the best network in the format of
:mod:`schedcp_cli.rl.plugins` (so ``QNetworkScheduler`` evaluates it); :func:`sb3_best_validation` is the same as a
Stable-Baselines3 callback.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..data.frames import SPLIT_CODES
from ..scheduling.env import EnvConfig, SchedulingEnv, reads_teacher_tables
from ..scheduling.policies import masked_argmax
from ..scheduling.rewards import RewardConfig
from .ddqn import AtBandwidths
from .train_config import VALIDATION_SEED_OFFSET

DEFAULT_VALIDATION_FRAMES = 80


def validation_data(features, frames, env_cfg: EnvConfig, max_frames: int = DEFAULT_VALIDATION_FRAMES):
    """(validation environment, its frames, the split's name) of a run with ``env_cfg`` (its seed k): the val split
    (the training split where a world has none), at most ``max_frames`` frames, channel seed k + 10,000."""
    from ..scheduling.data import load_scheduling_data

    val_seed = VALIDATION_SEED_OFFSET + env_cfg.seed
    split = "val" if len(features.rows(SPLIT_CODES["val"])) else "train"
    data = load_scheduling_data(features, frames, split, env_cfg.channel, seed=val_seed, max_frames=max_frames,
                                teacher=reads_teacher_tables(env_cfg))
    env = SchedulingEnv(data, dataclasses.replace(env_cfg, seed=val_seed))
    return env, np.arange(data.num_frames), split


def selection_split(features) -> str:
    """The split that decides between finished candidates (agents, settings, checkpoints): ``select`` where the
    world has one (sized to resolve small differences: ``schedcp selection-size``), else ``val``, else ``train``;
    never ``test`` (docs/training.md, "Which split decides")."""
    for split in ("select", "val"):
        if len(features.rows(SPLIT_CODES[split])):
            return split
    return "train"


def at_bandwidths(env: SchedulingEnv, bandwidths_khz: tuple[float, ...] | list[float],
                  reward_weights: str = "run") -> SchedulingEnv | AtBandwidths:
    """The validation environment, or that environment at several bandwidths on the same frames and channel seed
    (an agent trained over a mixture of bandwidths validates on several; its validation return is the mean over
    them). ``reward_weights`` "paper": score with the paper's weights of the run's reward kind instead of the run's
    own."""
    cfg = env.cfg if reward_weights == "run" else dataclasses.replace(env.cfg, rewards=RewardConfig())
    if not bandwidths_khz:
        return env if cfg is env.cfg else SchedulingEnv(env.data, cfg)
    return AtBandwidths(SchedulingEnv(env.data, cfg), tuple(float(bw) for bw in bandwidths_khz))


def one_env_per_bandwidth(val: AtBandwidths) -> list[SchedulingEnv]:
    """The plain form of :class:`AtBandwidths`: one environment per bandwidth (the mean of their greedy returns is
    the batch's validation return)."""
    return [SchedulingEnv(val.env.data, dataclasses.replace(val.env.cfg, bandwidth_khz=bw))
            for bw in val.bandwidths_khz]


def greedy_return_of(q_values: Callable[[np.ndarray], np.ndarray], env: Any, frames: np.ndarray) -> float:
    """Mean undiscounted return over ``frames`` of acting greedily on ``q_values(obs) -> (E, N)``, absent
    collaborators masked (the validation curve of Fig. 6)."""
    obs, info = env.reset(frames)
    total = np.zeros(len(frames))
    done = False
    while not done:
        obs, r, done, info = env.step(masked_argmax(np.asarray(q_values(obs), np.float64), info["action_mask"]))
        total += r
    return float(total.mean())


class Validator:
    """The validation return of any Q-function, on the frames and draws ``schedcp train`` validates on."""

    def __init__(self, env: Any, frames: np.ndarray):
        self.env, self.frames = env, np.asarray(frames)

    @classmethod
    def from_cache(cls, cache_root: str | Path, dataset: str, env_cfg: EnvConfig,
                   max_frames: int = DEFAULT_VALIDATION_FRAMES) -> Validator:
        from ..scheduling.data import open_scheduling_caches

        with open_scheduling_caches(cache_root, dataset) as (frames, features):
            env, val_frames, _ = validation_data(features, frames, env_cfg, max_frames)
        return cls(env, val_frames)

    def score(self, q_values: Callable[[np.ndarray], np.ndarray]) -> float:
        return greedy_return_of(q_values, self.env, self.frames)


def sb3_best_validation(validator: Validator | None, every_episodes: int, slots: int, num_envs: int,
                        out: str | Path | None, collaborators: int, quantiles: int = 1, events: Any = None):
    """A Stable-Baselines3 callback: every ``every_episodes`` finished episodes, the model's greedy validation return;
    the network of the best return so far saved to ``out`` (:class:`BestNetwork`), the curve in ``callback.curve``
    [(episodes, return)]; with ``events`` (a :class:`~schedcp_cli.rl.tensorboard.LoopEvents`), the returns and,
    after every rollout, SB3's last TD loss, its exploration rate and episodes/s as TensorBoard scalars."""
    import time

    from stable_baselines3.common.callbacks import BaseCallback

    keeper = BestNetwork(validator, every_episodes, out, collaborators, "stable-baselines3", quantiles)
    keeper.events = events
    started = [0.0]
    last_loss: list[float | None] = [None]  # SB3's latest "train/loss", caught as its logger records it

    class SB3BestValidation(BaseCallback):
        keeps = keeper

        @property
        def curve(self) -> list[tuple[int, float]]:
            return keeper.curve

        @property
        def best(self) -> float:
            return keeper.best

        def _net(self):
            return self.model.policy.quantile_net if quantiles > 1 else self.model.policy.q_net

        def _on_training_start(self) -> None:
            started[0] = time.perf_counter()
            if events is not None:
                record = self.model.logger.record

                def catch_loss(key: str, value: Any, *args: Any, **kwargs: Any) -> None:
                    if key == "train/loss":
                        last_loss[0] = float(value)
                    record(key, value, *args, **kwargs)

                self.model.logger.record = catch_loss  # type: ignore[method-assign]
            keeper.after(self.num_timesteps // slots, self._net())

        def _on_step(self) -> bool:
            keeper.after(self.num_timesteps // slots, self._net())
            return True

        def _on_rollout_end(self) -> None:
            if events is not None:
                done = self.num_timesteps // slots
                events.block(done, loss=last_loss[0],
                             epsilon=float(getattr(self.model, "exploration_rate", "nan")),
                             episodes_per_s=done / max(time.perf_counter() - started[0], 1e-9))

    return SB3BestValidation()


class BestNetwork:
    """Validation every ``every_episodes`` finished episodes for a trainer's own loop (TorchRL, Tianshou): the
    greedy validation return of a torch Q-network, and the network of the best return so far saved to ``out``
    (:func:`~schedcp_cli.rl.plugins.save_q_network`). ``validator=None`` validates nothing (a timed run)."""

    def __init__(self, validator: Validator | None, every_episodes: int, out: str | Path | None, collaborators: int,
                 source: str, quantiles: int = 1):
        if every_episodes < 1:
            raise ValueError(f"every_episodes {every_episodes}: expected at least 1")
        self.validator, self.every, self.out = validator, int(every_episodes), out
        self.collaborators, self.source, self.quantiles = collaborators, source, quantiles
        self.curve: list[tuple[int, float]] = []
        self.best = -np.inf
        self._next_at = 0
        self.events: Any = None  # a tensorboard.LoopEvents: each validation return also as a TensorBoard scalar

    def after(self, episodes: int, net: Any, final: bool = False) -> None:
        """Call after each collection with the episodes finished so far: validates at 0 and each multiple of
        ``every_episodes`` passed since the last call; ``final=True`` (after the last) also at the end, as
        ``schedcp train`` does."""
        if self.validator is None or (self.curve and self.curve[-1][0] == episodes):
            return
        if episodes < self._next_at and not final:
            return
        import torch

        def q_of(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                out = net(torch.as_tensor(np.asarray(obs, np.float32)))
            q = (out[0] if isinstance(out, tuple) else out).numpy()
            return q.reshape(len(q), self.quantiles, -1).mean(1) if self.quantiles > 1 else q

        value = self.validator.score(q_of)
        self.curve.append((int(episodes), value))
        if self.events is not None:
            self.events.validation(int(episodes), value)
        if value > self.best:
            self.best = value
            if self.out is not None:
                from .plugins import q_network_layers, save_q_network

                save_q_network(self.out, q_network_layers(net), collaborators=self.collaborators,
                               quantiles=self.quantiles,
                               source=f"{self.source}, best validation return {value:.4f} at episode {episodes}")
        self._next_at = (int(episodes) // self.every + 1) * self.every

    def summary(self) -> dict[str, Any]:
        return {"every_episodes": self.every, "curve": self.curve,
                "best_return": None if not self.curve else self.best}
