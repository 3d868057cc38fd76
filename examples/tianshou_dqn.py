"""Tianshou's double DQN on schedcp's batched environment, then `schedcp eval` through the one Q-network plug-in:

    pip install -e ".[tianshou]"
    python examples/tianshou_dqn.py --episodes 30000 --seeds 3

`schedcp_cli.rl.tianshou.SchedulingTianshouEnv` is the batched environment behind the interface Tianshou's
`Collector` steps (E episodes per numpy step instead of a list of single envs; fresh channels from the one episode
source). Tianshou's `DQN` (double-Q, Huber loss, target copied every 10 updates) over a `Net` of `schedcp train`'s
500/250/125 layers trains at its settings: Adam 5e-4, gamma 0.95, batch 64, 200,000 transitions, one update per
finished episode, epsilon 1 -> 0.02 over the first 16,000 episodes. Like `schedcp train` it validates every 100
episodes on the validation frames (`schedcp_cli.rl.validation.Validator`) and keeps the best network, saved with
`save_q_network` as cache/<dataset>/tianshou/dqn_seed_<k>.best.qnet.pt, which `schedcp eval` reads:

    schedcp eval --seeds 3 --methods 'greedy,schedcp,tianshou_dqn=schedcp_cli.rl.plugins:QNetworkScheduler' \\
        --method-option 'tianshou_dqn.model=cache/synthetic-quick/tianshou/dqn_seed_{seed}.best.qnet.pt'

Exploration here does not mask absent collaborators (choosing one delivers nothing); the plug-in masks them when it
schedules, as schedcp's own agents do.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def train_one(root: Path, dataset: str, seed: int, episodes: int, envs: int, reward: str,
              val_every: int = 100) -> Path:
    """Train one seed; returns the path of its best network (a Q-network file of schedcp_cli.rl.plugins)."""
    import numpy as np
    import torch
    from tianshou.algorithm import DQN
    from tianshou.algorithm.algorithm_base import policy_within_training_step
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.utils.net.common import Net

    from schedcp_cli.rl.ddqn import DDQNConfig, epsilon_at
    from schedcp_cli.rl.plugins import q_network_layers, save_q_network
    from schedcp_cli.rl.tianshou import SchedulingTianshouEnv
    from schedcp_cli.rl.validation import Validator
    from schedcp_cli.scheduling.data import open_split
    from schedcp_cli.scheduling.env import EnvConfig

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    dq = DDQNConfig()
    data = open_split(root, dataset, "train", seed=seed)
    cfg = EnvConfig(reward=reward, seed=seed)
    slots, n = cfg.slots, data.num_collaborators
    env = SchedulingTianshouEnv(data, envs, cfg, seed=seed)
    net = Net(state_shape=env.observation_space[0].shape, action_shape=n, hidden_sizes=list(dq.hidden))
    policy = DiscreteQLearningPolicy(model=net, action_space=env.action_space[0], eps_training=dq.eps_start)
    algo = DQN(policy=policy, optim=AdamOptimizerFactory(lr=dq.lr), gamma=dq.gamma,
               target_update_freq=dq.target_every, is_double=True, huber_loss_delta=1.0)
    buffer = VectorReplayBuffer(dq.memory_size, envs)
    collector = Collector(algo, env, buffer, exploration_noise=True)
    collector.reset()
    validator = Validator.from_cache(root, dataset, cfg)
    out = root / dataset / "tianshou" / f"dqn_seed_{seed}.best.qnet.pt"

    def q_of(obs):
        with torch.no_grad():
            return net(torch.as_tensor(np.asarray(obs, np.float32)))[0].numpy()

    best, curve, done_episodes, t0 = -np.inf, [], 0, time.perf_counter()
    while done_episodes < episodes:
        policy.set_eps_training(float(epsilon_at(done_episodes, dq)))
        stats = collector.collect(n_step=envs * slots)
        before, done_episodes = done_episodes, done_episodes + int(stats.n_collected_episodes)
        if len(buffer) >= max(dq.warmup_transitions, dq.batch_size):
            with policy_within_training_step(policy):
                for _ in range(int(stats.n_collected_episodes) * dq.updates_per_episode):
                    algo.update(buffer=buffer, sample_size=dq.batch_size)
        if done_episodes // val_every > before // val_every or before == 0:
            score = validator.score(q_of)
            curve.append((done_episodes, score))
            if score > best:
                best = score
                save_q_network(out, q_network_layers(net), collaborators=n,
                               source=f"tianshou dqn, episode {done_episodes}")
    elapsed = time.perf_counter() - t0
    info = {"library": "tianshou", "seed": seed, "episodes": done_episodes, "num_envs": envs, "reward": reward,
            "elapsed_s": elapsed, "episodes_per_s": done_episodes / elapsed,
            "validation": {"every_episodes": val_every, "curve": curve, "best_return": best}}
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"tianshou dqn seed {seed}: {done_episodes} episodes in {elapsed:.1f} s "
          f"({done_episodes / elapsed:,.0f} episodes/s), best validation return {best:.3f} -> {out}")
    return out


def eval_command(root: Path, dataset: str, seeds: int, compare: str, bandwidth: str) -> list[str]:
    """The `schedcp eval` command line comparing the saved networks with ``compare``."""
    from schedcp_cli.rl.plugins import q_network_eval_command

    model = root / dataset / "tianshou" / "dqn_seed_{seed}.best.qnet.pt"  # the best validation weights
    return q_network_eval_command(root, dataset, "tianshou_dqn", model, seeds, compare, bandwidth)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", default="cache")
    p.add_argument("--dataset", default="synthetic-quick")
    p.add_argument("--episodes", type=int, default=30_000)
    p.add_argument("--seeds", type=int, default=1, help="train seeds 0 .. seeds-1")
    p.add_argument("--envs", type=int, default=100, help="episodes stepped at once")
    p.add_argument("--reward", choices=("label-free", "label"), default="label-free")
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--compare", default="round_robin,max_rate,greedy,schedcp")
    p.add_argument("--bandwidth", default="50,300kHz")
    p.add_argument("--no-eval", dest="run_eval", action="store_false")
    args = p.parse_args(argv)
    root = Path(args.cache)
    for k in range(args.seeds):
        train_one(root, args.dataset, k, args.episodes, args.envs, args.reward, args.val_every)
    if args.run_eval:
        cmd = eval_command(root, args.dataset, args.seeds, args.compare, args.bandwidth)
        print(" ".join(cmd[2:]))
        return subprocess.call(cmd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
