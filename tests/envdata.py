"""Random but structured scheduling data (no detector), for environment and policy tests."""

from __future__ import annotations

import numpy as np

from schedcp_cli.scheduling.env import SchedulingData


def random_scheduling_data(frames: int = 6, n: int = 4, hw: tuple[int, int] = (8, 8), seed: int = 0
                           ) -> SchedulingData:
    rng = np.random.default_rng(seed)
    c = hw[0] * hw[1]
    s = 1 << n
    gt = (rng.random((frames, c)) < 0.2).astype(np.float32)
    visible = rng.random((frames, n + 1, c)) < 0.5  # which agent sees each occupied cell
    high = rng.beta(5.0, 2.0, size=(frames, n + 1, c))
    low = rng.beta(0.5, 4.0, size=(frames, n + 1, c))
    tau0 = np.where(visible & (gt[:, None] > 0), high, low).astype(np.float32)
    prio = tau0[:, 1:] ** 2 * (1 - tau0[:, :1])
    order = np.argsort(-prio, axis=2, kind="stable")
    tau_e = np.empty((frames, s, c), np.float32)
    for sub in range(s):
        members = [j for j in range(n) if sub >> j & 1]
        group = tau0[:, [0] + [1 + j for j in members]]
        # occupied cells: the most confident agent wins; empty cells: averaged (softmax-like fusion)
        tau_e[:, sub] = np.where(gt > 0, group.max(1), group.mean(1))
    l_cls = (-(gt[:, None] * np.log(tau_e + 1e-3) + (1 - gt[:, None]) * np.log(1 - tau_e + 1e-3)) / c)
    l_cls = l_cls.astype(np.float32)
    l_det = (l_cls * 1.5).astype(np.float32)
    return SchedulingData(
        frame_ids=np.arange(frames) + 100,
        tau0=tau0, order=order, tau_e=tau_e, l_det=l_det, l_cls=l_cls,
        distance_m=rng.uniform(8, 45, (frames, n)), relative_speed_mps=rng.uniform(0, 7, (frames, n)),
        tx_height_m=np.where(np.arange(n) == n - 1, 5.0, 1.5)[None].repeat(frames, 0),
        present=np.ones((frames, n), bool), shadowing_db=rng.normal(0, 3, (frames, n)),
        score_threshold=0.2, grid_shape=hw,
    )
