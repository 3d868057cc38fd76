"""Dataclass configs of the perception stage: the detector, its training (``schedcp pretrain``) and the presets.

The numbers and the reasons for them are in docs/perception.md.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import field
from typing import Annotated, Any

from pydantic import AfterValidator, Field

from ..config import MAX_SEED, drop_unsigned_defaults, signed_since
from ..errors import SchedcpError
from ..settings import Bool, Fraction, Int, Name, NonNegative, Positive, Real, Str, assign, one_of, settings

Width = Annotated[Int, Field(ge=1, le=4096)]  # channels of a layer
Layers = Annotated[Int, Field(ge=0, le=64)]
PRECISIONS = ("auto", "float32", "bfloat16")


def _device(name: str) -> str:
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", name.lower()):
        raise ValueError("expected auto, cpu or cuda")
    return name


Device = Annotated[Str, AfterValidator(_device)]


@settings
class DetectorConfig:
    """PointPillars encoder + per-cell DiscoNet fusion + per-cell anchor heads (docs/perception.md)."""

    # Phi_enc: pillars and backbone
    pillar_size_m: Positive = 0.4  # 64 m / 0.4 m = 160 x 160 pseudo-image
    pfn_channels: Width = 32  # pillar feature net width (one linear layer + BN + ReLU, max over the pillar's points)
    max_points_per_pillar: Width = 16  # PointPillars caps points per pillar (random subset in training)
    block_channels: tuple[Width, Width, Width] = (32, 64, 128)  # backbone blocks at strides 2, 4, 8 of the pseudo-image
    block_layers: tuple[Layers, Layers, Layers] = (1, 2, 2)  # extra 3x3 convs per block after the strided one
    up_channels: Width = 64  # each block is brought to the fusion grid with this many channels and concatenated
    feature_channels: Width = 64  # D: the transmitted BEV feature per cell (float16 on the air and in the cache)
    out_kernel: Annotated[Int, Field(ge=1, le=15)] = 3  # kernel of the last backbone conv (concatenated blocks -> F)
    stride: Annotated[Int, Field(ge=1, le=64)] = 4  # fusion grid = pseudo-image / 4 -> 40 x 40 cells of 1.6 m
    # arithmetic of the backbone convolutions: "float32" (the default: one detector on every CPU), "bfloat16"
    # (autocast; weights, PFN, fusion, heads and losses stay float32) or "auto" (bfloat16 where the device computes
    # it natively, else float32); opt-ins, resolved when the detector is built, so a checkpoint always holds the
    # concrete value. A checkpoint without it is float32.
    precision: Annotated[Str, one_of(PRECISIONS)] = "float32"
    # Phi_fus: a fusion of fusion.FUSIONS; "disconet": DiscoNet PixelWeightedFusionSoftmax, 1x1 convs 2D -> 128 ->
    # 32 -> 8 -> 1 of fusion_hidden
    fusion: Str = signed_since(2, "disconet")
    fusion_hidden: Annotated[tuple[Width, ...], Field(max_length=16)] = (128, 32, 8)
    # heads: one shared hidden 1x1 conv, then 1x1 convs for cls / reg / dir
    head_hidden: Width = 64
    # anchors: one class (vehicle), two yaws per cell; size and z from the training GT medians when None
    anchor_yaws: Annotated[tuple[Real, ...], Field(min_length=1, max_length=16)] = (0.0, math.pi / 2)
    anchor_size: tuple[Positive, Positive, Positive] | None = None  # (w, l, h)
    anchor_z: Real | None = None
    pos_iou: Fraction = 0.6  # anchor is positive at nearest-BEV IoU >= pos_iou (and the best anchor of every GT)
    neg_iou: Fraction = 0.45  # negative below; in between ignored
    dir_offset: Real = math.pi / 4  # direction bins split at dir_offset and dir_offset + pi
    # losses: L_det = l_cls L_cls + l_loc L_loc + l_dir L_dir (paper, line above eq. loss_cls)
    focal_alpha: Fraction = 0.25
    focal_gamma: NonNegative = 2.0
    smooth_l1_beta: Positive = 1.0 / 9.0
    w_cls: NonNegative = 1.0
    w_loc: NonNegative = 2.0
    w_dir: NonNegative = 0.2
    # decoding (AP and detections); zeta = score_threshold is also the label-free reward's threshold
    score_threshold: Fraction = 0.2
    nms_iou: Fraction = 0.15  # rotated BEV IoU above which the lower-scored box is suppressed
    pre_nms_top_k: Annotated[Int, Field(ge=1, le=100_000)] = 300
    max_detections: Annotated[Int, Field(ge=1, le=100_000)] = 100
    # GT with fewer LiDAR points than this summed over all agents is unobservable: ignored in training and AP
    min_points_gt: Annotated[Int, Field(ge=0)] = 1


@settings
class ReceptionConfig:
    """Random partial reception during training: per frame and collaborator, which of its cells arrived."""

    p_none: Fraction = 0.2  # nothing from this collaborator (as when it was never scheduled)
    p_all: Fraction = 0.3  # every cell
    p_priority: Fraction = 0.5  # of the rest: its top cells by selection priority (eq. Mask) rather than random cells
    min_rate: Fraction = 0.05  # kept fraction drawn uniformly in [min_rate, 1]


@settings
class AugmentConfig:
    """Augmentation of every agent's pillars and the GT together: a random one of the 8 symmetries of the square grid
    around the ego (mirrors and quarter turns). They map pillars onto pillars, so no re-voxelisation is needed, and
    they keep the intersection's roads axis-aligned as in the world."""

    dihedral: Bool = True


@settings
class PretrainConfig:
    """``schedcp pretrain``: train the detector, evaluate AP, write the features cache."""

    dataset: Name = "synthetic-quick"
    cache_root: Str = "cache"
    preset: Str = "quick"
    epochs: Annotated[Int, Field(ge=1, le=100_000)] = 12
    batch_size: Annotated[Int, Field(ge=1, le=100_000)] = 4  # frames per step (each frame encodes every present agent)
    lr: Positive = 2e-3
    weight_decay: NonNegative = 1e-4
    schedule: Annotated[Str, one_of(("onecycle", "cosine", "constant"))] = "onecycle"
    grad_clip: NonNegative = 10.0
    seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0
    device: Device = "auto"  # auto | cpu | cuda
    # torch CPU threads, fixed so that a seed gives the same detector on a busy or an idle machine; 0 = "auto": the
    # faster of 1 and all cores, measured as it runs (faster on a shared machine, but then not reproducible)
    num_threads: Annotated[Int, Field(ge=0, le=1024)] = 2
    prefetch: Bool = True  # prepare the next step's batch (pillars, targets, masks) in a worker thread
    max_steps_per_epoch: Annotated[Int, Field(ge=1)] | None = None  # cap (tests)
    max_train_frames: Annotated[Int, Field(ge=1)] | None = None
    resume: Bool = False
    partial_fraction: Fraction = 0.3  # partial_30: each collaborator's top 30% cells by its own selection priority
    build_features: Bool = True
    # 2^N subset tables up to this N (7: the OpenCOOD datasets' most); above it only the direct mode, and no training
    max_table_collaborators: Annotated[Int, Field(ge=0, le=16)] = 7
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    reception: ReceptionConfig = field(default_factory=ReceptionConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


PRETRAIN_PRESETS = ("quick", "paper", "tiny")


def pretrain_preset(name: str, **overrides: Any) -> PretrainConfig:
    """``quick``: minutes on 2 CPU cores; ``paper``: a longer schedule for the paper-sized world; ``tiny``: tests."""
    if name == "quick":
        cfg = PretrainConfig(dataset="synthetic-quick", preset="quick")
    elif name == "paper":
        # 10.7x the quick preset's training frames: 4 epochs are 2,574 updates, 3.6x the quick preset's 720
        cfg = PretrainConfig(dataset="synthetic-paper", preset="paper", epochs=4, batch_size=4, lr=2e-3)
    elif name == "tiny":
        cfg = PretrainConfig(
            dataset="synthetic-tiny", preset="tiny", epochs=1, batch_size=2, max_steps_per_epoch=2,
            detector=DetectorConfig(pfn_channels=8, block_channels=(8, 16, 16), block_layers=(0, 1, 0),
                                    up_channels=8, feature_channels=16, fusion_hidden=(16, 8, 4), head_hidden=16),
        )
    else:
        raise SchedcpError(f"unknown preset '{name}'", hint=f"choose one of: {', '.join(PRETRAIN_PRESETS)}")
    for key, value in overrides.items():
        if value is not None:
            assign(cfg, key, value, f"--{key.replace('_', '-')}")
    return cfg


# Keys that may differ between a checkpoint and a --resume run (they do not change what is trained).
RESUME_FREE_KEYS = ("cache_root", "device", "num_threads", "prefetch", "resume", "build_features",
                    "max_table_collaborators")


def training_signature(cfg: PretrainConfig) -> dict[str, Any]:
    """The part of the config a checkpoint must match for ``--resume`` (the detector's later fields,
    ``config.signed_since``, left out while at their defaults)."""
    d = dataclasses.asdict(cfg)
    d["detector"] = detector_config_dict(cfg.detector)
    for k in RESUME_FREE_KEYS:
        d.pop(k, None)
    return d


def detector_config_dict(cfg: DetectorConfig) -> dict[str, Any]:
    """The detector config as checkpoints and signatures store it: its fields but the later ones at their defaults,
    so detectors written before those fields existed keep their bytes and stay current."""
    return drop_unsigned_defaults(dataclasses.asdict(cfg), DetectorConfig)


def detector_config_from_dict(d: dict[str, Any]) -> DetectorConfig:
    kw: dict[str, Any] = {"precision": "float32"}  # detectors written before the field existed
    for f in dataclasses.fields(DetectorConfig):
        if f.name in d:
            v = d[f.name]
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    return DetectorConfig(**kw)
