"""A user-defined scheduler, plugged into `schedcp eval` by import path, with an option:

    schedcp eval --bandwidth 200-600kHz --methods max_rate,examples.custom_scheduler:BestSnrOfUnseen
    schedcp eval --methods "examples.custom_scheduler:BestSnrOfUnseen,soft=examples.custom_scheduler:BestSnrOfUnseen" \
        --method-option soft.weight=0.5

A policy is any class with a ``name``, ``reset(env)`` and ``act(obs, info) -> actions``, batched over E episodes;
``--method-option NAME.key=value`` becomes a keyword argument of its constructor, and the results are named by its
``name`` (or by the alias of ``NAME=module:Class``). ``obs`` is eq. (state), shape (E, 4N): per collaborator
log1p sum R^2, max R^2, scaled alpha, |h|^2 dB / 10 (docs/plugins.md has the layout); ``info`` holds what the ego
knows at the slot's start (``rate_now_bps``, ``distance_m``, ``present``, ``sent``, ...).
"""

from __future__ import annotations

import numpy as np


class BestSnrOfUnseen:
    """Weight each link's instantaneous rate by how much unseen priority mass its collaborator still holds, raised
    to ``weight`` (0: Max Rate)."""

    name = "best_snr_of_unseen"

    def __init__(self, weight: float = 1.0):
        self.weight = float(weight)

    def reset(self, env):
        self.n = env.n

    def act(self, obs, info):
        remaining = obs[:, : self.n]  # log1p(sum R_j^t^2) >= 0
        score = info["rate_now_bps"] * remaining ** self.weight
        score = np.where(info["present"], score, -np.inf)
        return np.argmax(score, axis=1)
