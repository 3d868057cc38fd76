"""Validation as ``schedcp train`` does it, for every trainer: the greedy return on fixed validation frames.

``schedcp train`` validates every ``val_every`` episodes on the validation split (80 frames of the quick preset's 8
validation scenes, their paired channel draws under seed + 10,000, never the test split) and keeps the weights of the
best return; ``schedcp eval`` schedules with those. :func:`validation_data` builds exactly that split and channel for
any trainer (``schedcp train`` included: one home), :class:`Validator` scores any Q-function on it, and
:class:`SB3BestValidation` is the Stable-Baselines3 callback that validates every N episodes and keeps the best
network in the format of :mod:`schedcp_cli.rl.plugins` (so ``QNetworkScheduler`` evaluates it).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..scheduling.env import EnvConfig, SchedulingEnv
from .train_config import VALIDATION_SEED_OFFSET

DEFAULT_VALIDATION_FRAMES = 80


def validation_data(features, frames, env_cfg: EnvConfig, max_frames: int = DEFAULT_VALIDATION_FRAMES):
    """(validation environment, its frames, the split's name) of a run with ``env_cfg`` (its seed k): the val split
    (the training split where a world has none), at most ``max_frames`` frames, channel seed k + 10,000."""
    from ..scheduling.data import load_scheduling_data

    val_seed = VALIDATION_SEED_OFFSET + env_cfg.seed
    split = "val" if len(features.rows(1)) else "train"
    data = load_scheduling_data(features, frames, split, env_cfg.channel, seed=val_seed, max_frames=max_frames)
    env = SchedulingEnv(data, dataclasses.replace(env_cfg, seed=val_seed))
    return env, np.arange(data.num_frames), split


def greedy_return_of(q_values: Callable[[np.ndarray], np.ndarray], env: Any, frames: np.ndarray) -> float:
    """Mean undiscounted return over ``frames`` of acting greedily on ``q_values(obs) -> (E, N)``, absent
    collaborators masked (the validation curve of Fig. 6)."""
    obs, info = env.reset(frames)
    total = np.zeros(len(frames))
    done = False
    while not done:
        q = np.where(info["present"], np.asarray(q_values(obs), np.float64), -np.inf)
        obs, r, done, info = env.step(np.argmax(q, axis=1))
        total += r
    return float(total.mean())


class Validator:
    """The validation return of any Q-function, on the frames and draws ``schedcp train`` validates on."""

    def __init__(self, env: Any, frames: np.ndarray):
        self.env, self.frames = env, np.asarray(frames)

    @classmethod
    def from_cache(cls, cache_root: str | Path, dataset: str, env_cfg: EnvConfig,
                   max_frames: int = DEFAULT_VALIDATION_FRAMES) -> "Validator":
        from ..scheduling.data import open_scheduling_caches

        with open_scheduling_caches(cache_root, dataset) as (frames, features):
            env, val_frames, _ = validation_data(features, frames, env_cfg, max_frames)
        return cls(env, val_frames)

    def score(self, q_values: Callable[[np.ndarray], np.ndarray]) -> float:
        return greedy_return_of(q_values, self.env, self.frames)


def sb3_best_validation(validator: Validator, every_episodes: int, slots: int, num_envs: int, out: str | Path,
                        collaborators: int, quantiles: int = 1):
    """A Stable-Baselines3 callback: every ``every_episodes`` finished episodes, the model's greedy validation return;
    the network of the best return so far saved to ``out`` (:func:`~schedcp_cli.rl.plugins.save_q_network`), the
    curve in ``callback.curve`` [(episodes, return)]."""
    from stable_baselines3.common.callbacks import BaseCallback

    from .plugins import q_network_layers, save_q_network

    class SB3BestValidation(BaseCallback):
        def __init__(self):
            super().__init__()
            self.curve: list[tuple[int, float]] = []
            self.best = -np.inf
            self.next_at = 0

        def _q(self, obs: np.ndarray) -> np.ndarray:
            import torch

            net = self.model.policy.quantile_net if quantiles > 1 else self.model.policy.q_net
            with torch.no_grad():
                q = net(torch.as_tensor(np.asarray(obs, np.float32))).numpy()
            return q.reshape(len(q), quantiles, -1).mean(1) if quantiles > 1 else q

        def _validate(self) -> None:
            episodes = self.num_timesteps // slots
            value = validator.score(self._q)
            self.curve.append((int(episodes), value))
            if value > self.best:
                self.best = value
                net = self.model.policy.quantile_net if quantiles > 1 else self.model.policy.q_net
                save_q_network(out, q_network_layers(net), collaborators=collaborators, quantiles=quantiles,
                               source=f"stable-baselines3, best validation return {value:.4f} at episode {episodes}")

        def _on_training_start(self) -> None:
            self._validate()
            self.next_at = every_episodes

        def _on_step(self) -> bool:
            if self.num_timesteps // slots >= self.next_at:
                self._validate()
                self.next_at += every_episodes
            return True

    return SB3BestValidation()
