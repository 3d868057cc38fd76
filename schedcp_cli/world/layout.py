"""The static layout of the synthetic intersection: roads, lanes, parking strips, sidewalks and corner buildings.

A CARLA Town03/04/05-like four-way urban intersection centred on the global origin. Two straight roads cross: the
"NS" road along y and the "EW" road along x. Each carries one or two lanes of ``lane_width`` each way (right-hand
traffic), then, on some roads, a parking strip along each curb, then a sidewalk (lanes and parking are drawn per
road and scene, as the towns mix wide avenues and narrow streets); the four corner blocks beyond the
sidewalks are filled with axis-aligned buildings (several per block, with gaps), which are what occludes the crossing
road from a vehicle waiting on an approach.

Lane coordinates: a lane is a straight line ``p(s) = s * u + c`` with unit direction ``u`` and perpendicular offset
``c``; ``s`` is the signed distance along ``u`` from the centre line of the crossing road, negative on the way in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .records import WorldMap


@dataclass(frozen=True)
class RoadGeometry:
    """Cross-section of the two roads (metres); the NS road (along y) and the EW road (along x) may differ in lanes."""

    lanes_ns: int = 2  # lanes per direction on the NS road
    lanes_ew: int = 2  # lanes per direction on the EW road
    parking_ns: bool = True  # whether the NS road has a parking strip along each curb
    parking_ew: bool = True
    lane_width: float = 3.5
    parking_width: float = 2.5  # parked vehicles stand in a strip between the outer lane and the curb
    sidewalk_width: float = 3.0
    extent: float = 90.0  # roads and blocks run out to +-extent from the centre
    stop_margin: float = 1.0  # vehicles wait with their front this far before the crossing road's curb

    def lanes_per_direction(self, road: str) -> int:
        return self.lanes_ns if road == "NS" else self.lanes_ew

    def carriageway_half_width(self, road: str) -> float:
        """Centre line to the outer edge of the outer traffic lane of ``road``."""
        return self.lane_width * self.lanes_per_direction(road)

    def has_parking(self, road: str) -> bool:
        return self.parking_ns if road == "NS" else self.parking_ew

    def half_width(self, road: str) -> float:
        """Centre line to the curb of ``road`` (traffic lanes plus parking strip, if any)."""
        return self.carriageway_half_width(road) + (self.parking_width if self.has_parking(road) else 0.0)

    @property
    def half_widths(self) -> tuple[float, float]:
        """(NS road half width, measured in x; EW road half width, measured in y)."""
        return self.half_width("NS"), self.half_width("EW")

    @property
    def block_start(self) -> tuple[float, float]:
        """Where the corner blocks begin: |x| beyond the NS road's sidewalk, |y| beyond the EW road's."""
        return self.half_width("NS") + self.sidewalk_width, self.half_width("EW") + self.sidewalk_width

    def crossing_half_width(self, road: str) -> float:
        """Half the length of the conflict area along ``road``: the half width of the other road."""
        return self.half_width("EW" if road == "NS" else "NS")

    def stop_s(self, road: str) -> float:
        """Lane coordinate of the stop line on ``road`` (a waiting vehicle's front bumper stays at s <= stop_s)."""
        return -(self.crossing_half_width(road) + self.stop_margin)


@dataclass(frozen=True)
class Lane:
    """One straight traffic lane or parking strip; ``road`` is "NS" or "EW", ``approach`` where it comes from."""

    index: int
    road: str
    approach: str  # "south" | "north" | "west" | "east": the arm a vehicle in this lane comes in on
    u: tuple[float, float]
    c: tuple[float, float]
    parking: bool = False

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.u[1], self.u[0]))

    def point(self, s: float) -> np.ndarray:
        return np.array([s * self.u[0] + self.c[0], s * self.u[1] + self.c[1]])


PLAZA_PROB = 0.15

APPROACHES = ("south", "west", "north", "east")
_DIRS = {  # approach -> (road, direction u, unit vector of the lane offset for right-hand traffic)
    "south": ("NS", (0.0, 1.0), (1.0, 0.0)),  # northbound, lanes east of the centre line
    "north": ("NS", (0.0, -1.0), (-1.0, 0.0)),  # southbound, lanes west of it
    "west": ("EW", (1.0, 0.0), (0.0, -1.0)),  # eastbound, lanes south of it
    "east": ("EW", (-1.0, 0.0), (0.0, 1.0)),  # westbound, lanes north of it
}


def make_lanes(road: RoadGeometry) -> tuple[list[Lane], list[Lane]]:
    """The traffic lanes (lane 0 of each direction is the inner one) and the parking strips, one per curb of a road
    that has them."""
    lanes: list[Lane] = []
    parking: list[Lane] = []
    for approach in APPROACHES:
        rd, u, n = _DIRS[approach]
        for k in range(road.lanes_per_direction(rd)):
            off = (k + 0.5) * road.lane_width
            lanes.append(Lane(len(lanes), rd, approach, u, (n[0] * off, n[1] * off)))
        if not road.has_parking(rd):
            continue
        off = road.carriageway_half_width(rd) + road.parking_width / 2
        parking.append(Lane(len(parking), rd, approach, u, (n[0] * off, n[1] * off), parking=True))
    return lanes, parking


def make_buildings(rng: np.random.Generator, road: RoadGeometry) -> list[tuple[float, float, float, float, float]]:
    """Buildings for the four corner blocks, ``(xmin, ymin, xmax, ymax, height)``, drawn from ``rng``.

    Each block gets two frontage rows, one along each road, of buildings 8-26 m wide and 10-22 m deep with 0-8 m gaps,
    set back 0-2 m from the sidewalk and 6-28 m tall (city-centre blocks as in CARLA Town03/05). With probability
    ``PLAZA_PROB`` the corner lot itself is an open plaza, so some corners give a view across.
    """
    out: list[tuple[float, float, float, float, float]] = []
    bu, bv = road.block_start
    ext = road.extent
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            depth_a = rng.uniform(10.0, 22.0)  # row along the EW road (u = |x|), occupying v = |y| in [bv, bv+depth]
            depth_b = rng.uniform(10.0, 22.0)  # row along the NS road (v = |y|), occupying u in [bu, bu+depth]
            plaza = rng.random() < PLAZA_PROB
            rects = []  # in block coordinates (u0, v0, u1, v1, h), u = sx * x >= bu, v = sy * y >= bv
            cursor = bu + (rng.uniform(12.0, 20.0) if plaza else rng.uniform(0.0, 1.0))
            first = True
            while cursor < ext - 4.0:
                width = min(rng.uniform(8.0, 26.0), ext - cursor)
                setback = 0.0 if first else rng.uniform(0.0, 2.0)
                depth = depth_a * rng.uniform(0.7, 1.0)
                rects.append((cursor, bv + setback, cursor + width, bv + setback + depth, rng.uniform(6.0, 28.0)))
                first = False
                cursor += width + (0.0 if rng.random() < 0.4 else rng.uniform(2.0, 8.0))
            # the NS row starts beyond the EW row's depth (the corner building belongs to the EW row)
            cursor = bv + depth_a + rng.uniform(0.0, 6.0)
            while cursor < ext - 4.0:
                width = min(rng.uniform(8.0, 26.0), ext - cursor)
                setback = rng.uniform(0.0, 2.0)
                depth = depth_b * rng.uniform(0.7, 1.0)
                rects.append((bu + setback, cursor, bu + setback + depth, cursor + width, rng.uniform(6.0, 28.0)))
                cursor += width + (0.0 if rng.random() < 0.4 else rng.uniform(2.0, 8.0))
            for u0, v0, u1, v1, h in rects:
                xa, xb = sorted((sx * u0, sx * u1))
                ya, yb = sorted((sy * v0, sy * v1))
                out.append((float(xa), float(ya), float(xb), float(yb), float(h)))
    return out


def _xy(p: np.ndarray) -> tuple[float, float]:
    return float(p[0]), float(p[1])


def world_map(name: str, road: RoadGeometry,
              buildings: Sequence[tuple[float, float, float, float, float]]) -> WorldMap:
    """The :class:`WorldMap` record: buildings and lane centre polylines (traffic lanes and parking strips)."""
    lanes, parking = make_lanes(road)
    polylines = [[_xy(ln.point(-road.extent)), _xy(ln.point(road.extent))] for ln in lanes + parking]
    hx, hy = road.half_widths
    return WorldMap(name=name, buildings=[(float(x0), float(y0), float(x1), float(y1), float(h))
                                          for x0, y0, x1, y1, h in buildings], lanes=polylines,
                    road_half_width=float(max(road.half_widths)),
                    road_half_widths=(float(hx), float(hy)))
