"""Dataclass configs of the perception stage: the detector, its training (``schedcp pretrain``) and the presets.

The numbers and the reasons for them are in docs/perception.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from ..config import MAX_SEED, check_number, drop_unsigned_defaults, signed_since
from ..errors import SchedcpError


@dataclass
class DetectorConfig:
    """PointPillars encoder + per-cell DiscoNet fusion + per-cell anchor heads (docs/perception.md)."""

    # Phi_enc: pillars and backbone
    pillar_size_m: float = 0.4  # 64 m / 0.4 m = 160 x 160 pseudo-image
    pfn_channels: int = 32  # pillar feature net width (one linear layer + BN + ReLU, max over the pillar's points)
    max_points_per_pillar: int = 16  # PointPillars caps points per pillar (random subset in training)
    block_channels: tuple[int, int, int] = (32, 64, 128)  # backbone blocks at strides 2, 4, 8 of the pseudo-image
    block_layers: tuple[int, int, int] = (1, 2, 2)  # extra 3x3 convs per block after the strided one
    up_channels: int = 64  # each block is brought to the fusion grid with this many channels and concatenated
    feature_channels: int = 64  # D: the transmitted BEV feature per cell (float16 on the air and in the cache)
    out_kernel: int = 3  # kernel of the last backbone conv (concatenated blocks -> F)
    stride: int = 4  # fusion grid = pseudo-image / 4 -> 40 x 40 cells of 1.6 m
    # arithmetic of the backbone convolutions: "float32" (the default: one detector on every CPU), "bfloat16"
    # (autocast; weights, PFN, fusion, heads and losses stay float32) or "auto" (bfloat16 where the device computes
    # it natively, else float32); opt-ins, resolved when the detector is built, so a checkpoint always holds the
    # concrete value. A checkpoint without it is float32.
    precision: str = "float32"
    # Phi_fus: a fusion of fusion.FUSIONS; "disconet": DiscoNet PixelWeightedFusionSoftmax, 1x1 convs 2D -> 128 ->
    # 32 -> 8 -> 1 of fusion_hidden
    fusion: str = signed_since(2, "disconet")
    fusion_hidden: tuple[int, ...] = (128, 32, 8)
    # heads: one shared hidden 1x1 conv, then 1x1 convs for cls / reg / dir
    head_hidden: int = 64
    # anchors: one class (vehicle), two yaws per cell; size and z from the training GT medians when None
    anchor_yaws: tuple[float, ...] = (0.0, math.pi / 2)
    anchor_size: tuple[float, float, float] | None = None  # (w, l, h)
    anchor_z: float | None = None
    pos_iou: float = 0.6  # anchor is positive at nearest-BEV IoU >= pos_iou (and the best anchor of every GT)
    neg_iou: float = 0.45  # negative below; in between ignored
    dir_offset: float = math.pi / 4  # direction bins split at dir_offset and dir_offset + pi
    # losses: L_det = l_cls L_cls + l_loc L_loc + l_dir L_dir (paper, line above eq. loss_cls)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    w_cls: float = 1.0
    w_loc: float = 2.0
    w_dir: float = 0.2
    # decoding (AP and detections); zeta = score_threshold is also the label-free reward's threshold
    score_threshold: float = 0.2
    nms_iou: float = 0.15  # rotated BEV IoU above which the lower-scored box is suppressed
    pre_nms_top_k: int = 300
    max_detections: int = 100
    # GT with fewer LiDAR points than this summed over all agents is unobservable: ignored in training and AP
    min_points_gt: int = 1


@dataclass
class ReceptionConfig:
    """Random partial reception during training: per frame and collaborator, which of its cells arrived."""

    p_none: float = 0.2  # nothing from this collaborator (as when it was never scheduled)
    p_all: float = 0.3  # every cell
    p_priority: float = 0.5  # of the rest: its top cells by selection priority (eq. Mask) rather than random cells
    min_rate: float = 0.05  # kept fraction drawn uniformly in [min_rate, 1]


@dataclass
class AugmentConfig:
    """Augmentation of every agent's pillars and the GT together: a random one of the 8 symmetries of the square grid
    around the ego (mirrors and quarter turns). They map pillars onto pillars, so no re-voxelisation is needed, and
    they keep the intersection's roads axis-aligned as in the world."""

    dihedral: bool = True


@dataclass
class PretrainConfig:
    """``schedcp pretrain``: train the detector, evaluate AP, write the features cache."""

    dataset: str = "synthetic-quick"
    cache_root: str = "cache"
    preset: str = "quick"
    epochs: int = 12
    batch_size: int = 4  # frames per step (each frame encodes every present agent)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    schedule: str = "onecycle"  # "onecycle" | "cosine" | "constant"
    grad_clip: float = 10.0
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    # torch CPU threads, fixed so that a seed gives the same detector on a busy or an idle machine; 0 = "auto": the
    # faster of 1 and all cores, measured as it runs (faster on a shared machine, but then not reproducible)
    num_threads: int = 2
    prefetch: bool = True  # prepare the next step's batch (pillars, targets, masks) in a worker thread
    max_steps_per_epoch: int | None = None  # cap (tests)
    max_train_frames: int | None = None
    resume: bool = False
    partial_fraction: float = 0.3  # partial_30: each collaborator's top 30% cells by its own selection priority
    build_features: bool = True
    max_table_collaborators: int = 6  # 2^N subset tables up to this N; above it only the direct mode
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
        if value is None:
            continue
        if not hasattr(cfg, key):
            raise SchedcpError(f"unknown pretrain option '{key}'")
        setattr(cfg, key, value)
    return cfg


def validate_pretrain_config(cfg: PretrainConfig) -> None:
    """The training options in range (a NaN or negative learning rate, an empty batch: one-line errors)."""
    check_number(cfg.epochs, "--epochs", minimum=1, integer=True)
    check_number(cfg.batch_size, "--batch-size", minimum=1, integer=True)
    check_number(cfg.lr, "--lr", minimum=0.0, exclusive=True)
    check_number(cfg.weight_decay, "weight_decay", minimum=0.0)
    check_number(cfg.grad_clip, "grad_clip", minimum=0.0)
    check_number(cfg.seed, "--seed", minimum=0, maximum=MAX_SEED, integer=True)
    check_number(cfg.partial_fraction, "partial_fraction", minimum=0.0, maximum=1.0)
    if cfg.max_steps_per_epoch is not None:
        check_number(cfg.max_steps_per_epoch, "--max-steps", minimum=1, integer=True)
    if cfg.schedule not in ("onecycle", "cosine", "constant"):
        raise SchedcpError(f"schedule '{cfg.schedule}': expected onecycle, cosine or constant")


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


PRECISIONS = ("auto", "float32", "bfloat16")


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
