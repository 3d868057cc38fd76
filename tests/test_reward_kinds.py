"""A new reward kind is one table row plus its test: registered here (not in the package), it is trained by
``schedcp train --reward``, found by evaluation as a learned method and refused where its weights do not apply."""

import json

import numpy as np
import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.errors import SchedcpError
from schedcp_cli.scheduling import rewards
from schedcp_cli.scheduling.rewards import RewardConfig, RewardKind, SlotOutcome

runner = CliRunner()


def rate_only_reward(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """r^t = lambda_{r,nl} C_r^t: the label-free reward without its utility (Max Rate's objective, learned)."""
    return rw.lambda_rate_free * s.rate_mbps


RATE_ONLY = RewardKind("rate-only", rate_only_reward, "schedcp_rate", 300, "lambda_rate_free",
                       ("lambda_rate_free",), labels=False)


@pytest.fixture
def rate_only():
    rewards.register_reward_kind(RATE_ONLY)
    yield RATE_ONLY
    rewards.REWARD_KINDS.pop(RATE_ONLY.name, None)
    rewards.REWARDS.pop(RATE_ONLY.name, None)


def test_a_registered_reward_kind_trains_evaluates_and_keeps_its_own_weights(rate_only, tiny_pipeline):
    d = tiny_pipeline / "synthetic-tiny"
    r = runner.invoke(app, ["train", "--reward", "rate-only", "--dataset", "synthetic-tiny", "--cache",
                            str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    seed = d / "agents" / "schedcp_rate" / "seed_0"
    stored = json.loads((seed / "config.json").read_text())["config"]
    assert stored["reward"] == "rate-only" and stored["train"]["episodes"] == 300  # the kind's default episodes
    curve = json.loads((seed / "curve.json").read_text())
    assert len(curve["val_return"]) >= 2 and all(np.isfinite(curve["val_return"]))
    # the utility's weight is not this kind's: refused, naming the kinds that read it
    r = runner.invoke(app, ["train", "--reward", "rate-only", "--lambda-det", "1", "--dataset", "synthetic-tiny",
                            "--cache", str(tiny_pipeline)])
    one_line_error(r, "--lambda-det weighs the label reward")
    # evaluation knows the kind's default agent as a learned method and evaluates it beside the baselines
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "schedcp_rate,max_rate", "--dataset",
                            "synthetic-tiny", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 0, r.output
    methods = json.loads((d / "results" / "eval.json").read_text())["methods"]
    assert set(methods) == {"schedcp_rate", "max_rate"}
    assert all(0.0 <= v <= 1.0 for v in methods["schedcp_rate"]["ap70"])


def test_the_reward_is_its_equation_on_a_slot(rate_only):
    s = SlotOutcome(rate_mbps=np.array([2.0, 0.5]), utility=np.array([9.0, 9.0]), l_det_before=np.array([1.0, 1.0]),
                    l_det_after=np.array([0.0, 0.0]), object_flips=np.zeros(2))
    bound = rewards.bind_reward("rate-only", RewardConfig(lambda_rate_free=0.1))
    np.testing.assert_allclose(bound(s), [0.2, 0.05])  # 0.1 x the rate; the utility and L_det do not enter


def test_a_kind_must_be_new_and_read_reward_config_fields(rate_only):
    with pytest.raises(SchedcpError, match="the name or agent is taken"):
        rewards.register_reward_kind(RATE_ONLY)
    bad = RewardKind("odd", rate_only_reward, "schedcp_odd", 10, "lambda_x", ("lambda_x",), labels=False)
    with pytest.raises(SchedcpError, match="must be RewardConfig fields"):
        rewards.register_reward_kind(bad)
    assert "odd" not in rewards.REWARD_KINDS
