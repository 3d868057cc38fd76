"""``run_pretrain``: train the detector with random partial reception, write the features cache, evaluate AP.

Artifacts under ``<cache>/<dataset>/``:
  detector/checkpoint.pt    every epoch (atomic): weights, optimiser, schedule, history (for an exact --resume:
                            every random stream is derived from the seed, the epoch and the step)
  detector/detector.pt      the trained detector (weights + config + anchors), what later stages load
  features-<hash>.h5        F_j, tau_j^0, selection orders, targets, GT and the 2^N subset tables
  results/pretrain.json     AP@0.5 / AP@0.7 for no / full / partial_30 collaboration, timings, provenance
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from .. import __version__
from ..data.frames import SPLIT_CODES, FramesCache
from ..errors import CacheError, SchedcpError
from ..io import record_describes_detector, sha256_file, sha256_json, write_json
from ..locks import artifact_lock
from ..paths import DatasetDir
from .checkpoint import build_detector, bundle_from_payload, detector_payload, load_payload, save_payload
from .config import PretrainConfig, training_signature
from .dataset import load_samples, to_train_frame
from .evaluation import evaluate_features
from .features import FeaturesCache, build_features_cache, features_hash, features_match_detector, remove_stale_features
from .threads import ThreadTuner
from .training import StepBatch, anchor_from_gt, iterate_steps, make_scheduler, prepare_step, step_rng, train_step

RESULTS_SCHEMA_VERSION = 1
FRAMES_REL_PATH = "frames.h5"  # the frames cache, relative to the dataset folder (what payloads record)
STAGED_DETECTOR = ".detector.next.pt"  # the new detector until its features and AP are in place (then renamed)


@dataclass
class PretrainResult:
    dataset_dir: Path
    detector_path: Path
    checkpoint_path: Path
    features_path: Path | None
    results_path: Path
    ap: dict[str, dict[str, float]]
    device: str
    epochs_run: int
    train_frames: int
    test_frames: int
    train_fps: float | None
    features_fps: float | None
    timings: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from_epoch: int | None = None
    summary: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------------------------
def _preprocess_hint(cfg: PretrainConfig) -> str:
    if cfg.dataset == f"synthetic-{cfg.preset}":
        return f"run `schedcp preprocess --preset {cfg.preset}` first"
    return f"run `schedcp preprocess` for dataset '{cfg.dataset}' first"


def _fresh_hint(cfg: PretrainConfig) -> str:
    return f"start afresh with `schedcp pretrain --preset {cfg.preset}` (without --resume)"


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU; ``cuda`` requires CUDA; ``cpu`` always works."""
    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SchedcpError(f"--device {name}: CUDA is not available here", hint="use --device auto or cpu")
        return torch.device(name)
    raise SchedcpError(f"--device '{name}': expected auto, cpu or cuda")


def open_frames(cfg: PretrainConfig) -> FramesCache:
    path = DatasetDir(cfg.cache_root, cfg.dataset).frames
    if not path.is_file():
        raise CacheError(f"{path}: frames cache not found", hint=_preprocess_hint(cfg))
    return FramesCache(path)


# --------------------------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _progress(console: Console | None, enabled: bool) -> Iterator[Progress]:
    prog = Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[fps]} frames/s"),
        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        console=console or Console(stderr=True), disable=not enabled, transient=False,
    )
    with prog:
        yield prog


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _set_seeds(seed: int, epoch: int) -> np.random.Generator:
    torch.manual_seed(seed * 100003 + epoch)
    return np.random.default_rng([seed, epoch])


# --------------------------------------------------------------------------------------------------------------------
# Features cache
# --------------------------------------------------------------------------------------------------------------------
def _detector_matches(path: Path, sig_hash: str, frames_hash: str, epochs: int) -> bool:
    if not path.is_file():
        return False
    try:
        p = load_payload(path, fix="")
    except CacheError:
        return False
    return (p.get("signature_hash") == sig_hash and p.get("frames_input_hash") == frames_hash
            and p.get("epochs") == epochs)


# --------------------------------------------------------------------------------------------------------------------
def _portable(cfg: PretrainConfig) -> dict[str, Any]:
    """The config as recorded in the cache: without the cache root (a cache stands on its own when moved)."""
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k != "cache_root"}


def run_pretrain(cfg: PretrainConfig, console: Console | None = None, progress: bool = True, *,
                 wait: bool = False) -> PretrainResult:
    """Train the detector on the cached training frames, write detector + features cache + results/pretrain.json.

    The options were checked where ``cfg`` was built; the dataset's detector, features and results are locked
    while it runs (a second run fails at once, or waits with ``wait``). The torch thread count is
    ``cfg.num_threads`` (fixed, the default) or chosen by timing (0, "auto"); the process's own setting is restored afterwards."""
    ddir = Path(cfg.cache_root) / cfg.dataset
    on_wait = (lambda m: console.print(m, highlight=False)) if console is not None else None
    threads_before = torch.get_num_threads()
    try:
        with artifact_lock(ddir, "pretrain", f"{ddir / 'detector'} and its features cache", wait=wait,
                           on_wait=on_wait):
            return _run_pretrain(cfg, console, progress)
    finally:
        torch.set_num_threads(threads_before)


def _run_pretrain(cfg: PretrainConfig, console: Console | None, progress: bool) -> PretrainResult:
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    frames = open_frames(cfg)
    d = DatasetDir(cfg.cache_root, cfg.dataset)
    dataset_dir = d.path
    device = resolve_device(cfg.device)
    ckpt_path, detector_path, results_path = d.detector_checkpoint, d.detector, d.result("pretrain")
    frames_hash = str(frames.attrs.get("input_hash", ""))
    signature = training_signature(cfg)
    sig_hash = sha256_json(signature)

    train_idx, test_idx = _split_indices(frames, cfg)
    # --resume: validate everything before anything is touched
    resume_payload = _resume_payload(cfg, ckpt_path, signature, sig_hash, frames_hash) if cfg.resume else None

    t0 = time.perf_counter()
    samples = load_samples(frames, train_idx, cfg.detector.min_points_gt)
    timings["load_s"] = time.perf_counter() - t0
    bundle = _detector_bundle(cfg, resume_payload, samples, frames, device, ckpt_path)
    model = bundle.model
    if device.type == "cpu":
        model.to(memory_format=torch.channels_last)
    t0 = time.perf_counter()
    train_frames = [to_train_frame(s, model) for s in samples]
    timings["voxelize_s"] = time.perf_counter() - t0
    n_train = len(train_frames)
    del samples  # the pillars are all training needs

    steps_per_epoch, opt, sched, run = _optimiser(cfg, model, n_train, resume_payload, ckpt_path)
    start_epoch = run.start_epoch

    tuner = ThreadTuner(cfg.num_threads, device)
    t_train = time.perf_counter()
    with _progress(console, progress) as prog:
        task = (prog.add_task("pretrain", total=(cfg.epochs - start_epoch) * steps_per_epoch, loss="-", fps="-")
                if start_epoch < cfg.epochs else None)
        for epoch in range(start_epoch, cfg.epochs):
            sums, n_ep, frames_ep, ep_time = _train_epoch(cfg, bundle, train_frames, epoch, steps_per_epoch, opt,
                                                          sched, tuner, device, prog, task, run, t_train)
            _record_epoch(run, epoch, sums, n_ep, ep_time, opt, tuner)
            if not progress and console is not None:
                _print_epoch(console, run.history[-1], cfg.epochs, frames_ep / ep_time, tuner.best)
            save_payload(ckpt_path, detector_payload(
                bundle, optimizer=opt.state_dict(), scheduler=sched.state_dict(), epoch=epoch + 1,
                history=run.history, signature=signature, signature_hash=sig_hash, frames_input_hash=frames_hash,
                frames_path=FRAMES_REL_PATH, train_time_s=run.train_time, epoch_times=run.epoch_times,
                threads=torch.get_num_threads()))
        timings["train_s"] = time.perf_counter() - t_train
        train_fps = run.frames_trained / timings["train_s"] if run.frames_trained else None

        payload = detector_payload(bundle, epochs=cfg.epochs, history=run.history, signature=signature,
                                   signature_hash=sig_hash, frames_input_hash=frames_hash, frames_path=FRAMES_REL_PATH)
        new_detector = run.frames_trained or not _detector_matches(detector_path, sig_hash, frames_hash, cfg.epochs)
        features_path, features_fps, with_tables, ev = _commit_detector(
            cfg, bundle, payload if new_detector else None, detector_path, frames, frames_hash, test_idx, prog, device,
            tuner, timings)
    timings["total_s"] = time.perf_counter() - t_start

    summary = _pretrain_summary(cfg, ev, bundle, run, n_train, train_fps, features_path, features_fps, with_tables,
                                timings, device, frames_hash)
    write_json(results_path, summary)
    frames.close()
    return PretrainResult(
        dataset_dir=dataset_dir, detector_path=detector_path, checkpoint_path=ckpt_path, features_path=features_path,
        results_path=results_path, ap={"ap50": ev["ap50"], "ap70": ev["ap70"]}, device=str(device),
        epochs_run=cfg.epochs - start_epoch, train_frames=n_train, test_frames=int(len(test_idx)),
        train_fps=train_fps, features_fps=features_fps, timings=timings, history=run.history,
        resumed_from_epoch=start_epoch if cfg.resume else None, summary=summary)


def _commit_detector(cfg: PretrainConfig, bundle, payload: dict | None, detector_path: Path, frames, frames_hash: str,
                     test_idx, prog, device, tuner: ThreadTuner, timings: dict[str, float]):
    """The trained detector (``payload``; None: the one in place is kept, a --resume with nothing left to train), its
    features cache and test AP. The new detector is staged beside the working one and replaces it only once its
    features and AP are computed: a full disk or a failure on the way leaves the working detector and its features
    as they were. Returns (features path, features frames/s, with tables, test AP)."""
    dataset_dir = detector_path.parent.parent
    staged = detector_path.with_name(STAGED_DETECTOR)
    if payload is not None:
        save_payload(staged, payload)
    try:
        bundle.path = detector_path
        bundle.sha256 = sha256_file(staged if payload is not None else detector_path)
        bundle.model.eval()
        # features cache (reused when it is there for this very detector and frames cache)
        t0 = time.perf_counter()
        features_path, features_fps, with_tables = _features_cache(cfg, bundle, frames, dataset_dir, frames_hash,
                                                                   prog, device, tuner)
        timings["features_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = _test_ap(features_path, test_idx, bundle, cfg, bundle.model, prog)
        timings["eval_s"] = time.perf_counter() - t0
    except BaseException:
        staged.unlink(missing_ok=True)
        raise
    if payload is not None:
        os.replace(staged, detector_path)  # the commit: the new detector, its features already in place
    if features_path is not None:
        remove_stale_features(dataset_dir, keep=features_path)
    return features_path, features_fps, with_tables, ev


@dataclass
class _TrainingRun:
    """What a pretraining carries from epoch to epoch (restored on --resume)."""

    start_epoch: int
    history: list[dict[str, float]]
    epoch_times: list[dict[str, Any]]
    train_time: float
    frames_trained: int = 0


def _resume_payload(cfg: PretrainConfig, ckpt_path: Path, signature: dict, sig_hash: str, frames_hash: str) -> dict:
    """The checkpoint --resume continues from, refused (one line) if it was written for another config or frames
    cache."""
    payload = load_payload(ckpt_path, fix=_fresh_hint(cfg))
    if payload.get("signature_hash") != sig_hash:
        diff = _diff_keys(json.loads(json.dumps(payload.get("signature", {}))), json.loads(json.dumps(signature)))
        raise CacheError(f"{ckpt_path}: --resume with another config (differs in: {', '.join(diff) or '?'})",
                         hint=f"rerun with the checkpoint's options or {_fresh_hint(cfg)}")
    if payload.get("frames_input_hash") != frames_hash:
        raise CacheError(f"{ckpt_path}: the frames cache changed since this checkpoint was written",
                         hint=_fresh_hint(cfg))
    return payload


def _detector_bundle(cfg: PretrainConfig, resume_payload: dict | None, samples, frames, device, ckpt_path: Path):
    """The detector to train: the checkpoint's (--resume), or a new one with the anchor from the training GT and
    initial weights from the seed."""
    if resume_payload is not None:
        bundle = bundle_from_payload(resume_payload, ckpt_path, fix=_fresh_hint(cfg), device=device)
        bundle.model.train()
        return bundle
    dcfg = dataclasses.replace(cfg.detector)
    if dcfg.anchor_size is None or dcfg.anchor_z is None:
        size, z = anchor_from_gt(samples)
        dcfg.anchor_size = dcfg.anchor_size or size
        dcfg.anchor_z = z if dcfg.anchor_z is None else dcfg.anchor_z
    z_range = tuple(json.loads(frames.attrs["z_range_m"])) if isinstance(frames.attrs.get("z_range_m"), str) \
        else tuple(np.asarray(frames.attrs.get("z_range_m", (-1.0, 4.0)), dtype=float).tolist())
    torch.manual_seed(cfg.seed)  # the initial weights
    try:
        bundle = build_detector(dcfg, frames.bev_range_m, z_range, device)
    except ValueError as exc:
        raise SchedcpError(f"detector config: {exc}") from None
    bundle.model.to(device)
    return bundle


def _optimiser(cfg: PretrainConfig, model, n_train: int, resume_payload: dict | None, ckpt_path: Path):
    """Steps per epoch, Adam and its learning-rate schedule over the whole run, and where the run stands (restored
    from the checkpoint on --resume)."""
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    if cfg.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = make_scheduler(opt, cfg, cfg.epochs * steps_per_epoch)
    run = _TrainingRun(start_epoch=0, history=[], epoch_times=[], train_time=0.0)
    if resume_payload is not None:
        run = _restore_optimiser(opt, sched, resume_payload, ckpt_path, cfg)
    return steps_per_epoch, opt, sched, run


def _restore_optimiser(opt, sched, payload: dict, ckpt_path: Path, cfg: PretrainConfig) -> _TrainingRun:
    """The optimiser and schedule states of a --resume, and where the run stood."""
    try:
        opt.load_state_dict(payload["optimizer"])
        sched.load_state_dict(payload["scheduler"])
    except Exception as exc:
        raise CacheError(f"{ckpt_path}: corrupt optimiser state ({type(exc).__name__})",
                         hint=_fresh_hint(cfg)) from None
    return _TrainingRun(start_epoch=int(payload["epoch"]), history=list(payload.get("history", [])),
                        epoch_times=list(payload.get("epoch_times", [])),
                        train_time=float(payload.get("train_time_s", 0.0)))


def _train_epoch(cfg: PretrainConfig, bundle, train_frames: list, epoch: int, steps_per_epoch: int, opt, sched,
                 tuner: ThreadTuner, device, prog, task, run: _TrainingRun, t_train: float
                 ) -> tuple[dict[str, float], int, int, float]:
    """One epoch of optimiser steps over the training frames in this epoch's order (every step's inputs from its
    own generator); returns the summed losses, the steps and frames trained, and the epoch's seconds."""
    model = bundle.model
    n_train = len(train_frames)
    model.train()
    rng = _set_seeds(cfg.seed, epoch)
    perm = rng.permutation(n_train)
    sums = {"loss": 0.0, "cls": 0.0, "loc": 0.0, "dir": 0.0}
    t_ep = time.perf_counter()
    n_ep = frames_ep = 0
    tuner.start_epoch(steps_per_epoch)
    n_steps = min(steps_per_epoch, math.ceil(n_train / cfg.batch_size))

    def prepare(k: int) -> StepBatch:
        ids = perm[k * cfg.batch_size:(k + 1) * cfg.batch_size]
        return prepare_step([train_frames[i] for i in ids], cfg, step_rng(cfg.seed, epoch, k), bundle.grid,
                            bundle.anchors, bundle.cfg, device)

    for step, batch in enumerate(iterate_steps(prepare, n_steps, cfg.prefetch and device.type == "cpu")):
        tuner.before_step()
        t_step = time.perf_counter()
        loss, parts = train_step(bundle, batch)
        if not torch.isfinite(loss):
            raise SchedcpError(f"pretrain: the loss diverged at epoch {epoch + 1} step {step + 1}",
                               hint="lower --lr and run `schedcp pretrain` again")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        tuner.after_step(time.perf_counter() - t_step, parts["sweeps"])
        sums["loss"] += float(loss.detach())
        for k in ("cls", "loc", "dir"):
            sums[k] += parts[k]
        n_ep += 1
        run.frames_trained += batch.num_frames
        frames_ep += batch.num_frames
        fps = run.frames_trained / max(time.perf_counter() - t_train, 1e-9)
        prog.update(task, advance=1, loss=f"{sums['loss'] / n_ep:.3f}", fps=f"{fps:.1f}",
                    description=f"pretrain epoch {epoch + 1}/{cfg.epochs}")
    return sums, n_ep, frames_ep, time.perf_counter() - t_ep


def _split_indices(frames, cfg: PretrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """The training frames (at most ``max_train_frames``; none is a one-line error) and the test frames."""
    train_idx = frames.split_indices("train")
    if cfg.max_train_frames is not None:
        train_idx = train_idx[:cfg.max_train_frames]
    if len(train_idx) == 0:
        raise CacheError(f"{frames.path}: the training split is empty",
                         hint="rebuild it with training scenes: `schedcp preprocess --force`")
    return train_idx, frames.split_indices("test")


def _print_epoch(console: Console, h: dict[str, float], epochs: int, fps: float, threads: int) -> None:
    console.print(f"epoch {h['epoch']}/{epochs}: loss {h['loss']:.4f} (cls {h['cls']:.4f} loc {h['loc']:.4f} dir "
                  f"{h['dir']:.4f}), {fps:.1f} frames/s, {threads} thread(s)", highlight=False, soft_wrap=True)


def _record_epoch(run: _TrainingRun, epoch: int, sums: dict[str, float], n_ep: int, ep_time: float, opt,
                  tuner: ThreadTuner) -> None:
    """An epoch's mean losses and learning rate into the history; its time and threads apart (checkpoint and results
    only), so that the detector file is a function of the config, the data and the thread count alone."""
    run.train_time += ep_time
    run.history.append({"epoch": epoch + 1, **{k: round(v / max(n_ep, 1), 5) for k, v in sums.items()},
                        "lr": float(opt.param_groups[0]["lr"])})
    run.epoch_times.append({"epoch": epoch + 1, "seconds": round(ep_time, 2), "threads": tuner.best,
                            "probe_s": tuner.probe_times()})


def _features_cache(cfg: PretrainConfig, bundle, frames, dataset_dir: Path, frames_hash: str, prog, device,
                    tuner: ThreadTuner) -> tuple[Path | None, float | None, bool]:
    """The features cache of this detector and frames cache (built unless it is already there; stale ones removed):
    (its path or None when not built, frames/s of building it or None, whether it holds the subset tables)."""
    with_tables = frames.num_collaborators <= cfg.max_table_collaborators
    if not cfg.build_features:
        return None, None, with_tables
    features_path = dataset_dir / f"features-{features_hash(bundle.sha256, frames_hash, with_tables)}.h5"
    features_fps = None
    if not features_match_detector(features_path, bundle.sha256):
        features_fps = build_features_cache(bundle, frames, features_path, cfg, with_tables, prog, device, tuner=tuner)
    return features_path, features_fps, with_tables  # (the stale ones are removed once the detector is replaced)


def _test_ap(features_path: Path | None, test_idx, bundle, cfg: PretrainConfig, model, prog) -> dict:
    """AP per reception mode on the test split, from the features cache (empty without test frames or cache)."""
    if features_path is not None and len(test_idx):
        with FeaturesCache(features_path) as fc:
            rows = fc.rows(SPLIT_CODES["test"])
            etask = prog.add_task("AP (test)", total=len(rows), loss="-", fps="-")
            return evaluate_features(fc, rows, bundle.cfg, bundle.anchors, cfg.partial_fraction, model,
                                     on_frame=lambda: prog.update(etask, advance=1))
    return {"ap50": {}, "ap70": {}, "num_frames": 0, "num_gt": 0,
            "note": "no test frames" if not len(test_idx) else "features cache not built"}


def _pretrain_summary(cfg: PretrainConfig, ev: dict, bundle, run: _TrainingRun, n_train: int, train_fps,
                      features_path: Path | None, features_fps, with_tables: bool, timings: dict[str, float], device,
                      frames_hash: str) -> dict[str, Any]:
    """results/pretrain.json: the AP per reception mode, the AP rule, the training and feature-extraction figures,
    the detector's checksum and anchor, and the provenance."""
    return {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "dataset": cfg.dataset,
        "ap50": ev["ap50"],
        "ap70": ev["ap70"],
        "test": {k: v for k, v in ev.items() if k not in ("ap50", "ap70")},
        "ap_rule": {"iou": "rotated BEV (exact convex-quad intersection)", "interpolation": "all-point", "score_threshold":
                    bundle.cfg.score_threshold, "nms_iou": bundle.cfg.nms_iou,
                    "max_detections": bundle.cfg.max_detections, "partial_fraction": cfg.partial_fraction,
                    "min_points_gt": bundle.cfg.min_points_gt},
        "train": {"epochs": cfg.epochs, "frames": int(n_train), "frames_per_s": train_fps,
                  "resumed_from_epoch": run.start_epoch if cfg.resume else None,
                  "final": run.history[-1] if run.history else None, "epoch_times": run.epoch_times,
                  "precision": bundle.cfg.precision, "prefetch": bool(cfg.prefetch)},
        "features_path": features_path.name if features_path else None,  # relative to the dataset folder
        "detector_path": "detector/detector.pt",
        "features": {"path": features_path.name if features_path else None, "frames_per_s": features_fps,
                     "subset_tables": with_tables},
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "threads_requested": cfg.num_threads or "auto",
        "detector": {"path": "detector/detector.pt", "sha256": bundle.sha256,
                     "anchor_size": list(bundle.cfg.anchor_size), "anchor_z": bundle.cfg.anchor_z},
        "provenance": {"config": _portable(cfg), "frames_input_hash": frames_hash,
                       "frames_path": "frames.h5", "package_version": __version__},
    }


def pretrained_is_current(cfg: PretrainConfig) -> bool:
    """True when ``detector.pt``, its features cache and ``results/pretrain.json`` are there for this very config
    and frames cache (what `schedcp demo` skips)."""
    d = DatasetDir(cfg.cache_root, cfg.dataset)
    dataset_dir, detector_path, results, frames_path = d.path, d.detector, d.result("pretrain"), d.frames
    if not (detector_path.is_file() and results.is_file() and frames_path.is_file()):
        return False
    try:
        with FramesCache(frames_path) as frames:
            frames_hash = str(frames.attrs.get("input_hash", ""))
        summary = json.loads(results.read_text())
    except (CacheError, OSError, json.JSONDecodeError):
        return False
    if not _detector_matches(detector_path, sha256_json(training_signature(cfg)), frames_hash, cfg.epochs):
        return False
    if not record_describes_detector(summary, detector_path):  # a pretrain stopped before its record was written
        return False
    fpath = summary.get("features_path")  # a name in the dataset folder (an older record: an absolute path)
    return isinstance(fpath, str) and bool(fpath) and features_match_detector(dataset_dir / Path(fpath).name,
                                                                       sha256_file(detector_path))
