"""Gymnasium adapters of the scheduling environment, so any RL library can train a scheduler on it.

- ``SchedulingGymEnv``: one episode (one sensor interval of one frame) as a ``gymnasium.Env``, registered as
  ``schedcp/Scheduling-v0``; observation = eq. (state) (normalised, see :mod:`schedcp_cli.scheduling.env`), action = which
  collaborator transmits (``Discrete(N)``), reward = eq. (reward2) or eq. (reward). The observation is the batched
  environment's own (:meth:`~schedcp_cli.scheduling.env.SchedulingEnv.observation`, clipped to +-OBS_BOUND there), so a policy
  trained here sees in ``schedcp eval`` exactly what it saw in training.
- ``SchedulingVectorEnv``: a ``gymnasium.vector.VectorEnv`` view of the natively batched environment (all
  episodes start and end together; same-step autoreset). For Stable-Baselines3 use :mod:`schedcp_cli.rl.sb3`, a
  ``VecEnv`` of the same batched environment.

Episodes drawn by the adapters (training) come from the one episode source every trainer uses
(:mod:`schedcp_cli.scheduling.episodes`): a fresh channel each, keyed by (channel seed, episode, stream), the stream
following from the seed given to ``reset`` (copy i of a Gymnasium vector env gets seed + i, so copies never share
channels). An episode on a frame named in ``options`` gets that frame's paired draw, the one ``schedcp eval`` uses.
Absent collaborators are masked: ``info["action_mask"]`` (int8, 1 where the action is allowed), as Gymnasium's
``Discrete.sample(mask=...)`` takes it.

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
from .episodes import EpisodeSource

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
        self.action_space = spaces.Discrete(self.core.num_actions)
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
        self._info: dict[str, Any] = {}
        self.source: EpisodeSource | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:  # a seed fixes the stream: the same seed, the same episodes
            self.source = EpisodeSource.seeded(self.core.data.num_frames, seed)
        elif self.source is None:
            self.source = EpisodeSource.unseeded(self.core.data.num_frames, self.np_random)
        if options and "frame" in options:
            frame = int(options["frame"])
            obs, info = self.core.reset(np.array([frame]))  # the paired evaluation draw of this frame
        else:
            batch = self.source.draw(1)
            frame = int(batch.frames[0])
            obs, info = self.core.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
        return obs[0], self._public(info, frame)

    def step(self, action):
        obs, reward, done, info = self.core.step(np.array([int(action)]))
        return (obs[0], float(reward[0]), bool(done), False,
                self._public(info, int(self.core.frames[0])))

    def _public(self, info: dict[str, Any], frame: int) -> dict[str, Any]:
        return {"frame": frame, "t": int(info["t"]), "rate_now_bps": info["rate_now_bps"][0].copy(),
                "distance_m": info["distance_m"][0].copy(), "present": info["present"][0].copy(),
                "action_mask": info["action_mask"][0].astype(np.int8)}

    def action_masks(self) -> np.ndarray:
        """(A,) bool: the actions open in this episode's frame (K = 1: the collaborators present; the name sb3-contrib's maskable
        algorithms call)."""
        return self.core.action_mask()[0].copy()


class SchedulingVectorEnv(VectorEnv):
    """``num_envs`` episodes stepped together by the batched environment; all end after T slots and reset at once."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, data: SchedulingData, num_envs: int, config: EnvConfig | None = None, seed: int = 0):
        self.core = SchedulingEnv(data, config)
        self.num_envs = int(num_envs)
        self.single_action_space = spaces.Discrete(self.core.num_actions)
        self.single_observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, self.core.num_actions))
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.num_envs, self.core.obs_dim), np.float32)
        self.source = EpisodeSource.seeded(self.core.data.num_frames, seed)

    @property
    def autoreset_mode(self) -> AutoresetMode:
        """Same-step autoreset (also in ``metadata``; wrappers such as TorchRL's ``GymWrapper`` read the attribute)."""
        return AutoresetMode.SAME_STEP

    def _reset_drawn(self) -> tuple[np.ndarray, np.ndarray]:
        batch = self.source.draw(self.num_envs)
        obs, _ = self.core.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
        return obs, batch.frames

    def _infos(self, frames: np.ndarray) -> dict[str, Any]:
        return {"frame": np.asarray(frames).copy(),
                "action_mask": self.core.action_mask(frames).astype(np.int8)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.source = EpisodeSource.seeded(self.core.data.num_frames, seed)
        if options and "frames" in options:
            frames = np.asarray(options["frames"])
            obs, _ = self.core.reset(frames)  # the paired evaluation draws of these frames
        else:
            obs, frames = self._reset_drawn()
        return obs, self._infos(frames)

    def step(self, actions):
        obs, reward, done, _ = self.core.step(np.asarray(actions, dtype=np.int64))
        term = np.full(self.num_envs, done)
        trunc = np.zeros(self.num_envs, bool)
        frames = self.core.frames.copy()
        if done:
            final = obs
            obs, frames = self._reset_drawn()
            infos = self._infos(frames)
            infos["final_obs"] = final
        else:
            infos = self._infos(frames)
        return obs, reward.astype(np.float64), term, trunc, infos

    def action_masks(self) -> np.ndarray:
        """(num_envs, A) bool: the actions open in each episode's frame (K = 1: the collaborators present)."""
        return self.core.action_mask().copy()


def register() -> None:
    """Register ``schedcp/Scheduling-v0`` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="schedcp_cli.scheduling.gym_env:SchedulingGymEnv")


register()
