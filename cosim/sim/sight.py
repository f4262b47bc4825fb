"""Sight from the geometry (``perception.model = "geometric"``): what the ego's driver can see.

A vehicle is perceived when it is within ``perception.range_m`` (centre distance, the
sensor's reach, as with the "range" model) and the sight line from the driver's eye to at
least one of its five points (four footprint corners and its centre: "any visible part") is
clear. A sight line is blocked by

* the roadside: a continuous obstruction (forest edge, embankment, building line) on both
  sides of the road at ``roadside_offset_m`` beyond the road edge (d = +-(lane width +
  offset) in the road frame). Eye and targets are on the road, between these two lines, so a
  sight line is blocked exactly when it crosses one of them: on a straight road never, on a
  bend across its inside;
* any other vehicle's footprint (not the ego's, not the target's own): a truck ahead hides
  the oncoming car behind it.

The sight distance (``Snapshot.sight_distance_m``) is how far ahead of the ego's centre,
along the road, the opposite lane's centre line is visible: the last station, sampled every
``SIGHT_STEP_M`` and refined to ``SIGHT_TOL_M``, before the first one whose
sight line is blocked (by the roadside or by a same-direction vehicle), at most ``range_m``.
Oncoming vehicles do not limit it: an unseen car behind a seen oncoming one meets the ego
after it (it cannot pass it while the ego is in its lane), so the seen one's own conflict
check covers it.

Eye point (an assumption for a passenger car, no single source): the driver sits left of the
centre line in right-hand traffic, ``EYE_LEFT_M`` = 0.35 m (half the ~0.7 m spacing of the
two front seats), ``EYE_BEHIND_FRONT_M`` = 1.8 m behind the front bumper (bonnet ~1.1 m plus
the windscreen's slope; about 2/5 of a 4.5 m car). Heights are not modelled (2-D): a
vehicle hides what is behind it whatever their heights, as a truck does for a car driver.

Shapely 2 array functions test all sight lines of a step at once against an STR tree of the
footprints and one of pieces of the roadside lines (the cost per step: docs/performance.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import shapely
from shapely import STRtree

from cosim.sim.scenario import PerceptionSection
from cosim.sim.world import WorldState, perceive
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road

EYE_BEHIND_FRONT_M = 1.8  # [m] driver's eye behind the ego's front bumper (see module doc)
EYE_LEFT_M = 0.35  # [m] driver's eye left of the ego's centre line (left-hand drive)
SIGHT_STEP_M = 5.0  # [m] station spacing of the sight-distance samples
SIGHT_TOL_M = 0.25  # [m] resolution of the refinement before the first blocked sample
ROADSIDE_STEP_M = 2.0  # [m] vertex spacing of the roadside lines on a curved road
ROADSIDE_PIECE = 10  # segments per piece of the roadside lines' tree
_POINTS = 5  # sight targets per vehicle: four corners and the centre


@dataclass(frozen=True)
class SightResult:
    visible: tuple[PerceivedVehicle, ...]  # within range and in sight
    sight_distance_m: float  # [m] along the road from the ego's centre, <= range_m


def eye_point(x_m: float, y_m: float, psi_rad: float, ego_length_m: float) -> tuple[float, float]:
    """World (x, y) of the driver's eye of an ego with its centre at (x_m, y_m)."""
    ahead = 0.5 * ego_length_m - EYE_BEHIND_FRONT_M
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return x_m + c * ahead - s * EYE_LEFT_M, y_m + s * ahead + c * EYE_LEFT_M


def footprints(vehicles: tuple[PerceivedVehicle, ...]) -> np.ndarray:
    """One shapely polygon per vehicle (its rectangle)."""
    if not vehicles:
        return np.empty(0, dtype=object)
    a = np.array([(v.x_m, v.y_m, v.psi_rad, 0.5 * v.length_m, 0.5 * v.width_m)
                  for v in vehicles])
    return shapely.polygons(_corners(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]))


def _corners(x: np.ndarray, y: np.ndarray, psi: np.ndarray, hl: np.ndarray, hw: np.ndarray
             ) -> np.ndarray:
    """(n, 4, 2) footprint corners, counter-clockwise from the front right."""
    c, s = np.cos(psi), np.sin(psi)
    sl = np.array([1.0, 1.0, -1.0, -1.0])
    sw = np.array([-1.0, 1.0, 1.0, -1.0])
    lx = hl[:, None] * sl[None, :]
    ly = hw[:, None] * sw[None, :]
    out = np.empty((len(x), 4, 2))
    out[:, :, 0] = x[:, None] + c[:, None] * lx - s[:, None] * ly
    out[:, :, 1] = y[:, None] + s[:, None] * lx + c[:, None] * ly
    return out


def roadside_lines(road: Road, offset_m: float) -> STRtree:
    """The obstruction lines ``offset_m`` beyond both road edges, as a tree of pieces of
    ``ROADSIDE_PIECE`` segments: a sight line is tested only against the pieces near it
    (one prepared line along a 1.5 km road cost 0.17 ms per test of a step's lines)."""
    if road.path is None:
        s = np.array([0.0, road.length_m])
        width = np.full(2, road.lane_width_m)
    else:
        n = max(int(math.ceil(road.length_m / ROADSIDE_STEP_M)), 1) + 1
        s = np.linspace(0.0, road.length_m, n)
        width = np.asarray(road.path.lane_width_at(s), dtype=float)
    pieces = []
    for side in (1.0, -1.0):
        x, y = road.to_world(s, side * (width + offset_m))
        xy = np.column_stack([x, y])
        for i in range(0, len(xy) - 1, ROADSIDE_PIECE):
            pieces.append(shapely.linestrings(xy[i:i + ROADSIDE_PIECE + 1]))
    return STRtree(pieces)


class SightModel:
    """The geometric perception of one run: the roadside is built once, the vehicles every
    step."""

    def __init__(self, road: Road, roadside_offset_m: float | None, range_m: float,
                 ego_length_m: float) -> None:
        self.road = road
        self.range_m = range_m
        self.ego_length_m = ego_length_m
        # None: no roadside obstruction (open land on both sides)
        self.roadside = None if roadside_offset_m is None else roadside_lines(
            road, roadside_offset_m)

    def _blocked(self, origin: tuple[float, float], targets: np.ndarray, tree: STRtree | None,
                 ignore: np.ndarray, own: np.ndarray | None = None) -> np.ndarray:
        """For sight lines from ``origin`` to each target (m, 2): blocked by the roadside or by
        a footprint of the tree that ``ignore`` does not mark and that is not the line's
        ``own[i]`` (the target vehicle's)."""
        m = len(targets)
        coords = np.empty((m, 2, 2))
        coords[:, 0, :] = origin
        coords[:, 1, :] = targets
        lines = shapely.linestrings(coords)
        blocked = np.zeros(m, dtype=bool)
        if self.roadside is not None:
            blocked[self.roadside.query(lines, predicate="intersects")[0]] = True
        if tree is not None:
            line_i, poly_i = tree.query(lines, predicate="intersects")
            hit = ~ignore[poly_i]
            if own is not None:
                hit &= poly_i != own[line_i]
            blocked[line_i[hit]] = True
        return blocked

    def perceive(self, vehicles: tuple[PerceivedVehicle, ...], ego_x_m: float, ego_y_m: float,
                 ego_psi_rad: float, ego_s_m: float) -> SightResult:
        """The vehicles in sight and the sight distance along the opposite lane this step."""
        eye = eye_point(ego_x_m, ego_y_m, ego_psi_rad, self.ego_length_m)
        polys = footprints(vehicles)
        tree = STRtree(polys) if len(polys) else None
        visible: tuple[PerceivedVehicle, ...] = ()
        if vehicles:
            a = np.array([(v.x_m, v.y_m, v.psi_rad, 0.5 * v.length_m, 0.5 * v.width_m)
                          for v in vehicles])
            in_range = np.hypot(a[:, 0] - ego_x_m, a[:, 1] - ego_y_m) <= self.range_m
            idx = np.flatnonzero(in_range)
            if len(idx):
                pts = np.empty((len(idx), _POINTS, 2))
                pts[:, :4, :] = _corners(a[idx, 0], a[idx, 1], a[idx, 2], a[idx, 3], a[idx, 4])
                pts[:, 4, 0] = a[idx, 0]
                pts[:, 4, 1] = a[idx, 1]
                blocked = self._blocked(eye, pts.reshape(-1, 2), tree,
                                        np.zeros(len(vehicles), dtype=bool),
                                        np.repeat(idx, _POINTS))
                seen = ~blocked.reshape(-1, _POINTS).all(axis=1)
                visible = tuple(vehicles[int(i)] for i in idx[seen])
        # oncoming footprints do not end the sight (module doc): excluded from the hits
        oncoming = np.array([v.direction is Direction.ONCOMING for v in vehicles], dtype=bool)
        return SightResult(visible, self._sight_distance(eye, ego_s_m, tree, oncoming))

    def _sight_distance(self, eye: tuple[float, float], ego_s_m: float, tree: STRtree | None,
                        ignore: np.ndarray) -> float:
        """[m] along the road from ``ego_s_m`` to the last visible point of the opposite
        lane's centre line before the first blocked one (``range_m`` if none is), the
        footprints ``ignore`` marks not counting."""
        if (tree is None or ignore.all()) and self.roadside is None:
            return self.range_m
        ahead = np.append(np.arange(SIGHT_STEP_M, self.range_m, SIGHT_STEP_M), self.range_m)
        blocked = self._blocked(eye, self._lane_points(ego_s_m + ahead), tree, ignore)
        if not blocked.any():
            return self.range_m
        k = int(np.argmax(blocked))
        lo = 0.0 if k == 0 else float(ahead[k - 1])  # visible (or the ego's own station)
        # refine between the last visible and the first blocked sample, in one call
        fine = np.arange(lo + SIGHT_TOL_M, float(ahead[k]), SIGHT_TOL_M)
        if len(fine):
            hit = self._blocked(eye, self._lane_points(ego_s_m + fine), tree, ignore)
            if hit.any():
                j = int(np.argmax(hit))
                return lo if j == 0 else float(fine[j - 1])
            return float(fine[-1])
        return lo

    def _lane_points(self, s_m: np.ndarray) -> np.ndarray:
        """(n, 2) world points on the opposite lane's centre line at stations ``s_m``."""
        half: np.ndarray | float = 0.5 * self.road.lane_width_m
        if self.road.path is not None:
            half = 0.5 * np.asarray(self.road.path.lane_width_at(s_m), dtype=float)
        x, y = self.road.to_world(s_m, half)
        return np.column_stack([np.broadcast_to(x, s_m.shape), np.broadcast_to(y, s_m.shape)])


Perceive = Callable[[WorldState, EgoState, float], tuple[tuple[PerceivedVehicle, ...], float]]


def perception_for(perception: PerceptionSection, road: Road, ego_length_m: float) -> Perceive:
    """The run's perception: (world, ego, ego's station) -> (vehicles seen, sight distance
    [m]). "range": ``cosim.sim.world.perceive`` and the sight distance ``range_m``."""
    range_m = perception.range_m
    if perception.model == "range":
        def by_range(ws: WorldState, ego: EgoState, s_m: float
                     ) -> tuple[tuple[PerceivedVehicle, ...], float]:
            return perceive(ws, (ego.x_m, ego.y_m), range_m), range_m
        return by_range
    model = SightModel(road, perception.roadside_offset_m, range_m, ego_length_m)

    def by_sight(ws: WorldState, ego: EgoState, s_m: float
                 ) -> tuple[tuple[PerceivedVehicle, ...], float]:
        seen = model.perceive(ws.vehicles, ego.x_m, ego.y_m, ego.psi_rad, s_m)
        return seen.visible, seen.sight_distance_m
    return by_sight
