"""``schedcp eval``: every method on every test frame at every bandwidth, paired channel draws, AP@0.5/0.7.

Per method, bandwidth and seed it measures AP@0.5 and AP@0.7 (pooled over the test frames), the average rate of the
scheduled links (Table IV), the final L_det and L_cls (Fig. 8) and the label-free utility summed over the interval
(Fig. 9); over K seeds it reports the mean and a 95% Student-t confidence interval.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .channel import ChannelConfig, validate_bandwidth
from .env import EnvConfig, SchedulingEnv
from .errors import SchedcpError
from .policies import BOUNDS, BUILTIN, load_policy, method_label, split_alias
from .progress import NullProgress

DEFAULT_METHODS = ("nearest", "round_robin", "max_rate", "random", "proportional_fair", "greedy",
                   "no_collab", "full_collab")
LEARNED = ("schedcp", "schedcp_wl")
METRICS = ("ap50", "ap70", "rate_mbps", "loss_det", "loss_cls", "utility", "objects_detected")


@dataclass
class EvalConfig:
    dataset: str = "synthetic-quick"
    bandwidths_khz: list[float] = field(default_factory=lambda: [200.0, 300.0, 400.0, 500.0, 600.0])
    methods: list[str] | None = None  # None: the baselines, the bounds, and every trained agent found
    interval_ms: float = 200.0
    frames: int | None = None  # cap on test frames
    seeds: int = 1
    split: str = "test"
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    # keyword options per method, keyed by its name (policies.method_label); "{seed}" in a string is the eval seed
    method_options: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class RolloutResult:
    actions: np.ndarray  # (E, T)
    rates_mbps: np.ndarray  # (E, T)
    utility: np.ndarray  # (E,)
    masks: np.ndarray  # (E, C) final per-cell received sets
    loss_det: np.ndarray  # (E,)
    loss_cls: np.ndarray  # (E,)
    remaining: np.ndarray | None = None  # (E, T+1, N) sum R_j^t^2 per slot, when recorded
    rates_all: np.ndarray | None = None  # (E, T, N) every link's mean rate per slot (Mbps), when recorded


def rollout(env: SchedulingEnv, policy: Any, frames: np.ndarray, record: bool = False) -> RolloutResult:
    """Run ``policy`` on one episode per frame (all at once) and collect what eval and the case study need."""
    obs, info = env.reset(frames)
    policy.reset(env)
    remaining = [env.remaining_priority_squared().sum(-1)] if record else None
    done = False
    while not done:
        a = np.asarray(policy.act(obs, info), dtype=np.int64)
        if a.shape != (len(frames),) or (a < 0).any() or (a >= env.n).any():
            raise SchedcpError(f"method '{getattr(policy, 'name', policy)}' returned invalid actions {a[:8]}...",
                               hint=f"act() must return ints in [0, {env.n}) of shape (E,)")
        obs, _, done, info = env.step(a)
        if record:
            remaining.append(env.remaining_priority_squared().sum(-1))
    rates_all = env.channel.rate_bps.mean(-1).transpose(0, 2, 1) / 1e6 if record else None
    return RolloutResult(env.actions.copy(), env.rates_mbps.copy(), env.utility.copy(), env.mask.copy(),
                         env.l_det.copy(), env.final_l_cls(), np.stack(remaining, 1) if record else None, rates_all)


def bound_result(env: SchedulingEnv, frames: np.ndarray, which: str) -> RolloutResult:
    """no_collab: nothing received; full_collab: every present collaborator's every cell (no channel limit)."""
    env.reset(frames)
    present = env.data.present[frames]
    if which == "full_collab":
        bits = (present * (1 << np.arange(env.n))[None]).sum(1)
        env.mask = np.broadcast_to(bits[:, None], env.mask.shape).astype(np.int64).copy()
    tau0 = env.tau_e.copy()
    env.tau_e = env._gather(env.data.tau_e)
    from .env import label_free_utility

    util = label_free_utility(env.tau_e, tau0, env.zeta, env.cfg.rewards.xi, env.mask != 0)
    e = len(frames)
    return RolloutResult(np.full((e, env.slots), -1), np.full((e, env.slots), np.nan), util, env.mask.copy(),
                         env._gather(env.data.l_det).sum(-1), env.final_l_cls())


def mean_ci95(values: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of a 95% Student-t confidence interval (0 for one value)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), 0.0
    from scipy.stats import t

    return float(v.mean()), float(t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))


def resolve_methods(requested: list[str] | None, agents_dir: Path) -> list[str]:
    """The methods to run; learned agents need their checkpoint (one-line error naming the command otherwise)."""
    trained = [m for m in LEARNED if (agents_dir / m).is_dir()]
    if requested is None:
        return [*DEFAULT_METHODS, *trained]
    out = []
    for m in requested:
        if m in LEARNED and m not in trained:
            reward = "label-free" if m == "schedcp" else "label"
            raise SchedcpError(f"--methods {m}: no trained agent in {agents_dir / m}",
                               hint=f"run `schedcp train --reward {reward}` first")
        if m not in BUILTIN and m not in BOUNDS and m not in LEARNED and ":" not in m and split_alias(m)[0] is None:
            if (agents_dir / m).is_dir():
                out.append(m)
                continue
            load_policy(m)  # raises the one-line unknown-method error
        out.append(m)
    return out


def check_method_options(methods: list[str], options: dict[str, dict[str, Any]]) -> None:
    """Methods have distinct names, and every ``--method-option NAME.key`` names a method that is run and that takes
    options."""
    labels: dict[str, str] = {}
    for m in methods:
        label = method_label(m)
        if label in labels:
            raise SchedcpError(f"--methods: {labels[label]} and {m} are both named '{label}'",
                               hint="name one of them: NAME=module:Class")
        labels[label] = m
    for name in options:
        if name not in labels:
            raise SchedcpError(f"--method-option {name}.{next(iter(options[name]))}: no method named '{name}' "
                               f"in --methods", hint=f"methods: {', '.join(labels)}")
        target = split_alias(labels[name])[1]
        if not (target in BUILTIN or ":" in target):
            raise SchedcpError(f"--method-option {name}.{next(iter(options[name]))}: '{name}' takes no options")


def method_names(policies: dict[str, Any], methods: list[str]) -> dict[str, str]:
    """Each method's name in the results: a policy's ``name`` attribute (the bounds by their own); two methods
    with one name are an error."""
    names: dict[str, str] = {}
    for m in methods:
        name = m if m in BOUNDS else str(policies[m].name)
        clash = [k for k, v in names.items() if v == name]
        if clash:
            raise SchedcpError(f"--methods: {clash[0]} and {m} are both named '{name}'",
                               hint="name one of them: NAME=module:Class")
        names[m] = name
    return names


@dataclass
class EvalResult:
    summary: dict[str, Any]
    per_seed: dict[str, dict[str, np.ndarray]]
    timings_s: dict[str, float]


def validate_interval(channel: ChannelConfig, interval_ms: float) -> None:
    """The sensor interval must be a positive whole number of scheduling slots."""
    slot = channel.slot_ms
    if interval_ms <= 0 or abs(interval_ms / slot - round(interval_ms / slot)) > 1e-9:
        raise SchedcpError(f"--interval {interval_ms:g}ms is not a positive multiple of the {slot:g} ms slot")


def run_eval(cfg: EvalConfig, cache_root: str | Path = "cache", progress=None) -> EvalResult:
    """Evaluate every method at every bandwidth over ``cfg.seeds`` channel seeds on the test frames."""
    from .data.frames import FramesCache
    from .perception.features import FeaturesCache
    from .scheduling_data import decode_final, features_path_for, load_scheduling_data
    from .perception.ap import ap_from_frame_matches, match_frame_thresholds

    progress = progress or NullProgress()
    validate_interval(cfg.channel, cfg.interval_ms)
    for bw in cfg.bandwidths_khz:
        validate_bandwidth(cfg.channel, bw)
    if cfg.seeds < 1:
        raise SchedcpError("--seeds must be at least 1")
    root = Path(cache_root)
    ddir = root / cfg.dataset
    frames = FramesCache(ddir / "frames.h5")
    fpath = features_path_for(root, cfg.dataset)
    features = FeaturesCache(fpath)
    _check_features_match(features, frames)
    agents_dir = ddir / "agents"
    methods = resolve_methods(cfg.methods, agents_dir)
    check_method_options(methods, cfg.method_options)
    names: dict[str, str] = {}
    t0 = time.perf_counter()
    rows_by_frame = {int(fid): int(r) for r, fid in enumerate(features.index)}
    per_seed: dict[str, dict[str, np.ndarray]] = {
        m: {k: np.full((cfg.seeds, len(cfg.bandwidths_khz)), np.nan) for k in METRICS} for m in methods}
    total = cfg.seeds * len(cfg.bandwidths_khz) * len(methods)
    task = progress.add("evaluating", total)
    decode_cache: dict[tuple[int, bytes], Any] = {}
    tables_cache: dict[int, dict[str, np.ndarray]] = {}  # per test frame: about 2 MB (cls, reg, dir of 2^N subsets)
    n_frames = 0
    for seed in range(cfg.seeds):
        data = load_scheduling_data(features, frames, cfg.split, cfg.channel, seed=seed, max_frames=cfg.frames)
        if data.num_frames == 0:
            raise SchedcpError(f"the {cfg.split} split of {cfg.dataset} has no frames")
        n_frames = data.num_frames
        ep_frames = np.arange(data.num_frames)
        policies = {m: _make_policy(m, agents_dir, seed, data.num_collaborators, cfg.method_options)
                    for m in methods if m not in BOUNDS}
        names = names or method_names(policies, methods)
        for b, bw in enumerate(cfg.bandwidths_khz):
            env = SchedulingEnv(data, EnvConfig(interval_ms=cfg.interval_ms, bandwidth_khz=bw, seed=seed,
                                                channel=cfg.channel))
            for m in methods:
                res = bound_result(env, ep_frames, m) if m in BOUNDS else rollout(env, policies[m], ep_frames)
                matches = []
                for fid, mask in zip(data.frame_ids, res.masks):
                    key = (int(fid), mask.astype(np.uint8).tobytes())
                    if key not in decode_cache:  # the same final received sets decode (and match) only once
                        out = decode_final(features, rows_by_frame, np.array([fid]), mask[None], tables_cache)
                        d = out.detections[0]
                        decode_cache[key] = match_frame_thresholds(d.boxes, d.scores, out.gts[0], (0.5, 0.7),
                                                                   out.ignores[0])
                    matches.append(decode_cache[key])
                ap = ap_from_frame_matches(matches, (0.5, 0.7))
                ps = per_seed[m]
                ps["ap50"][seed, b] = ap[0.5]
                ps["ap70"][seed, b] = ap[0.7]
                ps["rate_mbps"][seed, b] = float(np.nanmean(res.rates_mbps)) if m not in BOUNDS else np.nan
                ps["loss_det"][seed, b] = float(res.loss_det.mean())
                ps["loss_cls"][seed, b] = float(res.loss_cls.mean())
                ps["utility"][seed, b] = float(res.utility.mean())
                ps["objects_detected"][seed, b] = float(env.objects_detected().mean())
                progress.advance(task, 1, seed=seed, bw=f"{bw:g}kHz", method=names[m])
    elapsed = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "dataset": cfg.dataset, "bandwidths_khz": list(cfg.bandwidths_khz), "interval_ms": cfg.interval_ms,
        "frames": n_frames, "seeds": cfg.seeds, "split": cfg.split, "features_path": str(fpath),
        "bits_per_cell": cfg.channel.bits_per_cell, "methods": {},
    }
    for m in methods:
        entry: dict[str, Any] = {}
        for k in METRICS:
            stats = [mean_ci95(per_seed[m][k][:, b]) for b in range(len(cfg.bandwidths_khz))]
            entry[k] = [_num(s[0]) for s in stats]
            entry[f"{k}_ci95"] = [_num(s[1]) for s in stats]
        summary["methods"][names[m]] = entry
    summary["elapsed_s"] = elapsed
    features.close()
    return EvalResult(summary, {names[m]: v for m, v in per_seed.items()}, {"eval_s": elapsed})


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def _make_policy(name: str, agents_dir: Path, seed: int, num_collaborators: int,
                 options: dict[str, dict[str, Any]] | None = None):
    if split_alias(name)[0] is None and (agents_dir / name).is_dir():
        from .agents import load_agent_policy

        return load_agent_policy(agents_dir / name, seed=seed, num_collaborators=num_collaborators)
    return load_policy(name, seed=seed, options=(options or {}).get(method_label(name), {}))


def _check_features_match(features, frames) -> None:
    """The features must come from this frames cache and from the detector now in ``detector/detector.pt``."""
    from .errors import CacheError
    from .io import sha256_file

    fh = features.attrs.get("frames_input_hash")
    if fh is not None and fh != frames.attrs.get("input_hash"):
        raise CacheError(f"{features.path}: features were built from another frames cache",
                         hint="rerun `schedcp pretrain`")
    det = frames.path.parent / "detector" / "detector.pt"
    want = features.attrs.get("detector_sha256")
    if want is not None and det.is_file() and sha256_file(det) != want:
        raise CacheError(f"{features.path}: features were built by another detector than {det}",
                         hint="rerun `schedcp pretrain` to rebuild the features")
