"""TensorBoard events from every training loop under one set of tags: `schedcp train --tensorboard` (tested with the
CLI in test_train_cli.py) and the Stable-Baselines3, TorchRL and Tianshou loops, each on a small random world."""

from __future__ import annotations

import numpy as np
import pytest
from envdata import random_scheduling_data

pytest.importorskip("tensorboard")
pytest.importorskip("gymnasium")

from schedcp_cli.rl.validation import Validator  # noqa: E402
from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv  # noqa: E402

TAGS = {"val/return", "train/loss", "train/epsilon", "time/episodes_per_s"}


def _trainer(library: str):
    if library == "sb3":
        pytest.importorskip("stable_baselines3")
        from schedcp_cli.rl.sb3 import train_sb3_dqn

        return lambda *a, **k: train_sb3_dqn(*a, **k)[1], "sb3_dqn"
    if library == "torchrl":
        pytest.importorskip("torchrl")
        from schedcp_cli.rl.torchrl import train_torchrl_dqn

        return train_torchrl_dqn, "torchrl_dqn"
    pytest.importorskip("tianshou")
    from schedcp_cli.rl.tianshou import train_tianshou_dqn

    return train_tianshou_dqn, "tianshou_dqn"


@pytest.mark.slow
@pytest.mark.parametrize("library", ["sb3", "torchrl", "tianshou"])
def test_each_library_loop_writes_the_tags_schedcp_train_writes(library, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train, run = _trainer(library)
    data = random_scheduling_data(frames=6, n=3)
    cfg = EnvConfig(interval_ms=20.0)
    validator = Validator(SchedulingEnv(data, cfg), np.arange(3))
    info = train(data, cfg, episodes=400, seed=0, envs=20, validator=validator, val_every=100,
                 tensorboard=tmp_path / "tb")
    assert info["gradient_steps"] > 0  # past the warm-up: the loss was computed
    events = EventAccumulator(str(tmp_path / "tb" / run / "seed_0"))
    events.Reload()
    assert TAGS <= set(events.Tags()["scalars"])
    curve = info["validation"]["curve"]
    val = events.Scalars("val/return")
    assert [e.step for e in val] == [ep for ep, _ in curve]
    assert [e.value for e in val] == pytest.approx([v for _, v in curve], rel=1e-6)
    eps = [e.value for e in events.Scalars("train/epsilon")]
    assert eps[0] <= 1.0 and eps[-1] < eps[0] and eps == sorted(eps, reverse=True)
    assert all(e.value > 0 for e in events.Scalars("time/episodes_per_s"))
