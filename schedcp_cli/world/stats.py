"""Occlusion statistics of generated scenes: how much the ego misses on its own and how much collaborators recover.

For every keyframe, all agents' points are brought into the ego body frame (chi_{j->e} of the paper, Section II-A);
the ground-truth vehicle boxes whose centres lie within the ego's BEV range (|x|, |y| <= 32 m, V2X-Sim convention) are
kept, the ego's own box excluded. A box is *visible* to an agent if it holds at least ``min_points`` of that agent's
points (point-in-oriented-box test, box inflated a little); it is *hidden* from the ego otherwise, and *recovered* if
at least one collaborator sees it. This is pure geometry on the records: it is the reason collaboration helps (the
paper's Fig. 1 and Section IV-D) and should be large enough for scheduling to matter.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable

import numpy as np

from .geometry import agent_points_global, boxes_to_array, global_to_body, points_in_boxes_count
from .records import SceneRecord


def frame_visibility(scene: SceneRecord, frame_index: int, ego: str = "id_1", bev_range_m: float = 32.0,
                     inflate_m: float = 0.1) -> tuple[list[str], dict[str, np.ndarray]]:
    """Per-agent point counts in the in-range GT vehicle boxes of one keyframe.

    Returns the instance tokens of the kept boxes (ego's own excluded, vehicles only, centre within the ego's BEV
    square) and, per agent present in the frame, the (M,) number of its points inside each box.
    """
    kf = scene.keyframes[frame_index]
    specs = {a.name: a for a in scene.agents}
    ego_frame = kf.agents[ego]
    ego_token = specs[ego].instance_token
    boxes = [b for b in kf.boxes if b.category.startswith("vehicle.") and b.instance_token != ego_token]
    arr = boxes_to_array(boxes)
    if len(arr):
        centre_e = global_to_body(arr[:, :3], ego_frame.translation, ego_frame.yaw)
        in_range = (np.abs(centre_e[:, 0]) <= bev_range_m) & (np.abs(centre_e[:, 1]) <= bev_range_m)
        arr = arr[in_range]
        boxes = [b for b, keep in zip(boxes, in_range, strict=True) if keep]
        # boxes in the ego frame: centres transformed, yaw relative to the ego
        arr_e = arr.copy()
        arr_e[:, :3] = centre_e[in_range]
        arr_e[:, 6] = arr[:, 6] - ego_frame.yaw
    else:
        arr_e = arr
    counts: dict[str, np.ndarray] = {}
    reach = bev_range_m + 10.0
    for name, frame in kf.agents.items():
        if len(arr_e) == 0:
            counts[name] = np.zeros(0, dtype=np.int64)
            continue
        pts = global_to_body(agent_points_global(frame, specs[name]), ego_frame.translation, ego_frame.yaw)
        pts = pts[(np.abs(pts[:, 0]) <= reach) & (np.abs(pts[:, 1]) <= reach)]
        counts[name] = points_in_boxes_count(pts, arr_e, inflate_m=inflate_m)
    return [b.instance_token for b in boxes], counts


def occlusion_stats(scene_records: Iterable[SceneRecord], ego: str = "id_1", bev_range_m: float = 32.0,
                    min_points: int = 5, inflate_m: float = 0.1) -> dict:
    """Aggregate occlusion figures over all keyframes of ``scene_records`` (an iterable: scenes are consumed once).

    Returns a dict with
    - ``frames``, ``boxes`` (in-range GT vehicles over all frames), ``boxes_per_frame``;
    - ``ego_occluded_fraction``: boxes holding fewer than ``min_points`` ego points / boxes;
    - ``collaborator_recovered_fraction``: of those hidden boxes, the share some collaborator sees;
    - ``hidden_from_all_fraction``: boxes no agent sees (out of all boxes);
    - ``visible_fraction_by_agent``: per agent, the share of boxes it sees;
    - ``exclusive_recoveries_by_agent``: per collaborator, hidden boxes only it recovers (different information);
    - ``points_per_scan``: mean number of points per agent scan.
    """
    frames = n_boxes = n_hidden = n_recovered = n_none = 0
    seen: defaultdict[str, int] = defaultdict(int)
    exclusive: defaultdict[str, int] = defaultdict(int)
    pts_total = scans = 0
    for scene in scene_records:
        for fi, kf in enumerate(scene.keyframes):
            if ego not in kf.agents:
                continue
            frames += 1
            for fr in kf.agents.values():
                pts_total += len(fr.points)
                scans += 1
            _, counts = frame_visibility(scene, fi, ego, bev_range_m, inflate_m)
            m = len(counts[ego])
            if m == 0:
                continue
            n_boxes += m
            vis = {name: c >= min_points for name, c in counts.items()}
            for name, v in vis.items():
                seen[name] += int(v.sum())
            hidden = ~vis[ego]
            collab = [name for name in vis if name != ego]
            if collab:
                stack = np.stack([vis[n] for n in collab])  # (C, M)
                any_c = stack.any(axis=0)
                only_one = stack.sum(axis=0) == 1
                for ci, name in enumerate(collab):
                    exclusive[name] += int((hidden & only_one & stack[ci]).sum())
            else:
                any_c = np.zeros(m, dtype=bool)
            n_hidden += int(hidden.sum())
            n_recovered += int((hidden & any_c).sum())
            n_none += int((hidden & ~any_c).sum())
    return {
        "frames": frames,
        "boxes": n_boxes,
        "boxes_per_frame": n_boxes / frames if frames else 0.0,
        "ego_occluded_fraction": n_hidden / n_boxes if n_boxes else 0.0,
        "collaborator_recovered_fraction": n_recovered / n_hidden if n_hidden else 0.0,
        "hidden_from_all_fraction": n_none / n_boxes if n_boxes else 0.0,
        "visible_fraction_by_agent": {k: seen[k] / n_boxes if n_boxes else 0.0 for k in sorted(seen)},
        "exclusive_recoveries_by_agent": dict(sorted(exclusive.items())),
        "points_per_scan": pts_total / scans if scans else 0.0,
    }

