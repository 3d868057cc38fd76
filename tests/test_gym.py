"""The Gymnasium adapters pass Gymnasium's own checker and match the batched environment."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from envdata import random_scheduling_data  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv  # noqa: E402
from schedcp_cli.scheduling.gym_env import ENV_ID, SchedulingGymEnv, SchedulingVectorEnv  # noqa: E402


@pytest.mark.filterwarnings("error")  # a checker that only warns has not passed
def test_check_env_passes():
    env = SchedulingGymEnv(random_scheduling_data(frames=4, n=3), EnvConfig(interval_ms=25.0))
    check_env(env, skip_render_check=True)


def test_registered_and_makeable():
    data = random_scheduling_data(frames=3, n=2)
    env = gym.make(ENV_ID, data=data, config=EnvConfig(interval_ms=20.0))
    obs, info = env.reset(seed=1)
    assert obs.shape == (8,) and info["t"] == 0
    steps = 0
    term = False
    while not term:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
    assert steps == 4


def test_single_episode_equals_batched_episode():
    data = random_scheduling_data(frames=5, n=3)
    cfg = EnvConfig(interval_ms=30.0)
    single = SchedulingGymEnv(data, cfg)
    batched = SchedulingEnv(data, cfg)
    acts = [0, 2, 1, 1, 0, 2]
    o1, _ = single.reset(options={"frame": 3})
    o2, _ = batched.reset(np.array([1, 3]))
    assert np.allclose(o1, o2[1])
    for a in acts:
        o1, r1, *_ = single.step(a)
        o2, r2, _, _ = batched.step(np.array([0, a]))
        assert np.allclose(o1, o2[1]) and r1 == pytest.approx(float(r2[1]))


def test_vector_env_autoresets():
    data = random_scheduling_data(frames=5, n=3)
    venv = SchedulingVectorEnv(data, num_envs=4, config=EnvConfig(interval_ms=10.0), seed=0)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, 12)
    _, _, term, _, _ = venv.step(np.zeros(4, int))
    assert not term.any()
    obs, rew, term, trunc, info = venv.step(np.ones(4, int))
    assert term.all() and "final_obs" in info and rew.shape == (4,)
    assert venv.core.t == 0  # already reset for the next episodes


@pytest.mark.filterwarnings("error")  # a checker that only warns has not passed
def test_gym_adapters_act_over_assignments_with_subchannels():
    """With K = 2 subchannels the Gymnasium env and its vector view act over the C(N + 1, 2) assignments, pass
    Gymnasium's checker, mask the assignments that use an absent collaborator, and step as the batched env does."""
    data = random_scheduling_data(frames=4, n=3)
    data.present[1, 2] = False
    cfg = EnvConfig(interval_ms=20.0, subchannels=2)
    env = SchedulingGymEnv(data, cfg)
    check_env(env, skip_render_check=True)
    assert env.action_space.n == 6
    _, info = env.reset(seed=0, options={"frame": 1})
    mask = env.action_masks()
    np.testing.assert_array_equal(mask, env.core.assignments[:, 2] == 0)
    np.testing.assert_array_equal(info["action_mask"], mask.astype(np.int8))
    core = SchedulingEnv(data, cfg)
    core.reset(np.array([1]))
    a = int(np.flatnonzero(mask)[-1])
    obs, r, *_ = env.step(a)
    obs2, r2, _, _ = core.step(np.array([a]))
    np.testing.assert_array_equal(obs, obs2[0])
    assert r == pytest.approx(float(r2[0]))
    venv = SchedulingVectorEnv(data, 3, cfg)
    venv.reset(seed=0)
    assert venv.single_action_space.n == 6 and venv.action_masks().shape == (3, 6)
