"""Throughput of ``schedcp pretrain`` measured side by side in one process (``schedcp bench pretrain``).

Training: frames/s of the optimiser step (forward, backward, Adam) on the same training frames for every variant
(torch threads x precision of the backbone x data path), the variants interleaved ``repeats`` times, medians.
Feature extraction: frames/s of what the features cache holds per frame (encoding, tau_j^0 and selection orders,
targets, the 2^N subset tables) written into an in-memory HDF5 file with the cache's layout, per variant (threads x
precision x tables form). A profile splits a training step and a frame of feature extraction into their stages.
"""

from __future__ import annotations

import contextlib
import dataclasses
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, cast

import h5py
import numpy as np
import torch

from ..data.frames import FramesCache
from .anchors import assign_targets
from .checkpoint import DetectorBundle, build_detector
from .config import PretrainConfig
from .dataset import FrameSample, TrainFrame, load_samples, to_train_frame
from .features import (
    FeaturesWriter,
    FrameRecord,
    encode_agents,
    selection_order,
    selection_priority,
    subset_tables,
    targets_to_tensors,
    zero_undecodable,
)
from .losses import detection_loss
from .model import confidence_map, native_bfloat16
from .training import (
    StepBatch,
    anchor_from_gt,
    iterate_steps,
    prepare_step,
    received_cells,
    scatter_features,
    step_rng,
    train_step,
)

DATA_PATHS = ("inline", "prefetch")  # the step's batch prepared in the training thread, or one step ahead in a worker
TABLE_FORMS = ("plain", "fast")  # subset tables: masked sum over (S, A, D, H, W), or one contraction (fuse_subsets)


@dataclass(frozen=True)
class TrainVariant:
    threads: int
    precision: str  # float32 | bfloat16
    data: str  # inline | prefetch
    load: int = 0  # CPU-bound `nice -n 19` processes running beside it (niced_load)
    compile: str = "eager"  # eager | backbone (torch.compile of the backbone, inductor; COMPILE_FORMS)

    @property
    def label(self) -> str:
        return (f"{self.precision}, {self.data}, {self.threads} thr" + (f", load {self.load}" if self.load else "")
                + (f", compiled {self.compile}" if self.compile != "eager" else ""))


COMPILE_FORMS = ("eager", "backbone")


@dataclass(frozen=True)
class FeatureVariant:
    threads: int
    precision: str
    tables: str  # plain | fast
    load: int = 0

    @property
    def label(self) -> str:
        return f"{self.precision}, {self.tables} tables, {self.threads} thr" + (f", load {self.load}" if self.load
                                                                                 else "")


MAX_LOAD = 8  # niced busy processes one benchmark starts


@contextlib.contextmanager
def niced_load(n: int) -> Iterator[None]:
    """``n`` CPU-bound processes at the lowest priority (``nice -n 19``, a busy loop each) while the block runs: what
    a browser, an editor or a test run is to a laptop. They are stopped when the block ends, however it ends."""
    if not 0 <= n <= MAX_LOAD:
        raise ValueError(f"load {n}: at most {MAX_LOAD} processes")
    procs = [subprocess.Popen([sys.executable, "-c", "import os\nos.nice(19)\nwhile True: pass"],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for _ in range(n)]
    try:
        if procs:
            time.sleep(0.5)  # running, and niced, before the timing starts
        yield
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _z_range(frames: FramesCache) -> tuple[float, float]:
    z = frames.attrs.get("z_range_m", (-1.0, 4.0))
    if isinstance(z, str):
        import json

        z = json.loads(z)
    return cast("tuple[float, float]", tuple(float(v) for v in np.asarray(z, dtype=float).tolist()))  # read from HDF5


def _detector(cfg: PretrainConfig, frames: FramesCache, samples: list[FrameSample], precision: str,
              seed: int = 0) -> DetectorBundle:
    """The detector ``schedcp pretrain`` starts from (seeded initial weights, anchors from the GT medians)."""
    size, z = anchor_from_gt(samples)
    dcfg = dataclasses.replace(cfg.detector, anchor_size=size, anchor_z=z, precision=precision)
    torch.manual_seed(seed)
    bundle = build_detector(dcfg, frames.bev_range_m, _z_range(frames))
    # Module.to takes memory_format at run time; torch's stubs do not list it
    bundle.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return bundle


def _batches(train_frames: list[TrainFrame], cfg: PretrainConfig, bundle: DetectorBundle,
             steps: int) -> Callable[[int], StepBatch]:
    n = len(train_frames)

    def prepare(k: int) -> StepBatch:
        ids = [(k * cfg.batch_size + i) % n for i in range(cfg.batch_size)]
        return prepare_step([train_frames[i] for i in ids], cfg, step_rng(cfg.seed, 0, k), bundle.grid,
                            bundle.anchors, bundle.cfg)
    return prepare


def time_training(bundle: DetectorBundle, train_frames: list[TrainFrame], cfg: PretrainConfig, variant: TrainVariant,
                  steps: int, warmup: int = 1, clock: dict[str, float] | None = None) -> float:
    """Frames/s of ``steps`` optimiser steps (after ``warmup``) of ``run_pretrain``'s loop under ``variant``;
    ``clock`` receives the warm-up's seconds (where a compiled variant compiles) and the last step's loss."""
    model = bundle.model
    if variant.compile == "backbone":
        eager = model.backbone
        model.backbone = torch.compile(eager, dynamic=True)  # type: ignore[assignment]
        try:
            return time_training(bundle, train_frames, cfg, dataclasses.replace(variant, compile="eager"), steps,
                                 warmup, clock)
        finally:
            model.backbone = eager
    torch.set_num_threads(variant.threads)
    model.train()
    clock = {} if clock is None else clock
    t_warm = time.perf_counter()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    prepare = _batches(train_frames, cfg, bundle, steps + warmup)
    t0 = None
    for k, batch in enumerate(iterate_steps(prepare, steps + warmup, variant.data == "prefetch")):
        if k == warmup:
            t0 = time.perf_counter()
            clock["warmup_s"] = t0 - t_warm
        loss, _ = train_step(bundle, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        clock["last_loss"] = float(loss.detach())
    if t0 is None:  # no step after the warmup: what float - None raised before the check
        raise TypeError(f"time_training: steps={steps}, no step after the warmup was timed")
    return steps * cfg.batch_size / (time.perf_counter() - t0)


def frame_record_timed(bundle: DetectorBundle, s: FrameSample, split: int, fast_tables: bool,
                       clock: dict[str, float] | None = None) -> FrameRecord:
    """:func:`features.frame_record` with the time of each stage added to ``clock`` (seconds)."""
    clock = {} if clock is None else clock
    model = bundle.model

    def tick(key: str, t: float) -> float:
        now = time.perf_counter()
        clock[key] = clock.get(key, 0.0) + now - t
        return now

    with torch.no_grad():
        t = time.perf_counter()
        feats = encode_agents(model, s.points, s.present)
        t = tick("encode (voxelise, PFN, backbone)", t)
        tau0_t = confidence_map(model.heads(feats)[0])
        tau0 = torch.where(torch.as_tensor(s.present)[:, None, None], tau0_t, 0.0).numpy()
        prio = selection_priority(tau0[1:], tau0[0])
        order = selection_order(prio)
        t = tick("tau0 and selection order", t)
        targets = assign_targets(bundle.anchors, s.boxes, s.ignore, bundle.cfg)
        t = tick("anchor targets", t)
        tables = zero_undecodable(subset_tables(model, feats, s.present, targets_to_tensors([targets]),
                                                fast=fast_tables), bundle.cfg.score_threshold)
        tick("subset tables", t)
    return FrameRecord(index=s.index, split=split, present=s.present, feats=feats.numpy().astype(np.float16),
                       tau0=tau0.astype(np.float32), priority=prio, order=order, targets=targets,
                       boxes=s.boxes, ignore=s.ignore, tables=tables)


def time_features(bundle: DetectorBundle, samples: list[FrameSample], variant: FeatureVariant,
                  clock: dict[str, float] | None = None) -> float:
    """Frames/s of computing and writing the features-cache records of ``samples`` (an in-memory HDF5 file with
    the cache's layout and compression)."""
    torch.set_num_threads(variant.threads)
    bundle.model.eval()
    clock = {} if clock is None else clock
    a = len(samples[0].points)
    with h5py.File(f"bench-{id(samples)}.h5", "w", driver="core", backing_store=False) as h5:
        writer = FeaturesWriter(h5, len(samples), a, bundle.cfg.feature_channels, bundle.grid.cells,
                                len(bundle.cfg.anchor_yaws), True, {})
        t0 = time.perf_counter()
        for i, s in enumerate(samples):
            rec = frame_record_timed(bundle, s, 2, variant.tables == "fast", clock)
            t = time.perf_counter()
            writer.write(i, rec)
            clock["HDF5 write"] = clock.get("HDF5 write", 0.0) + time.perf_counter() - t
        return len(samples) / (time.perf_counter() - t0)


def profile_train_step(bundle: DetectorBundle, batch: StepBatch, opt: torch.optim.Optimizer,
                       grad_clip: float) -> tuple[dict[str, float], torch.Tensor]:
    """One optimiser step cut into stages, each timed forward and backward (the graph is cut with ``detach`` at the
    stage boundaries and the gradients passed back by hand, so the arithmetic is the training step's). Returns
    seconds per stage and the loss."""
    model = bundle.model
    t_: dict[str, float] = {}

    def tick(key: str, t: float) -> float:
        now = time.perf_counter()
        t_[key] = t_.get(key, 0.0) + now - t
        return now

    def cut(x: torch.Tensor) -> torch.Tensor:
        return x.detach().requires_grad_(True)

    t = time.perf_counter()
    image = model.pfn(batch.pillars)  # point features -> pillar max -> scatter into the pseudo-image
    t = tick("PFN + scatter fwd", t)
    image_in = cut(image)
    with model._backbone_precision(image.device):
        f_img = model.backbone(image_in).float()
    t = tick("backbone fwd", t)
    f_in = cut(f_img)
    feats = scatter_features(batch, f_in)
    rec = received_cells(bundle, batch, feats)
    t = tick("reception masks", t)
    fused = model.fusion(feats, rec)
    t = tick("fusion fwd", t)
    fused_in = cut(fused)
    outs = model.heads(fused_in)
    t = tick("heads fwd", t)
    outs_in = [cut(o) for o in outs]
    loss, _ = detection_loss(outs_in[0], outs_in[1], outs_in[2], batch.targets, bundle.cfg)  # cls, reg, dir
    t = tick("losses fwd", t)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    t = tick("losses bwd", t)
    torch.autograd.backward(list(outs), [o.grad for o in outs_in])
    t = tick("heads bwd", t)
    fused.backward(fused_in.grad)
    t = tick("fusion bwd", t)
    f_img.backward(f_in.grad)
    t = tick("backbone bwd", t)
    image.backward(image_in.grad)
    t = tick("PFN + scatter bwd", t)
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    tick("optimiser (clip + Adam)", t)
    return t_, loss.detach()


def _median_dicts(ds: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(statistics.median(d[k] for d in ds)) for k in ds[0]}


def bench_pretrain(frames: FramesCache, cfg: PretrainConfig, train_variants: list[TrainVariant],
                   feature_variants: list[FeatureVariant], train_frames: int = 32, steps: int = 3,
                   feature_frames: int = 6, repeats: int = 5, profile_steps: int = 3) -> dict[str, Any]:
    """Every variant timed ``repeats`` times, interleaved, in this process; ratios are to the first variant of each
    table (the code path before the optimisations: float32, inline data, plain tables)."""
    threads_before = torch.get_num_threads()
    try:
        return _bench(frames, cfg, train_variants, feature_variants, train_frames, steps, feature_frames, repeats,
                      profile_steps)
    finally:
        torch.set_num_threads(threads_before)


def _bench(frames: FramesCache, cfg: PretrainConfig, train_variants: list[TrainVariant],
           feature_variants: list[FeatureVariant], n_train: int, steps: int, n_feat: int, repeats: int,
           profile_steps: int) -> dict[str, Any]:
    t_load = time.perf_counter()
    train_idx = frames.split_indices("train")[:n_train]
    samples = load_samples(frames, train_idx, cfg.detector.min_points_gt)
    load_s = time.perf_counter() - t_load
    test_idx = frames.split_indices("test")
    feat_idx = (test_idx if len(test_idx) else frames.split_indices("train"))[:n_feat]
    feat_samples = load_samples(frames, feat_idx, cfg.detector.min_points_gt)
    precisions = sorted({v.precision for v in train_variants} | {v.precision for v in feature_variants})
    bundles = {p: _detector(cfg, frames, samples, p) for p in precisions}
    t0 = time.perf_counter()
    tfs = [to_train_frame(s, bundles[precisions[0]].model) for s in samples]
    voxelise_s = (time.perf_counter() - t0) / max(len(samples), 1)
    init_state = {p: {k: v.clone() for k, v in b.model.state_dict().items()} for p, b in bundles.items()}

    train_runs: dict[TrainVariant, list[float]] = {v: [] for v in train_variants}
    train_clock: dict[TrainVariant, list[dict[str, float]]] = {v: [] for v in train_variants}
    feat_runs: dict[FeatureVariant, list[float]] = {v: [] for v in feature_variants}
    feat_clock: dict[FeatureVariant, list[dict[str, float]]] = {v: [] for v in feature_variants}
    for _ in range(repeats):
        for v in train_variants:
            b = bundles[v.precision]
            b.model.load_state_dict(init_state[v.precision])  # every variant from the same weights
            tclock: dict[str, float] = {}
            with niced_load(v.load):
                train_runs[v].append(time_training(b, tfs, cfg, v, steps, clock=tclock))
            train_clock[v].append(tclock)
        for fv in feature_variants:
            b = bundles[fv.precision]
            b.model.load_state_dict(init_state[fv.precision])
            clock: dict[str, float] = {}
            with niced_load(fv.load):
                feat_runs[fv].append(time_features(b, feat_samples, fv, clock))
            feat_clock[fv].append({k: s / len(feat_samples) for k, s in clock.items()})

    def table(runs: dict, key: str) -> list[dict[str, Any]]:
        # the median is the figure; the best repeat is shown beside it, as on a shared machine a repeat that
        # happened to run alone is the closest to an idle one
        out = []
        first = next(iter(runs.values()))
        for v, r in runs.items():
            med = statistics.median(r)
            out.append({"variant": v.label, **dataclasses.asdict(v), key: med, "runs": r,
                        "ratio": med / statistics.median(first), "best": max(r), "best_ratio": max(r) / max(first)})
        return out

    train_rows = table(train_runs, "frames_per_s")
    first_loss = train_clock[train_variants[0]][0].get("last_loss")
    for row, v in zip(train_rows, train_variants, strict=True):  # the warm-up (a compile's time) and the loss
        row["warmup_s"] = [c.get("warmup_s") for c in train_clock[v]]
        row["last_loss"] = [c.get("last_loss") for c in train_clock[v]]
        row["loss_difference_to_first"] = (abs(row["last_loss"][0] - first_loss) if first_loss is not None
                                           and row["last_loss"][0] is not None else None)
    res: dict[str, Any] = {
        "train": train_rows,
        "features": table(feat_runs, "frames_per_s"),
        "settings": {"train_frames": len(samples), "steps": steps, "batch_size": cfg.batch_size,
                     "feature_frames": len(feat_samples), "repeats": repeats, "profile_steps": profile_steps,
                     "native_bfloat16": native_bfloat16("cpu"), "cores": _cores()},
        "one_time_per_frame_s": {"load frames.h5": load_s / max(len(samples), 1), "voxelise (every agent)": voxelise_s},
    }
    for row, fv in zip(res["features"], feature_variants, strict=True):
        row["stages_s_per_frame"] = _median_dicts(feat_clock[fv])

    # profile: the first training variant (before) and the one ``schedcp pretrain`` runs by default (else the last)
    default = TrainVariant(cfg.num_threads or _cores(), _default_precision(cfg), "prefetch" if cfg.prefetch else "inline")
    res["profile"] = [_profile_training(v, bundles[v.precision], init_state[v.precision], tfs, cfg, profile_steps)
                      for v in dict.fromkeys([train_variants[0],
                                              default if default in train_variants else train_variants[-1]])]
    return res


def _profile_training(v: TrainVariant, b: Any, init_state: dict[str, torch.Tensor], tfs: list, cfg: PretrainConfig,
                      profile_steps: int) -> dict[str, Any]:
    """The median seconds of each stage of a training step (batch preparation, forward, loss, backward, step) of
    variant ``v``, over ``profile_steps`` steps after one warm-up, from the weights ``init_state``."""
    torch.set_num_threads(v.threads)
    b.model.load_state_dict(init_state)
    b.model.train()
    opt = torch.optim.Adam(b.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    prepare = _batches(tfs, cfg, b, profile_steps + 1)
    stages = []
    for k in range(profile_steps + 1):
        t = time.perf_counter()
        batch = prepare(k)
        prep_s = time.perf_counter() - t
        st, _ = profile_train_step(b, batch, opt, cfg.grad_clip)
        if k:  # the first one warms up
            stages.append({"data: prepare batch (pillars, targets, masks)": prep_s, **st})
    med = _median_dicts(stages)
    total = sum(med.values())
    return {"variant": v.label, "stages_s": med, "total_s": total, "share": {k: x / total for k, x in med.items()}}


def _default_precision(cfg: PretrainConfig) -> str:
    from .model import resolve_precision

    return resolve_precision(cfg.detector.precision, "cpu")


def _cores() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1
