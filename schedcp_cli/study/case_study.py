"""``schedcp case-study``: the paper's Section IV-D (Table V, Figs. 11-13) replayed slot by slot.

Every method schedules the same frame on the same channel draw (4 collaborators, 200 kHz, 5 ms slots, 40 slots by
default). By default the frame is the synthetic world's hand-built occlusion scene (``world/case_study.py``): it is
written in the V2X-Sim layout under ``cache/<dataset>/case_study/raw``, read back by the same reader as every dataset
(``case_study/frames.h5``) and encoded by the dataset's pretrained detector (``case_study/features-<hash>.h5``), so
the replay uses exactly the tables, channel and agents of ``schedcp eval``. ``frame`` replays any cached frame of the
dataset instead (a real V2X-Sim copy too).

Per slot it records every link's rate (Fig. 12a), every collaborator's remaining confidence score
sum_(x,y) R_j^t(x,y)^2 (Fig. 12b) and the decision (Fig. 12c); per method the final detections against GT (Fig. 13)
and which of the vehicles the ego cannot see (hidden) they recover.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field, model_validator

from ..config import MAX_SEED, LidarConfig, PreprocessConfig
from ..data.frames import FramesCache
from ..data.preprocess import run_preprocess
from ..errors import CacheError, SchedcpError
from ..io import atomic_dir, cache_relative, committed_together, sha256_file, write_json, written
from ..paths import DatasetDir
from ..perception.ap import evaluate_ap, rotated_iou_bev
from ..perception.config import PretrainConfig
from ..progress import NullProgress
from ..scheduling.channel import ChannelConfig, validate_bandwidth
from ..scheduling.data import check_features_match
from ..scheduling.subchannels import MAX_SUBCHANNELS, subchannel_agent_name
from ..settings import Fraction, Int, Name, Positive, Real, Str, build, settings
from ..world import CASE_STUDY_TARGETS, build_case_study_scene
from ..world.case_study import CASE_AGENT_NAMES
from ..world.traffic import instance_token
from ..world.v2xsim_writer import write_v2xsim
from .detections import decode_final
from .evaluate_names import BOUNDS, ORACLE, SEARCHES

CASE_METHODS = ("schedcp", "schedcp_wl", "nearest", "round_robin", "max_rate", "proportional_fair", "greedy")
CASE_SCHEMA = 1
FOUND_THRESHOLDS = (0.2, 0.3, 0.5)  # the counts of hidden vehicles found are also given at these scores


@settings
class CaseStudyConfig:
    """Table V by default: SchedCP and the baselines, 4 collaborators, 200 kHz, 5 ms slots, 40 slots (200 ms). Rules
    across fields: the bandwidth within the channel model's range, the interval a whole number of its slots."""

    dataset: Name = "synthetic-quick"  # whose detector and agents are replayed
    # None: the synthetic occlusion scene; else a frame index of the dataset's frames.h5
    frame: Annotated[Int, Field(ge=0)] | None = None
    keyframe: Annotated[Int, Field(ge=0, le=2)] = 0  # which keyframe of the occlusion scene (it has three, 5 Hz)
    bandwidth_khz: Positive = 200.0
    interval_ms: Positive = 200.0
    seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0  # channel seed (draws keyed by (seed, frame), as in eval)
    agent_seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0  # which trained seed of each learned agent
    methods: list[Str] | None = None  # None: SchedCP / SchedCP-wl when trained, and the baselines
    # detections drawn and counted as "found" at or above this score
    score_threshold: Annotated[Real, Field(gt=0, lt=1)] = 0.5
    iou_threshold: Fraction = 0.5  # a hidden vehicle is recovered by a detection with BEV IoU >= this
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    # K subchannels of W / K per slot (scheduling/subchannels.py); 1: the paper's one link
    subchannels: Annotated[Int, Field(ge=1, le=MAX_SUBCHANNELS)] = 1

    @model_validator(mode="after")
    def _the_replay(self) -> CaseStudyConfig:
        from ..scheduling.env import validate_interval

        validate_bandwidth(self.channel, self.bandwidth_khz)
        validate_interval(self.channel, self.interval_ms)
        return self

    @property
    def suffix(self) -> str:
        """The artifacts' suffix: none at K = 1, ``_k<K>`` with K > 1 subchannels (never overwriting K = 1's)."""
        return "" if self.subchannels == 1 else f"_k{self.subchannels}"


@dataclass
class CaseSource:
    """The frame being replayed and the caches it lives in."""

    frames: Any  # FramesCache
    features: Any  # FeaturesCache
    frame: int  # index in frames.h5
    row: int  # row in the features cache
    labels: list[str]  # display name per agent slot (0 = ego)
    world_map: dict | None  # buildings / lanes in the global frame (synthetic data only)
    origin: str
    names: dict[str, str] = field(default_factory=dict)  # instance token -> display name (occlusion scene)


@dataclass
class CaseStudyResult:
    summary: dict[str, Any]
    scene: dict[str, Any]  # what the BEV figures need (points per agent, boxes, map), not written to JSON
    paths: list[Path] = field(default_factory=list)  # what :func:`run_case_study` wrote (case_study.json first)


# --------------------------------------------------------------------------------------------------------------------
# Sources
# --------------------------------------------------------------------------------------------------------------------
def _require(path: Path, what: str, fix: str) -> None:
    if not path.is_file():
        raise CacheError(f"{path}: no {what}", hint=fix)


def _world_lidar(ddir: Path):
    """The LiDAR of the dataset's synthetic world (so the scene is scanned like the training data)."""
    manifest = ddir / "raw" / "world_manifest.json"
    world = None
    if manifest.is_file():
        try:
            world = json.loads(manifest.read_text()).get("world", {})
        except (json.JSONDecodeError, AttributeError):
            pass
    if not isinstance(world, dict) or "lidar" not in world:
        return LidarConfig()
    # values read from a cache are held to the bounds a config is (a million beams would allocate terabytes)
    return build(LidarConfig, world["lidar"], f"{manifest} [world].lidar")


def _load_world_map(frames, frame: int) -> dict | None:
    """The scene's buildings and lanes from ``world_map.json`` beside the dataset's tables, when there is one."""
    try:
        dataroot = frames.dataroot
        if dataroot is None:
            return None
        version = str(frames.attrs.get("version", ""))
        path = dataroot / version / "world_map.json"
        if not path.is_file():
            return None
        maps = json.loads(path.read_text())
        return maps.get(f"scene_{int(frames.scene[frame])}")
    except (OSError, json.JSONDecodeError, ValueError):
        return None


def _slot_labels(frames) -> list[str]:
    labels, cav = ["ego"], 0
    for kind in frames.agent_kinds[1:]:
        if kind == "rsu":
            labels.append("RSU")
        else:
            cav += 1
            labels.append(f"CAV{cav}")
    return labels


def occlusion_scene_source(cfg: CaseStudyConfig, root: Path, progress=None) -> CaseSource:
    """Write the occlusion scene as a one-scene V2X-Sim dataset, preprocess it and encode it (each step cached)."""
    from ..perception.checkpoint import load_detector
    from ..perception.features import FeaturesCache, build_features_cache, features_hash

    progress = progress or NullProgress()
    d = DatasetDir(root, cfg.dataset)
    ddir = d.path
    frames_src = d.frames
    det_path = d.detector
    _require(frames_src, "frames cache", f"run `schedcp preprocess --dataset {cfg.dataset}` first")
    _require(det_path, "pretrained detector", "run `schedcp pretrain` first")
    with FramesCache(frames_src) as src:
        src_cfg = json.loads(src.attrs["config"])
        n_src = src.num_collaborators
    if n_src != 4:
        raise SchedcpError(f"--dataset {cfg.dataset} has {n_src} collaborators; the occlusion scene has 4 "
                           "(3 CAVs and the RSU)", hint="replay one of its own frames with --frame ID")

    cdir = ddir / "case_study"
    raw = cdir / "raw"
    lidar = _world_lidar(ddir)
    version = "v2.0-mini"
    want = {"schema": CASE_SCHEMA, "seed": 0, "frames": 3, "lidar": asdict(lidar), "version": version}
    manifest = raw / "case_manifest.json"
    current = json.loads(manifest.read_text()) if manifest.is_file() else None
    if current != want:
        task = progress.add("scanning the occlusion scene", 1)
        with atomic_dir(raw) as tmp:
            write_v2xsim(tmp, version, [build_case_study_scene(seed=0, lidar=lidar, frames=3)])
            write_json(tmp / "case_manifest.json", want)
        progress.advance(task, 1)

    pcfg = build(PreprocessConfig, {k: v for k, v in src_cfg.items() if k in PreprocessConfig.__dataclass_fields__},
                 "preprocess.json [config]")
    pcfg.dataset = "case_study"
    pcfg.dataroot = str(raw)
    pcfg.version = version
    pre = run_preprocess(pcfg, cdir.parent, progress=progress)
    frames = FramesCache(pre.frames_path)

    det_sha = sha256_file(det_path)
    fpath = cdir / f"features-{features_hash(det_sha, str(frames.attrs.get('input_hash', '')), True)}.h5"
    if not fpath.is_file():
        bundle = load_detector(det_path)
        for old in cdir.glob("features-*.h5"):
            old.unlink(missing_ok=True)
        task = progress.add("encoding the occlusion scene", 1)
        build_features_cache(bundle, frames, fpath, PretrainConfig(dataset=cfg.dataset, cache_root=str(root)),
                             with_tables=True)
        progress.advance(task, 1)
    features = FeaturesCache(fpath)
    check_features_match(features, frames, det_path)  # the scene's own frames, the dataset's detector
    frame = int(np.flatnonzero(frames.keyframe == cfg.keyframe)[0])
    row = int(np.flatnonzero(features.index == frame)[0])
    labels = [CASE_AGENT_NAMES.get(a, a) for a in frames.agent_names]
    names = {instance_token("case-study", t): t.replace("target_", "hidden ") for t in CASE_STUDY_TARGETS}
    return CaseSource(frames, features, frame, row, labels, _load_world_map(frames, frame),
                      "the synthetic occlusion scene (paper Fig. 11)", names)


def dataset_frame_source(cfg: CaseStudyConfig, root: Path) -> CaseSource:
    """A frame of the dataset's own caches (any split)."""
    from ..perception.features import FeaturesCache

    d = DatasetDir(root, cfg.dataset)
    _require(d.frames, "frames cache", f"run `schedcp preprocess --dataset {cfg.dataset}` first")
    frames = FramesCache(d.frames)
    if cfg.frame is None:  # what int(None) raised here before the check (the occlusion scene has its own source)
        raise TypeError("dataset_frame_source: no --frame (occlusion_scene_source serves frame None)")
    if not 0 <= int(cfg.frame) < len(frames):
        raise SchedcpError(f"--frame {cfg.frame}: {d.frames} has frames 0..{len(frames) - 1}")
    features = FeaturesCache(d.features())
    check_features_match(features, frames, d.detector)
    rows = np.flatnonzero(features.index == int(cfg.frame))
    if len(rows) == 0:
        raise CacheError(f"{features.path}: frame {cfg.frame} is not in the features cache",
                         hint="rerun `schedcp pretrain`")
    return CaseSource(frames, features, int(cfg.frame), int(rows[0]), _slot_labels(frames),
                      _load_world_map(frames, int(cfg.frame)),
                      f"frame {cfg.frame} of {cfg.dataset} (scene {int(frames.scene[cfg.frame])}, "
                      f"keyframe {int(frames.keyframe[cfg.frame])})")


# --------------------------------------------------------------------------------------------------------------------
# The replay
# --------------------------------------------------------------------------------------------------------------------
def hidden_vehicles(num_points: np.ndarray, ignore: np.ndarray, owner: np.ndarray, min_points: int) -> np.ndarray:
    """Indices of the GT vehicles the ego cannot see (< ``min_points`` of its points) but a collaborator can; the
    collaborators' own vehicles are not counted (they announce themselves)."""
    ego = num_points[:, 0] < min_points
    other = num_points[:, 1:].max(axis=1) >= min_points if num_points.shape[1] > 1 else np.zeros(len(ego), bool)
    return np.flatnonzero(ego & other & ~np.asarray(ignore, bool) & (np.asarray(owner) < 0))


def recovered_by(det_boxes: np.ndarray, det_scores: np.ndarray, gt: np.ndarray, which: np.ndarray,
                 score_threshold: float, iou_threshold: float) -> np.ndarray:
    """Which GT boxes of ``which`` a detection (score >= threshold) overlaps with BEV IoU >= ``iou_threshold``."""
    keep = det_scores >= score_threshold
    if len(which) == 0 or not keep.any():
        return np.zeros(len(which), dtype=bool)
    iou = rotated_iou_bev(np.asarray(det_boxes[keep], np.float64), np.asarray(gt[which], np.float64))
    return iou.max(axis=0) >= iou_threshold


def schedule_reading(actions: np.ndarray, rates: np.ndarray, remaining: np.ndarray, present: np.ndarray,
                     low_fraction: float = 0.1) -> dict[str, Any]:
    """How a schedule relates to channel and semantics: agreement with the best link (rate) and with the richest
    collaborator (remaining confidence), in the slots where the remaining score is high (>= ``low_fraction`` of its
    initial total) and where it is low."""
    t = len(actions)
    rates = np.where(present[None], rates, -np.inf)
    rem = np.where(present[None], remaining[:t], -np.inf)
    best_rate = rates.argmax(1)
    richest = rem.argmax(1)
    total = remaining[:t].sum(1)
    high = total >= low_fraction * max(float(remaining[0].sum()), 1e-12)

    def frac(mask: np.ndarray, ref: np.ndarray) -> float | None:
        return None if not mask.any() else round(float((actions[mask] == ref[mask]).mean()), 4)

    return {"agrees_with_max_rate": frac(np.ones(t, bool), best_rate),
            "agrees_with_richest": frac(np.ones(t, bool), richest),
            "high_semantics_slots": int(high.sum()),
            "agrees_with_richest_while_high": frac(high, richest),
            "agrees_with_max_rate_while_low": frac(~high, best_rate),
            "low_fraction": low_fraction}


def decision_phases(actions: np.ndarray, rates: np.ndarray, remaining: np.ndarray, present: np.ndarray,
                    labels: list[str]) -> list[dict[str, Any]]:
    """Runs of the same decision, each with the chosen link's rank by rate and by remaining confidence at the run's
    first slot (1 = best): how channel and semantics shaped the schedule."""
    rates = np.where(present[None], rates, -np.inf)
    rem = np.where(present[None], remaining[:len(actions)], -np.inf)
    out: list[dict[str, Any]] = []
    start = 0
    for t in range(1, len(actions) + 1):
        if t == len(actions) or actions[t] != actions[start]:
            a = int(actions[start])
            out.append({"from_slot": start + 1, "to_slot": t, "collaborator": labels[a],
                        "rate_rank": int((rates[start] > rates[start, a]).sum()) + 1,
                        "remaining_rank": int((rem[start] > rem[start, a]).sum()) + 1})
            start = t
    return out


def run_case_study(cfg: CaseStudyConfig, cache_root: str | Path = "cache", progress=None, *, wait: bool = False,
                   on_wait=None) -> CaseStudyResult:
    """The case-study stage: :func:`replay_case_study`, then ``results/case_study.json`` and its three figures
    (:func:`write_case_outputs`), with the result file locked while it runs."""
    d = DatasetDir(cache_root, cfg.dataset)
    out = d.result(f"case_study{cfg.suffix}")
    from ..scheduling.data import check_inputs_unchanged, inputs_fingerprint

    with d.lock(out.stem, out, wait=wait, on_wait=on_wait):
        inputs = inputs_fingerprint(d)
        result = replay_case_study(cfg, cache_root, progress)
        check_inputs_unchanged(d, inputs, "the case study")  # as eval: never a result of two caches
        result.summary["inputs"] = case_study_inputs(d, result.summary["methods"], cfg.agent_seed,
                                                     of_dataset=result.summary["frames_path"] == d.frames.name)
        result.paths = write_case_outputs(result, d, cfg.suffix)
    return result


def case_study_inputs(d: DatasetDir, methods: Any, agent_seed: int, of_dataset: bool) -> dict[str, Any]:
    """What the case study was computed from, as eval records it (:mod:`~schedcp_cli.study.provenance`): the
    detector, the checkpoint of every trained agent it replayed (seed ``agent_seed``) and, for a frame of the
    dataset (``of_dataset``; the occlusion scene has caches of its own, built with the detector), the frames and
    features as they are now; the report marks it stale when any of them changed since."""
    from ..paths import AGENT_CHECKPOINT
    from .provenance import cache_inputs, file_sha256

    now = cache_inputs(d)
    agents = {m: {str(agent_seed): file_sha256(d.agent(m, agent_seed) / AGENT_CHECKPOINT)} for m in sorted(methods)
              if (d.agents / m).is_dir() and (d.agent(m, agent_seed) / AGENT_CHECKPOINT).is_file()}
    own = {"frames_input_hash": now["frames_input_hash"], "features": now["features"]} if of_dataset else {}
    return {**own, "detector_sha256": now["detector_sha256"], "agents": agents}


def write_case_outputs(result: CaseStudyResult, d: DatasetDir, suffix: str = "") -> list[Path]:
    """Figs. 11-13 under ``figures/``, then ``results/case_study<suffix>.json`` listing them by content (written last:
    a run stopped before it leaves the earlier record, beside which the report shows no figure of this run); returns
    the paths written, the record first. The slot-by-slot figure (one link per slot) is drawn at K = 1 only."""
    from .plots_case import plot_case_detections, plot_case_scene, plot_case_slots

    with committed_together():  # the figures and the record replace the old ones together, or none does
        figures = [plot_case_scene(result.scene, d.figure(f"case_study_scene{suffix}"))]
        if any("actions" in e for e in result.summary["methods"].values()):
            figures.append(plot_case_slots(result.summary, d.figure(f"case_study_slots{suffix}")))
        figures.append(plot_case_detections(result.summary, result.scene, d.figure(f"case_study_detections{suffix}")))
        result.summary["figures"] = {p.name: sha256_file(written(p)) for p in figures}
        record = write_json(d.result(f"case_study{suffix}"), result.summary)
    return [record, *figures]


def replay_case_study(cfg: CaseStudyConfig, cache_root: str | Path = "cache", progress=None) -> CaseStudyResult:
    """Replay one frame for every method on one channel draw (nothing is written); returns the per-slot series and
    the detections."""
    from ..scheduling.data import load_scheduling_data
    from ..scheduling.env import EnvConfig, SchedulingEnv
    from ..scheduling.rollout import bound_result, rollout
    from .evaluate import _make_policy, resolve_methods

    progress = progress or NullProgress()
    root = Path(cache_root)
    src = occlusion_scene_source(cfg, root, progress) if cfg.frame is None else dataset_frame_source(cfg, root)
    frames, features = src.frames, src.features
    agents_dir = DatasetDir(root, cfg.dataset).agents
    requested = cfg.methods
    if requested is None:
        agents = {m: subchannel_agent_name(m, cfg.subchannels) for m in ("schedcp", "schedcp_wl")}  # at this K
        requested = [agents.get(m, m) for m in CASE_METHODS if m not in agents or (agents_dir / agents[m]).is_dir()]
    for ref in SEARCHES:
        if ref in requested:
            raise SchedcpError(f"--methods {ref}: the {'label-aware' if ref == ORACLE else 'label-free'} reference "
                               "is a reference of `schedcp eval` only")
    methods = resolve_methods([m for m in requested if m not in BOUNDS], agents_dir, cfg.subchannels)
    # the agents must have been trained on the dataset's current features (the occlusion scene has its own cache,
    # encoded by the same detector)
    trained_on = DatasetDir(root, cfg.dataset).features().name if any((agents_dir / m).is_dir() for m in methods
                                                                  if ":" not in m) else None

    data = load_scheduling_data(features, frames, "test", cfg.channel, seed=cfg.seed, rows=np.array([src.row]))
    env = SchedulingEnv(data, EnvConfig(interval_ms=cfg.interval_ms, bandwidth_khz=cfg.bandwidth_khz, seed=cfg.seed,
                                        channel=cfg.channel, subchannels=cfg.subchannels))
    n = data.num_collaborators
    fd, gt, ignore, num_points, min_points, hidden, hidden_names = _case_frame(frames, features, src)
    present = data.present[0]

    rows_by_frame = {int(data.frame_ids[0]): src.row}
    task = progress.add("replaying", len(methods) + len(BOUNDS))
    out_methods: dict[str, Any] = {}
    rates_all = csi_all = None
    for m in [*methods, *BOUNDS]:
        if m in BOUNDS:
            res = bound_result(env, np.array([0]), m)
        else:
            policy = _make_policy(m, agents_dir, cfg.agent_seed, n, features_file=trained_on)
            res = rollout(env, policy, np.array([0]), record=True)
            assert res.rates_all is not None and res.csi_rates_all is not None  # record=True fills them
            if rates_all is None:
                rates_all, csi_all = res.rates_all[0], res.csi_rates_all[0]
            elif not np.allclose(rates_all, res.rates_all[0]):  # paired draws: a broken pairing must not pass
                raise SchedcpError(f"method '{m}' saw another channel draw than the first method")
        det = decode_final(features, rows_by_frame, data.frame_ids, res.masks).detections[0]
        entry = _method_entry(m, res, det, gt, ignore, hidden, hidden_names, cfg, src, rates_all, present, n,
                              env.assignments)
        out_methods[m] = entry
        progress.advance(task, 1, method=m)

    summary = _case_summary(cfg, root, src, frames, features, env, data, gt, hidden, hidden_names, num_points,
                            min_points, rates_all, csi_all, out_methods)
    scene = {"points": fd.points, "pose": fd.pose, "present": fd.present, "gt": gt, "ignore": ignore,
             "hidden": hidden, "hidden_names": hidden_names, "labels": src.labels, "world_map": src.world_map,
             "ego_global_pose": _ego_global_pose(frames, src.frame), "range_m": float(frames.bev_range_m)}
    features.close()
    frames.close()
    return CaseStudyResult(summary, scene)


def _case_summary(cfg: CaseStudyConfig, root: Path, src, frames, features, env, data, gt: np.ndarray,
                  hidden: np.ndarray, hidden_names: list[str], num_points: np.ndarray, min_points: int, rates_all,
                  csi_all, out_methods: dict[str, Any]) -> dict[str, Any]:
    """case_study.json: the source, the settings, the channel of the draw, the hidden vehicles (who sees them) and
    every method's record."""
    n = data.num_collaborators
    present = data.present[0]
    slot = cfg.channel.slot_ms
    seen_by = {hidden_names[k]: [src.labels[a] for a in range(1, n + 1) if num_points[i, a] >= min_points]
               for k, i in enumerate(hidden)}
    summary: dict[str, Any] = {
        "schema_version": CASE_SCHEMA,
        "source": src.origin, "dataset": cfg.dataset, "frame": src.frame,
        "frames_path": cache_relative(frames.path, root / cfg.dataset),
        "features_path": cache_relative(features.path, root / cfg.dataset),
        "config": {"bandwidth_khz": cfg.bandwidth_khz, "interval_ms": cfg.interval_ms, "slot_ms": slot,
                   "slots": env.slots, "collaborators": n, "seed": cfg.seed, "agent_seed": cfg.agent_seed,
                   "score_threshold": cfg.score_threshold, "iou_threshold": cfg.iou_threshold,
                   "bits_per_cell": cfg.channel.bits_per_cell,
                   **({"subchannels": cfg.subchannels} if cfg.subchannels > 1 else {})},
        "agents": src.labels, "present": [bool(p) for p in present],
        "distance_m": [_num(float(v)) for v in data.distance_m[0]],
        "rates_mbps": np.round(rates_all, 4).tolist() if rates_all is not None else None,
        "csi_rates_mbps": np.round(csi_all, 4).tolist() if csi_all is not None else None,
        "hidden": [{"name": hidden_names[k], "box": [round(float(v), 3) for v in gt[i]], "seen_by": seen_by[hidden_names[k]],
                    "points_by_agent": {src.labels[a]: int(num_points[i, a]) for a in range(n + 1)}}
                   for k, i in enumerate(hidden)],
        "methods": out_methods,
    }
    return summary


def _method_entry(m: str, res, det, gt: np.ndarray, ignore: np.ndarray, hidden: np.ndarray, hidden_names: list[str],
                  cfg: CaseStudyConfig, src, rates_all, present: np.ndarray, n: int,
                  assignments: np.ndarray | None = None) -> dict[str, Any]:
    """One method's case-study record: AP, L_det, utility, cells received per collaborator, the hidden vehicles it
    recovered, its detections, and for a scheduler its slot-by-slot schedule and how to read it."""
    ap = evaluate_ap([det], [gt], [ignore], (0.5, 0.7))
    found = recovered_by(det.boxes, det.scores, gt, hidden, cfg.score_threshold, cfg.iou_threshold)
    found_at = {f"{th:g}": int(recovered_by(det.boxes, det.scores, gt, hidden, th, cfg.iou_threshold).sum())
                for th in FOUND_THRESHOLDS}
    mask = res.masks[0].astype(np.int64)
    cells = {src.labels[j + 1]: int(((mask >> j) & 1).sum()) for j in range(n)}
    entry: dict[str, Any] = {
        "ap50": _num(ap[0.5]), "ap70": _num(ap[0.7]), "loss_det": _num(float(res.loss_det[0])),
        "utility": _num(float(res.utility[0])), "cells_received": cells,
        "hidden_recovered": [hidden_names[k] for k in np.flatnonzero(found)],
        "hidden_recovered_count": int(found.sum()), "hidden_total": int(len(hidden)),
        "hidden_recovered_at_score": found_at,
        "detections": [[round(float(v), 3) for v in b] + [round(float(s), 4)]
                       for b, s in zip(det.boxes, det.scores, strict=True) if s >= cfg.score_threshold],
    }
    if m not in BOUNDS and cfg.subchannels > 1:
        assert assignments is not None and res.remaining is not None
        counts = assignments[res.actions[0].astype(int)]  # (T, N) subchannels per collaborator per slot
        scheduled = ["+".join(f"{src.labels[j + 1]}x{c}" if c > 1 else src.labels[j + 1]
                              for j, c in enumerate(row) if c) for row in counts]
        entry.update(
            subchannel_counts=counts.tolist(), scheduled=scheduled,
            rate_mbps=_num(float(np.nanmean(res.rates_mbps[0]))),
            slot_rate_mbps=[_num(float(v)) for v in res.rates_mbps[0]],
            remaining_confidence=np.round(res.remaining[0], 4).tolist(),
            subchannel_slots_per_collaborator={src.labels[j + 1]: int(counts[:, j].sum()) for j in range(n)},
            first_scheduled=scheduled[0],
        )
    elif m not in BOUNDS:
        acts = res.actions[0].astype(int)
        rem = res.remaining[0]
        entry.update(
            actions=acts.tolist(), scheduled=[src.labels[a + 1] for a in acts],
            rate_mbps=_num(float(np.nanmean(res.rates_mbps[0]))),
            slot_rate_mbps=[_num(float(v)) for v in res.rates_mbps[0]],
            remaining_confidence=np.round(rem, 4).tolist(),
            slots_per_collaborator={src.labels[j + 1]: int((acts == j).sum()) for j in range(n)},
            first_scheduled=src.labels[acts[0] + 1],
            reading=schedule_reading(acts, rates_all, rem, present),
            phases=decision_phases(acts, rates_all, rem, present, src.labels[1:]),
        )
    return entry


def _case_frame(frames, features, src) -> tuple:
    """The case frame, its GT and ignore flags, each GT box's LiDAR points per agent, the visibility threshold, the
    vehicles the ego cannot see (indices and names)."""
    fd = frames.frame(src.frame)
    gt, ignore = features.gt(src.row)
    inside = (np.abs(fd.boxes[:, 0]) < frames.bev_range_m) & (np.abs(fd.boxes[:, 1]) < frames.bev_range_m)
    num_points = fd.box_num_points[inside]
    if len(num_points) != len(gt):
        raise CacheError(f"{features.path}: GT of frame {src.frame} does not match {frames.path}",
                         hint="rerun `schedcp pretrain`")
    min_points = int(json.loads(frames.attrs["config"]).get("min_points_visible", 5))
    hidden = hidden_vehicles(num_points, ignore, fd.box_agent[inside], min_points)
    with frames:
        instances = frames.read("boxes/instance", slice(frames.box_offsets[src.frame],
                                                        frames.box_offsets[src.frame + 1]))
    instances = [i.decode() if isinstance(i, bytes) else str(i) for i in np.asarray(instances)[inside]]
    hidden_names = [src.names.get(instances[i], f"vehicle {int(i)}") for i in hidden]
    return fd, gt, ignore, num_points, min_points, hidden, hidden_names


def _ego_global_pose(frames, frame: int) -> np.ndarray:
    with frames:
        return np.asarray(frames.read("agents/global_pose", (frame, 0)), np.float64)


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)
