"""Vectorised LiDAR ray casting against the ground plane, axis-aligned buildings and oriented vehicle boxes.

A spinning LiDAR (V2X-Sim: 32 channels, 70 m range) fires ``beams`` rays per azimuth step, at elevations spaced linearly
from ``fov_down_deg`` to ``fov_up_deg``, over a full turn. Each ray returns the nearest surface it meets (ground z = 0,
a building face, a vehicle face); anything farther along the ray is hidden, so occlusion is physical (docs/world.md).
Returns beyond ``max_range_m`` are dropped, the range gets Gaussian noise and returns are lost at random with
probability ``dropout``.

How it is fast. All boxes are vertical prisms (yaw-only), so a ray with elevation e and azimuth a meets a box where its
horizontal projection meets the box footprint, scaled by 1 / cos(e), and inside the box's z slab. The horizontal part
depends on the azimuth only: one 2-D slab test per (box, azimuth) pair, (M, A) numbers. Only the (box, azimuth) pairs
whose horizontal ray crosses the footprint within range go on to the per-beam test, (pairs, B) numbers; the nearest
box per ray comes from a grouped minimum (``np.minimum.reduceat``) over the pairs of each azimuth. Boxes beyond range
are culled first. A full 32 x 900 scan against ~70 boxes costs a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import LidarConfig

# Surface reflectivities (fraction of the emitted power returned at normal incidence), for the intensity channel.
REFLECTIVITY_ROAD = 0.10  # asphalt
REFLECTIVITY_PAVEMENT = 0.25  # concrete sidewalk / plaza
REFLECTIVITY_BUILDING = 0.35  # facades
REFLECTIVITY_VEHICLE = 0.60  # car paint, glass and metal averaged
ATTENUATION_PER_M = 0.004  # atmospheric attenuation of the return, as in CARLA's LiDAR intensity model

HIT_GROUND = -1  # hit code of a ground return; boxes are 0..M-1, buildings M..M+Nb-1


@dataclass(frozen=True)
class BeamPattern:
    """Elevations (B,) and sensor-frame azimuths (A,) of a scan, radians; ring b is elevation ``elevation[b]``."""

    elevation: np.ndarray
    azimuth: np.ndarray


def beam_pattern(cfg: LidarConfig) -> BeamPattern:
    """The scan pattern: ring 0 is the lowest beam (``fov_down_deg``), ring B-1 the highest (``fov_up_deg``)."""
    if cfg.beams == 1:
        elev = np.array([np.deg2rad(cfg.fov_down_deg)])
    else:
        elev = np.deg2rad(np.linspace(cfg.fov_down_deg, cfg.fov_up_deg, cfg.beams))
    n_az = int(round(360.0 / cfg.azimuth_step_deg))
    azim = np.deg2rad(np.arange(n_az) * (360.0 / n_az))
    return BeamPattern(elevation=elev, azimuth=azim)


def buildings_to_boxes(buildings) -> np.ndarray:
    """Axis-aligned buildings (N, 5) ``xmin, ymin, xmax, ymax, height`` as oriented boxes (N, 7) with yaw 0.

    An axis-aligned box is an oriented box with yaw 0 and length along x, so one slab test serves both.
    """
    b = np.asarray(buildings, dtype=np.float64).reshape(-1, 5)
    return np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2, b[:, 4] / 2,
                     b[:, 3] - b[:, 1], b[:, 2] - b[:, 0], b[:, 4], np.zeros(len(b))], axis=1)


def ground_distance(height: float, sin_e: np.ndarray) -> np.ndarray:
    """Per beam, the distance along the ray to the ground plane z = 0 from ``height`` (inf for beams at or above
    the horizon)."""
    with np.errstate(divide="ignore"):
        return np.where(sin_e < 0, height / -np.where(sin_e < 0, sin_e, -1.0), np.inf)


def boxes_in_range(allb: np.ndarray, origin: np.ndarray, exclude, n_boxes: int, rmax: float) -> np.ndarray:
    """Indices of the boxes and buildings a ray can hit: not excluded (the agent's own vehicle), footprint within
    ``rmax`` of the sensor."""
    keep = np.ones(len(allb), dtype=bool)
    ex = np.asarray(list(exclude), dtype=np.int64)
    if ex.size:
        keep[ex[(ex >= 0) & (ex < n_boxes)]] = False
    if len(allb):
        centre_dist = np.hypot(allb[:, 0] - origin[0], allb[:, 1] - origin[1])
        keep &= centre_dist - 0.5 * np.hypot(allb[:, 3], allb[:, 4]) < rmax
    return np.nonzero(keep)[0]


def nearest_object_hits(allb: np.ndarray, cand: np.ndarray, origin: np.ndarray, az_g: np.ndarray, elev: np.ndarray,
                        rmax: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (azimuth, beam): the distance to the nearest box or building the ray enters (inf: none), the cosine of its
    incidence on the entered face, and which box (index into ``allb``; -2: none). A 2-D slab test per (box, azimuth)
    in the box frame, then the vertical slab per beam; ``cand``: the boxes within range."""
    n_az, n_beam = len(az_g), len(elev)
    cos_e, sin_e = np.cos(elev), np.sin(elev)
    t_obj = np.full((n_az, n_beam), np.inf)
    cos_obj = np.zeros((n_az, n_beam))
    hit_obj = np.full((n_az, n_beam), -2, dtype=np.int64)
    if cand.size:
        cb = allb[cand]
        yaw = cb[:, 6]
        cy_, sy_ = np.cos(yaw), np.sin(yaw)
        ox, oy = origin[0] - cb[:, 0], origin[1] - cb[:, 1]
        lx = (cy_ * ox + sy_ * oy)[:, None]  # sensor in the box frame (K, 1)
        ly = (-sy_ * ox + cy_ * oy)[:, None]
        rel = az_g[None, :] - yaw[:, None]  # ray azimuth in the box frame (K, A)
        dx, dy = np.cos(rel), np.sin(rel)
        tiny = 1e-12
        dx = np.where(np.abs(dx) < tiny, tiny, dx)
        dy = np.where(np.abs(dy) < tiny, tiny, dy)
        hl, hw = (cb[:, 4] / 2)[:, None], (cb[:, 3] / 2)[:, None]
        tx1, tx2 = (-hl - lx) / dx, (hl - lx) / dx
        ty1, ty2 = (-hw - ly) / dy, (hw - ly) / dy
        x_near, x_far = np.minimum(tx1, tx2), np.maximum(tx1, tx2)
        y_near, y_far = np.minimum(ty1, ty2), np.maximum(ty1, ty2)
        rho_in = np.maximum(np.maximum(x_near, y_near), 0.0)
        rho_out = np.minimum(x_far, y_far)
        cos_h = np.where(x_near > y_near, np.abs(dx), np.abs(dy))  # cosine between the ray and the entered face normal
        valid = (rho_out > rho_in) & (rho_in < rmax)

        # pairs grouped by azimuth (nonzero of the transpose is sorted by azimuth, then box)
        a_idx, k_idx = np.nonzero(valid.T)
        if a_idx.size:
            r_in, r_out = rho_in[k_idx, a_idx], rho_out[k_idx, a_idx]
            # vertical slab per (box, beam): the ray is inside [z0, z1] for t in [tz_near, tz_far]
            z0 = (cb[:, 2] - cb[:, 5] / 2)[:, None] - origin[2]
            z1 = (cb[:, 2] + cb[:, 5] / 2)[:, None] - origin[2]
            se = np.where(np.abs(sin_e) < tiny, tiny, sin_e)[None, :]
            tz1, tz2 = z0 / se, z1 / se
            tz_near, tz_far = np.minimum(tz1, tz2), np.maximum(tz1, tz2)  # (K, B)
            inv_ce = (1.0 / cos_e)[None, :]
            t_h_in = r_in[:, None] * inv_ce  # (P, B)
            t_in = np.maximum(t_h_in, tz_near[k_idx])
            t_out = np.minimum(r_out[:, None] * inv_ce, tz_far[k_idx])
            t = np.where((t_in < t_out) & (t_out > 0.0), t_in, np.inf)
            # nearest box per (azimuth, beam)
            starts = np.concatenate([[0], np.nonzero(np.diff(a_idx))[0] + 1])
            az_u = a_idx[starts]
            best = np.minimum.reduceat(t, starts, axis=0)  # (U, B)
            t_obj[az_u] = best
            winner = np.isfinite(t) & (t == best[np.searchsorted(az_u, a_idx)])
            pw, bw = np.nonzero(winner)
            top_face = tz_near[k_idx[pw], bw] >= t_h_in[pw, bw]
            cos_obj[a_idx[pw], bw] = np.where(top_face, np.abs(sin_e[bw]), cos_h[k_idx[pw], a_idx[pw]] * cos_e[bw])
            hit_obj[a_idx[pw], bw] = cand[k_idx[pw]]
    return t_obj, cos_obj, hit_obj


def return_intensity(hit: np.ndarray, r_true: np.ndarray, ce: np.ndarray, az_k: np.ndarray, cos_inc: np.ndarray,
                     refl: np.ndarray, origin: np.ndarray, sensor_yaw: float, road_half_width) -> np.ndarray:
    """Each return's intensity in [0, 1]: the surface's reflectivity (asphalt on the crossing roads, pavement off
    them, the box's own) x (0.2 + 0.8 cos incidence) x atmospheric attenuation over the true range."""
    surf = np.empty(len(hit))
    is_gnd = hit == HIT_GROUND
    if road_half_width is None:
        surf[is_gnd] = REFLECTIVITY_ROAD
    else:
        gx = origin[0] + r_true[is_gnd] * ce[is_gnd] * np.cos(az_k[is_gnd] + sensor_yaw)
        gy = origin[1] + r_true[is_gnd] * ce[is_gnd] * np.sin(az_k[is_gnd] + sensor_yaw)
        hx, hy = np.broadcast_to(np.asarray(road_half_width, dtype=np.float64), (2,))
        on_road = (np.abs(gx) <= hx) | (np.abs(gy) <= hy)
        surf[is_gnd] = np.where(on_road, REFLECTIVITY_ROAD, REFLECTIVITY_PAVEMENT)
    surf[~is_gnd] = refl[hit[~is_gnd]]
    return np.clip(surf * (0.2 + 0.8 * cos_inc) * np.exp(-ATTENUATION_PER_M * r_true), 0.0, 1.0)


def measured_ranges(t_hit: np.ndarray, rmax: float, cfg: LidarConfig, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sensor's side of a scan: of the rays' true distances ``t_hit`` (inf: no hit), those within range, with
    Gaussian range noise and random dropout drawn from ``rng`` (noise first, then dropout, one draw per ray in
    range), kept where the measured range is in (0, rmax]. Returns (ray indices, measured ranges, true ranges)."""
    ok = np.isfinite(t_hit) & (t_hit <= rmax)
    idx = np.nonzero(ok)[0]
    rng_noise = rng.normal(0.0, cfg.range_noise_m, size=idx.size) if cfg.range_noise_m > 0 else np.zeros(idx.size)
    keep_mask = rng.random(idx.size) >= cfg.dropout if cfg.dropout > 0 else np.ones(idx.size, dtype=bool)
    r_true = t_hit[idx]
    r = r_true + rng_noise
    keep_mask &= (r > 0.0) & (r <= rmax)
    return idx[keep_mask], r[keep_mask], r_true[keep_mask]


def cast_lidar(sensor_origin, sensor_yaw: float, boxes, buildings, cfg: LidarConfig, rng: np.random.Generator,
               exclude=(), *, road_half_width=None, box_reflectivity=None,
               return_hits: bool = False):
    """Cast one full LiDAR scan and return its points in the sensor frame.

    Parameters
    ----------
    sensor_origin: (3,) sensor position in the global frame (z = mounting height above the ground plane z = 0).
    sensor_yaw: heading of the sensor (= its agent's body yaw) in the global frame, radians; no pitch or roll.
    boxes: (M, 7) oriented boxes ``cx, cy, cz, w, l, h, yaw`` in the global frame (length ``l`` along the heading).
    buildings: (Nb, 5) axis-aligned buildings ``xmin, ymin, xmax, ymax, height`` standing on the ground.
    cfg: the scan pattern, range, noise and dropout.
    rng: source of the range noise and dropout (the geometry itself is deterministic).
    exclude: indices into ``boxes`` the rays pass through (the agent's own vehicle).
    road_half_width: for the intensity of ground returns: ``(hx, hy)`` (or one number for both) makes the ground with
        |x| <= hx or |y| <= hy asphalt (the two crossing roads), the rest pavement; None: all asphalt.
    box_reflectivity: optional (M,) reflectivity per box (default ``REFLECTIVITY_VEHICLE``).
    return_hits: also return, per point, what it hit: -1 ground, m for ``boxes[m]``, M + j for ``buildings[j]``.

    Returns
    -------
    (P, 5) float32 ``x, y, z, intensity, ring`` in the sensor frame (intensity in [0, 1], ring = beam index), and the
    (P,) int hit codes when ``return_hits``.
    """
    origin = np.asarray(sensor_origin, dtype=np.float64).reshape(3)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n_boxes = len(boxes)
    bld = buildings_to_boxes(buildings)
    allb = np.concatenate([boxes, bld], axis=0)
    refl = np.concatenate([
        np.full(n_boxes, REFLECTIVITY_VEHICLE) if box_reflectivity is None
        else np.asarray(box_reflectivity, dtype=np.float64).reshape(n_boxes),
        np.full(len(bld), REFLECTIVITY_BUILDING)])

    pattern = beam_pattern(cfg)
    elev, az_s = pattern.elevation, pattern.azimuth
    n_beam, n_az = len(elev), len(az_s)
    sin_e = np.sin(elev)
    az_g = az_s + sensor_yaw  # global azimuths
    rmax = float(cfg.max_range_m)

    # ---- candidate boxes: not excluded, footprint within range of the sensor --------------------------------------
    cand = boxes_in_range(allb, origin, exclude, n_boxes, rmax)

    # ---- per (box, azimuth): horizontal entry / exit distance (2-D slab test in the box frame) --------------------
    t_obj, cos_obj, hit_obj = nearest_object_hits(allb, cand, origin, az_g, elev, rmax)

    # ---- ground plane z = 0 ---------------------------------------------------------------------------------------
    t_gnd = ground_distance(origin[2], sin_e)
    ground_wins = t_gnd[None, :] <= t_obj
    t_hit = np.where(ground_wins, t_gnd[None, :], t_obj)  # (A, B)
    hit = np.where(ground_wins, HIT_GROUND, hit_obj)

    # ---- ordering: beam-major (ring 0 first), azimuth increasing ----------------------------------------------------
    cos_inc = np.where(ground_wins, np.abs(sin_e)[None, :], cos_obj).T.ravel()
    t_hit, hit = t_hit.T.ravel(), hit.T.ravel()
    ring = np.repeat(np.arange(n_beam), n_az)
    az_flat = np.tile(az_s, n_beam)
    idx, r, r_true = measured_ranges(t_hit, rmax, cfg, rng)
    hit, ring_k, az_k = hit[idx], ring[idx], az_flat[idx]
    e_k = elev[ring_k]

    ce, se_k = np.cos(e_k), np.sin(e_k)
    x = r * ce * np.cos(az_k)
    y = r * ce * np.sin(az_k)
    z = r * se_k

    intensity = return_intensity(hit, r_true, ce, az_k, cos_inc[idx], refl, origin, sensor_yaw, road_half_width)

    pts = np.stack([x, y, z, intensity, ring_k.astype(np.float64)], axis=1).astype(np.float32)
    if return_hits:
        return pts, hit
    return pts
