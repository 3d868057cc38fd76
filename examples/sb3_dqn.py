"""Stable-Baselines3 DQN (or sb3-contrib's QR-DQN) trained on schedcp's batched environment, then compared with the
built-in schedulers and SchedCP by `schedcp eval`, with no wrapper code of your own:

    pip install -e ".[sb3]"
    python examples/sb3_dqn.py --episodes 30000 --seeds 3              # DQN, seeds 0, 1, 2, then schedcp eval
    python examples/sb3_dqn.py --episodes 30000 --seeds 3 --algo qrdqn  # QR-DQN (25 quantiles)

Each seed k trains on the training split with channel seed k (as `schedcp train --seed k`), E episodes at once
through `schedcp_cli.rl.sb3.SchedulingVecEnv`, at `schedcp train`'s settings (`schedcp_cli.rl.sb3.train_sb3_dqn`,
validating every 100 episodes as `schedcp train` does and keeping the best network), and is
saved as cache/<dataset>/sb3/<algo>_seed_<k>.zip (+ .json with its throughput), and also as
<algo>_seed_<k>.qnet.pt, the Q-network format any library's model can be saved in
(`schedcp_cli.rl.plugins:QNetworkScheduler`, `--method-option NAME.model=...qnet.pt`). The evaluation it runs at the end is
the plain command line, the models plugged in by import path with per-method options:

    schedcp eval --seeds 3 --methods 'max_rate,greedy,schedcp,sb3_dqn=schedcp_cli.rl.sb3:SB3Scheduler' \\
        --method-option 'sb3_dqn.model=cache/synthetic-quick/sb3/dqn_seed_{seed}.zip'

(`{seed}` becomes the evaluation seed, so evaluation seed k uses the model trained with seed k.)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


def train_one(root: Path, dataset: str, algo: str, seed: int, episodes: int, envs: int, reward: str,
              val_every: int = 100, tensorboard: str | None = None) -> Path:
    """Train one model and save it, validating every ``val_every`` episodes as `schedcp train` does (the best
    network in ``<algo>_seed_<k>.best.qnet.pt``); returns the .zip path (the final weights)."""
    from schedcp_cli.rl.plugins import q_network_layers, save_q_network
    from schedcp_cli.rl.sb3 import train_sb3_dqn
    from schedcp_cli.rl.validation import Validator
    from schedcp_cli.scheduling.data import open_split
    from schedcp_cli.scheduling.env import EnvConfig

    data = open_split(root, dataset, "train", seed=seed)
    cfg = EnvConfig(reward=reward, seed=seed)
    out = root / dataset / "sb3" / f"{algo}_seed_{seed}.zip"
    validator = Validator.from_cache(root, dataset, cfg)  # schedcp train's validation frames and draws
    model, info = train_sb3_dqn(data, cfg, episodes=episodes, seed=seed, envs=envs, algo=algo, validator=validator,
                                val_every=val_every, best_path=out.with_suffix(".best.qnet.pt"), tensorboard=tensorboard)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    # the same network in the one format every library's models share (schedcp_cli.rl.plugins:QNetworkScheduler)
    qnet = model.policy.quantile_net if algo == "qrdqn" else model.policy.q_net
    save_q_network(out.with_suffix(".qnet.pt"), q_network_layers(qnet), collaborators=data.num_collaborators,
                   quantiles=info["settings"].get("n_quantiles", 1), source=f"stable-baselines3 {algo}, final weights")
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"{algo} seed {seed}: {info['episodes']} episodes in {info['elapsed_s']:.1f} s "
          f"({info['episodes_per_s']:,.0f} episodes/s), best validation return {info['validation']['best_return']:.3f}"
          f" -> {out}")
    return out


def eval_command(root: Path, dataset: str, algo: str, seeds: int, compare: str, bandwidth: str) -> list[str]:
    """The `schedcp eval` command line that compares the saved models with ``compare``."""
    from schedcp_cli.rl.plugins import q_network_eval_command

    model = root / dataset / "sb3" / f"{algo}_seed_{{seed}}.best.qnet.pt"  # the best validation weights
    return q_network_eval_command(root, dataset, f"sb3_{algo}", model, seeds, compare, bandwidth)


def main(argv: list[str] | None = None) -> int:
    from schedcp_cli.scheduling.rewards import REWARD_KINDS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", default="cache", help="artifact root (default ./cache)")
    p.add_argument("--dataset", default="synthetic-quick")
    p.add_argument("--algo", choices=("dqn", "qrdqn"), default="dqn")
    p.add_argument("--episodes", type=int, default=30_000)
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--seeds", type=int, default=1, help="train seeds seed .. seed+seeds-1")
    p.add_argument("--envs", type=int, default=100, help="episodes stepped at once")
    p.add_argument("--reward", choices=tuple(REWARD_KINDS), default="label-free")
    p.add_argument("--val-every", type=int, default=100, help="validate every N episodes (schedcp train's 100)")
    p.add_argument("--compare", default="round_robin,max_rate,greedy,schedcp",
                   help="methods evaluated beside the model (trained agents only if present)")
    p.add_argument("--bandwidth", default="200-600kHz")
    p.add_argument("--no-eval", dest="run_eval", action="store_false", help="train and save only")
    p.add_argument("--tensorboard", default=None, metavar="DIR",
                   help="also write TensorBoard events, as schedcp train --tensorboard does")
    args = p.parse_args(argv)
    root = Path(args.cache)
    for k in range(args.seed, args.seed + args.seeds):
        train_one(root, args.dataset, args.algo, k, args.episodes, args.envs, args.reward, args.val_every,
                  args.tensorboard)
    if args.run_eval:
        if args.seed != 0:
            print("note: schedcp eval uses seeds 0..K-1; models of other seeds are not picked up")
        cmd = eval_command(root, args.dataset, args.algo, args.seeds, args.compare, args.bandwidth)
        print(" ".join(cmd[2:]))
        return subprocess.call(cmd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
