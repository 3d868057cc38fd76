"""What an example does around an outside library's DQN loop (TorchRL, Tianshou): train seeds from the cache with
``schedcp train``'s validation, keep each seed's best network and its throughput, then the ``schedcp eval`` line
that compares them through the one Q-network plug-in.

``train_seed`` opens the training split with channel seed k (as ``schedcp train --seed k``), validates as
``schedcp train`` does (:class:`~schedcp_cli.rl.validation.Validator`), and saves the best network as
``cache/<dataset>/<library>/dqn_seed_<k>.best.qnet.pt`` (its record beside it as ``.best.qnet.json``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..scheduling.rewards import REWARD_KINDS

Trainer = Callable[..., dict[str, Any]]  # train_torchrl_dqn / train_tianshou_dqn


def best_network_path(root: str | Path, dataset: str, library: str, seed: int | str) -> Path:
    """``<root>/<dataset>/<library>/dqn_seed_<seed>.best.qnet.pt`` (``seed`` may be the text ``{seed}``)."""
    return Path(root) / dataset / library / f"dqn_seed_{seed}.best.qnet.pt"


def train_seed(library: str, trainer: Trainer, root: str | Path, dataset: str, seed: int, episodes: int, envs: int,
               reward: str, val_every: int = 100, tensorboard: str | Path | None = None) -> Path:
    """Train one seed with ``trainer``; returns the path of its best network. ``tensorboard``: a folder for the
    run's TensorBoard events (``<DIR>/<library>_dqn/seed_<k>``)."""
    from ..scheduling.data import open_split
    from ..scheduling.env import EnvConfig
    from .validation import Validator

    data = open_split(root, dataset, "train", seed=seed)
    cfg = EnvConfig(reward=reward, seed=seed)
    out = best_network_path(root, dataset, library, seed)
    validator = Validator.from_cache(root, dataset, cfg)  # schedcp train's validation frames and draws
    info = trainer(data, cfg, episodes=episodes, seed=seed, envs=envs, validator=validator, val_every=val_every,
                   best_path=out, tensorboard=tensorboard)
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"{library} dqn seed {seed}: {info['episodes']} episodes in {info['elapsed_s']:.1f} s "
          f"({info['episodes_per_s']:,.0f} episodes/s), best validation return "
          f"{info['validation']['best_return']:.3f} -> {out}")
    return out


def eval_command(root: str | Path, dataset: str, library: str, seeds: int, compare: str, bandwidth: str) -> list[str]:
    """The ``schedcp eval`` command line comparing the saved best networks (method ``<library>_dqn``) with
    ``compare``."""
    from .plugins import q_network_eval_command

    model = best_network_path(root, dataset, library, "{seed}")
    return q_network_eval_command(root, dataset, f"{library}_dqn", model, seeds, compare, bandwidth)


def library_example_main(library: str, trainer: Trainer, description: str, argv: list[str] | None = None) -> int:
    """The command line of an example: train ``--seeds`` seeds from ``--seed``, then (unless ``--no-eval``) run
    ``schedcp eval``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--cache", default="cache")
    p.add_argument("--dataset", default="synthetic-quick")
    p.add_argument("--episodes", type=int, default=30_000)
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--seeds", type=int, default=1, help="train seeds seed .. seed+seeds-1")
    p.add_argument("--envs", type=int, default=100, help="episodes stepped at once")
    p.add_argument("--reward", choices=tuple(REWARD_KINDS), default="label-free")
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--compare", default="round_robin,max_rate,greedy,schedcp")
    p.add_argument("--bandwidth", default="50,300kHz")
    p.add_argument("--no-eval", dest="run_eval", action="store_false")
    p.add_argument("--tensorboard", default=None, metavar="DIR",
                   help="also write TensorBoard events, as schedcp train --tensorboard does")
    args = p.parse_args(argv)
    root = Path(args.cache)
    for k in range(args.seed, args.seed + args.seeds):
        train_seed(library, trainer, root, args.dataset, k, args.episodes, args.envs, args.reward, args.val_every,
                   args.tensorboard)
    if args.run_eval:
        if args.seed != 0:
            print("note: schedcp eval uses seeds 0..K-1; models of other seeds are not picked up")
        cmd = eval_command(root, args.dataset, library, args.seeds, args.compare, args.bandwidth)
        print(" ".join(cmd[2:]))
        return subprocess.call(cmd)
    return 0
