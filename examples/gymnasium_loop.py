"""Train any agent on the scheduling environment through Gymnasium (here: a plain loop with a random policy).

    schedcp preprocess && schedcp pretrain        # builds the caches this reads
    python examples/gymnasium_loop.py

Any library that takes a `gymnasium.Env` trains on it one episode at a time. For Stable-Baselines3 use the batched
VecEnv instead (`schedcp_cli.rl.sb3.SchedulingVecEnv`, `examples/sb3_dqn.py`): same observations, E episodes per step.
"""

from __future__ import annotations

import gymnasium as gym

import schedcp_cli.scheduling.gym_env  # noqa: F401  (registers schedcp/Scheduling-v0)

env = gym.make("schedcp/Scheduling-v0", cache="cache", dataset="synthetic-quick", split="train")
returns = []
for episode in range(20):
    obs, info = env.reset(seed=episode)
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        total += reward
        done = terminated or truncated
    returns.append(total)
print(f"random policy: mean return {sum(returns) / len(returns):.3f} over {len(returns)} episodes")
