"""Tianshou on the batched scheduling environment (``pip install -e ".[tianshou]"``).

Tianshou's vector envs are lists of single environments stepped one by one; :class:`SchedulingTianshouEnv` is the
batched :class:`~schedcp_cli.scheduling.env.SchedulingEnv` itself behind the same interface that Tianshou's
``Collector`` calls (``reset(env_id)``, ``step(action, id)``, ``len``, per-env ``action_space``), so E episodes move by
one numpy step. All E episodes start and end together (one sensor interval is T slots), so the collector always
resets and steps every episode at once; a request for a subset is refused with one line. Episodes come from the one
episode source every trainer uses (:mod:`schedcp_cli.scheduling.episodes`: a fresh channel each, the stream set by
``seed`` or ``reset(seed=...)``), and each info carries ``env_id``, ``frame`` and ``action_mask``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SchedcpError
from ..scheduling.env import OBS_BOUND, EnvConfig, SchedulingData, SchedulingEnv
from ..scheduling.episodes import EpisodeSource


class SchedulingTianshouEnv:
    """``num_envs`` scheduling episodes as one Tianshou vector env over one batched :class:`SchedulingEnv`."""

    is_async = False

    def __init__(self, data: SchedulingData, num_envs: int, config: EnvConfig | None = None, seed: int = 0):
        from gymnasium import spaces

        if num_envs < 1:
            raise SchedcpError(f"num_envs {num_envs}: expected at least 1")
        self.core = SchedulingEnv(data, config)
        self.env_num = int(num_envs)
        self.source = EpisodeSource.seeded(data.num_frames, seed)
        self.action_space = [spaces.Discrete(self.core.n) for _ in range(self.env_num)]
        self.observation_space = [spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
                                  for _ in range(self.env_num)]
        self.waiting_id: list[int] = []
        self.is_closed = False

    def __len__(self) -> int:
        return self.env_num

    def _all(self, ids: Any, what: str) -> None:
        if ids is None:
            return
        ids = np.atleast_1d(np.asarray(ids))
        if sorted(ids.tolist()) != list(range(self.env_num)):
            raise SchedcpError(f"SchedulingTianshouEnv.{what}: episodes {ids.tolist()} of {self.env_num}: all "
                               "episodes of the batched environment start and end together")

    def _infos(self, frames: np.ndarray) -> np.ndarray:
        present = self.core.data.present[np.asarray(frames)]
        return np.array([{"env_id": i, "frame": int(f), "action_mask": present[i].copy()}
                         for i, f in enumerate(frames)], dtype=object)

    def reset(self, env_id: Any = None, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        self._all(env_id, "reset")
        if kwargs.get("seed") is not None:
            self.source = EpisodeSource.seeded(self.core.data.num_frames, int(kwargs["seed"]))
        batch = self.source.draw(self.env_num)
        obs, _ = self.core.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
        return obs, self._infos(batch.frames)

    def step(self, action: Any, id: Any = None) -> tuple[np.ndarray, ...]:
        self._all(id, "step")
        a = np.asarray(action, dtype=np.int64).reshape(-1)
        if a.shape != (self.env_num,) or (a < 0).any() or (a >= self.core.n).any():
            raise SchedcpError(f"SchedulingTianshouEnv.step: expected {self.env_num} actions in [0, {self.core.n})")
        obs, reward, done, _ = self.core.step(a)
        term = np.full(self.env_num, bool(done))
        return obs, reward.astype(np.float64), term, np.zeros(self.env_num, bool), self._infos(self.core.frames)

    def seed(self, seed: int | None = None) -> list[int | None]:
        if seed is not None:
            self.source = EpisodeSource.seeded(self.core.data.num_frames, int(seed))
        return [seed] * self.env_num

    def action_masks(self) -> np.ndarray:
        """(num_envs, N) bool: the collaborators present in each episode's frame."""
        return self.core.data.present[self.core.frames].copy()

    def render(self, **kwargs: Any) -> list[Any]:
        raise SchedcpError("SchedulingTianshouEnv has no rendering")

    def close(self) -> None:
        self.is_closed = True
