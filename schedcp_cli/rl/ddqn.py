"""SchedCP's agent: a double deep Q-network (paper Section III-D, Algorithm 1, Table III).

- Q-network: three fully connected hidden layers 500 / 250 / 125 with ReLU over the state of eq. (state), one output
  per collaborator.
- Double-Q target, eq. (update): y = r + gamma (1 - done) Q_target(s', argmax_a Q_online(s', a)).
- Replay memory of compact state vectors (preallocated ring buffer).
- The paper's schedule: one mini-batch update at the end of every episode, the target network copied every 10
  episodes, epsilon linear from 1 to 0.02 over the first 16,000 episodes. Episodes are rolled out E at a time on the
  batched environment; the per-episode semantics are kept: each finished episode triggers its own update, its own
  epsilon (by episode index), and a target copy whenever the episode count passes a multiple of 10.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import torch
from pydantic import Field, model_validator
from torch import nn

from ..config import signed_since
from ..errors import SchedcpError
from ..io import check_memory
from ..scheduling.episodes import TRAIN_STREAM, EpisodeSource
from ..scheduling.policies import masked_argmax
from ..settings import Bool, Fraction, Int, NonNegative, Positive, Str, one_of, settings
from .demonstrations import demonstrations
from .fused import FusedUpdate
from .replay import ReplayMemory, mixed_batch, n_step_transitions  # noqa: F401  (ReplayMemory: the memory's readers)

MAX_LAYER_WIDTH = 65_536  # a wider Q-network layer is a typo (1e8 would ask for tens of GiB)
LR_SCHEDULES = ("constant", "linear", "cosine")
Episodes = Annotated[Int, Field(ge=1, le=10 ** 9)]
Width = Annotated[Int, Field(ge=1, le=MAX_LAYER_WIDTH)]


@settings
class DDQNConfig:
    """Hyperparameters. The paper gives the network, the schedule and the episode counts; the rest is ours."""

    hidden: Annotated[tuple[Width, ...], Field(min_length=1, max_length=32)] = (500, 250, 125)
    lr: Positive = 5e-4  # Adam (not in the paper)
    batch_size: Annotated[Int, Field(ge=1, le=1_000_000)] = 64  # (not in the paper)
    gamma: Fraction = 0.95  # discount over the 40 slots of an interval (not in the paper)
    memory_size: Annotated[Int, Field(ge=1, le=50_000_000)] = 200_000  # transitions (not in the paper)
    # "huber" | "mse": Huber keeps a rare large Delta L_det from dominating the update
    loss: Annotated[Str, one_of(("huber", "mse"))] = "huber"
    grad_clip: Positive = 10.0
    target_every: Episodes = 10  # episodes
    eps_start: Fraction = 1.0
    eps_end: Fraction = 0.02
    eps_decay_episodes: Annotated[Int, Field(ge=0, le=10 ** 9)] = 16_000
    updates_per_episode: Annotated[Int, Field(ge=0, le=1000)] = 1
    # no update before the memory holds this many transitions
    warmup_transitions: Annotated[Int, Field(ge=0, le=10 ** 9)] = 1_000
    # options beyond the paper, each off by default (docs/deviations.md)
    # n-step returns: r_t + ... + gamma^(n-1) r_(t+n-1) + gamma^n Q(s_(t+n)) (cut at the interval's end)
    n_step: Annotated[Int, Field(ge=1, le=1000)] = signed_since(3, 1)
    dueling: Bool = signed_since(3, False)  # a dueling head: Q = V + A - mean(A)
    # "constant" | "linear" | "cosine": lr to lr_end over the run's episodes
    lr_schedule: Annotated[Str, one_of(LR_SCHEDULES)] = signed_since(3, "constant")
    lr_end: NonNegative = signed_since(3, 5e-5)  # the learning rate at the last episode of a "linear" or "cosine" schedule
    # demonstrations (TrainConfig.demo_episodes; rl/demonstrations.py; not in the paper): the share of every
    # mini-batch drawn from them, and DQfD's large-margin loss on those rows, max_a [Q(s, a) + margin 1(a != a_E)]
    # - Q(s, a_E), added to the TD loss with this weight (0: the demonstrations enter the TD loss only)
    demo_fraction: Fraction = signed_since(7, 0.25)
    demo_margin: Positive = signed_since(7, 0.8)
    demo_weight: NonNegative = signed_since(7, 1.0)
    # how the update is computed, not what it computes (left out of signatures): False, DDQNAgent.update (autograd);
    # True, the hand-fused kernel of rl/fused.py, the same step up to float rounding and faster on CPU (`schedcp
    # bench train --update fused,autograd` measures both), the plain and the dueling network alike
    fused: Bool = False

    @property
    def demo_rows(self) -> int:
        """The rows of a mini-batch drawn from the demonstrations (where a run has them)."""
        return int(round(self.batch_size * self.demo_fraction))

    @property
    def bootstrap_discount(self) -> float:
        """gamma^n, the discount of the bootstrapped Q-value in the (n-step) double-Q target."""
        return self.gamma if self.n_step == 1 else self.gamma ** self.n_step


@settings
class TrainConfig:
    """The training schedule. Rules across fields: the weight average's snapshots (``_the_average``)."""

    episodes: Episodes = 30_000
    parallel_episodes: Annotated[Int, Field(ge=1, le=100_000)] = 100  # E episodes rolled out at once
    val_every: Episodes = 100  # episodes
    # fixed validation frames (Fig. 6; the paper: 15) on which the best checkpoint is kept
    val_frames: Annotated[Int, Field(ge=1, le=1_000_000)] = 80
    checkpoint_every: Episodes = 500  # episodes; every checkpoint holds the replay memory and RNG states (exact resume)
    # one torch thread per training, so that trainings run side by side (demo, sweep); 0: torch's default (all cores;
    # `schedcp bench train --threads 1,0` measures both)
    torch_threads: Annotated[Int, Field(ge=0, le=1024)] = 1
    # the bandwidths validation runs at, its return the mean over them (empty: the training bandwidth); for an agent
    # trained over a mixture of bandwidths (not in the paper)
    val_bandwidths_khz: Annotated[tuple[Positive, ...], Field(max_length=64)] = signed_since(3, ())
    # the reward weights validation scores with: "run" (the run's own) or "paper" (the paper's weights of the run's
    # reward kind), which makes validation returns comparable between runs of other weights (a search over them)
    val_reward_weights: Annotated[Str, one_of(("run", "paper"))] = signed_since(3, "run")
    # the weights kept (not in the paper): 0, the online weights of the best validation return (the paper's way);
    # N >= 2, the mean of the online weights at the run's last N multiples of average_every episodes (the last one the
    # final weights), a stochastic weight average that damps the checkpoint-to-checkpoint churn (docs/training.md)
    average_last: Annotated[Int, Field(ge=0, le=10_000)] = signed_since(6, 0)
    average_every: Episodes = signed_since(6, 1000)
    # demonstrations (rl/demonstrations.py; not in the paper): this many episodes of the label-free reference's
    # schedules, searched once before training on fresh channel draws of their own, kept in a memory of their own
    # ([ddqn] demo_fraction of every mini-batch, with the large-margin loss); and this many updates on them alone
    # before the first episode (DQfD's pre-training)
    demo_episodes: Annotated[Int, Field(ge=0, le=10 ** 7)] = signed_since(7, 0)
    demo_pretrain_updates: Annotated[Int, Field(ge=0, le=10 ** 7)] = signed_since(7, 0)
    # the demonstrations' bandwidths: () the run's (its bandwidth or its mixture's draws); (lo, hi) each drawn
    # log-uniformly over [lo, hi] kHz (where the reference is worth imitating, for instance where bandwidth binds)
    demo_bandwidth_mix_khz: Annotated[tuple[Positive, ...], Field(max_length=2)] = signed_since(7, ())
    ddqn: DDQNConfig = field(default_factory=DDQNConfig)

    @property
    def average_from(self) -> int:
        """The first episode whose online weights enter the average (``average_last`` > 0)."""
        return self.episodes - (self.average_last - 1) * self.average_every

    def snapshot_due(self, episode: int, block: int) -> bool:
        """Whether the block of episodes (episode - block, episode] ends at or passes one of the averaged snapshots'
        episodes E - j average_every, j < average_last (E the run's episodes; the snapshot is taken at the block's
        end)."""
        j = -((self.episodes - episode) // -self.average_every)  # the smallest j with E - j every <= episode
        return self.average_last > 0 and j < self.average_last and \
            self.episodes - j * self.average_every > episode - block

    @model_validator(mode="after")
    def _the_average(self) -> TrainConfig:
        from ..scheduling.channel import ChannelConfig, validate_bandwidth, validate_bandwidth_range

        for bw in self.val_bandwidths_khz:
            validate_bandwidth(ChannelConfig(), bw)
        if self.average_last == 1:
            raise ValueError("average_last = 1: an average needs at least 2 snapshots (0: keep the best validation "
                             "return's weights)")
        if self.average_last and self.average_every < self.parallel_episodes:
            raise ValueError(f"average_every = {self.average_every}: at least parallel_episodes "
                             f"({self.parallel_episodes}), one snapshot per block of episodes")
        validate_bandwidth_range(ChannelConfig(), self.demo_bandwidth_mix_khz, "demo_bandwidth_mix_khz")
        if self.demo_pretrain_updates and not self.demo_episodes:
            raise ValueError(f"demo_pretrain_updates = {self.demo_pretrain_updates}: pre-training needs "
                             "demonstrations (demo_episodes > 0)")
        if self.demo_episodes and not 1 <= self.ddqn.demo_rows < self.ddqn.batch_size:
            raise ValueError(f"demo_episodes = {self.demo_episodes}: [ddqn] demo_fraction = {self.ddqn.demo_fraction:g}"
                             f" of a batch of {self.ddqn.batch_size} must give at least one row of each memory")
        if self.demo_episodes and self.ddqn.fused:
            raise ValueError(f"demo_episodes = {self.demo_episodes}: the large-margin loss runs on the autograd "
                             "update only ([ddqn] fused = false)")
        if self.average_last and self.average_from < 1:
            raise ValueError(f"average_last = {self.average_last} snapshots every {self.average_every} episodes "
                             f"reach back before the run's first episode ({self.episodes} episodes): fewer "
                             "snapshots, a shorter average_every or more episodes")
        return self


LR_SCHEDULES = ("constant", "linear", "cosine")


def learning_rate_at(episode: int, episodes: int, cfg: DDQNConfig) -> float:
    """The learning rate after ``episode`` of ``episodes``: ``lr`` throughout ("constant"), or from ``lr`` to
    ``lr_end``, linearly or along half a cosine (not in the paper)."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    frac = min(max(episode, 0) / max(episodes, 1), 1.0)
    if cfg.lr_schedule == "linear":
        w = 1.0 - frac
    else:
        w = 0.5 * (1.0 + math.cos(math.pi * frac))
    return cfg.lr_end + (cfg.lr - cfg.lr_end) * w


class QNetwork(nn.Module):
    """Q(s, .) : R^{4N} -> R^N, hidden layers 500 / 250 / 125 with ReLU (Table III).

    ``dueling`` (not in the paper): the last hidden layer feeds a value head V(s) and an advantage head A(s, .), and
    Q = V + A - mean_a A (the dueling architecture of Wang et al., 2016)."""

    def __init__(self, state_dim: int, num_actions: int, hidden: tuple[int, ...] = (500, 250, 125),
                 dueling: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        d = state_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.dueling = bool(dueling)
        if self.dueling:
            self.net = nn.Sequential(*layers)
            self.value = nn.Linear(d, 1)
            self.advantage = nn.Linear(d, num_actions)
        else:
            layers.append(nn.Linear(d, num_actions))
            self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.dueling:
            return self.net(x)
        z = self.net(x)
        a = self.advantage(z)
        return self.value(z) + a - a.mean(dim=1, keepdim=True)


def large_margin_loss(q: torch.Tensor, a_demo: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's supervised loss, mean over the demonstrations: J_E = max_a [Q(s, a) + m 1(a != a_E)] - Q(s, a_E)."""
    q_demo = q.gather(1, a_demo.unsqueeze(1)).squeeze(1)
    penalty = torch.full_like(q, float(margin))
    penalty.scatter_(1, a_demo.unsqueeze(1), 0.0)
    return ((q + penalty).max(dim=1).values - q_demo).mean()


def epsilon_at(episode: int, cfg: DDQNConfig) -> float:
    """Linear from eps_start to eps_end over the first eps_decay_episodes, then constant (Section IV-A)."""
    frac = min(max(episode, 0) / max(cfg.eps_decay_episodes, 1), 1.0)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def _adam(params, lr: float) -> torch.optim.Optimizer:
    """Adam with torch's fused kernel where this torch build has it (faster updates on CPU), else foreach."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # pragma: no cover - older torch builds
        return torch.optim.Adam(params, lr=lr, foreach=True)


def _backward_grad(p: torch.Tensor) -> torch.Tensor:
    """``p.grad`` after ``backward()``: every parameter of the network takes part in its forward pass."""
    assert p.grad is not None
    return p.grad


def flatten_parameters(net: nn.Module) -> tuple[nn.Parameter, list[torch.Tensor]]:
    """Move every parameter of ``net`` into one flat buffer (in ``net.parameters()`` order) and rebind the module's
    parameters as views of it: the optimiser then steps one tensor and the gradient norm is one reduction. Returns
    the flat parameter and views of its gradient buffer shaped as each parameter, in the same order."""
    params = list(net.parameters())
    flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))
    flat.grad = torch.zeros_like(flat)
    grads = []
    offset = 0
    for module in net.modules():
        for name, p in list(module.named_parameters(recurse=False)):
            k = p.numel()
            setattr(module, name, nn.Parameter(flat.data[offset:offset + k].view_as(p), requires_grad=False))
            grads.append(flat.grad[offset:offset + k].view_as(p))
            offset += k
    return flat, grads


class DDQNAgent:
    """Online and target Q-networks, the optimiser, and the double-Q update (:meth:`update`, autograd).

    Each network's parameters are views of one flat tensor (:func:`flatten_parameters`): Adam steps one tensor and
    the gradient norm is one reduction. With ``[ddqn] fused = true`` (``DDQNConfig.fused``) training runs the same
    step through the hand-fused kernel of :mod:`schedcp_cli.rl.fused`, equal to :meth:`update` up to float rounding.
    """

    def __init__(self, state_dim: int, num_actions: int, cfg: DDQNConfig, seed: int = 0):
        self.cfg = cfg
        self.state_dim = state_dim
        self.num_actions = num_actions
        torch.manual_seed(seed)
        widths = [state_dim, *cfg.hidden, num_actions + (1 if cfg.dueling else 0)]
        params = sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:], strict=True))
        # online, target, gradient, Adam's two moments and the kept best weights, float32
        check_memory(6 * 4.0 * params, f"a Q-network of {params:,} parameters (hidden {list(cfg.hidden)})",
                     "narrower [ddqn] hidden layers")
        self.online = QNetwork(state_dim, num_actions, cfg.hidden, cfg.dueling)
        self.target = QNetwork(state_dim, num_actions, cfg.hidden, cfg.dueling)
        self.target.load_state_dict(self.online.state_dict())
        self.flat, self.grad_views = flatten_parameters(self.online)  # grad_views: flat.grad shaped as each parameter
        self.target_flat, _ = flatten_parameters(self.target)
        self.opt = _adam([self.flat], cfg.lr)
        self.updates = 0

    @torch.no_grad()
    def q_values(self, obs: np.ndarray) -> np.ndarray:
        return self.online(torch.from_numpy(np.asarray(obs, np.float32))).numpy()

    def greedy_actions(self, obs: np.ndarray, present: np.ndarray | None = None) -> np.ndarray:
        """argmax_a Q(s, a) over the present collaborators (what :meth:`act` does at epsilon 0, without drawing)."""
        q = self.q_values(obs)
        return masked_argmax(q, present) if present is not None else np.argmax(q, axis=1)

    def act(self, obs: np.ndarray, epsilon: np.ndarray | float, rng: np.random.Generator,
            present: np.ndarray | None = None) -> np.ndarray:
        """epsilon-greedy over the present collaborators; ``epsilon`` per episode."""
        greedy = self.greedy_actions(obs, present)
        e = len(greedy)
        explore = rng.random(e) < np.broadcast_to(np.asarray(epsilon), (e,))
        u = rng.random((e, self.num_actions))
        if present is not None:
            u = np.where(present, u, -1.0)
        return np.where(explore, np.argmax(u, axis=1), greedy)

    def double_q_target(self, r: torch.Tensor, s2: torch.Tensor, d: torch.Tensor,
                        q_online_next: torch.Tensor | None = None) -> torch.Tensor:
        """y = r + gamma (1 - done) Q_target(s', argmax_a Q_online(s', a)), eq. (update) (with n-step returns: r the
        n-step return, s' the state n slots on, gamma^n)."""
        with torch.no_grad():
            q_on = self.online(s2) if q_online_next is None else q_online_next.detach()
            a2 = q_on.argmax(dim=1, keepdim=True)
            q2 = self.target(s2).gather(1, a2).squeeze(1)
            return r + self.cfg.bootstrap_discount * (1.0 - d) * q2

    def td_loss(self, q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Huber (smooth L1, beta 1) or MSE between Q(s, a) and the double-Q target, mean over the batch."""
        if self.cfg.loss == "huber":
            return nn.functional.smooth_l1_loss(q, y)
        return nn.functional.mse_loss(q, y)

    def update(self, batch: tuple[np.ndarray, ...], demo_rows: int = 0) -> float:
        """One mini-batch step of eq. (update): the TD loss between Q(s, a) and the double-Q target, its gradient
        by autograd, the gradient norm clipped to ``grad_clip``, one Adam step. Returns the loss before the step.
        ``demo_rows``: the batch's last rows are demonstrations, on which ``demo_weight`` x the large-margin loss
        (:func:`large_margin_loss`) joins the TD loss (not in the paper)."""
        s, a, r, s2, d = (torch.from_numpy(x) for x in batch)
        params = list(self.online.parameters())  # views of self.flat, differentiated for this step only
        for p in params:
            p.requires_grad_(True)
            p.grad = None
        try:
            q_all = self.online(s)
            q = q_all.gather(1, a.unsqueeze(1)).squeeze(1)
            y = self.double_q_target(r, s2, d)
            loss = self.td_loss(q, y)
            if demo_rows and self.cfg.demo_weight > 0:
                loss = loss + self.cfg.demo_weight * large_margin_loss(q_all[-demo_rows:], a[-demo_rows:],
                                                                       self.cfg.demo_margin)
            loss.backward()
            nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
            flat_grad = self.flat.grad
            assert flat_grad is not None  # allocated by flatten_parameters, never unset
            flat_grad.copy_(torch.cat([_backward_grad(p).reshape(-1) for p in params]))
        finally:
            for p in params:
                p.requires_grad_(False)
                p.grad = None
        self.opt.step()
        self.updates += 1
        return float(loss.detach())

    def sync_target(self) -> None:
        with torch.no_grad():
            self.target_flat.copy_(self.flat)

    def state_dict(self) -> dict[str, Any]:
        return {"online": self.online.state_dict(), "target": self.target.state_dict(),
                "opt": self.opt.state_dict(), "updates": self.updates}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.online.load_state_dict(sd["online"])
        self.target.load_state_dict(sd["target"])
        self.opt.load_state_dict(_flat_adam_state(sd["opt"]))
        self.updates = int(sd["updates"])


def _flat_adam_state(opt_sd: dict[str, Any]) -> dict[str, Any]:
    """An Adam state dict over one flat parameter; one saved per layer tensor (older checkpoints) is concatenated in
    parameter order, which is the flat buffer's order, so such a run resumes with the same moments."""
    group = opt_sd["param_groups"][0]
    ids = list(group["params"])
    if len(ids) == 1:
        return opt_sd
    state = opt_sd["state"]
    if not all(i in state for i in ids):  # no step taken yet
        return {"state": {}, "param_groups": [{**group, "params": [0]}]}
    flat = {"step": state[ids[0]]["step"]}
    for key in ("exp_avg", "exp_avg_sq"):
        flat[key] = torch.cat([state[i][key].reshape(-1) for i in ids])
    return {"state": {0: flat}, "param_groups": [{**group, "params": [0]}]}


class NaNLossError(SchedcpError):
    """The TD loss became NaN or infinite."""


class TrainingInterrupted(SchedcpError):
    """SIGINT / SIGTERM during training: a checkpoint was written at the end of the current block of episodes."""

    def __init__(self, message: str, *, hint: str | None = None, exit_code: int = 130):
        super().__init__(message, hint=hint)
        self.exit_code = exit_code


@dataclass
class TrainState:
    """Everything of a run besides the agent: with the agent it resumes the run exactly (the replay memory, the
    generator of frames / exploration / mini-batches, the curve)."""

    episode: int = 0
    curve_episodes: list[int] = field(default_factory=list)
    curve_returns: list[float] = field(default_factory=list)
    losses: list[float] = field(default_factory=list)
    rng_state: Mapping[str, Any] | None = None
    memory: ReplayMemory | None = None
    best_episode: int = -1  # the validation point with the highest return so far (-1: none yet)
    best_return: float = float("-inf")
    best_online: dict | None = None  # the online network's weights at that point
    # TrainConfig.average_last: the running sum of the online weights at the snapshots so far, and their count
    average_sum: dict | None = None
    average_count: int = 0
    average_for: int = 0  # the run length (episodes) the snapshots were chosen for


def record_validation(state: TrainState, agent: DDQNAgent, value: float) -> None:
    """Append a validation point to the curve (Fig. 6) and keep the weights of the best one (ties: the earlier)."""
    state.curve_episodes.append(state.episode)
    state.curve_returns.append(value)
    if value > state.best_return:
        state.best_return = float(value)
        state.best_episode = int(state.episode)
        state.best_online = {k: v.detach().clone() for k, v in agent.online.state_dict().items()}


def add_to_average(state: TrainState, agent: DDQNAgent, episodes: int) -> None:
    """Add the online weights to the running sum of the weight average (TrainConfig.average_last) of a run of
    ``episodes`` episodes."""
    state.average_for = int(episodes)
    sd = agent.online.state_dict()
    if state.average_sum is None:
        state.average_sum = {k: v.detach().to(torch.float64).clone() for k, v in sd.items()}
    else:
        for k, v in sd.items():
            state.average_sum[k] += v.detach().to(torch.float64)
    state.average_count += 1


def keep_average(state: TrainState, agent: DDQNAgent, val_env: Any, val_frames: np.ndarray) -> None:
    """The kept weights become the average of the snapshots (the mean in float64, stored as the network's dtype),
    with their own validation return; the online weights are left as they are (they resume the run)."""
    assert state.average_sum is not None and state.average_count > 0
    online = {k: v.detach().clone() for k, v in agent.online.state_dict().items()}
    mean = {k: (v / state.average_count).to(online[k].dtype) for k, v in state.average_sum.items()}
    agent.online.load_state_dict(mean)
    try:
        value = validation_return(agent, val_env, val_frames)
    finally:
        agent.online.load_state_dict(online)
    state.best_online, state.best_return, state.best_episode = mean, float(value), int(state.episode)


@dataclass(frozen=True)
class AtBandwidths:
    """Validation at several bandwidths in one batch: every validation frame once per bandwidth, each on its paired
    draw at that bandwidth (the draws of one environment per bandwidth), stepped together
    (:func:`~schedcp_cli.rl.ddqn.validation_return`; tested equal to one environment per bandwidth)."""

    env: Any  # a SchedulingEnv
    bandwidths_khz: tuple[float, ...]

    def episodes(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(frames, bandwidths) of the batch: ``frames`` once per bandwidth, bandwidth-major."""
        frames = np.asarray(frames)
        return np.tile(frames, len(self.bandwidths_khz)), np.repeat(np.asarray(self.bandwidths_khz), len(frames))


def greedy_return(agent: DDQNAgent, env: Any, frames: np.ndarray) -> float:
    """Mean undiscounted return of the greedy policy on ``frames`` (the validation curve of Fig. 6)."""
    obs, info = env.reset(frames)
    total = np.zeros(len(frames))
    done = False
    while not done:
        obs, r, done, info = env.step(agent.greedy_actions(obs, info["action_mask"]))
        total += r
    return float(total.mean())


def greedy_returns_at_bandwidths(agent: DDQNAgent, val: AtBandwidths, frames: np.ndarray) -> list[float]:
    """:func:`greedy_return` at each bandwidth of ``val`` (:class:`AtBandwidths`), all
    bandwidths stepped as one batch. The Q-network runs on each bandwidth's block of episodes apart, as on one
    environment per bandwidth, so the actions and returns are theirs bit for bit."""
    nb, f = len(val.bandwidths_khz), len(frames)
    ep_frames, bws = val.episodes(frames)
    obs, info = val.env.reset(ep_frames, bandwidths_khz=bws)
    total = np.zeros(len(ep_frames))
    blocks = [slice(i * f, (i + 1) * f) for i in range(nb)]
    done = False
    while not done:
        mask = info["action_mask"]
        actions = np.concatenate([agent.greedy_actions(obs[b], mask[b]) for b in blocks])
        obs, r, done, info = val.env.step(actions)
        total += r
    return [float(total[b].mean()) for b in blocks]


def validation_return(agent: DDQNAgent, val_env: Any, frames: np.ndarray) -> float:
    """The validation return: :func:`greedy_return` on one environment, or the mean over several bandwidths
    (``TrainConfig.val_bandwidths_khz``): one environment per bandwidth (a list; the plain form) or one batch of
    them (:class:`AtBandwidths`, what ``schedcp train`` runs)."""
    if isinstance(val_env, (list, tuple)):
        return float(np.mean([greedy_return(agent, v, frames) for v in val_env]))
    if isinstance(val_env, AtBandwidths):
        return float(np.mean(greedy_returns_at_bandwidths(agent, val_env, frames)))
    return greedy_return(agent, val_env, frames)


def train_ddqn(env: Any, val_env: Any, val_frames: np.ndarray, cfg: TrainConfig, *, seed: int = 0,
               agent: DDQNAgent | None = None, state: TrainState | None = None,
               on_progress: Callable[[TrainState, dict[str, float]], None] | None = None,
               on_checkpoint: Callable[[DDQNAgent, TrainState], None] | None = None,
               should_stop: Callable[[], str | None] | None = None,
               on_demonstrations: Callable[[int], None] | None = None) -> tuple[DDQNAgent, TrainState]:
    """Algorithm 1: roll out episodes E at a time on random training frames, store transitions, one update per
    finished episode, target copied every ``target_every`` episodes, validation every ``val_every`` episodes.

    ``on_checkpoint`` is called every ``checkpoint_every`` episodes and at the end, between blocks of episodes, where
    ``(agent, state)`` (state holding the replay memory and the generator's state) resumes the run exactly. When
    ``should_stop()`` returns a reason (a signal's name), the run checkpoints and raises :class:`TrainingInterrupted`.
    ``seed``: the agent's initial weights and the generator of frames, exploration and mini-batches.
    ``on_demonstrations(done)``: after each block of demonstration episodes built (``demo_episodes``)."""
    threads_before = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    # Adam's second moments of tiny gradients reach subnormal floats, which are slow on x86; flush them to zero
    # (torch cannot report the previous setting: it is switched back off afterwards, torch's default)
    flushing = torch.set_flush_denormal(True)
    try:
        return _train_ddqn(env, val_env, val_frames, cfg, seed, agent, state, on_progress, on_checkpoint,
                           should_stop, on_demonstrations)
    finally:
        torch.set_num_threads(threads_before)
        if flushing:
            torch.set_flush_denormal(False)


def roll_out_block(env: Any, agent: DDQNAgent, batch: Any, eps: np.ndarray, rng: np.random.Generator,
                   memory: ReplayMemory) -> None:
    """E episodes at once, epsilon-greedy (``eps`` per episode), every episode on its own channel draw (Algorithm 1);
    their (n-step) transitions into the replay memory."""
    dq = agent.cfg
    e = len(eps)
    obs, info = env.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
    done = False
    trajectory: list[tuple[np.ndarray, ...]] = []
    while not done:
        a = agent.act(obs, eps, rng, info["action_mask"])
        obs2, r, done, info = env.step(a)
        if dq.n_step == 1:
            memory.add(obs, a, r, obs2, np.full(e, float(done), np.float32))
        else:
            trajectory.append((obs, a, r))
        obs = obs2
    if trajectory:
        states = np.stack([s for s, _, _ in trajectory] + [obs])
        memory.add(*n_step_transitions(states, np.stack([a for _, a, _ in trajectory]),
                                       np.stack([r for _, _, r in trajectory]), dq.gamma, dq.n_step))


def learn_from_block(agent: DDQNAgent, update: Callable, memory: ReplayMemory, state: TrainState, e: int,
                     cfg: TrainConfig, rng: np.random.Generator, demos: ReplayMemory | None = None) -> None:
    """Per-episode semantics over a block of ``e`` finished episodes: each gets its mini-batch update(s) once the
    memory holds the warm-up, and the target network is copied whenever the episode count passes a multiple of
    ``target_every``. With ``demos``, each mini-batch ends with ``demo_rows`` of them (:func:`mixed_batch`)."""
    dq = cfg.ddqn

    def sample() -> tuple[np.ndarray, ...]:
        if demos is None:
            return memory.sample(rng, dq.batch_size)
        return mixed_batch(memory, demos, rng, dq.batch_size, dq.demo_rows)
    for _ in range(e):
        state.episode += 1
        if memory.size >= max(dq.warmup_transitions, dq.batch_size):
            if dq.lr_schedule != "constant":
                for group in agent.opt.param_groups:
                    group["lr"] = learning_rate_at(state.episode, cfg.episodes, dq)
            for _ in range(dq.updates_per_episode):
                loss = update(sample())
                if not math.isfinite(loss):
                    raise NaNLossError(
                        f"the TD loss became {loss} at episode {state.episode}",
                        hint="the last good checkpoint was kept; lower --lr or check the reward scale")
                state.losses.append(loss)
        if state.episode % dq.target_every == 0:
            agent.sync_target()


def pretrain_on_demonstrations(agent: DDQNAgent, demos: ReplayMemory, cfg: TrainConfig,
                                rng: np.random.Generator) -> list[float]:
    """DQfD's pre-training: ``demo_pretrain_updates`` mini-batches of demonstrations alone (TD and large-margin
    loss), the target copied every ``target_every`` updates (training's ratio: one update an episode). Returns the
    losses."""
    dq = cfg.ddqn
    losses = []
    for i in range(cfg.demo_pretrain_updates):
        loss = agent.update(demos.sample(rng, dq.batch_size), dq.batch_size)
        if not math.isfinite(loss):
            raise NaNLossError(f"the loss became {loss} at pre-training update {i + 1}",
                               hint="lower --lr or [ddqn] demo_weight")
        losses.append(loss)
        if (i + 1) % dq.target_every == 0:
            agent.sync_target()
    return losses


def _train_ddqn(env: Any, val_env: Any, val_frames: np.ndarray, cfg: TrainConfig, seed: int,
                agent: DDQNAgent | None, state: TrainState | None, on_progress, on_checkpoint,
                should_stop=None, on_demonstrations=None) -> tuple[DDQNAgent, TrainState]:
    dq = cfg.ddqn
    n_frames = env.data.num_frames
    if n_frames == 0:
        raise SchedcpError("the training split has no frames", hint="run `schedcp preprocess` with more scenes")
    agent = agent or DDQNAgent(env.obs_dim, env.num_actions, dq, seed=seed)
    update: Callable[[tuple[np.ndarray, ...]], float]
    if dq.fused:
        update = FusedUpdate(agent)
    elif cfg.demo_episodes:  # each mini-batch ends with demo_rows demonstrations (the large-margin loss's rows)
        update = functools.partial(agent.update, demo_rows=dq.demo_rows)
    else:
        update = agent.update
    state = state or TrainState()
    rng = np.random.default_rng([seed, 0xD0])
    if state.rng_state is not None:
        rng.bit_generator.state = state.rng_state
    memory = state.memory
    if memory is None:
        memory = state.memory = ReplayMemory(dq.memory_size, env.obs_dim)
    demos = None
    if cfg.demo_episodes:  # a function of the seed, data and config: built again when a run resumes, never saved
        demos = ReplayMemory(cfg.demo_episodes * env.slots, env.obs_dim)
        demonstrations(env, cfg.demo_episodes, cfg.parallel_episodes, seed, dq.gamma, dq.n_step, demos,
                       on_block=on_demonstrations, bandwidth_mix_khz=cfg.demo_bandwidth_mix_khz)
        if state.episode == 0 and cfg.demo_pretrain_updates:
            state.losses.extend(pretrain_on_demonstrations(agent, demos, cfg, rng))
    t_start = time.perf_counter()
    ep0 = state.episode
    next_val = (state.episode // cfg.val_every + 1) * cfg.val_every
    next_ckpt = (state.episode // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    if state.average_count and state.average_for != cfg.episodes:
        raise SchedcpError(f"the weight average of this run was taken for {state.average_for} episodes, not "
                           f"{cfg.episodes}: its snapshots belong to that length",
                           hint=f"resume with --episodes {state.average_for}, or train afresh without --resume")
    if state.episode == 0:
        record_validation(state, agent, validation_return(agent, val_env, val_frames))
    # the episodes: schedcp train's stream of the one episode source (frames from the run's generator, which also
    # explores; channels keyed by the seed and the episode's index)
    source = EpisodeSource(n_frames, TRAIN_STREAM, rng, state.episode)
    while state.episode < cfg.episodes:
        e = min(cfg.parallel_episodes, cfg.episodes - state.episode)
        eps = np.array([epsilon_at(state.episode + i, dq) for i in range(e)])
        roll_out_block(env, agent, source.draw(e), eps, rng, memory)
        learn_from_block(agent, update, memory, state, e, cfg, rng, demos)
        if state.episode >= next_val or state.episode >= cfg.episodes:
            record_validation(state, agent, validation_return(agent, val_env, val_frames))
            next_val = (state.episode // cfg.val_every + 1) * cfg.val_every
        if cfg.snapshot_due(state.episode, e):
            add_to_average(state, agent, cfg.episodes)
        if cfg.average_last and state.episode >= cfg.episodes:
            keep_average(state, agent, val_env, val_frames)
        state.rng_state = rng.bit_generator.state
        saved = False
        if on_checkpoint is not None and (state.episode >= next_ckpt or state.episode >= cfg.episodes):
            on_checkpoint(agent, state)
            saved = True
            next_ckpt = (state.episode // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        reason = should_stop() if should_stop is not None else None
        if reason and state.episode < cfg.episodes:
            if on_checkpoint is not None and not saved:
                on_checkpoint(agent, state)
            raise TrainingInterrupted(f"training stopped by {reason} at episode {state.episode} of {cfg.episodes}; "
                                      "a checkpoint was written", exit_code=143 if reason == "SIGTERM" else 130)
        if on_progress is not None:
            elapsed = time.perf_counter() - t_start
            on_progress(state, {
                "eps_per_s": (state.episode - ep0) / max(elapsed, 1e-9),
                "epsilon": float(epsilon_at(state.episode, dq)),
                "loss": float(np.mean(state.losses[-50:])) if state.losses else float("nan"),
                "val_return": state.curve_returns[-1],
            })
    return agent, state
