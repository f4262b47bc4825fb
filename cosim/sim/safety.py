"""Safety metrics of a run, from the vehicles' footprints (pure shapely/numpy, no SUMO).

SUMO's own collision list and SSM device misjudge the ego on the opposite lane (oncoming
cars take it for a same-direction leader), so everything here is computed from rotated
rectangles; SUMO's list is only counted as a second opinion.

Definitions:

- footprint: the rectangle length x width around the centre pose, rotated by psi.
- collision: footprints intersecting (touching counts). Counted per vehicle pair and contact:
  a contact is a maximal run of consecutive steps in which the pair overlaps, so a crash that
  persists for many steps counts once, and the same pair touching again later counts again.
  Only pairs involving the ego are checked.
- distance: shortest footprint-to-footprint distance, ego to any vehicle (0 in contact).
- TTC to oncoming vehicles: gap / (v_ego + v_oncoming) for each oncoming vehicle still
  ahead of the ego (its centre at a larger road station s) whose footprint overlaps the
  ego's laterally, i.e. whose d-interval in the road frame comes within
  ``ttc_lateral_margin_m`` of the ego footprint's d-interval. gap = the longitudinal bumper
  gap along s between the two footprints (0 when they overlap). No such vehicle: no TTC.
- at fault: a collision is the ego's fault when, at its first step of contact, any part of
  the ego's footprint is across the centre line (it was where it had no right of way), or
  the other vehicle drives the ego's way and its centre is ahead of the ego's (the ego ran
  into it). Being hit from behind in its own lane, or by a vehicle that crossed into the
  ego's lane, is not.
- opposite lane: any part of the ego footprint at road-frame d > 0 (across the centre line).
  Intrusion = how far the footprint reaches across (max corner d, m); its integral over time
  is in m*s.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from cosim.sim.world import EGO_ID, SumoCollision
from overtake.geometry import set_pool_coordinates
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road


@dataclass(frozen=True)
class Contact:
    """One collision: a maximal run of overlapping steps between the ego and a vehicle."""

    vehicle_id: str
    t_start_s: float
    t_end_s: float  # last step still in contact
    at_fault: bool = False  # see the module docstring


@dataclass(frozen=True)
class StepSafety:
    """Per-step figures (for the trajectory); None where undefined."""

    gap_nearest_m: float | None  # footprint distance to the nearest vehicle
    gap_lead_m: float | None  # ... to the nearest same-direction vehicle ahead
    gap_oncoming_m: float | None  # ... to the nearest oncoming vehicle not yet passed
    ttc_oncoming_s: float | None
    intrusion_m: float  # [m] how far the ego footprint is across the centre line (>= 0)
    in_contact: tuple[str, ...]  # vehicles overlapping the ego now


@dataclass(frozen=True)
class SafetySummary:
    collisions: int  # footprint contacts involving the ego
    contacts: tuple[Contact, ...]
    collisions_at_fault: int  # of those, the ones that were the ego's fault
    sumo_collisions_ego: int  # SUMO's distinct collisions involving the ego
    sumo_collisions_total: int  # SUMO's distinct collisions, all vehicles
    min_distance_m: float | None  # None: never any other vehicle
    min_ttc_oncoming_s: float | None  # None: no oncoming vehicle ever ahead in the ego's path
    time_in_opposite_lane_s: float
    max_intrusion_m: float
    intrusion_integral_m_s: float
    max_abs_accel_mps2: float
    max_abs_steer_rad: float
    # [m] farthest any corner of the ego's footprint was beyond the road's edges (the
    # lane width either side of the centre line at its station); 0: on the road throughout
    max_off_road_m: float = 0.0


_BOUND_SLACK_M = 1e-6  # [m] widens every bound far beyond the rounding of the corners
_LEAD, _ONCOMING = 1, 2  # figure codes of a vehicle ahead (0: behind, only in gap_nearest)
_SCALAR_DISTANCES = 3  # up to this many exact distances, one shapely call each is cheaper
_UNIT_SQUARE = ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0))
_F8 = 8  # [bytes] per float64
_MAX_BUFFERS = 64  # _Footprints kept per monitor (one per rectangle and polygon count)


def _rect_row(x: float, y: float, c: float, s: float, hl: float, hw: float) -> list[float]:
    """A rectangle's 14 floats for ``_Footprints``: its local corners and rotation matrix as
    ``overtake.geometry.rectangle`` builds them from the half sizes and cos/sin of the
    heading, and its centre."""
    return [hl, -hw, hl, hw, -hl, hw, -hl, -hw, c, -s, s, c, x, y]


class _Footprints:
    """Reused buffers for n rectangles: their corners, bit for bit
    ``overtake.geometry.rectangle``'s, and the shapely polygons of the first m.

    The matmul sees rectangle's per-matrix shapes and memory layout (corners C-ordered, the
    rotation a transposed view), so numpy hands every matrix to the same BLAS kernel, whose
    rounding (it may fuse multiply-adds) a plain-float formula would not reproduce. Adding
    the centre is one IEEE addition per coordinate, the same on Python floats as in numpy.
    The buffers are filled and read through memoryviews: here each numpy call costs far
    more than the arithmetic.
    """

    def __init__(self, n: int, m: int) -> None:
        self.n, self.m = n, m
        self._inputs = np.zeros((n, 14))  # _rect_row per rectangle
        # views onto _inputs (never copies): local corners (4, 2), rotation transposed (2, 2)
        self._local = np.ndarray((n, 4, 2), np.float64, self._inputs, 0,
                                 (14 * _F8, 2 * _F8, _F8))
        self._rot_t = np.ndarray((n, 2, 2), np.float64, self._inputs, 8 * _F8,
                                 (14 * _F8, _F8, 2 * _F8))
        self._offsets = np.zeros((n, 4, 2))  # the matmul's result: corners about the centre
        # closed rings (the first corner again); a memoryview needs one even if m is 0
        self._rings = np.zeros((5 * max(m, 1), 2))
        # ndarray.data is memoryview(array); numpy's stubs give ndarray no buffer protocol
        # before Python 3.12, so mypy rejects memoryview(ndarray) for 3.10
        self._inputs_mv = self._inputs.data.cast("B").cast("d")
        self._offsets_mv = self._offsets.data.cast("B").cast("d")
        self._rings_mv = self._rings.data.cast("B").cast("d")
        # polygons with the footprints' five-point rings, for set_coordinates to replace
        self._pool = shapely.polygons(np.broadcast_to(_UNIT_SQUARE, (max(m, 1), 4, 2)))
        self.polygons = self._pool  # of the last compute: the first m footprints

    def compute(self, rows: list[float]) -> list[list[float]]:
        """Corners of the rectangles in ``rows`` (x0, y0, ..., x3, y3 each), and the
        footprints of the first m into ``polygons``."""
        self._inputs_mv[:] = array("d", rows)
        np.matmul(self._local, self._rot_t, out=self._offsets)
        offsets = self._offsets_mv.tolist()
        corners = []
        rings: list[float] = []
        closed = False  # a ring whose last corner is its first (a zero-length rectangle)
        for r in range(self.n):
            x, y = rows[14 * r + 12], rows[14 * r + 13]
            ax, ay, bx, by, cx, cy, dx, dy = offsets[8 * r:8 * r + 8]
            rect = [ax + x, ay + y, bx + x, by + y, cx + x, cy + y, dx + x, dy + y]
            corners.append(rect)
            if r < self.m:
                rings += rect
                rings += rect[:2]
                closed = closed or (rect[0] == rect[6] and rect[1] == rect[7])
        if closed:
            # shapely.polygons keeps such a ring at four points, which the pool's five-point
            # rings cannot take: build these polygons as it does
            self.polygons = shapely.polygons(np.array(corners[:self.m]).reshape(self.m, 4, 2))
        elif self.m:
            self._rings_mv[:] = array("d", rings)
            # new polygon objects in the pool, with the rings shapely.polygons would build
            set_pool_coordinates(self._pool, self._rings)
            self.polygons = self._pool
        return corners


class SafetyMonitor:
    """Call ``update`` once per step with the state after that step."""

    def __init__(
        self,
        road: Road,
        ego_length_m: float,
        ego_width_m: float,
        step_s: float,
        ttc_lateral_margin_m: float = 0.5,
    ) -> None:
        self.road = road
        self.ego_length_m = ego_length_m
        self.ego_width_m = ego_width_m
        self.step_s = step_s
        self.ttc_lateral_margin_m = ttc_lateral_margin_m
        self._cos_h, self._sin_h = math.cos(road.heading_rad), math.sin(road.heading_rad)
        self._ego_hl_m, self._ego_hw_m = 0.5 * ego_length_m, 0.5 * ego_width_m
        self._ego_outer_m = 0.5 * math.hypot(ego_length_m, ego_width_m)
        self._ego_inner_m = 0.5 * min(ego_length_m, ego_width_m)
        self._footprints: dict[tuple[int, int], _Footprints] = {}  # by rectangles, polygons
        self._open: dict[str, tuple[float, bool]] = {}  # vehicle id -> (start, at fault)
        self._last_t_s = 0.0
        self._contacts: list[Contact] = []
        self._sumo_open: set[tuple[str, ...]] = set()  # sorted (collider, victim) pairs
        self._sumo_ego = 0
        self._sumo_total = 0
        self._min_distance: float | None = None
        self._min_ttc: float | None = None
        self._opposite_s = 0.0
        self._max_intrusion = 0.0
        self._intrusion_integral = 0.0
        self._max_accel = 0.0
        self._max_steer = 0.0
        self._max_off_road = 0.0

    def update(
        self,
        time_s: float,
        ego: EgoState,
        vehicles: Iterable[PerceivedVehicle],
        accel_mps2: float = 0.0,
        steer_rad: float = 0.0,
        sumo_collisions: Iterable[SumoCollision] = (),
        count_time: bool = True,
    ) -> StepSafety:
        """Accumulate one step. ``count_time=False`` for the initial state (no step elapsed)."""
        if not isinstance(vehicles, (list, tuple)):
            vehicles = list(vehicles)
        # Exact footprint distances (shapely) only for the vehicles that can be the nearest of
        # a figure or touch the ego, and corners only for those and the ones that may set the
        # TTC: plain-float bounds decide which (see _scan). The exact values are unchanged.
        ce, se = math.cos(ego.psi_rad), math.sin(ego.psi_rad)
        rows = _rect_row(ego.x_m, ego.y_m, ce, se, self._ego_hl_m, self._ego_hw_m)
        exact, ttc_rows, figures = self._scan(ego, ce, se, vehicles, rows)
        # polygons for the ego and the exact ones (none without those: nothing to measure)
        key = (len(rows) // 14, 1 + len(exact) if exact else 0)
        footprints = self._footprints.get(key)
        if footprints is None:
            if len(self._footprints) >= _MAX_BUFFERS:  # dense traffic: many counts
                self._footprints.clear()
            footprints = self._footprints[key] = _Footprints(*key)
        corners = footprints.compute(rows)
        ego_s, ego_d = self._to_road(corners[0], ego.x_m, ego.y_m)
        ego_d_max, ego_d_min = max(ego_d), min(ego_d)
        path = self.road.path
        if path is None or path.uniform_width:  # (the same value as the per-corner form)
            off_road = max(ego_d_max - self.road.left_edge_d, self.road.right_edge_d - ego_d_min)
        else:  # each corner against the road's width at its own station, not the centre's
            widths = path.lane_width_m
            off_road = max(abs(d) - float(widths[path.segment_index(s)])
                           for s, d in zip(ego_s, ego_d))
        if off_road > self._max_off_road:
            self._max_off_road = off_road

        intrusion = max(0.0, ego_d_max)
        if count_time:
            if intrusion > 0.0:
                self._opposite_s += self.step_s
            self._intrusion_integral += intrusion * self.step_s
        self._max_intrusion = max(self._max_intrusion, intrusion)
        self._max_accel = max(self._max_accel, abs(accel_mps2))
        self._max_steer = max(self._max_steer, abs(steer_rad))

        gap_nearest = gap_lead = gap_onc = ttc = None
        touching: dict[str, bool] = {}  # vehicle id -> the ego's fault if it starts now
        if exact:
            polygons = footprints.polygons  # the ego, then the exact vehicles in turn
            ego_fp = polygons[0]
            # the same GEOS distance either way, as Python floats
            dists = ([ego_fp.distance(polygons[row]) for row in range(1, 1 + len(exact))]
                     if len(exact) <= _SCALAR_DISTANCES
                     else shapely.distance(ego_fp, polygons[1:]).tolist())
            for i, dist in zip(exact, dists):
                figure = figures[i]
                gap_nearest = dist if gap_nearest is None else min(gap_nearest, dist)
                if dist <= 0.0:
                    touching[vehicles[i].vehicle_id] = intrusion > 0.0 or figure == _LEAD
                if figure == _LEAD:
                    gap_lead = dist if gap_lead is None else min(gap_lead, dist)
                elif figure == _ONCOMING:
                    gap_onc = dist if gap_onc is None else min(gap_onc, dist)
            if gap_nearest is not None:
                self._min_distance = (gap_nearest if self._min_distance is None
                                      else min(self._min_distance, gap_nearest))

        if ttc_rows:
            ego_s_max = max(ego_s)
            for row, i in ttc_rows:
                v_s, v_d = self._to_road(corners[row], vehicles[i].x_m, vehicles[i].y_m)
                lateral_gap = max(min(v_d) - ego_d_max, ego_d_min - max(v_d))
                if lateral_gap <= self.ttc_lateral_margin_m:
                    long_gap = max(0.0, min(v_s) - ego_s_max)
                    t = long_gap / (ego.v_mps + vehicles[i].v_mps)
                    ttc = t if ttc is None else min(ttc, t)
            if ttc is not None:
                self._min_ttc = ttc if self._min_ttc is None else min(self._min_ttc, ttc)

        if touching or self._open:  # else no contact opens or closes
            now_touching = set(touching)
            for vehicle_id in now_touching - self._open.keys():
                self._open[vehicle_id] = (time_s, touching[vehicle_id])
            for vehicle_id in list(self._open.keys() - now_touching):
                t0, fault = self._open.pop(vehicle_id)
                self._contacts.append(Contact(vehicle_id, t0, self._last_t_s, fault))
        self._last_t_s = time_s

        if sumo_collisions or self._sumo_open:  # else nothing to count or forget
            pairs = {tuple(sorted((c.collider, c.victim))) for c in sumo_collisions}
            for pair in pairs - self._sumo_open:
                self._sumo_total += 1
                if EGO_ID in pair:
                    self._sumo_ego += 1
            self._sumo_open = pairs

        return StepSafety(
            gap_nearest_m=gap_nearest,
            gap_lead_m=gap_lead,
            gap_oncoming_m=gap_onc,
            ttc_oncoming_s=ttc,
            intrusion_m=intrusion,
            in_contact=tuple(sorted(touching)),
        )

    def _to_road(self, corners: list[float], centre_x_m: float, centre_y_m: float
                 ) -> tuple[list[float], list[float]]:
        """Road frame (s, d) of four corners (x0, y0, ..., x3, y3) of a footprint centred
        at (centre_x_m, centre_y_m)."""
        path = self.road.path
        if path is not None:  # found from the centre's station (projected in _scan already)
            return path.to_road_points_near(
                corners, self.road.to_road_point(centre_x_m, centre_y_m)[0])
        to_road = self.road.to_road_point
        a, b = to_road(corners[0], corners[1]), to_road(corners[2], corners[3])
        c, d = to_road(corners[4], corners[5]), to_road(corners[6], corners[7])
        return [a[0], b[0], c[0], d[0]], [a[1], b[1], c[1], d[1]]

    def _scan(self, ego: EgoState, ce: float, se: float, vehicles: Sequence[PerceivedVehicle],
              rows: list[float]) -> tuple[list[int], list[tuple[int, int]], list[int]]:
        """Which vehicles need exact checks: (those whose footprint distance can set a
        figure's minimum or be a contact, in vehicle order; (corner row, vehicle) of those
        that may set the TTC, in vehicle order; every vehicle's figure code). Appends the
        checked vehicles' ``_rect_row`` to ``rows``, the exact ones first."""
        figures: list[int] = []
        if not vehicles:
            return [], [], figures
        road = self.road
        ox, oy = road.origin_x_m, road.origin_y_m
        cos_h, sin_h = self._cos_h, self._sin_h
        ex, ey, ev = ego.x_m, ego.y_m, ego.v_mps
        ego_s_c, ego_d_c = road.to_road_point(ex, ey)
        curved = road.path is not None  # the inline straight-frame formulas do not hold
        outer_e, inner_e = self._ego_outer_m, self._ego_inner_m
        slack = _BOUND_SLACK_M
        same, oncoming = Direction.SAME, Direction.ONCOMING
        hypot = math.hypot

        # Bounding and inscribed discs bound each footprint distance from below and above; a
        # vehicle whose lower bound exceeds the smallest upper bound of its figure (or of
        # gap_nearest) cannot change that figure's minimum, nor touch the ego.
        lowers: list[float] = []
        maybe_ttc: list[int] = []  # oncoming, ahead and closing
        best_all = best_lead = best_onc = math.inf  # smallest upper bounds
        for i, v in enumerate(vehicles):
            x, y = v.x_m, v.y_m
            length, width = v.length_m, v.width_m
            centre = hypot(x - ex, y - ey)
            lowers.append(centre - outer_e - 0.5 * hypot(length, width) - slack)
            # max(0.0, .) + slack and min(., .) as comparisons (the same results, NaN too)
            upper = centre - inner_e - 0.5 * (width if width < length else length)
            upper = (upper if upper > 0.0 else 0.0) + slack
            if upper < best_all:
                best_all = upper
            s_v = road.to_road_point(x, y)[0] if curved else cos_h * (x - ox) + sin_h * (y - oy)
            if s_v > ego_s_c:  # ahead: Road.to_road's station
                if v.direction is same:
                    figures.append(_LEAD)
                    if upper < best_lead:
                        best_lead = upper
                else:
                    figures.append(_ONCOMING)
                    if upper < best_onc:
                        best_onc = upper
                    if v.direction is oncoming and ev + v.v_mps > 0.0:
                        maybe_ttc.append(i)
            else:
                figures.append(0)
        bounds = (best_all, max(best_all, best_lead), max(best_all, best_onc))
        exact = [i for i, lower in enumerate(lowers) if lower <= bounds[figures[i]]]
        for i in exact:
            v = vehicles[i]
            rows += _rect_row(v.x_m, v.y_m, math.cos(v.psi_rad), math.sin(v.psi_rad),
                              0.5 * v.length_m, 0.5 * v.width_m)

        # A TTC candidate needs corners only if the d-intervals of the footprints, bounded by
        # road-frame boxes (half extent across at relative heading a: hl |sin a| +
        # hw |cos a|), come within the lateral margin.
        ttc_rows: list[tuple[int, int]] = []
        if maybe_ttc:
            row_of = {i: row for row, i in enumerate(exact, start=1)}
            hl, hw = self._ego_hl_m, self._ego_hw_m
            reach = (hl * abs(se * cos_h - ce * sin_h) + hw * abs(ce * cos_h + se * sin_h)
                     + self.ttc_lateral_margin_m + slack)
            for i in maybe_ttc:
                row = row_of.get(i)
                if row is None:
                    v = vehicles[i]
                    if curved:  # no cheap bound in a curvilinear frame: check the corners
                        row = len(rows) // 14
                        rows += _rect_row(v.x_m, v.y_m, math.cos(v.psi_rad),
                                          math.sin(v.psi_rad), 0.5 * v.length_m,
                                          0.5 * v.width_m)
                        ttc_rows.append((row, i))
                        continue
                    c, s = math.cos(v.psi_rad), math.sin(v.psi_rad)
                    hl, hw = 0.5 * v.length_m, 0.5 * v.width_m
                    d_c = -sin_h * (v.x_m - ox) + cos_h * (v.y_m - oy)
                    half_d = hl * abs(s * cos_h - c * sin_h) + hw * abs(c * cos_h + s * sin_h)
                    if abs(d_c - ego_d_c) - half_d - slack > reach:
                        continue
                    row = len(rows) // 14
                    rows += _rect_row(v.x_m, v.y_m, c, s, hl, hw)
                ttc_rows.append((row, i))
        return exact, ttc_rows, figures

    def summary(self) -> SafetySummary:
        """The figures so far; contacts still open are closed at the last step."""
        contacts = list(self._contacts) + [
            Contact(vid, t0, self._last_t_s, fault)
            for vid, (t0, fault) in sorted(self._open.items())
        ]
        contacts.sort(key=lambda c: (c.t_start_s, c.vehicle_id))
        return SafetySummary(
            collisions=len(contacts),
            contacts=tuple(contacts),
            collisions_at_fault=sum(c.at_fault for c in contacts),
            sumo_collisions_ego=self._sumo_ego,
            sumo_collisions_total=self._sumo_total,
            min_distance_m=self._min_distance,
            min_ttc_oncoming_s=self._min_ttc,
            time_in_opposite_lane_s=round(self._opposite_s, 9),
            max_intrusion_m=self._max_intrusion,
            intrusion_integral_m_s=self._intrusion_integral,
            max_abs_accel_mps2=self._max_accel,
            max_abs_steer_rad=self._max_steer,
            max_off_road_m=self._max_off_road,
        )
