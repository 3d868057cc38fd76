"""Training logs as TensorBoard events (``schedcp train --tensorboard DIR``), where SB3 and CleanRL users look for them:
the validation return (the curve of Fig. 6), the TD loss, epsilon and episodes/s, each against the episode.

The events are a view of the run, written outside the cache: nothing the run computes reads them back, so the agent
is the same bytes with or without them (tested). ``tensorboard`` is an optional extra (``pip install -e
".[tensorboard]"``); :func:`require_tensorboard` says so in one line before any work."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..errors import SchedcpError


def require_tensorboard(option: str = "--tensorboard") -> None:
    """A one-line error when the ``tensorboard`` package (which torch's ``SummaryWriter`` needs) is missing."""
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise SchedcpError(f"{option} needs the tensorboard package",
                           hint='pip install -e ".[tensorboard]"') from None


def run_log_dir(log_dir: str | Path, agent_name: str, seed: int) -> Path:
    """One TensorBoard run per agent and seed: ``<DIR>/<agent name>/seed_<seed>``."""
    return Path(log_dir) / agent_name / f"seed_{seed}"


class LoopEvents:
    """TensorBoard scalars of any training loop under one set of tags, so that ``schedcp train`` and the library
    loops (Stable-Baselines3, TorchRL, Tianshou) are read side by side: ``val/return`` at every validation point,
    ``train/loss``, ``train/epsilon`` and ``time/episodes_per_s`` after every block of episodes."""

    def __init__(self, log_dir: str | Path):
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.path = Path(log_dir)
        self.writer = SummaryWriter(log_dir=str(self.path))

    def validation(self, episode: int, value: float) -> None:
        self.writer.add_scalar("val/return", float(value), int(episode))

    def block(self, episode: int, *, loss: float | None, epsilon: float | None, episodes_per_s: float) -> None:
        for tag, value in (("train/loss", loss), ("train/epsilon", epsilon), ("time/episodes_per_s", episodes_per_s)):
            if value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(tag, float(value), int(episode))

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


def loop_events(tensorboard: str | Path | None, run: str, seed: int) -> LoopEvents | None:
    """The events of one library loop's run (``<DIR>/<run>/seed_<seed>``), or None without ``tensorboard``."""
    return None if tensorboard is None else LoopEvents(run_log_dir(tensorboard, run, seed))


class TrainingEvents(LoopEvents):
    """An ``on_progress(state, metrics)`` hook of ``train_ddqn`` that writes :class:`LoopEvents`' scalars: the
    validation return at every validation point, and (after every block of parallel episodes) the mean of the last 50
    TD losses, epsilon and episodes/s. A resumed run appends to the same run folder, from the episode it resumed
    at."""

    def __init__(self, log_dir: str | Path, resumed_at: int | None = None):
        super().__init__(log_dir)
        self._next_val = 0 if resumed_at is None else int(resumed_at) + 1  # the first episode not logged yet

    def __call__(self, state: Any, metrics: dict[str, float]) -> None:
        for ep, ret in zip(state.curve_episodes, state.curve_returns, strict=True):
            if int(ep) >= self._next_val:
                self.validation(int(ep), float(ret))
                self._next_val = int(ep) + 1
        self.block(int(state.episode), loss=metrics["loss"], epsilon=metrics["epsilon"],
                   episodes_per_s=metrics["eps_per_s"])
