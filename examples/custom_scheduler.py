"""A user-defined scheduler, plugged into `schedcp eval` by import path:

    PYTHONPATH=examples schedcp eval --bandwidth 200-600kHz --methods max_rate,custom_scheduler:BestSnrOfUnseen

A policy is any class with ``reset(env)`` and ``act(obs, info) -> actions``: batched over E episodes, ``obs`` is
eq. (state) of shape (E, 4N) (per collaborator: log1p sum R^2, max R^2, scaled alpha, |h|^2 dB / 10) and ``info``
holds what the ego knows at the slot's start (``rate_now_bps``, ``distance_m``, ``present``, ``sent``, ...).
"""

from __future__ import annotations

import numpy as np


class BestSnrOfUnseen:
    """Weight each link's instantaneous rate by how much unseen priority mass its collaborator still holds."""

    name = "best_snr_of_unseen"

    def reset(self, env):
        self.n = env.n

    def act(self, obs, info):
        remaining = obs[:, : self.n]  # log1p(sum R_j^t^2)
        score = info["rate_now_bps"] * remaining
        score = np.where(info["present"], score, -np.inf)
        return np.argmax(score, axis=1)
