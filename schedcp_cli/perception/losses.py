"""Detection losses, as per-cell maps so that the subset tables can store them and sum them back to L_det.

L_det = w_cls L_cls + w_loc L_loc + w_dir L_dir (paper, the line above eq. loss_cls). Per frame, every term is a sum
over anchors divided by the frame's number of positive anchors (at least 1), as in SECOND / PointPillars; a batch
loss is the mean over frames. The per-cell maps sum the terms over the cell's anchors with the same normaliser, so
summing a map over the cells gives the frame's term exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .config import DetectorConfig
from .ldet import detection_loss_weights, weighted_detection_loss


@dataclass
class TargetTensors:
    """Batched anchor targets: labels (B, H, W, A) int (1/0/-1), reg (B, H, W, A, 7), dir (B, H, W, A) long,
    num_pos (B,) float."""

    labels: torch.Tensor
    reg: torch.Tensor
    dir: torch.Tensor
    num_pos: torch.Tensor

    def to(self, device: torch.device | str) -> TargetTensors:
        return TargetTensors(self.labels.to(device), self.reg.to(device), self.dir.to(device), self.num_pos.to(device))


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Eq. loss_cls per anchor: -alpha_t (1 - p_t)^gamma log p_t, p_t = tau if the anchor is positive else 1 - tau."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    return alpha_t * (1 - p_t).pow(gamma) * ce


def smooth_l1(diff: torch.Tensor, beta: float) -> torch.Tensor:
    a = diff.abs()
    return torch.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def loss_maps(cls: torch.Tensor, reg: torch.Tensor, dr: torch.Tensor, targets: TargetTensors,
              cfg: DetectorConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-cell L_cls, L_loc, L_dir maps, each (B, H, W), normalised by the frame's positive-anchor count.

    cls (B, H, W, A) logits, reg (B, H, W, A, 7), dr (B, H, W, A, 2) logits. Classification: sigmoid focal loss over
    all non-ignored anchors. Localisation: smooth L1 over the 7 residuals of positive anchors, the yaw residual as
    sin(pred - target) (SECOND's sin-difference). Direction: cross-entropy of the 2 direction bins at positives."""
    labels = targets.labels
    norm = targets.num_pos.clamp_min(1.0).to(cls.dtype)[:, None, None]
    pos = (labels == 1).to(cls.dtype)
    care = (labels >= 0).to(cls.dtype)
    l_cls = (sigmoid_focal_loss(cls, pos, cfg.focal_alpha, cfg.focal_gamma) * care).sum(-1) / norm
    t = targets.reg
    sin_pred = torch.sin(reg[..., 6]) * torch.cos(t[..., 6])
    sin_tgt = torch.cos(reg[..., 6]) * torch.sin(t[..., 6])
    diff = torch.cat([reg[..., :6] - t[..., :6], (sin_pred - sin_tgt)[..., None]], dim=-1)
    l_loc = (smooth_l1(diff, cfg.smooth_l1_beta).sum(-1) * pos).sum(-1) / norm
    ce = F.cross_entropy(dr.reshape(-1, 2), targets.dir.reshape(-1), reduction="none").reshape(pos.shape)
    l_dir = (ce * pos).sum(-1) / norm
    return l_cls, l_loc, l_dir


def detection_loss(cls: torch.Tensor, reg: torch.Tensor, dr: torch.Tensor, targets: TargetTensors,
                   cfg: DetectorConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """L_det averaged over the batch's frames, and its three terms for logging."""
    l_cls, l_loc, l_dir = loss_maps(cls, reg, dr, targets, cfg)
    c = l_cls.sum((1, 2)).mean()
    lo = l_loc.sum((1, 2)).mean()
    di = l_dir.sum((1, 2)).mean()
    total = weighted_detection_loss(c, lo, di, detection_loss_weights(cfg))
    return total, {"cls": float(c.detach()), "loc": float(lo.detach()), "dir": float(di.detach())}
