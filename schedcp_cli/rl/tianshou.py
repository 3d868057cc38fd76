"""Tianshou on the batched scheduling environment (``pip install -e ".[tianshou]"``).

Tianshou's vector envs are lists of single environments stepped one by one; :class:`SchedulingTianshouEnv` is the
batched :class:`~schedcp_cli.scheduling.env.SchedulingEnv` itself behind the same interface that Tianshou's
``Collector`` calls (``reset(env_id)``, ``step(action, id)``, ``len``, per-env ``action_space``), so E episodes move by
one numpy step. All E episodes start and end together (one sensor interval is T slots), so the collector always
resets and steps every episode at once; a request for a subset is refused with one line. Episodes come from the one
episode source every trainer uses (:mod:`schedcp_cli.scheduling.episodes`: a fresh channel each, the stream set by
``seed`` or ``reset(seed=...)``), and each info carries ``env_id``, ``frame`` and ``action_mask``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SchedcpError
from ..scheduling.env import OBS_BOUND, EnvConfig, SchedulingData, SchedulingEnv
from ..scheduling.episodes import EpisodeSource


class SchedulingTianshouEnv:
    """``num_envs`` scheduling episodes as one Tianshou vector env over one batched :class:`SchedulingEnv`."""

    is_async = False

    def __init__(self, data: SchedulingData, num_envs: int, config: EnvConfig | None = None, seed: int = 0):
        from gymnasium import spaces

        if num_envs < 1:
            raise SchedcpError(f"num_envs {num_envs}: expected at least 1")
        self.core = SchedulingEnv(data, config)
        self.env_num = int(num_envs)
        self.source = EpisodeSource.seeded(data.num_frames, seed)
        self.action_space = [spaces.Discrete(self.core.num_actions) for _ in range(self.env_num)]
        self.observation_space = [spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
                                  for _ in range(self.env_num)]
        self.waiting_id: list[int] = []
        self.is_closed = False

    def __len__(self) -> int:
        return self.env_num

    def _all(self, ids: Any, what: str) -> None:
        if ids is None:
            return
        ids = np.atleast_1d(np.asarray(ids))
        if sorted(ids.tolist()) != list(range(self.env_num)):
            raise SchedcpError(f"SchedulingTianshouEnv.{what}: episodes {ids.tolist()} of {self.env_num}: all "
                               "episodes of the batched environment start and end together")

    def _infos(self, frames: np.ndarray) -> np.ndarray:
        present = self.core.action_mask(frames)
        return np.array([{"env_id": i, "frame": int(f), "action_mask": present[i].copy()}
                         for i, f in enumerate(frames)], dtype=object)

    def reset(self, env_id: Any = None, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        self._all(env_id, "reset")
        if kwargs.get("seed") is not None:
            self.source = EpisodeSource.seeded(self.core.data.num_frames, int(kwargs["seed"]))
        batch = self.source.draw(self.env_num)
        obs, _ = self.core.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
        return obs, self._infos(batch.frames)

    def step(self, action: Any, id: Any = None) -> tuple[np.ndarray, ...]:
        self._all(id, "step")
        a = np.asarray(action, dtype=np.int64).reshape(-1)
        if a.shape != (self.env_num,) or (a < 0).any() or (a >= self.core.num_actions).any():
            raise SchedcpError(f"SchedulingTianshouEnv.step: expected {self.env_num} actions in [0, {self.core.num_actions})")
        obs, reward, done, _ = self.core.step(a)
        term = np.full(self.env_num, bool(done))
        return obs, reward.astype(np.float64), term, np.zeros(self.env_num, bool), self._infos(self.core.frames)

    def seed(self, seed: int | None = None) -> list[int | None]:
        if seed is not None:
            self.source = EpisodeSource.seeded(self.core.data.num_frames, int(seed))
        return [seed] * self.env_num

    def action_masks(self) -> np.ndarray:
        """(num_envs, A) bool: the actions open in each episode's frame (K = 1: the collaborators present)."""
        return self.core.action_mask().copy()

    def render(self, **kwargs: Any) -> list[Any]:
        raise SchedcpError("SchedulingTianshouEnv has no rendering")

    def close(self) -> None:
        self.is_closed = True


def require_tianshou() -> None:
    try:
        import tianshou  # noqa: F401
    except ImportError:
        raise SchedcpError("Tianshou is not installed", hint='pip install -e ".[tianshou]"') from None


def tianshou_env(data: SchedulingData, cfg: EnvConfig, envs: int, seed: int, single: bool = False):
    """The vector env Tianshou trains on: :class:`SchedulingTianshouEnv` of ``envs`` episodes, or (``single=True``)
    Tianshou's own ``DummyVectorEnv`` over one :class:`~schedcp_cli.scheduling.gym_env.SchedulingGymEnv`."""
    if not single:
        return SchedulingTianshouEnv(data, envs, cfg, seed=seed)
    from tianshou.env import DummyVectorEnv

    from ..scheduling.gym_env import SchedulingGymEnv

    env = DummyVectorEnv([lambda: SchedulingGymEnv(data, cfg)])
    env.seed(seed)
    return env


def clipped_dqn(policy: Any, dq: Any = None) -> Any:
    """Tianshou's double ``DQN`` at ``schedcp train``'s settings (:class:`~schedcp_cli.rl.ddqn.DDQNConfig`: Adam at
    its learning rate, gamma, target copied every ``target_every`` updates, Huber loss) with the gradient norm
    clipped at its ``grad_clip`` before every step, as ``schedcp train`` clips (Tianshou's DQN builds its optimiser
    without a norm bound; its ``Algorithm._create_optimizer`` takes one)."""
    from tianshou.algorithm import DQN
    from tianshou.algorithm.optim import AdamOptimizerFactory

    from .ddqn import DDQNConfig

    dq = dq or DDQNConfig()

    class ClippedDQN(DQN):
        def _create_policy_optimizer(self, optim: Any) -> Any:
            return self._create_optimizer(self.policy, optim, max_grad_norm=float(dq.grad_clip))

    return ClippedDQN(policy=policy, optim=AdamOptimizerFactory(lr=dq.lr), gamma=dq.gamma,
                      target_update_freq=dq.target_every, is_double=True, huber_loss_delta=1.0)


def dqn_collector(env: Any, obs_dim: int, n: int, dq: Any) -> tuple[Any, Any, Any, Any, Any]:
    """Tianshou's DQN at ``dq``'s settings over ``env``, built in a fixed order (the weights drawn from the torch
    generator as seeded by the caller): (the ``Net`` of ``dq.hidden`` layers, its epsilon-greedy policy, the
    algorithm of :func:`clipped_dqn`, a replay buffer of ``memory_size`` transitions per env, the exploring
    collector)."""
    from gymnasium import spaces
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.data import Collector, CollectStats, VectorReplayBuffer
    from tianshou.utils.net.common import Net

    net = Net(state_shape=(obs_dim,), action_shape=n, hidden_sizes=list(dq.hidden))
    policy = DiscreteQLearningPolicy(model=net, action_space=spaces.Discrete(n), eps_training=dq.eps_start)
    algo = clipped_dqn(policy, dq)
    buffer = VectorReplayBuffer(dq.memory_size, len(env))
    collector: Collector[CollectStats] = Collector(algo, env, buffer, exploration_noise=True)
    return net, policy, algo, buffer, collector


def train_tianshou_dqn(data: SchedulingData, cfg: EnvConfig, *, episodes: int, seed: int = 0, envs: int = 100,
                       single: bool = False, validator: Any = None, val_every: int = 100,
                       best_path: Any = None, tensorboard: Any = None) -> dict[str, Any]:
    """Tianshou's ``DQN`` (double-Q, Huber loss, target copied every 10 updates, gradient norm clipped at 10:
    :func:`clipped_dqn`) over a ``Net`` of ``schedcp
    train``'s 500/250/125 layers at its settings (Adam 5e-4, gamma 0.95, batch 64, 200,000 transitions, one update per
    finished episode, epsilon 1 -> 0.02 over the first 16,000 episodes) for ``episodes`` episodes, on the batched env
    or (``single=True``) Tianshou's own path over one single env; with a
    :class:`~schedcp_cli.rl.validation.Validator`, validation every ``val_every`` episodes and the best network saved
    to ``best_path``; ``tensorboard``: a folder that also gets the validation return, loss, epsilon and episodes/s as
    TensorBoard events (``<DIR>/tianshou_dqn/seed_<k>``, the tags of ``schedcp train --tensorboard``). Exploration
    does not mask absent collaborators (choosing one delivers nothing); the Q-network
    plug-in masks them when it schedules. Returns throughput, gradient steps and the validation curve."""
    require_tianshou()
    import time

    import torch
    from tianshou.algorithm.algorithm_base import policy_within_training_step

    from .ddqn import DDQNConfig, epsilon_at
    from .validation import BestNetwork

    torch.manual_seed(seed)
    np.random.seed(seed)  # Tianshou's epsilon-greedy draws from numpy's global generator
    dq = DDQNConfig()
    slots, n = cfg.slots, data.num_collaborators
    env = tianshou_env(data, cfg, envs, seed, single)
    per_batch = len(env)
    net, policy, algo, buffer, collector = dqn_collector(env, SchedulingEnv(data, cfg).obs_dim, n, dq)
    keeper = BestNetwork(validator, val_every, best_path, n, "tianshou dqn")
    from .tensorboard import loop_events

    keeper.events = events = loop_events(tensorboard, "tianshou_dqn", seed)
    last_loss: float | None = None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `schedcp train` (fastest for this small network)
    done_episodes, updates = 0, 0
    t0 = time.perf_counter()
    try:
        collector.reset()
        keeper.after(0, net)
        first_actions = None
        while done_episodes < episodes:
            eps_now = float(epsilon_at(done_episodes, dq))
            policy.set_eps_training(eps_now)
            # collection inside the training step too: Tianshou explores with eps_training only there (outside,
            # with eps_inference, which is 0: a collector outside it never explores)
            with policy_within_training_step(policy):
                stats = collector.collect(n_step=per_batch * slots)
            if first_actions is None:  # what the first rollout chose, at epsilon 1: every action about equally
                acts = np.asarray(buffer[buffer.sample_indices(0)].act, np.int64)
                first_actions = np.bincount(acts, minlength=n).tolist()
            finished = int(stats.n_collected_episodes)
            done_episodes += finished
            if len(buffer) >= max(dq.warmup_transitions, dq.batch_size):
                with policy_within_training_step(policy):
                    for _ in range(finished * dq.updates_per_episode):
                        step = algo.update(buffer=buffer, sample_size=dq.batch_size)
                        updates += 1
                        last_loss = getattr(step, "loss", None) if events is not None else None
            keeper.after(done_episodes, net)
            if events is not None:
                events.block(done_episodes, loss=last_loss, epsilon=eps_now,
                             episodes_per_s=done_episodes / max(time.perf_counter() - t0, 1e-9))
        keeper.after(done_episodes, net, final=True)
    finally:
        torch.set_num_threads(threads)
        env.close()
        if events is not None:
            events.close()
    elapsed = time.perf_counter() - t0
    return {"library": "tianshou", "path": "single" if single else "batched", "seed": seed, "num_envs": per_batch,
            "episodes": done_episodes, "elapsed_s": elapsed, "episodes_per_s": done_episodes / elapsed,
            "gradient_steps": updates, "reward": cfg.reward, "validation": keeper.summary(),
            "first_rollout_actions": first_actions}
