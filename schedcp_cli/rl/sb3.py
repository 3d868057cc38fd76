"""Stable-Baselines3 on the batched scheduling environment (``pip install -e ".[sb3]"``).

- :class:`SchedulingVecEnv`: the batched :class:`~schedcp_cli.scheduling.env.SchedulingEnv` (E episodes stepped at once by
  numpy) as an SB3 ``VecEnv``, so SB3's off-policy algorithms collect E transitions per call instead of one. All E
  episodes start and end together (one sensor interval is T slots): at the last slot every ``done`` is True, each
  ``info`` holds ``terminal_observation`` (what SB3 stores as s' of the terminal transition) and
  ``TimeLimit.truncated = False`` (the interval's end is a real end, as in the Gymnasium adapter), and the returned
  observations are those of E new episodes from the one episode source every trainer uses
  (:mod:`schedcp_cli.scheduling.episodes`: a fresh channel per episode, the stream following from ``VecEnv.seed(s)``,
  applied at the next ``reset``). Observations are the environment's own, shared with every other path; each info
  holds ``action_mask`` and ``action_masks()`` answers sb3-contrib's maskable algorithms.
- :func:`dqn_settings`: SB3 DQN keyword arguments at ``schedcp train``'s settings (network, optimiser, memory,
  exploration, one update per finished episode); :func:`target_every_updates`: the algorithm class with its target
  copied every 10 updates, as ``schedcp train`` copies (SB3 copies during collection only).
- :class:`SB3Scheduler`: a saved SB3 DQN / QR-DQN model as a ``schedcp eval`` plug-in
  (``--methods schedcp_cli.rl.sb3:SB3Scheduler --method-option sb3.model=path/dqn_{seed}.zip``). The model file is read
  as data (the JSON description and the ``policy.pth`` weights, ``torch.load(weights_only=True)``), never unpickled.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import SchedcpError
from ..scheduling.env import OBS_BOUND, EnvConfig, SchedulingData, SchedulingEnv
from ..scheduling.episodes import EpisodeSource
from .plugins import LinearQScheduler

if TYPE_CHECKING:
    from sb3_contrib import QRDQN
    from stable_baselines3 import DQN

INSTALL_HINT = 'pip install -e ".[sb3]" (stable-baselines3, sb3-contrib)'


def require_sb3() -> None:
    """One-line error unless Stable-Baselines3 is installed."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise SchedcpError("Stable-Baselines3 is not installed", hint=INSTALL_HINT) from None


try:
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import VecEnv
except ImportError:  # pragma: no cover - the sb3 extra is missing; SB3Scheduler still works
    VecEnv = object  # type: ignore[misc,assignment]  # a stand-in base class


PER_EPISODE_METHODS = ("action_masks",)  # env_method answers these per index, one episode each


class SchedulingVecEnv(VecEnv):
    """``num_envs`` scheduling episodes as one SB3 ``VecEnv`` over one batched :class:`SchedulingEnv`."""

    render_mode = None

    def __init__(self, data: SchedulingData, num_envs: int, config: EnvConfig | None = None, seed: int = 0):
        require_sb3()
        if num_envs < 1:
            raise SchedcpError(f"num_envs {num_envs}: expected at least 1")
        if data.num_frames == 0:
            raise SchedcpError("SchedulingVecEnv: the data holds no frames")
        self.core = SchedulingEnv(data, config)
        obs_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), np.float32)
        super().__init__(int(num_envs), obs_space, spaces.Discrete(self.core.num_actions))
        self.source = EpisodeSource.seeded(data.num_frames, seed)
        self._actions: np.ndarray | None = None

    # -- the VecEnv contract -----------------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:
            self.source = EpisodeSource.seeded(self.core.data.num_frames, self._seeds[0])
        frames = self._options[0].get("frames")
        obs = self._start() if frames is None else self._start_paired(np.asarray(frames, dtype=np.int64))
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, dtype=np.int64).reshape(-1)
        if a.shape != (self.num_envs,) or (a < 0).any() or (a >= self.core.num_actions).any():
            raise ValueError(f"expected {self.num_envs} actions in [0, {self.core.num_actions}), got {actions!r}")
        self._actions = a

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, reward, done, _ = self.core.step(self._actions)
        self._actions = None
        infos = self._infos(self.core.frames)
        if done:
            for i, info in enumerate(infos):
                info["terminal_observation"] = obs[i]
                info["TimeLimit.truncated"] = False
            obs = self._start()
        return obs, reward.astype(np.float32), np.full(self.num_envs, done), infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: Any = None, **method_kwargs) -> list[Any]:
        out = getattr(self, method_name)(*method_args, **method_kwargs)  # one environment serves every index
        if method_name in PER_EPISODE_METHODS:  # one row per episode: index i answers for episode i
            return [out[i] for i in self._indices(indices)]
        return [out for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    # -- helpers -----------------------------------------------------------------------------------------------------
    def _indices(self, indices: Any) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices

    def _infos(self, frames: np.ndarray) -> list[dict[str, Any]]:
        present = self.core.action_mask(frames)
        return [{"frame": int(f), "action_mask": present[i].copy()} for i, f in enumerate(frames)]

    def _start(self) -> np.ndarray:
        """E new training episodes from the episode source (fresh channels)."""
        batch = self.source.draw(self.num_envs)
        obs, _ = self.core.reset(batch.frames, episodes=batch.episodes, stream=batch.stream)
        self.reset_infos = self._infos(batch.frames)
        return obs

    def _start_paired(self, frames: np.ndarray) -> np.ndarray:
        """Episodes on the given frames with their paired (evaluation) draws: ``reset`` with options ``frames``."""
        obs, _ = self.core.reset(frames)
        self.reset_infos = self._infos(frames)
        return obs

    def action_masks(self) -> np.ndarray:
        """(num_envs, A) bool: the actions open in each episode's frame (K = 1: the collaborators present; sb3-contrib's maskable
        algorithms call this through ``env_method``)."""
        return self.core.action_mask().copy()


QRDQN_QUANTILES = 25  # fewer than sb3-contrib's default of 200, which trains several times slower (`bench rl --algo qrdqn`)


def dqn_settings(episodes: int, slots: int, num_envs: int, ddqn: Any = None,
                 schedule_episodes: int | None = None, algo: str = "dqn",
                 n_quantiles: int = QRDQN_QUANTILES) -> dict[str, Any]:
    """SB3 ``DQN`` keyword arguments at ``schedcp train``'s settings (:class:`~schedcp_cli.rl.ddqn.DDQNConfig`), in
    SB3's units (transitions): one gradient step per finished episode (``train_freq`` T steps, ``num_envs`` gradient
    steps), epsilon 1 -> 0.02 over the first 16,000 episodes (of
    ``schedule_episodes``, default ``episodes``: a shorter run with the schedule of a longer one), Huber loss, grad
    norm clip 10, Adam with torch's fused kernel (the same step; SB3's default is the per-tensor loop). The target:
    ``target_update_interval`` is every 10 episodes in env steps, which SB3 counts during collection only (one copy
    per burst of ``num_envs`` updates on the batched env); :func:`target_every_updates`, which
    :func:`train_sb3_dqn` uses, copies every 10 updates instead. Not the same:
    SB3's DQN target is not double-Q, and its exploration draws one coin per step for all E episodes. For
    ``algo="qrdqn"`` (sb3-contrib's QR-DQN) the same settings, with ``n_quantiles`` quantiles."""
    from .ddqn import DDQNConfig

    dq = ddqn or DDQNConfig()
    kwargs: dict[str, Any] = {
        "learning_rate": dq.lr, "batch_size": dq.batch_size, "gamma": dq.gamma, "buffer_size": dq.memory_size,
        "learning_starts": max(dq.warmup_transitions, dq.batch_size), "max_grad_norm": dq.grad_clip,
        "train_freq": (slots, "step"), "gradient_steps": num_envs * dq.updates_per_episode,
        "target_update_interval": dq.target_every * slots, "exploration_initial_eps": dq.eps_start,
        "exploration_final_eps": dq.eps_end,
        "exploration_fraction": dq.eps_decay_episodes / max(schedule_episodes or episodes, 1),
        "policy_kwargs": {"net_arch": list(dq.hidden), "optimizer_kwargs": {"fused": True}},
    }
    if algo == "qrdqn":
        kwargs["policy_kwargs"]["n_quantiles"] = int(n_quantiles)
    return kwargs


SB3_COPY_OFF = 2 ** 62  # an env-step interval no run reaches: SB3's own target copy never fires


def target_every_updates(algo_cls: Any, updates: int) -> Any:
    """``algo_cls`` (SB3's ``DQN`` or sb3-contrib's ``QRDQN``) with its target network copied after every ``updates``
    gradient steps, inside ``train()``, as ``schedcp train`` copies. SB3 itself copies in ``_on_step``, during
    collection, counting env steps: with a collection of E episodes followed by E gradient steps, every copy falls
    between two bursts, so the target was refreshed once per burst of E = 100 updates, not every 10. Here
    ``_on_step`` runs as SB3's with its copy switched off (exploration is updated as before) and ``train(n)`` runs
    SB3's ``train(1)`` n times, the same samples and steps, with a copy after every ``updates``-th."""
    from stable_baselines3.common.utils import polyak_update

    if updates < 1:
        raise ValueError(f"target copy every {updates} updates: at least 1")

    class TargetEveryUpdates(algo_cls):
        def _on_step(self) -> None:
            interval = getattr(self, "target_update_interval")  # noqa: B009 (SB3's attribute, untyped here)
            setattr(self, "target_update_interval", SB3_COPY_OFF)  # noqa: B010
            try:
                super()._on_step()
            finally:
                setattr(self, "target_update_interval", interval)  # noqa: B010

        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            for _ in range(gradient_steps):
                super().train(1, batch_size)
                if self._n_updates % updates == 0:
                    online, target = (self.quantile_net, self.quantile_net_target) if hasattr(self, "quantile_net") \
                        else (self.q_net, self.q_net_target)
                    polyak_update(online.parameters(), target.parameters(), 1.0)
                    polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

    TargetEveryUpdates.__name__ = TargetEveryUpdates.__qualname__ = f"{algo_cls.__name__}TargetEvery{updates}"
    return TargetEveryUpdates


def train_sb3_dqn(data: SchedulingData, cfg: EnvConfig, *, episodes: int, seed: int = 0, envs: int = 100,
                  single: bool = False, algo: str = "dqn", validator: Any = None, val_every: int = 100,
                  best_path: str | Path | None = None, schedule_episodes: int | None = None,
                  tensorboard: str | Path | None = None) -> tuple[Any, dict[str, Any]]:
    """SB3 DQN (or sb3-contrib's QR-DQN) at :func:`dqn_settings` for ``episodes`` episodes on the batched
    :class:`SchedulingVecEnv` of ``envs`` episodes, or (``single=True``) on the single Gymnasium env, one episode at a
    time, as SB3 runs any ``gymnasium.Env``; with a :class:`~schedcp_cli.rl.validation.Validator`, validation every
    ``val_every`` episodes and the best network saved to ``best_path``; ``tensorboard``: a folder that also gets the
    validation return, loss, epsilon and episodes/s as TensorBoard events (``<DIR>/sb3_<algo>/seed_<k>``, the tags
    of ``schedcp train --tensorboard``). Returns (model, throughput and curve)."""
    require_sb3()
    import time

    import torch
    from stable_baselines3.common.vec_env import VecMonitor

    from ..scheduling.gym_env import SchedulingGymEnv
    from .ddqn import DDQNConfig
    from .validation import sb3_best_validation

    Algo: type[DQN] | type[QRDQN]
    if algo == "qrdqn":
        try:
            from sb3_contrib import QRDQN as Algo
        except ImportError:
            raise SchedcpError("QR-DQN needs sb3-contrib", hint=INSTALL_HINT) from None
    elif algo == "dqn":
        from stable_baselines3 import DQN as Algo
    else:
        raise SchedcpError(f"algo {algo}: expected dqn or qrdqn")
    Algo = target_every_updates(Algo, DDQNConfig().target_every)
    n_envs = 1 if single else envs
    kwargs = dqn_settings(episodes, cfg.slots, n_envs, schedule_episodes=schedule_episodes, algo=algo)
    quantiles = kwargs["policy_kwargs"].get("n_quantiles", 1)
    env = SchedulingGymEnv(data, cfg) if single else VecMonitor(SchedulingVecEnv(data, envs, cfg, seed=seed))
    from .tensorboard import loop_events

    events = loop_events(tensorboard, f"sb3_{algo}", seed)
    callback = None
    if validator is not None or events is not None:
        callback = sb3_best_validation(validator, val_every, cfg.slots, n_envs, best_path, data.num_collaborators,
                                       quantiles, events=events)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `schedcp train` (fastest for this small network)
    flushing = torch.set_flush_denormal(True)  # as `schedcp train`: Adam's subnormal moments are slow on x86
    try:
        model = Algo("MlpPolicy", env, seed=seed, device="cpu", **kwargs)
        t0 = time.perf_counter()
        model.learn(total_timesteps=episodes * cfg.slots, callback=callback)
        elapsed = time.perf_counter() - t0
        if callback is not None:
            callback.keeps.after(model.num_timesteps // cfg.slots, callback._net(), final=True)
    finally:
        torch.set_num_threads(threads)
        if flushing:
            torch.set_flush_denormal(False)
        if events is not None:
            events.close()
    done = model.num_timesteps // cfg.slots
    info = {"library": "sb3", "algo": algo, "path": "single" if single else "batched", "seed": seed,
            "num_envs": n_envs, "episodes": int(done), "elapsed_s": elapsed, "episodes_per_s": done / elapsed,
            "env_steps_per_s": model.num_timesteps / elapsed, "gradient_steps": int(model._n_updates),
            "gradient_steps_per_episode": model._n_updates / max(done, 1), "reward": cfg.reward,
            "validation": callback.keeps.summary() if validator is not None and callback is not None else None,
            "settings": {k: v for k, v in kwargs.items() if k != "policy_kwargs"} | {
                k: v for k, v in kwargs["policy_kwargs"].items() if k in ("net_arch", "n_quantiles")}}
    return model, info


# ---------------------------------------------------------------------------------------------------------------------
# A saved SB3 model as a schedcp eval plug-in
# ---------------------------------------------------------------------------------------------------------------------
def read_sb3_q_network(path: str | Path) -> dict[str, Any]:
    """From an SB3 DQN / QR-DQN ``.zip``, as data only: the algorithm (``dqn`` | ``qrdqn``), the observation size,
    the number of actions, quantiles, and the online network's layers as (weight, bias) tensors (ReLU between)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise SchedcpError(f"{path}: no such SB3 model file", hint="train one first (examples/sb3_dqn.py)")
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
            with zf.open("policy.pth") as fh:
                import io

                state = torch.load(io.BytesIO(fh.read()), map_location="cpu", weights_only=True)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, RuntimeError, OSError) as exc:
        raise SchedcpError(f"{path}: not a readable SB3 model ({type(exc).__name__}: {exc})") from None
    policy = str(data.get("policy_class", ""))
    kwargs = data.get("policy_kwargs", {})
    act = str(kwargs.get("activation_fn", "ReLU")) if isinstance(kwargs, dict) else "ReLU"
    if "ReLU" not in act:
        raise SchedcpError(f"{path}: activation {act} is not supported (ReLU, SB3's default, is)")
    for algo, prefix in (("qrdqn", "quantile_net.quantile_net."), ("dqn", "q_net.q_net.")):  # noqa: B007 (algo is read after the break)
        idx = sorted({int(k[len(prefix):].split(".")[0]) for k in state if k.startswith(prefix)})
        if idx:
            break
    else:
        raise SchedcpError(f"{path}: neither a DQN nor a QR-DQN model (no q_net / quantile_net weights)",
                           hint=f"policy: {policy[:80]}")
    layers = [(state[f"{prefix}{i}.weight"], state[f"{prefix}{i}.bias"]) for i in idx]
    obs_dim = int(layers[0][0].shape[1])
    out = int(layers[-1][0].shape[0])
    n_quantiles = int(kwargs.get("n_quantiles", 200)) if algo == "qrdqn" and isinstance(kwargs, dict) else 1
    if out % n_quantiles:
        raise SchedcpError(f"{path}: {out} outputs are not a multiple of {n_quantiles} quantiles")
    return {"algo": algo, "obs_dim": obs_dim, "num_actions": out // n_quantiles, "n_quantiles": n_quantiles,
            "layers": layers}


class SB3Scheduler(LinearQScheduler):
    """A saved SB3 DQN or QR-DQN model: argmax of its Q-values (QR-DQN: the mean over quantiles) over the present
    collaborators, as schedcp's own agents act. Options: ``model`` (the ``.zip``; ``{seed}`` in it becomes the
    evaluation seed), ``time_feature`` / ``lookahead_feature`` as the model was trained. The acting is
    :class:`~schedcp_cli.rl.plugins.LinearQScheduler`'s, shared with the plug-in for any Q-network."""

    name = "sb3"

    def __init__(self, model: str, time_feature: bool = False, lookahead_feature: bool = False):
        net = read_sb3_q_network(model)
        self.model_path = str(model)
        self.algo = net["algo"]
        self.obs_dim = net["obs_dim"]
        self.num_actions = net["num_actions"]
        self.n_quantiles = net["n_quantiles"]
        self.layers = net["layers"]
        self.time_feature = bool(time_feature)
        self.lookahead_feature = bool(lookahead_feature)
        for i, (w, b) in enumerate(self.layers):
            if not (w.isfinite().all() and b.isfinite().all()):
                raise SchedcpError(f"{model}: layer {i} holds weights that are not finite (NaN or inf)")
