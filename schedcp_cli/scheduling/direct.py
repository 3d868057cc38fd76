"""Direct mode of the scheduling environment: fusion + heads run on the received features at every step.

The same environment as :class:`~schedcp_cli.scheduling.env.SchedulingEnv` (same channel, selection order, state and rewards),
but tau_e^t and the per-cell losses come from the network instead of the subset tables. It is the reference the
tables are tested against and the baseline of ``schedcp bench env``. (For N > 6 collaborators no tables are written; the
training and evaluation stages need them, and only ``schedcp observations`` scores such frames directly.)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from ..perception.ldet import detection_loss_weights, weighted_detection_loss
from .env import EnvConfig, SchedulingData, SchedulingEnv

if TYPE_CHECKING:
    from ..perception.model import CollaborativeDetector


class DirectSchedulingEnv(SchedulingEnv):
    """Runs ``fuse_and_predict_direct`` on each episode's per-collaborator received-cell masks every step."""

    def __init__(self, data: SchedulingData, cfg: EnvConfig | None, model: CollaborativeDetector, features,
                 rows_by_frame: dict[int, int]):
        super().__init__(data, cfg)
        self.model = model.eval()
        self.features = features
        self.rows_by_frame = rows_by_frame
        self.w = detection_loss_weights(features.detector_config)
        self._cache: dict[int, tuple] = {}

    def _frame_inputs(self, f: int) -> tuple:
        from ..perception.features import targets_to_tensors

        if f not in self._cache:
            row = self.rows_by_frame[int(self.data.frame_ids[f])]
            feats = torch.from_numpy(self.features.features(row).astype(np.float32))
            targets = targets_to_tensors([self.features.targets(row)])
            present = self.features.present[row].astype(bool)
            self._cache[f] = (feats, targets, present)
        return self._cache[f]

    def fused_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        from ..perception.features import fuse_and_predict_direct

        h, w = self.data.grid_shape
        tau = np.zeros((self.e, self.c), np.float32)
        loss = np.zeros((self.e, self.c), np.float32)
        bits = (self.mask[:, None, :] >> np.arange(self.n)[None, :, None]) & 1  # (E, N, C)
        for i, f in enumerate(self.frames):
            feats, targets, present = self._frame_inputs(int(f))
            out = fuse_and_predict_direct(self.model, feats, bits[i].reshape(self.n, h, w).astype(bool), present,
                                          targets)
            tau[i] = out["tau_e"].reshape(-1)
            loss[i] = weighted_detection_loss(out["l_cls"], out["l_loc"], out["l_dir"], self.w).reshape(-1)
        return tau, loss

    def cell_outputs(self, ep: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Runs the network on every episode's received features, then reads the requested cells."""
        tau, loss = self.fused_outputs()
        return tau[ep, cells], loss[ep, cells]

    def final_l_cls(self) -> np.ndarray:
        from ..perception.features import fuse_and_predict_direct

        h, w = self.data.grid_shape
        out = np.zeros(self.e)
        bits = (self.mask[:, None, :] >> np.arange(self.n)[None, :, None]) & 1
        for i, f in enumerate(self.frames):
            feats, targets, present = self._frame_inputs(int(f))
            o = fuse_and_predict_direct(self.model, feats, bits[i].reshape(self.n, h, w).astype(bool), present,
                                        targets)
            out[i] = o["l_cls"].sum()
        return out
