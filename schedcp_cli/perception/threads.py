"""Torch CPU threads for pretraining: a fixed count (the default, reproducible), or ``--threads auto``: the faster of
one and all cores, measured as the run goes (not reproducible: docs/perception.md)."""

from __future__ import annotations

import os

import torch


class ThreadTuner:
    """Torch CPU threads: fixed, or (``requested == 0``) the faster of 1 and all cores, measured as it runs.

    On a shared machine two OpenMP threads competing with other processes can be several times slower than one (the
    threads wait for each other at every layer); on an idle one two are nearly twice as fast. So every epoch starts
    with ``probe`` steps per candidate, and every ``every`` steps one more step per candidate re-checks the choice;
    steps are compared by time per unit of work (encoded sweeps)."""

    def __init__(self, requested: int, device: torch.device, probe: int = 2, every: int = 20):
        cores = os.cpu_count() or 1
        if requested > 0 or device.type != "cpu" or cores == 1:
            self.candidates = [requested if requested > 0 else torch.get_num_threads()]
        else:
            self.candidates = [cores, 1]
        self.probe = probe
        self.every = every
        self.best = self.candidates[0]
        self._plan: list[int] = []
        self._times: dict[int, list[float]] = {}
        self._since = 0
        torch.set_num_threads(self.best)

    def _start_round(self, steps_each: int) -> None:
        self._times = {c: [] for c in self.candidates}
        others = [c for c in self.candidates if c != self.best]
        self._plan = [c for c in others + [self.best] for _ in range(steps_each)]
        self._since = 0

    def start_epoch(self, steps: int) -> None:
        self._plan = []
        if len(self.candidates) > 1 and steps >= 2 * self.probe * len(self.candidates):
            self._start_round(self.probe)

    def before_step(self) -> None:
        if not self._plan and len(self.candidates) > 1 and self._since >= self.every:
            self._start_round(1)
        n = self._plan[0] if self._plan else self.best
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)

    def after_step(self, seconds: float, work: float = 1.0) -> None:
        self._since += 1
        if not self._plan:
            return
        n = self._plan.pop(0)
        self._times[n].append(seconds / max(work, 1e-9))
        if not self._plan:
            self.best = min(self.candidates, key=lambda c: min(self._times[c]) if self._times[c] else float("inf"))

    def probe_times(self) -> dict[str, float]:
        """Best time per unit of work per candidate in the last probe round (seconds)."""
        return {str(c): round(min(t), 4) for c, t in self._times.items() if t}
