"""The rewards of the scheduling environment (paper Section III-C), one function per equation.

- eq. (reward2), SchedCP, label-free: r^t = lambda_{r,nl} C_r^t + lambda_u sum_{Xi^t} max[T^t, G^t]
  (:func:`label_free_reward`, its utility :func:`label_free_utility`);
- eq. (reward), SchedCP-wl, label-dependent: r^t = lambda_{r,l} C_r^t + lambda_det Delta L_det^t
  (:func:`label_reward` with the paper's term :func:`detection_loss_gain`, or the "objects" term
  :func:`object_detection_gain`, ours);
- the label-free reward's "teacher" term (ours): lambda_teacher x the change of the label-free reference's proxy in
  place of the utility (:func:`teacher_gain`).

:data:`REWARD_KINDS` is the one table of reward kinds (equation, default agent and episodes, weights);
:func:`bind_reward` checks a kind and its weights and returns the function the environment calls every slot (an
unknown kind is an error, never silently another reward).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np

from ..config import signed_since
from ..errors import SchedcpError
from ..settings import Fraction, NonNegative, Str, one_of, settings
from .subchannels import subchannel_agent_name


@settings
class RewardConfig:
    """Weights of eqs. (reward) and (reward2); the paper's values (Section IV-A). Rates enter in Mbps. Every weight
    is a finite number >= 0 (a NaN weight would train a NaN agent)."""

    lambda_rate_label: NonNegative = 0.02  # lambda_{r,l}
    lambda_det: NonNegative = 8.0  # lambda_det, on Delta L_det^t
    # "det": eq. (reward), lambda_det Delta L_det^t; "objects": lambda_obj x object-cell flips (not the paper's)
    label_term: Annotated[Str, one_of(lambda: LABEL_TERMS)] = signed_since(2, "det")
    # weight of the signed detection flips of object cells (label_term "objects")
    lambda_obj: NonNegative = signed_since(2, 4.0)
    lambda_rate_free: NonNegative = 0.04  # lambda_{r,nl}
    lambda_u: NonNegative = 0.3  # lambda_u, on the label-free utility
    xi: NonNegative = 0.05  # G^t = ReLU(|tau_e^t - tau_e^{t-1}|^2 - xi)
    zeta: Fraction | None = None  # T^t threshold; None: the detector's score threshold
    # "utility": eq. (reward2)'s lambda_u term; "teacher": lambda_teacher x the change of the label-free reference's
    # proxy (full collaboration's detections as labels; not the paper's); "utility+teacher": both
    free_term: Annotated[Str, one_of(lambda: FREE_TERMS)] = signed_since(5, "utility")
    lambda_teacher: NonNegative = signed_since(5, 4.0)


@dataclass
class SlotOutcome:
    """What one slot did in every episode, which the rewards weigh: arrays over the E episodes."""

    rate_mbps: np.ndarray  # C_r^t: the scheduled link's mean rate over the slot's data sub-slots
    utility: np.ndarray  # sum over the cells that arrived of max[T^t, G^t]
    l_det_before: np.ndarray  # L_det^{t-1}
    l_det_after: np.ndarray  # L_det^t
    object_flips: np.ndarray  # signed detection flips of labelled object cells (zeros without object cells)
    # the change of the label-free reference's proxy over the slot (free term "teacher" only; None otherwise)
    teacher_gain: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------------------------------
# The terms
# ---------------------------------------------------------------------------------------------------------------------
def label_free_utility(tau_now: np.ndarray, tau_prev: np.ndarray, zeta: float, xi: float,
                       sent_cells: np.ndarray) -> np.ndarray:
    """Sum over the cells sent this slot of max[T^t, G^t], eq. (reward2): T^t = 1[(tau^t - zeta)(tau^{t-1} - zeta) < 0],
    G^t = ReLU(|tau^t - tau^{t-1}|^2 - xi)."""
    flip = ((tau_now - zeta) * (tau_prev - zeta) < 0).astype(np.float64)
    gap = np.maximum((tau_now - tau_prev) ** 2 - xi, 0.0)
    return (np.maximum(flip, gap) * sent_cells).sum(-1)


def object_flips(tau_now: np.ndarray, tau_prev: np.ndarray, zeta: float, object_cells: np.ndarray) -> np.ndarray:
    """Signed detection flips of labelled object cells this slot (the "objects" label term, not in the paper):
    sum over the object cells that arrived of 1[tau^t >= zeta] - 1[tau^{t-1} >= zeta]."""
    gained = (tau_now >= zeta).astype(np.float64) - (tau_prev >= zeta)
    return (gained * object_cells).sum(-1)


def detection_loss_gain(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """lambda_det Delta L_det^t = lambda_det (L_det^{t-1} - L_det^t): the detection term of eq. (reward)."""
    return rw.lambda_det * (s.l_det_before - s.l_det_after)


def object_detection_gain(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """lambda_obj x the signed detection flips of labelled object cells: the "objects" label term (not in the
    paper; :func:`object_flips`)."""
    return rw.lambda_obj * s.object_flips


def teacher_gain(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """lambda_teacher x the change of the label-free reference's proxy over the slot: the reference's per-frame
    proxy of AP (scheduling/oracle.py) with full collaboration's detections in place of the labels (the label-free
    reward's "teacher" term, not in the paper)."""
    if s.teacher_gain is None:
        raise SchedcpError("the teacher reward needs the label-free reference's tables",
                           hint="load the data with load_scheduling_data(..., teacher=True)")
    return rw.lambda_teacher * s.teacher_gain


LABEL_TERMS: dict[str, Callable[[RewardConfig, SlotOutcome], np.ndarray]] = {
    "det": detection_loss_gain, "objects": object_detection_gain}  # RewardConfig.label_term


# ---------------------------------------------------------------------------------------------------------------------
# The rewards
# ---------------------------------------------------------------------------------------------------------------------
def utility_gain(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """lambda_u sum_{Xi^t} max[T^t, G^t]: the utility term of eq. (reward2)."""
    return rw.lambda_u * s.utility


def utility_and_teacher_gain(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """Both terms: eq. (reward2)'s utility term plus :func:`teacher_gain` (the label-free reward's
    ``"utility+teacher"`` term, not in the paper)."""
    return utility_gain(rw, s) + teacher_gain(rw, s)


FREE_TERMS: dict[str, Callable[[RewardConfig, SlotOutcome], np.ndarray]] = {
    "utility": utility_gain, "teacher": teacher_gain,
    "utility+teacher": utility_and_teacher_gain}  # RewardConfig.free_term


def label_free_reward(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """eq. (reward2), SchedCP: lambda_{r,nl} C_r^t + lambda_u sum_{Xi^t} max[T^t, G^t] (with ``free_term =
    "teacher"``, ours: lambda_{r,nl} C_r^t + lambda_teacher x the change of the label-free reference's proxy)."""
    return rw.lambda_rate_free * s.rate_mbps + FREE_TERMS[rw.free_term](rw, s)


def label_reward(rw: RewardConfig, s: SlotOutcome) -> np.ndarray:
    """eq. (reward), SchedCP-wl: lambda_{r,l} C_r^t + the label term (the paper's lambda_det Delta L_det^t, or
    ours, ``label_term = "objects"``)."""
    return rw.lambda_rate_label * s.rate_mbps + LABEL_TERMS[rw.label_term](rw, s)


@dataclass(frozen=True)
class RewardKind:
    """One kind of reward (``EnvConfig.reward``): its equation and what a run of it defaults to. Every stage reads
    this table (the environment, ``schedcp train`` and its options, evaluation's hints, the demo, the examples), so a
    new kind is one entry here, its function above, and its test."""

    name: str
    reward: Callable[[RewardConfig, SlotOutcome], np.ndarray]  # r^t from the weights and the slot's outcome
    default_agent: str  # the agent name a run of this kind trains by default
    default_episodes: int  # Table III
    rate_weight: str  # the RewardConfig field of its rate term (what --lambda-rate sets)
    weights: tuple[str, ...]  # the RewardConfig fields it reads (the options that shape it)
    labels: bool  # reads the labels (L_det, object cells): not deployable


REWARD_KINDS: dict[str, RewardKind] = {k.name: k for k in (
    RewardKind("label-free", label_free_reward, "schedcp", 30_000, "lambda_rate_free",
               ("lambda_rate_free", "lambda_u", "xi", "zeta", "free_term", "lambda_teacher"), labels=False),
    RewardKind("label", label_reward, "schedcp_wl", 20_000, "lambda_rate_label",
               ("lambda_rate_label", "lambda_det", "label_term", "lambda_obj"), labels=True),
)}
REWARDS: dict[str, Callable[[RewardConfig, SlotOutcome], np.ndarray]] = {
    name: kind.reward for name, kind in REWARD_KINDS.items()}  # kind -> equation


def register_reward_kind(kind: RewardKind) -> None:
    """Add ``kind`` to :data:`REWARD_KINDS` (and :data:`REWARDS`), where every stage reads it: ``schedcp train
    --reward <name>``, its default agent and episodes, evaluation's learned methods, the demo. A kind of the package
    is a row of the table above; this is for a kind defined elsewhere (a test, a user's script). Its weights must be
    :class:`RewardConfig` fields, its rate weight among them; its name and default agent new."""
    fields = {f for f in RewardConfig.__dataclass_fields__}
    if kind.name in REWARD_KINDS or any(k.default_agent == kind.default_agent for k in REWARD_KINDS.values()):
        raise SchedcpError(f"reward kind '{kind.name}' (agent '{kind.default_agent}'): the name or agent is taken")
    if kind.rate_weight not in kind.weights or not set(kind.weights) <= fields:
        raise SchedcpError(f"reward kind '{kind.name}': weights {kind.weights} must be RewardConfig fields and hold "
                           f"its rate weight '{kind.rate_weight}'")
    REWARD_KINDS[kind.name] = kind
    REWARDS[kind.name] = kind.reward


def default_agents() -> tuple[str, ...]:
    """The default agent of every reward kind, in the table's order (the methods evaluation knows as learned)."""
    return tuple(k.default_agent for k in REWARD_KINDS.values())


def reward_kind_of_agent(agent_name: str, subchannels: int = 1) -> str | None:
    """The reward kind whose default agent (at K ``subchannels``) is ``agent_name`` (None: a name of the user's)."""
    return next((k.name for k in REWARD_KINDS.values()
                 if subchannel_agent_name(k.default_agent, subchannels) == agent_name), None)


def check_reward_kind(kind: object, option: str = "--reward") -> str:
    """``kind`` if it names a reward of :data:`REWARDS`, else a one-line error naming ``option``."""
    if not isinstance(kind, str) or kind not in REWARDS:
        raise SchedcpError(f"{option} '{kind}': expected one of {', '.join(REWARDS)}")
    return kind


def bind_reward(kind: str, rw: RewardConfig) -> Callable[[SlotOutcome], np.ndarray]:
    """The reward ``kind`` of :data:`REWARDS` with its weights ``rw`` bound: what the environment calls every slot
    (the kind and the terms were checked where the config was built: ``EnvConfig.reward``, ``RewardConfig``)."""
    return functools.partial(REWARDS[kind], rw)
