"""Gymnasium adapters of the scheduling environment, so any RL library can train a scheduler on it.

- ``SchedulingGymEnv``: one episode (one sensor interval of one frame) as a ``gymnasium.Env``, registered as
  ``schedcp/Scheduling-v0``; observation = eq. (state) (normalised, see :mod:`schedcp_cli.scheduling.env`), action = which
  collaborator transmits (``Discrete(N)``), reward = eq. (reward2) or eq. (reward). The observation is the batched
  environment's own (:meth:`~schedcp_cli.scheduling.env.SchedulingEnv.observation`, clipped to +-OBS_BOUND there), so a policy
  trained here sees in ``schedcp eval`` exactly what it saw in training.
- ``SchedulingVectorEnv``: a ``gymnasium.vector.VectorEnv`` view of the natively batched environment (all
  episodes start and end together; same-step autoreset). For Stable-Baselines3 use :mod:`schedcp_cli.rl.sb3`, a
  ``VecEnv`` of the same batched environment.

Episodes drawn by the adapters (training) get a fresh channel each, keyed by (channel seed, episode count), as
``schedcp train`` does; an episode on a frame named in ``options`` gets that frame's paired draw, the one
``schedcp eval`` uses.

Build either from a :class:`~schedcp_cli.scheduling.env.SchedulingData` or from a cache
(``gymnasium.make("schedcp/Scheduling-v0", cache="cache", dataset="synthetic-quick", split="train")``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from .env import OBS_BOUND, EnvConfig, SchedulingData, SchedulingEnv

ENV_ID = "schedcp/Scheduling-v0"


def _data_from_cache(cache: str, dataset: str, split: str, seed: int, max_frames: int | None) -> SchedulingData:
    from .data import open_split

    return open_split(cache, dataset, split, seed=seed, max_frames=max_frames)


class SchedulingGymEnv(gym.Env):
    """One scheduling episode on a frame drawn from the data (or ``options={"frame": i}``)."""

    metadata = {"render_modes": []}

    def __init__(self, data: SchedulingData | None = None, config: EnvConfig | None = None, *,
                 cache: str | None = None, dataset: str = "synthetic-quick", split: str = "train",
                 max_frames: int | None = None):
        if data is None:
            if cache is None:
                raise ValueError("pass data=SchedulingData or cache=<cache dir>")
            data = _data_from_cache(cache, dataset, split, (config or EnvConfig()).seed, max_frames)
        self.core = SchedulingEnv(data, config)
        n = self.core.n
        self.action_space = spaces.Discrete(n)
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
        self._info: dict[str, Any] = {}
        self._episodes = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._episodes = 0
        if options and "frame" in options:
            frame = int(options["frame"])
            obs, info = self.core.reset(np.array([frame]))  # the paired evaluation draw of this frame
        else:
            frame = int(self.np_random.integers(0, self.core.data.num_frames))
            obs, info = self.core.reset(np.array([frame]), episodes=np.array([self._episodes]))
            self._episodes += 1
        return obs[0], self._public(info, frame)

    def step(self, action):
        obs, reward, done, info = self.core.step(np.array([int(action)]))
        return (obs[0], float(reward[0]), bool(done), False,
                self._public(info, int(self.core.frames[0])))

    def _public(self, info: dict[str, Any], frame: int) -> dict[str, Any]:
        return {"frame": frame, "t": int(info["t"]), "rate_now_bps": info["rate_now_bps"][0].copy(),
                "distance_m": info["distance_m"][0].copy(), "present": info["present"][0].copy()}


class SchedulingVectorEnv(VectorEnv):
    """``num_envs`` episodes stepped together by the batched environment; all end after T slots and reset at once."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, data: SchedulingData, num_envs: int, config: EnvConfig | None = None, seed: int = 0):
        self.core = SchedulingEnv(data, config)
        self.num_envs = int(num_envs)
        self.single_action_space = spaces.Discrete(self.core.n)
        self.single_observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, self.core.n))
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.num_envs, self.core.obs_dim), np.float32)
        self._rng = np.random.default_rng(seed)
        self._episodes = 0

    def _draw(self) -> np.ndarray:
        return self._rng.integers(0, self.core.data.num_frames, size=self.num_envs)

    def _reset_drawn(self) -> tuple[np.ndarray, np.ndarray]:
        frames = self._draw()
        episodes = self._episodes + np.arange(self.num_envs)
        self._episodes += self.num_envs
        obs, _ = self.core.reset(frames, episodes=episodes)
        return obs, frames

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._episodes = 0
        if options and "frames" in options:
            frames = np.asarray(options["frames"])
            obs, _ = self.core.reset(frames)  # the paired evaluation draws of these frames
        else:
            obs, frames = self._reset_drawn()
        return obs, {"frame": frames.copy()}

    def step(self, actions):
        obs, reward, done, _ = self.core.step(np.asarray(actions, dtype=np.int64))
        term = np.full(self.num_envs, done)
        trunc = np.zeros(self.num_envs, bool)
        infos: dict[str, Any] = {"frame": self.core.frames.copy()}
        if done:
            infos["final_obs"] = obs
            obs, _ = self._reset_drawn()
        return obs, reward.astype(np.float64), term, trunc, infos


def register() -> None:
    """Register ``schedcp/Scheduling-v0`` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="schedcp_cli.scheduling.gym_env:SchedulingGymEnv")


register()
