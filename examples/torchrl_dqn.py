"""TorchRL's double DQN on schedcp's batched environment, then `schedcp eval` through the one Q-network plug-in, with no
adapter code of your own:

    pip install -e ".[torchrl]"
    python examples/torchrl_dqn.py --episodes 30000 --seeds 3

`SchedulingVectorEnv` (E episodes stepped at once by numpy, fresh channels from the one episode source, an
`action_mask`) is wrapped as it is by TorchRL's `GymWrapper`; a `QValueActor` over an MLP of `schedcp train`'s
500/250/125 layers acts on it, masked and epsilon-greedy (1 -> 0.02 over the first 16,000 episodes; the loss's
copy of the actor is unmasked, since TorchRL's -inf fill would meet DQNLoss's one-hot gather as NaN); `DQNLoss`
(double DQN, Huber) takes one gradient step of batch 64 per finished episode, the target network copied every 10
episodes (`HardUpdate`), Adam 5e-4, gamma 0.95, 200,000 transitions. Like `schedcp train` it validates every 100
episodes on the validation frames (`schedcp_cli.rl.validation.Validator`) and keeps the best network, saved with
`save_q_network` as cache/<dataset>/torchrl/dqn_seed_<k>.best.qnet.pt, which `schedcp eval` reads:

    schedcp eval --seeds 3 --methods 'greedy,schedcp,torchrl_dqn=schedcp_cli.rl.plugins:QNetworkScheduler' \\
        --method-option 'torchrl_dqn.model=cache/synthetic-quick/torchrl/dqn_seed_{seed}.best.qnet.pt'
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
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs import GymWrapper
    from torchrl.modules import MLP, EGreedyModule, QValueActor
    from torchrl.objectives import DQNLoss, HardUpdate

    from schedcp_cli.rl.ddqn import DDQNConfig
    from schedcp_cli.rl.plugins import q_network_layers, save_q_network
    from schedcp_cli.rl.validation import Validator
    from schedcp_cli.scheduling.data import open_split
    from schedcp_cli.scheduling.env import EnvConfig
    from schedcp_cli.scheduling.gym_env import SchedulingVectorEnv

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    dq = DDQNConfig()
    data = open_split(root, dataset, "train", seed=seed)
    cfg = EnvConfig(reward=reward, seed=seed)
    slots, n = cfg.slots, data.num_collaborators
    env = GymWrapper(SchedulingVectorEnv(data, envs, cfg, seed=seed), device="cpu")
    net = MLP(in_features=env.observation_spec["observation"].shape[-1], out_features=n,
              num_cells=list(dq.hidden), activation_class=torch.nn.ReLU)
    # acting reads the mask; the loss's copy does not (TorchRL fills masked values with -inf, and the one-hot
    # gather of DQNLoss would turn -inf x 0 into NaN): both share the one MLP
    actor = QValueActor(net, in_keys=["observation"], spec=env.action_spec, action_mask_key="mask")
    learner = QValueActor(net, in_keys=["observation"], spec=env.action_spec)

    def with_mask(td):  # the env's int8 action_mask as the boolean mask TorchRL's modules read (s and s')
        td.set("mask", td.get("action_mask").bool())
        if ("next", "action_mask") in td.keys(include_nested=True):
            td.set(("next", "mask"), td.get(("next", "action_mask")).bool())
        return td

    explore = EGreedyModule(env.action_spec, eps_init=dq.eps_start, eps_end=dq.eps_end,
                            annealing_num_steps=dq.eps_decay_episodes * slots, action_mask_key="mask")
    policy = TensorDictSequential(with_mask, actor, explore)
    loss = DQNLoss(learner, loss_function="smooth_l1", delay_value=True, double_dqn=True, action_space=env.action_spec)
    loss.make_value_estimator(gamma=dq.gamma)
    target = HardUpdate(loss, value_network_update_interval=dq.target_every)
    optim = torch.optim.Adam(loss.parameters(), lr=dq.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(dq.memory_size), batch_size=dq.batch_size)
    collector = Collector(env, policy, frames_per_batch=envs * slots, total_frames=episodes * slots)
    validator = Validator.from_cache(root, dataset, cfg)
    out = root / dataset / "torchrl" / f"dqn_seed_{seed}.best.qnet.pt"

    def q_of(obs):
        with torch.no_grad():
            return net(torch.as_tensor(np.asarray(obs, np.float32))).numpy()

    best, curve, done_episodes, t0 = -np.inf, [], 0, time.perf_counter()
    for batch in collector:
        buffer.extend(with_mask(batch.reshape(-1)))
        finished = int(batch["next", "done"].sum())
        if len(buffer) >= max(dq.warmup_transitions, dq.batch_size):
            for _ in range(finished * dq.updates_per_episode):  # one gradient step per finished episode
                sample = with_mask(buffer.sample())
                value = loss(sample)["loss"]
                optim.zero_grad()
                value.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), dq.grad_clip)
                optim.step()
                target.step()  # counts updates: a copy every target_every of them
        explore.step(batch.numel())
        collector.update_policy_weights_()
        before, done_episodes = done_episodes, done_episodes + finished
        if done_episodes // val_every > before // val_every or before == 0:
            score = validator.score(q_of)
            curve.append((done_episodes, score))
            if score > best:
                best = score
                save_q_network(out, q_network_layers(net), collaborators=n, source=f"torchrl dqn, episode {done_episodes}")
    collector.shutdown()
    elapsed = time.perf_counter() - t0
    info = {"library": "torchrl", "seed": seed, "episodes": done_episodes, "num_envs": envs, "reward": reward,
            "elapsed_s": elapsed, "episodes_per_s": done_episodes / elapsed,
            "validation": {"every_episodes": val_every, "curve": curve, "best_return": best}}
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"torchrl dqn seed {seed}: {done_episodes} episodes in {elapsed:.1f} s "
          f"({done_episodes / elapsed:,.0f} episodes/s), best validation return {best:.3f} -> {out}")
    return out


def eval_command(root: Path, dataset: str, seeds: int, compare: str, bandwidth: str) -> list[str]:
    """The `schedcp eval` command line comparing the saved networks with ``compare``."""
    from schedcp_cli.rl.plugins import q_network_eval_command

    model = root / dataset / "torchrl" / "dqn_seed_{seed}.best.qnet.pt"  # the best validation weights
    return q_network_eval_command(root, dataset, "torchrl_dqn", model, seeds, compare, bandwidth)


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
