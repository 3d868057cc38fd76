"""Schedulers behind one small interface: ``reset(env)`` then ``act(obs, info) -> actions (E,)``, batched.

The paper's baselines (Section IV-B): ``nearest`` (the link to the nearest CAV), ``round_robin``, ``max_rate`` (largest
rate at the slot's start). Ours in addition: ``nearest_any`` (the nearest collaborator, the RSU included),
``random``, ``proportional_fair`` (the classic cellular scheduler), ``greedy`` (one-step lookahead on the priority
mass the next slot would deliver, from what the ego knows), and the bounds ``no_collab`` / ``full_collab`` (evaluated
directly on the tables, no channel).

A user's own scheduler plugs in by import path, ``--methods mypkg.mod:MyPolicy`` (or ``NAME=mypkg.mod:MyPolicy`` to
name it), with keyword options ``--method-option NAME.key=value`` (see :func:`load_policy` and docs/plugins.md). The
protocol, checked when the plug-in is loaded (:class:`Policy`, :func:`check_policy`):

- ``name``: a non-empty string, the method's name in the result tables and ``eval.json``;
- ``reset(env)``: called before every batch of episodes with the :class:`~schedcp_cli.scheduling.env.SchedulingEnv` (``env.n``
  collaborators, ``env.e`` episodes, ``env.cfg`` its config, ``env.observation(...)``);
- ``act(obs, info) -> actions``: ``obs`` float32 (E, D), the observation of every training path
  (:meth:`~schedcp_cli.scheduling.env.SchedulingEnv.observation`); ``info`` what the ego knows at the slot's start; returns E
  integers in [0, N) (with K > 1 subchannels per slot, in [0, ``env.num_actions``): indices of assignments,
  :mod:`~schedcp_cli.scheduling.subchannels`; :class:`BasePolicy` encodes the counts its ``assign`` returns);
- optional ``reads_observation = False``: the scheduler reads ``info`` only, so evaluation steps it without the
  eq. (state) statistics (``obs`` is None; the built-ins say so, a plug-in without the attribute gets ``obs``).
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
import tomllib
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..config import MAX_SEED, check_number, validate_name
from ..errors import SchedcpError
from .channel import lookahead_cells
from .subchannels import allocate_best, allocate_greedy, assignment_index, spread_counts


@runtime_checkable
class Policy(Protocol):
    """What ``schedcp eval`` calls; :func:`check_policy` checks a loaded plug-in against it."""

    name: str

    def reset(self, env: Any) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray: ...


def masked_argmax(score: np.ndarray, present: np.ndarray) -> np.ndarray:
    """(E,) the collaborator of the highest ``score`` (E, N) among those present (the first on ties): how every
    scorer acts, the heuristics below and every Q-value scheduler (schedcp's agents, the Q-network plug-ins,
    validation)."""
    return np.argmax(np.where(present, score, -np.inf), axis=1)


class BasePolicy:
    """A built-in scheduler: :meth:`pick` one collaborator per episode (K = 1, the paper's rule), or, with K > 1
    subchannels, :meth:`assign` each collaborator its subchannel counts (E, N) (scheduling/subchannels.py); ``act``
    returns the assignment's index either way."""

    name = "base"
    # the built-ins read ``info`` only, so evaluation runs them without the eq. (state) statistics (``obs`` None;
    # scheduling/rollout.py); a subclass that reads ``obs`` inherits True from this default
    reads_observation = True

    def reset(self, env: Any) -> None:
        self.env = env

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        k = int(info.get("subchannels", 1))
        if k == 1:
            return self.pick(obs, info)
        return assignment_index(self.assign(obs, info, k), k)

    def pick(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def assign(self, obs: np.ndarray, info: dict[str, Any], k: int) -> np.ndarray:  # pragma: no cover - interface
        raise SchedcpError(f"method '{self.name}' has no rule for {k} subchannels per slot")


def _by_distance(info: dict[str, Any]) -> np.ndarray:
    """(E, N) collaborators from the nearest to the farthest (stable: the lower index first on ties)."""
    return np.argsort(info["distance_m"], axis=1, kind="stable")


def _share_value(info: dict[str, Any], per_share: np.ndarray) -> np.ndarray:
    """(E, N, K + 1): a score with 0 subchannels (0), then ``per_share`` (E, N, K) with 1..K."""
    return np.concatenate([np.zeros(per_share.shape[:2] + (1,)), per_share], axis=2)


class Nearest(BasePolicy):
    """The link to the nearest CAV (the paper's Nearest): roadside units are passed over while a CAV is present;
    with no CAV present, the nearest present collaborator."""

    name = "nearest"
    reads_observation = False

    @staticmethod
    def eligible(info):
        present = info["present"]
        cav = present & ~info["is_rsu"]
        return np.where(cav.any(1, keepdims=True), cav, present)

    def pick(self, obs, info):
        return masked_argmax(-info["distance_m"], self.eligible(info))

    def assign(self, obs, info, k):
        """One subchannel each to the K nearest CAVs (with fewer, the nearest take several)."""
        return spread_counts(_by_distance(info), self.eligible(info), k)


class NearestAny(BasePolicy):
    """Always the closest collaborator, a roadside unit included (not the paper's rule: its Nearest is a CAV)."""

    name = "nearest_any"
    reads_observation = False

    def pick(self, obs, info):
        return masked_argmax(-info["distance_m"], info["present"])

    def assign(self, obs, info, k):
        """One subchannel each to the K nearest collaborators."""
        return spread_counts(_by_distance(info), info["present"], k)


class RoundRobin(BasePolicy):
    """Cycle through the present collaborators, one slot each (the paper's RR)."""

    name = "round_robin"
    reads_observation = False

    def assign(self, obs, info, k):
        """K at a time: slot t's subchannels to the present collaborators tK .. tK + K - 1 (mod their count)."""
        present = info["present"]
        ranked = np.broadcast_to(np.arange(present.shape[1]), present.shape)
        return spread_counts(ranked, present, k, start=info["t"] * k)

    def pick(self, obs, info):
        present = info["present"]
        n_present = np.maximum(present.sum(1), 1)
        k = info["t"] % n_present  # the k-th present collaborator
        order = np.cumsum(present, axis=1) - 1
        hit = (order == k[:, None]) & present
        return np.where(hit.any(1), np.argmax(hit, axis=1), 0)


class MaxRate(BasePolicy):
    """The link with the largest instantaneous rate at the slot's start (the paper's Max Rate)."""

    name = "max_rate"
    reads_observation = False

    def pick(self, obs, info):
        return masked_argmax(info["rate_now_bps"], info["present"])

    def assign(self, obs, info, k):
        """The assignment of the largest sum rate at the slot's start (greedy on the marginal rate of one more
        subchannel: exact, the rate being concave in the subchannels)."""
        return allocate_greedy(_share_value(info, info["share_rate_now_bps"]), info["present"], k)


class RandomPolicy(BasePolicy):
    """A uniformly random present collaborator each slot (seeded)."""

    name = "random"
    reads_observation = False

    def __init__(self, seed: int = 0):
        check_number(seed, "--method-option random.seed", minimum=0, maximum=MAX_SEED, integer=True)
        self.seed = seed

    def reset(self, env):
        super().reset(env)
        self.rng = np.random.default_rng([self.seed, 0x7A])

    def pick(self, obs, info):
        u = self.rng.random(info["present"].shape)
        return masked_argmax(u, info["present"])

    def assign(self, obs, info, k):
        """Each subchannel to a uniformly random present collaborator."""
        present = info["present"]
        counts = np.zeros(present.shape, np.int64)
        rows = np.arange(present.shape[0])
        for _ in range(k):
            counts[rows, masked_argmax(self.rng.random(present.shape), present)] += 1
        return counts


class ProportionalFair(BasePolicy):
    """argmax_j r_j(t) / T_j(t), T_j an exponential average of the throughput served to j (beta = 0.1)."""

    name = "proportional_fair"
    reads_observation = False

    def __init__(self, beta: float = 0.1):
        check_number(beta, "--method-option proportional_fair.beta", minimum=0.0, exclusive=True, maximum=1.0)
        self.beta = float(beta)

    def reset(self, env):
        super().reset(env)
        self.avg = None

    def assign(self, obs, info, k):
        """Greedy on r_j(m) / T_j per subchannel (r_j(m): the rate with m subchannels); T_j is updated with the
        rate served under the assignment."""
        share = info["share_rate_now_bps"]  # (E, N, K)
        full = share[..., -1]
        if self.avg is None or info["t"] == 0:
            self.avg = np.maximum(full.mean(1, keepdims=True) * np.ones_like(full) * 0.1, 1.0)
        counts = allocate_greedy(_share_value(info, share / self.avg[:, :, None]), info["present"], k)
        served = np.where(counts > 0, np.take_along_axis(share, np.maximum(counts - 1, 0)[:, :, None], 2)[..., 0], 0.0)
        self.avg = (1 - self.beta) * self.avg + self.beta * served
        return counts

    def pick(self, obs, info):
        r = info["rate_now_bps"]
        if self.avg is None or info["t"] == 0:
            self.avg = np.maximum(r.mean(1, keepdims=True) * np.ones_like(r) * 0.1, 1.0)
        a = masked_argmax(r / self.avg, info["present"])
        served = np.zeros_like(r)
        served[np.arange(len(a)), a] = r[np.arange(len(a)), a]
        self.avg = (1 - self.beta) * self.avg + self.beta * served
        return a


class Greedy(BasePolicy):
    """One-step lookahead: the collaborator whose next B^_j cells (from h^{t,0}) carry the most remaining priority
    sum R_j^t (the label-free utility's proxy), using only what the ego knows."""

    name = "greedy"
    reads_observation = False

    def assign(self, obs, info, k):
        """Collaborator j's score with m subchannels is the remaining priority sum R_j^t over its next B^_j(m) cells
        (B^_j(m) at the CSI rate C_j(m)); the assignment of the highest total. The score is not concave in m (the
        lookahead's floor, minimum of one cell and cap), so the assignments are enumerated where they are few and
        allocated one subchannel at a time beyond (:func:`~schedcp_cli.scheduling.subchannels.allocate_best`)."""
        r = info["remaining_priority"]()  # (E, N, C)
        sent = info["sent"]
        rank = info["rank"]
        c = rank.shape[-1]
        order = info["order"]  # (E, N, C) each collaborator's cells in transmission order
        cum = np.concatenate([np.zeros(r.shape[:2] + (1,)), np.cumsum(np.take_along_axis(r, order, 2), 2,
                                                                          dtype=np.float64)], axis=2)
        grids = info["share_grids_now"]  # (E, N, K)
        base = np.take_along_axis(cum, sent[:, :, None], 2)[..., 0]
        per_share = np.empty(grids.shape)
        for m in range(k):
            b_hat = lookahead_cells(grids[..., m], info["carry"], sent, c)
            per_share[..., m] = np.take_along_axis(cum, (sent + b_hat)[:, :, None], 2)[..., 0] - base
        per_share = per_share + 1e-9 * info["share_rate_now_bps"]  # ties (nothing left anywhere): the faster link
        return allocate_best(_share_value(info, per_share), info["present"], k)

    def pick(self, obs, info):
        r = info["remaining_priority"]()  # (E, N, C)
        sent = info["sent"]
        rank = info["rank"]
        b_hat = lookahead_cells(info["grids_now"], info["carry"], sent, rank.shape[-1])  # B^_j, eq. (7) at the CSI
        nxt = (rank >= sent[:, :, None]) & (rank < (sent + b_hat)[:, :, None])
        gain = (r * nxt).sum(-1)
        gain = gain + 1e-9 * info["rate_now_bps"]  # ties (nothing left anywhere) go to the faster link
        return masked_argmax(gain, info["present"])


BUILTIN: dict[str, type] = {
    p.name: p for p in (Nearest, NearestAny, RoundRobin, MaxRate, RandomPolicy, ProportionalFair, Greedy)
}
BOUNDS = ("no_collab", "full_collab")
PAPER_BASELINES = ("nearest", "round_robin", "max_rate")
ORACLE = "oracle"  # the label-aware reference (scheduling/oracle.py): its one name, as a method and in results
# the label-free reference: the same search with full collaboration's detections in place of the labels (knows the
# channel in advance, so not deployable either)
TEACHER = "teacher"
# method names no trained agent or plug-in alias may take
RESERVED_NAMES = (*BUILTIN, *BOUNDS, TEACHER, ORACLE)


def validate_method_name(name: Any, option: str) -> str:
    """A name a trained agent or a plug-in alias may take: one path component (:func:`~schedcp_cli.config.
    validate_name`) without the separators of ``--methods`` lists and aliases (``,`` ``=``), and not a built-in
    method's name (it would shadow that method in every comparison)."""
    validate_name(name, option)
    if "," in name or "=" in name:
        raise SchedcpError(f"{option} {name!r}: a method name may not hold ',' or '=' (they separate --methods "
                           "entries and aliases)")
    if name in RESERVED_NAMES:
        raise SchedcpError(f"{option} {name!r}: the name of a built-in method; a trained agent or plug-in of that "
                           "name would replace it in every comparison", hint=f"choose another name, e.g. {name}_2")
    return name


def names_agent(name: str, agents_dir: Any) -> bool:
    """Whether a ``--methods`` entry means the trained agent under ``agents_dir``: a plain name (no alias, no
    import path) that is not a built-in method's, with a folder there."""
    from pathlib import Path

    return (name not in RESERVED_NAMES and split_alias(name)[0] is None and ":" not in name
            and (Path(agents_dir) / name).is_dir())


def split_alias(spec: str) -> tuple[str | None, str]:
    """``NAME=module:Class`` (or ``NAME=<built-in>``) -> (NAME, target); any other spec -> (None, spec)."""
    head, eq, tail = spec.partition("=")
    if eq and head.strip() and (":" in tail or tail.strip() in BUILTIN):
        return head.strip(), tail.strip()
    return None, spec


_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def _import_from_current_folder(mod_name: str, missing: ModuleNotFoundError) -> Any:
    """The module ``mod_name`` from the current folder, as ``python -m`` would find it, when it is not importable
    otherwise (an installed ``schedcp`` script does not put the current folder on the path): ``my_scheduler.py`` or
    a folder ``examples/`` (a package, or a plain folder as a namespace package); None if the folder holds neither.
    The folder is appended to ``sys.path``, so installed packages keep their precedence."""
    top = mod_name.partition(".")[0]
    here = Path.cwd()
    if missing.name != top or not ((here / f"{top}.py").is_file() or (here / top).is_dir()):
        return None
    if str(here) not in sys.path:
        sys.path.append(str(here))
    importlib.invalidate_caches()
    try:
        return importlib.import_module(mod_name)
    except Exception as exc:  # the module's own code failed while importing
        raise SchedcpError(f"--methods: importing '{mod_name}' from {here} raised {type(exc).__name__}: "
                           f"{str(exc)[:160]}") from None


def _import_class(spec: str) -> type:
    """The class of an import path ``package.module:ClassName``. Importing runs the module's code, by design, like any
    ``import`` (only name code you trust); nothing read from a cache is ever imported or unpickled."""
    mod_name, _, cls_name = spec.partition(":")
    if not _DOTTED.fullmatch(mod_name) or not cls_name.isidentifier():
        raise SchedcpError(f"--methods {spec}: expected an import path module:Class",
                           hint="a dotted module name (e.g. mypkg.schedulers, no leading dot) and a class name")
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        mod = _import_from_current_folder(mod_name, exc)
        if mod is None:
            raise SchedcpError(f"--methods {spec}: cannot import module '{mod_name}' ({exc})",
                               hint="is its folder the current one, or on PYTHONPATH?") from None
    except ImportError as exc:
        raise SchedcpError(f"--methods {spec}: cannot import module '{mod_name}' ({exc})",
                           hint="is its folder on PYTHONPATH?") from None
    except Exception as exc:  # the module's own code failed while importing
        raise SchedcpError(f"--methods {spec}: importing '{mod_name}' raised {type(exc).__name__}: "
                           f"{str(exc)[:160]}") from None
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise SchedcpError(f"--methods {spec}: module '{mod_name}' has no '{cls_name}'")
    if not inspect.isclass(cls):
        raise SchedcpError(f"--methods {spec}: '{cls_name}' is a {type(cls).__name__}, not a class",
                           hint="name a scheduler class with reset(env) and act(obs, info)")
    return cls


def method_label(spec: str) -> str:
    """The name a method's options are given under (``--method-option NAME.key=value``), known before it is built:
    the alias of ``NAME=module:Class``, else the class's ``name`` attribute, else the class name; a built-in's or a
    trained agent's own name otherwise."""
    alias, target = split_alias(spec)
    if alias is not None:
        return alias
    if ":" not in target:
        return target
    cls = _import_class(target)
    name = getattr(cls, "name", None)
    return name if isinstance(name, str) and name else target.partition(":")[2]


def parse_option_value(text: str) -> Any:
    """A TOML value if ``text`` is one (``3``, ``0.5``, ``true``, ``"a b"``, ``[1, 2]``), else the text itself."""
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError):
        return text
    return value if isinstance(value, (bool, int, float, str, list)) else text  # a TOML date stays text


def parse_method_options(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """``["sb3.model=a_{seed}.zip", "random.seed=3"]`` -> ``{"sb3": {"model": "a_{seed}.zip"}, "random": {...}}``."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        name, dot, opt = key.strip().rpartition(".")
        if not eq or not dot or not name or not opt.isidentifier():
            raise SchedcpError(f"--method-option {item}: expected NAME.KEY=VALUE, e.g. sb3.model=model_{{seed}}.zip")
        if opt in out.get(name, {}):
            raise SchedcpError(f"--method-option {item}: {name}.{opt} is given twice")
        out.setdefault(name, {})[opt] = parse_option_value(value.strip())
    return out


def substitute_seed(options: dict[str, Any], seed: int | None) -> dict[str, Any]:
    """``{seed}`` in string option values replaced by the evaluation seed, then read as a TOML value if it is one
    (``{seed}`` alone gives an int; ``model_{seed}.zip`` stays text)."""
    if seed is None:
        return dict(options)
    return {k: parse_option_value(v.replace("{seed}", str(seed))) if isinstance(v, str) and "{seed}" in v else v
            for k, v in options.items()}


def _accepts(cls: type, keyword: str) -> bool:
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == keyword or p.kind is p.VAR_KEYWORD for p in params)


def _check_options(label: str, cls: type, options: dict[str, Any]) -> None:
    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):
        return
    try:
        sig.bind_partial(**options)
    except TypeError:
        accepted = [p.name for p in sig.parameters.values() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
        if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
            return
        unknown = sorted(set(options) - set(accepted))
        raise SchedcpError(f"--method-option {label}.{unknown[0] if unknown else '?'}: {cls.__name__} takes no such "
                           f"option", hint=f"it accepts: {', '.join(accepted) or 'none'}") from None
    missing = [p.name for p in sig.parameters.values() if p.default is p.empty and p.name not in options
               and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if missing:
        raise SchedcpError(f"--methods {label}: {cls.__name__} needs the option(s) {', '.join(missing)}",
                           hint=f"--method-option {label}.{missing[0]}=...")


def check_policy(pol: Any, where: str) -> None:
    """One-line error unless ``pol`` follows :class:`Policy`: a string ``name``, ``reset(env)``, ``act(obs, info)``."""
    for method, args in (("reset", ("env",)), ("act", ("obs", "info"))):
        fn = getattr(pol, method, None)
        if not callable(fn):
            raise SchedcpError(f"{where}: {type(pol).__name__} has no method {method}({', '.join(args)})",
                               hint="a scheduler defines name, reset(env) and act(obs, info) -> actions (E,)")
        try:
            inspect.signature(fn).bind(*args)
        except TypeError:
            raise SchedcpError(f"{where}: {type(pol).__name__}.{method} must take ({', '.join(args)})",
                               hint="a scheduler defines name, reset(env) and act(obs, info) -> actions (E,)") from None
        except ValueError:  # no signature to inspect (a builtin): trust it
            pass
    name = getattr(pol, "name", None)
    if not isinstance(name, str) or not name.strip():
        raise SchedcpError(f"{where}: {type(pol).__name__}.name must be a non-empty string, not {name!r}")
    if not isinstance(pol, Policy):  # pragma: no cover - implied by the checks above
        raise SchedcpError(f"{where}: {type(pol).__name__} does not follow the scheduler protocol")


def load_policy(spec: str, seed: int | None = None, options: dict[str, Any] | None = None, **kwargs: Any
                ) -> BasePolicy:
    """A built-in policy by name, or a user's class by import path ``package.module:ClassName`` (optionally named:
    ``NAME=package.module:ClassName``), built with ``options`` and ``kwargs`` as keyword arguments.

    ``{seed}`` in a string option becomes ``seed``; ``seed`` itself is passed as the keyword ``seed`` to a class that
    takes one (unless an option sets it). The result is checked against :class:`Policy` (one-line error otherwise);
    its ``name`` is the alias if one is given, else its own ``name``, else the class name."""
    alias, target = split_alias(spec)
    if target in BUILTIN:
        cls = BUILTIN[target]
    elif ":" in target:
        cls = _import_class(target)
    else:
        raise SchedcpError(f"--methods: unknown method '{spec}'",
                           hint=f"built-in: {', '.join([*BUILTIN, *BOUNDS])}, or an import path module:Class")
    label = alias or (target if target in BUILTIN else method_label(target))
    kwargs = substitute_seed({**(options or {}), **kwargs}, seed)
    if seed is not None and "seed" not in kwargs and _accepts(cls, "seed"):
        kwargs["seed"] = seed
    _check_options(label, cls, kwargs)
    try:
        pol = cls(**kwargs)
    except SchedcpError:
        raise
    except Exception as exc:  # the plug-in's own failure (a missing model file, a bad value): one line
        raise SchedcpError(f"--methods {spec}: {cls.__name__}({', '.join(f'{k}={v!r}' for k, v in kwargs.items())}) "
                           f"failed: {type(exc).__name__}: {exc}") from None
    if alias is not None:
        pol.name = alias
    elif not getattr(pol, "name", None) and ":" in target:
        pol.name = target.partition(":")[2]
    check_policy(pol, f"--methods {spec}")
    return pol
