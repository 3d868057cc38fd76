"""Schedulers behind one small interface: ``reset(env)`` then ``act(obs, info) -> actions (E,)``, batched.

The paper's baselines (Section IV-B): ``nearest`` (the link to the nearest CAV), ``round_robin``, ``max_rate`` (largest
rate at the slot's start). Ours in addition: ``nearest_any`` (the nearest collaborator, the RSU included), ``random``, ``proportional_fair`` (the classic cellular scheduler),
``greedy`` (one-step lookahead on the priority mass the next slot would deliver, from what the ego knows), and the
bounds ``no_collab`` / ``full_collab`` (evaluated directly on the tables, no channel). A user's own policy plugs in by
import path: ``--methods mypkg.mod:MyPolicy`` (see examples/custom_scheduler.py).
"""

from __future__ import annotations

import importlib
import inspect
import re
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .errors import SchedcpError


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, env: Any) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray: ...


def _mask_absent(score: np.ndarray, present: np.ndarray) -> np.ndarray:
    return np.where(present, score, -np.inf)


class BasePolicy:
    name = "base"

    def reset(self, env: Any) -> None:
        self.env = env

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class Nearest(BasePolicy):
    """The link to the nearest CAV (the paper's Nearest): roadside units are passed over while a CAV is present;
    with no CAV present, the nearest present collaborator."""

    name = "nearest"

    def act(self, obs, info):
        present = info["present"]
        cav = present & ~info["is_rsu"]
        eligible = np.where(cav.any(1, keepdims=True), cav, present)
        return np.argmax(_mask_absent(-info["distance_m"], eligible), axis=1)


class NearestAny(BasePolicy):
    """Always the closest collaborator, a roadside unit included (not the paper's rule: its Nearest is a CAV)."""

    name = "nearest_any"

    def act(self, obs, info):
        return np.argmax(_mask_absent(-info["distance_m"], info["present"]), axis=1)


class RoundRobin(BasePolicy):
    """Cycle through the present collaborators, one slot each (the paper's RR)."""

    name = "round_robin"

    def act(self, obs, info):
        present = info["present"]
        n_present = np.maximum(present.sum(1), 1)
        k = info["t"] % n_present  # the k-th present collaborator
        order = np.cumsum(present, axis=1) - 1
        hit = (order == k[:, None]) & present
        return np.where(hit.any(1), np.argmax(hit, axis=1), 0)


class MaxRate(BasePolicy):
    """The link with the largest instantaneous rate at the slot's start (the paper's Max Rate)."""

    name = "max_rate"

    def act(self, obs, info):
        return np.argmax(_mask_absent(info["rate_now_bps"], info["present"]), axis=1)


class RandomPolicy(BasePolicy):
    """A uniformly random present collaborator each slot (seeded)."""

    name = "random"

    def __init__(self, seed: int = 0):
        self.seed = seed

    def reset(self, env):
        super().reset(env)
        self.rng = np.random.default_rng([self.seed, 0x7A])

    def act(self, obs, info):
        u = self.rng.random(info["present"].shape)
        return np.argmax(_mask_absent(u, info["present"]), axis=1)


class ProportionalFair(BasePolicy):
    """argmax_j r_j(t) / T_j(t), T_j an exponential average of the throughput served to j (beta = 0.1)."""

    name = "proportional_fair"

    def __init__(self, beta: float = 0.1):
        self.beta = beta

    def reset(self, env):
        super().reset(env)
        self.avg = None

    def act(self, obs, info):
        r = info["rate_now_bps"]
        if self.avg is None or info["t"] == 0:
            self.avg = np.maximum(r.mean(1, keepdims=True) * np.ones_like(r) * 0.1, 1.0)
        a = np.argmax(_mask_absent(r / self.avg, info["present"]), axis=1)
        served = np.zeros_like(r)
        served[np.arange(len(a)), a] = r[np.arange(len(a)), a]
        self.avg = (1 - self.beta) * self.avg + self.beta * served
        return a


class Greedy(BasePolicy):
    """One-step lookahead: the collaborator whose next B^_j cells (from h^{t,0}) carry the most remaining priority
    sum R_j^t (the label-free utility's proxy), using only what the ego knows."""

    name = "greedy"

    def act(self, obs, info):
        r = info["remaining_priority"]()  # (E, N, C)
        sent = info["sent"]
        # cells the next slot would deliver at the slot-start rate, fractional bits carried over; at least one, so that
        # a link too slow to finish a cell this slot is still judged by the cell it is working on
        b_hat = np.maximum(np.floor(info["grids_now"] + info["carry"]), 1).astype(np.int64)
        rank = info["rank"]
        nxt = (rank >= sent[:, :, None]) & (rank < (sent + b_hat)[:, :, None])
        gain = (r * nxt).sum(-1)
        gain = gain + 1e-9 * info["rate_now_bps"]  # ties (nothing left anywhere) go to the faster link
        return np.argmax(_mask_absent(gain, info["present"]), axis=1)


BUILTIN: dict[str, type] = {
    p.name: p for p in (Nearest, NearestAny, RoundRobin, MaxRate, RandomPolicy, ProportionalFair, Greedy)
}
BOUNDS = ("no_collab", "full_collab")
PAPER_BASELINES = ("nearest", "round_robin", "max_rate")


def load_policy(spec: str, **kwargs: Any) -> BasePolicy:
    """A built-in policy by name, or a user's class by import path ``package.module:ClassName``.

    An import path imports that module, by design: it runs the module's code like any ``import`` (only name code
    you trust). Nothing read from a cache is ever imported or unpickled."""
    if spec in BUILTIN:
        return BUILTIN[spec](**kwargs) if kwargs and spec == "random" else BUILTIN[spec]()
    if ":" not in spec:
        raise SchedcpError(f"--methods: unknown method '{spec}'",
                           hint=f"built-in: {', '.join([*BUILTIN, *BOUNDS])}, or an import path module:Class")
    mod_name, _, cls_name = spec.partition(":")
    if not _DOTTED.fullmatch(mod_name) or not cls_name.isidentifier():
        raise SchedcpError(f"--methods {spec}: expected an import path module:Class",
                           hint="a dotted module name (e.g. mypkg.schedulers, no leading dot) and a class name")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise SchedcpError(f"--methods {spec}: cannot import module '{mod_name}' ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - the module's own code failed while importing
        raise SchedcpError(f"--methods {spec}: importing '{mod_name}' raised {type(exc).__name__}: "
                           f"{str(exc)[:160]}") from None
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise SchedcpError(f"--methods {spec}: module '{mod_name}' has no '{cls_name}'")
    if not inspect.isclass(cls):
        raise SchedcpError(f"--methods {spec}: '{cls_name}' is a {type(cls).__name__}, not a class",
                           hint="name a scheduler class with reset(env) and act(obs, info)")
    try:
        pol = cls()
    except Exception as exc:  # noqa: BLE001 - the user's constructor
        raise SchedcpError(f"--methods {spec}: {cls_name}() raised {type(exc).__name__}: {str(exc)[:160]}",
                           hint="the class must be constructible without arguments") from None
    if not (callable(getattr(pol, "act", None)) and callable(getattr(pol, "reset", None))):
        raise SchedcpError(f"--methods {spec}: {cls_name} must define reset(env) and act(obs, info)")
    if not getattr(pol, "name", None):
        pol.name = cls_name
    return pol


_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")
