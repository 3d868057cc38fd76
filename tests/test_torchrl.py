"""TorchRL on the batched environment with no adapter code: `GymWrapper` over `SchedulingVectorEnv` passes TorchRL's
own spec check, and `examples/torchrl_dqn.py` trains a few hundred episodes, keeps its best validation network and
comes back through `schedcp eval` by the one Q-network plug-in."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torchrl")

from envdata import random_scheduling_data  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from schedcp_cli.cli import app  # noqa: E402
from schedcp_cli.scheduling.env import EnvConfig  # noqa: E402
from schedcp_cli.scheduling.gym_env import SchedulingVectorEnv  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.filterwarnings("error")  # a checker that only warns has not passed
def test_gym_wrapper_takes_the_batched_env_as_it_is():
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    data = random_scheduling_data(frames=5, n=3)
    data.present[2, 1] = False
    env = GymWrapper(SchedulingVectorEnv(data, 4, EnvConfig(interval_ms=20.0), seed=0), device="cpu")
    check_env_specs(env)  # raises if the specs and the data disagree
    assert env.batch_size == (4,)
    td = env.rollout(4, break_when_any_done=False)
    assert td.batch_size == (4, 4) and bool(td["next", "done"][:, -1].all())
    mask = td["action_mask"][:, 0].numpy().astype(bool)
    assert np.array_equal(mask, data.present[td["frame"][:, 0].numpy()])


def test_example_trains_validates_and_schedcp_eval_compares(tiny_pipeline, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    sys.modules.pop("torchrl_dqn", None)
    import torchrl_dqn

    paths = [torchrl_dqn.train_one(tiny_pipeline, "synthetic-tiny", k, episodes=200, envs=20, reward="label-free")
             for k in (0, 1)]
    info = json.loads(paths[0].with_suffix(".json").read_text())
    assert info["episodes"] == 200 and [e for e, _ in info["validation"]["curve"]] == [0, 100, 200]
    cmd = torchrl_dqn.eval_command(tiny_pipeline, "synthetic-tiny", 2, "max_rate", "300kHz")
    r = CliRunner().invoke(app, cmd[3:])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert s["methods"]["torchrl_dqn"]["ap50"][0] is not None and s["paired"]["kinds"]["torchrl_dqn"] == "trained"


def test_the_target_is_copied_every_ten_updates():
    """``schedcp train`` copies its target after every 10th update; TorchRL's HardUpdate, given the interval n,
    after every (n + 1)th: hard_update_every corrects it. The online net changes at every step; the target equals it
    exactly after steps 10, 20 and 30 and at no other step."""
    import torch
    from torchrl.data import OneHot
    from torchrl.modules import MLP, QValueActor
    from torchrl.objectives import DQNLoss

    from schedcp_cli.rl.torchrl import hard_update_every

    torch.manual_seed(0)
    spec = OneHot(3)
    net = MLP(in_features=4, out_features=3, num_cells=[8])
    loss = DQNLoss(QValueActor(net, in_keys=["observation"], spec=spec), delay_value=True, action_space=spec)
    target = hard_update_every(loss, 10)
    source = list(loss.value_network_params.values(True, True))
    targets = list(loss.target_value_network_params.values(True, True))
    copied = []
    for step in range(1, 31):
        with torch.no_grad():
            for p in source:
                p.add_(0.01)  # an update
        target.step()
        if all(torch.equal(a, b) for a, b in zip(source, targets, strict=True)):
            copied.append(step)
    assert copied == [10, 20, 30]
