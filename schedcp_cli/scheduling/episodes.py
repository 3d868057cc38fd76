"""Where every trainer's episodes come from: one sampler of (frame, channel key) per training episode.

Algorithm 1 draws a new channel for every episode. Every training path takes its episodes from an
:class:`EpisodeSource`: ``schedcp train``, the Gymnasium env and vector env (:mod:`schedcp_cli.scheduling.gym_env`) and
the Stable-Baselines3 ``VecEnv`` (:mod:`schedcp_cli.rl.sb3`). Episode i of stream s gets a frame drawn by the
stream's generator and a channel keyed by (channel seed, i, s) (:func:`~schedcp_cli.scheduling.channel.
episode_channel_rng`), so

- two episodes on one frame see different channels (their indices differ),
- two copies of an environment (two streams) see different channels,
- the same seed gives the same episodes.

Streams: ``schedcp train`` is stream 0 (its channel keys are the ones it always had). An adapter seeded with
``reset(seed=s)`` (Gymnasium; ``VecEnv.seed(s)`` for SB3; copy i of a Gymnasium vector env gets s + i) takes stream
``1 + s``, with its episode count set back to 0; unseeded, it takes a stream from its own random generator.
Evaluation and validation never use a source: they replay each frame's paired draw, keyed by (seed, frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TRAIN_STREAM = 0  # schedcp train's episodes
MAX_STREAM = 2 ** 62


def stream_of_seed(seed: int) -> int:
    """The stream of an adapter seeded with ``seed`` (never ``schedcp train``'s stream 0)."""
    s = int(seed)
    if s < 0:
        raise ValueError(f"seed {seed}: expected a non-negative integer")
    return 1 + s


@dataclass
class EpisodeBatch:
    frames: np.ndarray  # (E,) indices into the data
    episodes: np.ndarray  # (E,) the episodes' indices in the stream: their channel keys
    stream: int


@dataclass
class EpisodeSource:
    """Episodes of one stream: frames from ``rng``, channel keys counting up from ``next_episode``."""

    num_frames: int
    stream: int = TRAIN_STREAM
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    next_episode: int = 0

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError("an episode source needs at least one frame")

    @classmethod
    def seeded(cls, num_frames: int, seed: int) -> EpisodeSource:
        """The stream of an adapter seeded with ``seed``: its frames and channels follow from the seed alone."""
        stream = stream_of_seed(seed)
        return cls(num_frames, stream, np.random.default_rng([stream, 0xE9_50]), 0)

    @classmethod
    def unseeded(cls, num_frames: int, rng: np.random.Generator) -> EpisodeSource:
        """A stream for an adapter nobody seeded, drawn from its own generator."""
        return cls.seeded(num_frames, int(rng.integers(0, MAX_STREAM - 1)))

    def draw(self, count: int) -> EpisodeBatch:
        """The next ``count`` episodes of the stream."""
        frames = self.rng.integers(0, self.num_frames, size=int(count))
        episodes = self.next_episode + np.arange(int(count), dtype=np.int64)
        self.next_episode += int(count)
        return EpisodeBatch(frames, episodes, self.stream)
