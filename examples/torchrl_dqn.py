"""TorchRL's double DQN on schedcp's batched environment, then `schedcp eval` through the one Q-network plug-in, with no
adapter code of your own:

    pip install -e ".[torchrl]"
    python examples/torchrl_dqn.py --episodes 30000 --seeds 3

`SchedulingVectorEnv` (E episodes stepped at once by numpy, fresh channels from the one episode source, an
`action_mask`) is wrapped as it is by TorchRL's `GymWrapper`, and TorchRL's double DQN trains on it at `schedcp
train`'s settings: the loop is `schedcp_cli.rl.torchrl.train_torchrl_dqn` (also what `schedcp bench rl` times), read
it to see every TorchRL piece. Like `schedcp train` it validates every 100 episodes on the validation frames
(`schedcp_cli.rl.validation.Validator`) and keeps the best network, saved with `save_q_network` as
cache/<dataset>/torchrl/dqn_seed_<k>.best.qnet.pt, which `schedcp eval` reads:

    schedcp eval --seeds 3 --methods 'greedy,schedcp,torchrl_dqn=schedcp_cli.rl.plugins:QNetworkScheduler' \\
        --method-option 'torchrl_dqn.model=cache/synthetic-quick/torchrl/dqn_seed_{seed}.best.qnet.pt'
"""

from __future__ import annotations

import sys
from pathlib import Path


def train_one(root: Path, dataset: str, seed: int, episodes: int, envs: int, reward: str,
              val_every: int = 100) -> Path:
    """Train one seed; returns the path of its best network (a Q-network file of schedcp_cli.rl.plugins)."""
    from schedcp_cli.rl.library_runs import train_seed
    from schedcp_cli.rl.torchrl import train_torchrl_dqn

    return train_seed("torchrl", train_torchrl_dqn, root, dataset, seed, episodes, envs, reward, val_every)


def eval_command(root: Path, dataset: str, seeds: int, compare: str, bandwidth: str) -> list[str]:
    """The `schedcp eval` command line comparing the saved best networks with ``compare``."""
    from schedcp_cli.rl.library_runs import eval_command as command

    return command(root, dataset, "torchrl", seeds, compare, bandwidth)


def main(argv: list[str] | None = None) -> int:
    from schedcp_cli.rl.library_runs import library_example_main
    from schedcp_cli.rl.torchrl import train_torchrl_dqn

    return library_example_main("torchrl", train_torchrl_dqn, __doc__.split("\n\n")[0], argv)


if __name__ == "__main__":
    sys.exit(main())
