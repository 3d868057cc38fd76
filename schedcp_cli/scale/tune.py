"""``schedcp tune``: Ray Tune search over the DDQN hyperparameters on the validation frames' return.

Each trial trains with :func:`run_train` (the same as ``schedcp train``) and reports the greedy policy's return on
the 15 validation frames every 100 episodes (the curve of Fig. 6), so ASHA can stop poor trials early; ``random``
runs every sampled trial to the end. Which split decides: the validation return only ranks and stops trials; the
``select_top`` finished trials of highest validation return are then evaluated on the selection split (the world's
``select`` scenes, else ``val``; never ``test``) and the highest mean AP@0.7 over ``select_bandwidths_khz`` (25, 50
and 100 kHz: where bandwidth binds) wins (:func:`decide_on_selection_split`; ``decision`` in the JSON). The winner's
configuration is written as TOML that ``schedcp train --config`` takes (``[train]`` and ``[ddqn]`` tables), with the
search itself in ``results/tune_<name>.json``.

Search space (``[tune.space]`` in the TOML, keys ``ddqn.<field>``, ``train.<TrainConfig field or run key>`` (state
options, the bandwidth mixture; not the seed or the reward kind) or ``reward.<RewardConfig field>``), each value one
of ``{loguniform = [lo, hi]}``, ``{uniform = [lo, hi]}``, ``{randint = [lo, hi]}``, ``{choice = [...]}`` (a choice of
one value fixes a setting for every trial). No trial and no decision sees the test split.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, Field, model_validator

from ..config import MAX_SEED, load_toml
from ..errors import SchedcpError
from ..io import atomic_path, write_json
from ..paths import AGENT_CHECKPOINT, DatasetDir
from ..scheduling.rewards import REWARDS, RewardConfig
from ..settings import Int, Name, NonNegative, Positive, Real, Str, build, one_of, settings
from .sweep import ray_session, require_ray, run_name, trial_error_line

DEFAULT_SPACE: dict[str, dict[str, list]] = {
    "ddqn.lr": {"loguniform": [1e-4, 2e-3]},
    "ddqn.batch_size": {"choice": [32, 64, 128]},
    "ddqn.gamma": {"uniform": [0.8, 0.99]},
    "ddqn.eps_decay_episodes": {"choice": [4000, 8000, 16000]},
    "ddqn.memory_size": {"choice": [50_000, 200_000]},
}
KINDS = ("loguniform", "uniform", "randint", "choice")


def searchable_keys() -> dict[str, set[str]]:
    """The fields a search space may set, per section (``ddqn``, ``train``, ``reward``)."""
    from ..rl.ddqn import DDQNConfig, TrainConfig
    from ..rl.train_config import RUN_KEYS

    return {"ddqn": {f.name for f in dataclasses.fields(DDQNConfig)},
            "train": ({f.name for f in dataclasses.fields(TrainConfig)} - {"ddqn", "episodes"})
            | (set(RUN_KEYS) - {"seed", "reward"}),
            "reward": {f.name for f in dataclasses.fields(RewardConfig)}}


@settings
class TuneConfig:
    """``schedcp tune``. Rule across fields: a search space of known keys and well-formed ranges, and validation on
    the paper's weights wherever the reward's weights vary (``_the_space``)."""

    name: Annotated[Name, AfterValidator(run_name)] = "ddqn"
    dataset: Name = "synthetic-quick"
    reward: Annotated[Str, one_of(lambda: REWARDS)] = "label-free"
    bandwidth_khz: Positive = 300.0
    episodes: Annotated[Int, Field(ge=100, le=10 ** 9)] = 10_000  # per trial (the budget ASHA allocates)
    num_samples: Annotated[Int, Field(ge=1, le=100_000)] = 8
    scheduler: Annotated[Str, one_of(("asha", "random"))] = "asha"
    grace_episodes: Annotated[Int, Field(ge=1)] = 2_000  # ASHA: no stop before this many episodes
    reduction_factor: Annotated[Int, Field(ge=2)] = 2
    seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0
    space: dict[Str, dict[Str, list]] = field(default_factory=lambda: dict(DEFAULT_SPACE))
    cpus_per_trial: Positive = 1.0
    gpus_per_trial: NonNegative = 0.0
    address: Str | None = None
    max_concurrent: Annotated[Int, Field(ge=1)] | None = None
    # the decision: the select_top trials of highest validation return that ran to the end are evaluated on the
    # selection split (rl.validation.selection_split) and the best mean AP@0.7 over these bandwidths wins; 1: the
    # validation return alone decides
    select_top: Annotated[Int, Field(ge=1, le=64)] = 3
    select_bandwidths_khz: Annotated[tuple[Annotated[Real, Field(gt=0, le=1e6)], ...], Field(min_length=1)] = (
        25.0, 50.0, 100.0)

    @model_validator(mode="after")
    def _the_space(self) -> TuneConfig:
        if self.scheduler == "asha" and self.grace_episodes > self.episodes:
            raise ValueError(f"grace_episodes = {self.grace_episodes}: ASHA's grace period must be within a trial's "
                             f"episodes = {self.episodes} (lower [tune] grace_episodes, or scheduler = \"random\")")
        check_space(self.space)
        return self


def load_tune_toml(path: Path) -> TuneConfig:
    doc = load_toml(path, sections=("tune",))
    return build(TuneConfig, dict(doc.get("tune", {})), f"{path} [tune]")


def _check_range(key: str, kind: str, vals: Any) -> None:
    """A distribution's ``[low, high]``: two finite numbers (integers for ``randint``) with low < high, and low > 0
    for ``loguniform``."""
    numbers = isinstance(vals, list) and len(vals) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
    if not numbers:
        what = "integers" if kind == "randint" else "numbers"
        raise SchedcpError(f"[tune.space]: '{key}' {kind} needs [low, high] of {what}, got {vals!r}")
    if not all(math.isfinite(v) for v in vals):
        raise SchedcpError(f"[tune.space]: '{key}' {kind} needs [low, high] of finite numbers, got {vals!r}")
    if kind == "randint" and not all(isinstance(v, int) for v in vals):
        raise SchedcpError(f"[tune.space]: '{key}' randint needs [low, high] of integers, got {vals!r}")
    if not vals[0] < vals[1]:
        raise SchedcpError(f"[tune.space]: '{key}' {kind} needs [low, high] with low < high, got {vals!r}")
    if kind == "loguniform" and vals[0] <= 0:
        raise SchedcpError(f"[tune.space]: '{key}' loguniform needs 0 < low < high, got {vals!r}")


def check_space(space: dict[str, dict[str, list]]) -> None:
    """The search space: known keys, one kind of distribution each, ``[low, high]`` ranges with low < high, and
    validation on the paper's weights wherever the reward's weights vary (a rule the types cannot say)."""
    searchable = searchable_keys()
    for key, spec in space.items():
        section, _, name = key.partition(".")
        if name not in searchable.get(section, ()):
            raise SchedcpError(f"[tune.space]: unknown key '{key}'",
                               hint="ddqn.<DDQNConfig field>, train.<TrainConfig field or run key> or "
                                    "reward.<RewardConfig field>")
        if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in KINDS:
            raise SchedcpError(f"[tune.space]: '{key}' must be one of {{{' | '.join(KINDS)} = [...]}}")
        kind, vals = next(iter(spec.items()))
        if kind != "choice":
            _check_range(key, kind, vals)
        if kind == "choice" and (not isinstance(vals, list) or not vals):
            raise SchedcpError(f"[tune.space]: '{key}' choice needs a non-empty list")
    # validation returns of runs trained with other reward weights are on other scales: comparable only when every
    # trial validates with the paper's weights
    weights = [k for k, spec in space.items() if k.startswith("reward.") and _varies(spec)]
    if weights and space.get("train.val_reward_weights") != {"choice": ["paper"]}:
        raise SchedcpError(f"[tune.space]: '{weights[0]}' varies the reward's weights, so the trials' validation "
                           "returns are on different scales",
                           hint='add "train.val_reward_weights" = {choice = ["paper"]} (validation scored with the '
                                "paper's weights in every trial)")


def _varies(spec: dict[str, list]) -> bool:
    kind, vals = next(iter(spec.items()))
    return kind != "choice" or len(vals) > 1


def _ray_space(space: dict[str, dict[str, list]]) -> dict[str, Any]:
    from ray import tune

    out = {}
    for key, spec in space.items():
        kind, vals = next(iter(spec.items()))
        out[key] = {"loguniform": lambda v: tune.loguniform(*v), "uniform": lambda v: tune.uniform(*v),
                    "randint": lambda v: tune.randint(int(v[0]), int(v[1])),
                    "choice": lambda v: tune.choice(list(v))}[kind](vals)
    return out


def train_config_for(cfg: TuneConfig, params: dict[str, Any], agent_name: str):
    """The training config of one search trial: the search's run settings and the sampled ``params``."""
    from ..rl.train_config import build_train_config

    typed = _typed(params)
    train = {"reward": cfg.reward, "bandwidth_khz": cfg.bandwidth_khz, "seed": cfg.seed, "episodes": cfg.episodes}
    train.update({k.split(".", 1)[1]: v for k, v in typed.items() if k.startswith("train.")})
    ddqn = {k.split(".", 1)[1]: v for k, v in typed.items() if k.startswith("ddqn.")}
    reward = {k.split(".", 1)[1]: v for k, v in typed.items() if k.startswith("reward.")}
    return build_train_config(cfg.dataset, {"train": train, "ddqn": ddqn, "reward": reward}, name=agent_name,
                              where="tune trial [{section}]")


def _tune_trainable(config: dict[str, Any]) -> None:
    """One search trial: train and report the validation return every 100 episodes."""
    import torch
    from ray import tune

    from ..rl.agents import run_train

    torch.set_num_threads(1)
    cfg = TuneConfig(**config["cfg"])
    trial_id = tune.get_context().get_trial_id()
    params = {k: config[k] for k in cfg.space}
    tcfg = train_config_for(cfg, params, f"tune-{cfg.name}-{trial_id}")
    reported = [-1]

    def on_progress(state, metrics) -> None:
        ep = state.curve_episodes[-1] if state.curve_episodes else 0
        if ep > reported[0] and ep > 0:
            reported[0] = ep
            tune.report({"val_return": float(state.curve_returns[-1]), "episode": int(ep)})

    run_train(tcfg, Path(config["root"]), on_progress=on_progress)


def run_tune(cfg: TuneConfig, cache_root: str | Path = "cache", *, wait: bool = False, on_wait=None,
             ray_log: bool = False) -> dict[str, Any]:
    """Run the search; write the best config as TOML and the search as JSON. Returns the summary. The search is
    locked while it runs (a second run of it fails at once, or waits with ``wait``). ``ray_log``: show Ray Tune's
    own log (a failed trial's traceback)."""
    root = Path(cache_root).resolve()
    d = DatasetDir(root, cfg.dataset)
    ddir = d.path
    DatasetDir(root, cfg.dataset).require_frames()
    with d.lock(f"tune-{cfg.name}", d.tune(cfg.name), wait=wait, on_wait=on_wait):
        return _run_tune(cfg, root, ddir, ray_log)


def _run_tune(cfg: TuneConfig, root: Path, ddir: Path, ray_log: bool = False) -> dict[str, Any]:
    DatasetDir(root, cfg.dataset).features()  # one-line error when pretrain has not run
    require_ray()
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler
    from ray.tune.search.basic_variant import BasicVariantGenerator

    t0 = time.perf_counter()
    with ray_session(cfg.address, ray_log):
        sched: ASHAScheduler | FIFOScheduler
        if cfg.scheduler == "asha":
            sched = ASHAScheduler(time_attr="episode", max_t=cfg.episodes, grace_period=cfg.grace_episodes,
                                  reduction_factor=cfg.reduction_factor)
        else:
            sched = FIFOScheduler()
        space = _ray_space(cfg.space)
        space.update(cfg=dataclasses.asdict(cfg), root=str(root))
        tuner = tune.Tuner(
            tune.with_resources(_tune_trainable, {"cpu": cfg.cpus_per_trial, "gpu": cfg.gpus_per_trial}),
            param_space=space,
            tune_config=tune.TuneConfig(metric="val_return", mode="max", num_samples=cfg.num_samples,
                                        scheduler=sched, max_concurrent_trials=cfg.max_concurrent or 0,
                                        search_alg=BasicVariantGenerator(random_state=cfg.seed)),
            run_config=tune.RunConfig(name=f"tune-{cfg.name}-{int(time.time())}",
                                      storage_path=str(DatasetDir(root, cfg.dataset).tune(cfg.name) / "ray"), verbose=0),
        )
        grid = tuner.fit()
    trials: list[dict[str, Any]] = []  # params and metrics as Ray reports them
    for r in grid:  # type: ignore[attr-defined]  # ResultGrid iterates by __getitem__, which mypy does not follow
        if r.error is not None:
            trials.append({"params": {k: r.config.get(k) for k in cfg.space}, "error": trial_error_line(r.error)})
            continue
        hist = r.metrics_dataframe
        trial_id = (r.metrics or {}).get("trial_id")
        trials.append({"params": {k: r.config[k] for k in cfg.space},
                       "agent": f"tune-{cfg.name}-{trial_id}" if trial_id else None,
                       "episodes": int(r.metrics.get("episode", 0)),
                       "val_return": float(r.metrics.get("val_return", float("nan"))),
                       "best_val_return": float(hist["val_return"].max()) if hist is not None and len(hist) else None,
                       "stopped_early": int(r.metrics.get("episode", 0)) < cfg.episodes})
    ok = [t for t in trials if "error" not in t and t["val_return"] is not None and math.isfinite(t["val_return"])]
    if not ok:
        raise SchedcpError(f"every tune trial failed ({len(trials)}); first: {trials[0].get('error') if trials else '-'}")
    full = [t for t in ok if not t["stopped_early"]] or ok
    best, decision = decide_on_selection_split(cfg, root, full)
    summary = {"name": cfg.name, "dataset": cfg.dataset, "reward": cfg.reward, "scheduler": cfg.scheduler,
               "episodes": cfg.episodes, "num_samples": cfg.num_samples, "space": cfg.space, "trials": trials,
               "best": best, "decision": decision, "elapsed_s": round(time.perf_counter() - t0, 2)}
    d = DatasetDir(root, cfg.dataset)
    write_json(d.result(f"tune_{cfg.name}"), summary)
    toml_path = d.result(f"tune_{cfg.name}", ".toml")
    with atomic_path(toml_path) as tmp:
        tmp.write_text(best_config_toml(cfg, best["params"], best["val_return"], decision))
    summary["toml"] = str(toml_path)  # (returned to the caller only, not stored in the cache)
    return summary


def decide_on_selection_split(cfg: TuneConfig, root: Path, candidates: list[dict[str, Any]]
                              ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The winner among finished trials and how it was decided: the ``select_top`` of highest validation return
    (the small in-training split ASHA needs) evaluated with ``schedcp eval``'s code on the selection split, the
    highest mean AP@0.7 over ``select_bandwidths_khz`` winning (ties: the higher validation return)."""
    from ..perception.features import FeaturesCache
    from ..rl.validation import selection_split
    from ..study.evaluate import EvalConfig, evaluate_methods

    d = DatasetDir(root, cfg.dataset)
    ranked = sorted(candidates, key=lambda t: -t["val_return"])
    top = [t for t in ranked if t.get("agent") and (d.agent(t["agent"], cfg.seed) / AGENT_CHECKPOINT).is_file()]
    top = top[:cfg.select_top]
    if len(top) < 2:
        return ranked[0], {"by": "validation return", "split": "val", "reason": "select_top = 1" if
                           cfg.select_top == 1 else "fewer than two finished trials with an agent"}
    with FeaturesCache(d.features()) as features:
        split = selection_split(features)
    ecfg = EvalConfig(dataset=cfg.dataset, bandwidths_khz=list(cfg.select_bandwidths_khz),
                      methods=[t["agent"] for t in top], seeds=1, first_seed=cfg.seed, split=split, workers=1,
                      channel=train_config_for(cfg, top[0]["params"], top[0]["agent"]).env.channel)
    res = evaluate_methods(ecfg, root)
    scores = {t["agent"]: float(np.nanmean(res.per_seed[t["agent"]]["ap70"][0])) for t in top}
    best = max(top, key=lambda t: (scores[t["agent"]], t["val_return"]))
    return best, {"by": "mean AP@0.7 over the bandwidths", "split": split, "frames": res.summary["frames"],
                  "bandwidths_khz": list(cfg.select_bandwidths_khz), "ap70": scores,
                  "candidates": [t["agent"] for t in top]}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def _typed(params: dict[str, Any]) -> dict[str, Any]:
    """Values cast to the type of the config field they set (a sampled 128.0 batch is the int 128)."""
    from ..rl.ddqn import DDQNConfig, TrainConfig
    from ..scheduling.env import EnvConfig

    out = {}
    for key, value in params.items():
        section, _, name = key.partition(".")
        owner: TrainConfig | EnvConfig | DDQNConfig | RewardConfig
        if section == "train":
            owner = TrainConfig() if name in {f.name for f in dataclasses.fields(TrainConfig)} else EnvConfig()
        else:
            owner = DDQNConfig() if section == "ddqn" else RewardConfig()
        cur = getattr(owner, name)
        if isinstance(cur, (int, float)) and not isinstance(cur, bool) and isinstance(value, (int, float)):
            value = type(cur)(value)
        elif isinstance(cur, tuple) and isinstance(value, list):
            value = tuple(value)
        out[key] = value
    return out


def best_config_toml(cfg: TuneConfig, params: dict[str, Any], val_return: float,
                     decision: dict[str, Any] | None = None) -> str:
    """``[train]`` / ``[ddqn]`` / ``[reward]`` tables for ``schedcp train --config``."""
    params = _typed(params)
    decision = decision or {"by": "validation return", "split": "val"}
    lines = [f"# schedcp tune '{cfg.name}' on {cfg.dataset}: validation return {val_return:.4f}",
             f"# ({cfg.scheduler}, {cfg.num_samples} samples, {cfg.episodes} episodes per trial, reward {cfg.reward})",
             f"# decided by {decision['by']} on the {decision['split']} split",
             f"# Use: schedcp train --reward {cfg.reward} --config <this file>", "", "[train]"]
    if cfg.bandwidth_khz != 300.0:
        lines.append(f"bandwidth_khz = {_toml_value(cfg.bandwidth_khz)}")
    lines += [f"{k.split('.', 1)[1]} = {_toml_value(v)}" for k, v in params.items() if k.startswith("train.")]
    lines += ["", "[ddqn]"]
    lines += [f"{k.split('.', 1)[1]} = {_toml_value(v)}" for k, v in params.items() if k.startswith("ddqn.")]
    lines += ["", "[reward]"]
    lines += [f"{k.split('.', 1)[1]} = {_toml_value(v)}" for k, v in params.items() if k.startswith("reward.")]
    return "\n".join(lines) + "\n"
