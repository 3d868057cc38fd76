"""TorchRL's double DQN at ``schedcp train``'s settings, on the batched environment or on TorchRL's single-env path
(``pip install -e ".[torchrl]"``).

No adapter is needed: TorchRL's ``GymWrapper`` takes :class:`~schedcp_cli.scheduling.gym_env.SchedulingVectorEnv` as
it is (E episodes per numpy step, fresh channels from the one episode source, ``action_mask`` in its infos). For
comparison, ``single=True`` wraps :class:`~schedcp_cli.scheduling.gym_env.SchedulingGymEnv` instead, one episode per
step, as TorchRL runs any single ``gymnasium.Env``; everything else (network, loss, updates) is the same.

:func:`train_torchrl_dqn` is the loop ``examples/torchrl_dqn.py`` runs and ``schedcp bench rl`` times: a
``QValueActor`` over an MLP of ``schedcp train``'s 500/250/125 layers acts, masked and epsilon-greedy (1 -> 0.02 over
the first 16,000 episodes; the loss's copy of the actor is unmasked, since TorchRL's -inf fill would meet
``DQNLoss``'s one-hot gather as NaN); ``DQNLoss`` (double DQN, Huber) takes one gradient step of batch 64 per
finished episode, the target network copied every 10 updates (``HardUpdate``), Adam 5e-4, gamma 0.95, 200,000
transitions. With a :class:`~schedcp_cli.rl.validation.Validator` it validates every ``val_every`` episodes and keeps
the best network (:class:`~schedcp_cli.rl.validation.BestNetwork`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..errors import SchedcpError
from ..scheduling.env import EnvConfig, SchedulingData
from .validation import BestNetwork, Validator


def require_torchrl() -> None:
    try:
        import torchrl  # noqa: F401
    except ImportError:
        raise SchedcpError("TorchRL is not installed", hint='pip install -e ".[torchrl]"') from None


def torchrl_env(data: SchedulingData, cfg: EnvConfig, envs: int, seed: int, single: bool = False):
    """The environment TorchRL trains on: ``GymWrapper`` over the batched vector env of ``envs`` episodes, or over
    the single Gymnasium env (``single=True``, its ``action_mask`` read by an info reader), seeded with ``seed``."""
    import torch
    from torchrl.data import Binary
    from torchrl.envs import GymWrapper
    from torchrl.envs.libs.gym import default_info_dict_reader

    from ..scheduling.gym_env import SchedulingGymEnv, SchedulingVectorEnv

    if not single:
        return GymWrapper(SchedulingVectorEnv(data, envs, cfg, seed=seed), device="cpu")
    env = GymWrapper(SchedulingGymEnv(data, cfg), device="cpu")
    n = data.num_collaborators
    env.set_info_dict_reader(default_info_dict_reader(["action_mask"],
                                                      spec={"action_mask": Binary(n, shape=(n,), dtype=torch.int8)}))
    env.set_seed(seed)
    return env


def hard_update_every(loss: Any, updates: int) -> Any:
    """TorchRL's ``HardUpdate`` copying the target every ``updates`` calls of ``step()``: its counter starts at 0 and
    copies when it equals the interval, so ``value_network_update_interval = n`` copies after n + 1 steps; n =
    ``updates`` - 1 gives a copy after every ``updates`` steps (``schedcp train``'s every 10 updates)."""
    from torchrl.objectives import HardUpdate

    if updates < 1:
        raise ValueError(f"target copy every {updates} updates: at least 1")
    return HardUpdate(loss, value_network_update_interval=updates - 1)


def dqn_modules(env: Any, slots: int, n: int, dq: Any) -> Any:
    """TorchRL's double DQN at ``dq``'s settings on ``env``, built in a fixed order (the weights are drawn from the
    torch generator as seeded by the caller): the MLP ``net``; ``with_mask`` (the env's int8 ``action_mask`` as the
    boolean mask TorchRL's modules read, for s and s'); the acting ``policy`` (masked Q-actor, then ``explore``, an
    epsilon-greedy 1 -> 0.02 over the first ``eps_decay_episodes`` episodes); the unmasked learner's ``loss`` (Huber,
    double DQN, gamma), its hard ``target`` update every ``target_every`` updates and Adam ``optim``."""
    from types import SimpleNamespace

    import torch
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import MLP, EGreedyModule, QValueActor
    from torchrl.objectives import DQNLoss

    net = MLP(in_features=env.observation_spec["observation"].shape[-1], out_features=n,
              num_cells=list(dq.hidden), activation_class=torch.nn.ReLU)
    actor = QValueActor(net, in_keys=["observation"], spec=env.action_spec, action_mask_key="mask")
    learner = QValueActor(net, in_keys=["observation"], spec=env.action_spec)

    def with_mask(td):
        td.set("mask", td.get("action_mask").bool())
        if ("next", "action_mask") in td.keys(include_nested=True):
            td.set(("next", "mask"), td.get(("next", "action_mask")).bool())
        return td

    explore = EGreedyModule(env.action_spec, eps_init=dq.eps_start, eps_end=dq.eps_end,
                            annealing_num_steps=dq.eps_decay_episodes * slots, action_mask_key="mask")
    policy = TensorDictSequential(with_mask, actor, explore)
    loss = DQNLoss(learner, loss_function="smooth_l1", delay_value=True, double_dqn=True, action_space=env.action_spec)
    loss.make_value_estimator(gamma=dq.gamma)
    target = hard_update_every(loss, dq.target_every)
    optim = torch.optim.Adam(loss.parameters(), lr=dq.lr)
    return SimpleNamespace(net=net, with_mask=with_mask, policy=policy, explore=explore, loss=loss, target=target,
                           optim=optim)


def train_torchrl_dqn(data: SchedulingData, cfg: EnvConfig, *, episodes: int, seed: int = 0, envs: int = 100,
                      single: bool = False, validator: Validator | None = None, val_every: int = 100,
                      best_path: str | Path | None = None, tensorboard: str | Path | None = None) -> dict[str, Any]:
    """Train TorchRL's double DQN for ``episodes`` episodes (see the module); returns its throughput, gradient steps
    and validation curve, the best network saved to ``best_path`` when a ``validator`` is given; ``tensorboard``: a
    folder that also gets them as TensorBoard events (``<DIR>/torchrl_dqn/seed_<k>``, the tags of ``schedcp train
    --tensorboard``)."""
    require_torchrl()
    import torch
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from .ddqn import DDQNConfig

    torch.manual_seed(seed)
    dq = DDQNConfig()
    slots, n = cfg.slots, data.num_collaborators
    per_batch = 1 if single else envs
    env = torchrl_env(data, cfg, envs, seed, single)
    m = dqn_modules(env, slots, n, dq)
    net, with_mask, policy, explore, loss, target, optim = (m.net, m.with_mask, m.policy, m.explore, m.loss, m.target,
                                                            m.optim)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(dq.memory_size), batch_size=dq.batch_size)
    collector = Collector(env, policy, frames_per_batch=per_batch * slots, total_frames=episodes * slots)
    keeper = BestNetwork(validator, val_every, best_path, n, "torchrl dqn")
    from .tensorboard import loop_events

    keeper.events = events = loop_events(tensorboard, "torchrl_dqn", seed)
    last_loss: float | None = None
    done_episodes, updates = 0, 0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `schedcp train` (fastest for this small network)
    t0 = time.perf_counter()
    try:
        keeper.after(0, net)
        for batch in collector:
            buffer.extend(with_mask(batch.reshape(-1)))
            finished = int(batch["next", "done"].sum())
            if len(buffer) >= max(dq.warmup_transitions, dq.batch_size):
                for _ in range(finished * dq.updates_per_episode):  # one gradient step per finished episode
                    value = loss(with_mask(buffer.sample()))["loss"]
                    optim.zero_grad()
                    value.backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), dq.grad_clip)
                    optim.step()
                    target.step()  # counts updates: a copy every target_every of them
                    updates += 1
                    last_loss = float(value.detach()) if events is not None else None
            explore.step(batch.numel())
            collector.update_policy_weights_()
            done_episodes += finished
            keeper.after(done_episodes, net)
            if events is not None:
                events.block(done_episodes, loss=last_loss, epsilon=float(explore.eps),
                             episodes_per_s=done_episodes / max(time.perf_counter() - t0, 1e-9))
        collector.shutdown()
        keeper.after(done_episodes, net, final=True)
    finally:
        torch.set_num_threads(threads)
        if events is not None:
            events.close()
    elapsed = time.perf_counter() - t0
    return {"library": "torchrl", "path": "single" if single else "batched", "seed": seed,
            "num_envs": per_batch, "episodes": done_episodes, "elapsed_s": elapsed,
            "episodes_per_s": done_episodes / elapsed, "gradient_steps": updates, "reward": cfg.reward,
            "validation": keeper.summary()}
