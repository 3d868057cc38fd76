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


class TrainingEvents:
    """An ``on_progress(state, metrics)`` hook of ``train_ddqn`` that writes TensorBoard scalars: ``val/return`` at
    every validation point, and ``train/loss`` (the mean of the last 50 TD losses), ``train/epsilon`` and
    ``time/episodes_per_s`` after every block of parallel episodes. A resumed run appends to the same run folder,
    from the episode it resumed at."""

    def __init__(self, log_dir: str | Path, resumed_at: int | None = None):
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.path = Path(log_dir)
        self.writer = SummaryWriter(log_dir=str(self.path))
        self._next_val = 0 if resumed_at is None else int(resumed_at) + 1  # the first episode not logged yet

    def __call__(self, state: Any, metrics: dict[str, float]) -> None:
        episode = int(state.episode)
        for ep, ret in zip(state.curve_episodes, state.curve_returns, strict=True):
            if int(ep) >= self._next_val:
                self.writer.add_scalar("val/return", float(ret), int(ep))
                self._next_val = int(ep) + 1
        for tag, key in (("train/loss", "loss"), ("train/epsilon", "epsilon"), ("time/episodes_per_s", "eps_per_s")):
            value = float(metrics[key])
            if math.isfinite(value):
                self.writer.add_scalar(tag, value, episode)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
