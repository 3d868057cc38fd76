"""Tianshou's double DQN on schedcp's batched environment, then `schedcp eval` through the one Q-network plug-in:

    pip install -e ".[tianshou]"
    python examples/tianshou_dqn.py --episodes 30000 --seeds 3

`schedcp_cli.rl.tianshou.SchedulingTianshouEnv` is the batched environment behind the interface Tianshou's
`Collector` steps (E episodes per numpy step instead of a list of single envs; fresh channels from the one episode
source). Tianshou's `DQN` trains on it at `schedcp train`'s settings: the loop is
`schedcp_cli.rl.tianshou.train_tianshou_dqn` (also what `schedcp bench rl` times). Like `schedcp train` it validates
every 100 episodes on the validation frames (`schedcp_cli.rl.validation.Validator`) and keeps the best network, saved
with `save_q_network` as cache/<dataset>/tianshou/dqn_seed_<k>.best.qnet.pt, which `schedcp eval` reads:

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
from pathlib import Path


def train_one(root: Path, dataset: str, seed: int, episodes: int, envs: int, reward: str,
              val_every: int = 100) -> Path:
    """Train one seed; returns the path of its best network (a Q-network file of schedcp_cli.rl.plugins)."""
    from schedcp_cli.rl.tianshou import train_tianshou_dqn
    from schedcp_cli.rl.validation import Validator
    from schedcp_cli.scheduling.data import open_split
    from schedcp_cli.scheduling.env import EnvConfig

    data = open_split(root, dataset, "train", seed=seed)
    cfg = EnvConfig(reward=reward, seed=seed)
    out = root / dataset / "tianshou" / f"dqn_seed_{seed}.best.qnet.pt"
    validator = Validator.from_cache(root, dataset, cfg)  # schedcp train's validation frames and draws
    info = train_tianshou_dqn(data, cfg, episodes=episodes, seed=seed, envs=envs, validator=validator,
                              val_every=val_every, best_path=out)
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"tianshou dqn seed {seed}: {info['episodes']} episodes in {info['elapsed_s']:.1f} s "
          f"({info['episodes_per_s']:,.0f} episodes/s), best validation return "
          f"{info['validation']['best_return']:.3f} -> {out}")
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
