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
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import shapely

from cosim.world import EGO_ID, SumoCollision
from overtake.geometry import rectangle as footprint_corners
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


_BOUND_SLACK_M = 1e-6  # [m] widens the disc bounds far beyond the rounding of the corners


@dataclass
class _Candidate:
    """One vehicle of a step, before any exact footprint check."""

    vehicle: PerceivedVehicle
    ahead: bool  # its centre at a larger road station than the ego's
    lower: float  # [m] lower bound of the footprint distance (bounding discs)
    figure: Direction | None  # the gap it may be the nearest for besides gap_nearest
    ttc_candidate: bool  # oncoming, ahead, closing, and maybe within the lateral margin
    bound: float = math.inf  # [m] smallest upper bound among the figures it belongs to
    corners: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))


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
        self._ego_outer_m = 0.5 * math.hypot(ego_length_m, ego_width_m)
        self._ego_inner_m = 0.5 * min(ego_length_m, ego_width_m)
        self._open: dict[str, tuple[float, bool]] = {}  # vehicle id -> (start, at fault)
        self._last_t_s = 0.0
        self._contacts: list[Contact] = []
        self._sumo_open: set[tuple[str, str]] = set()
        self._sumo_ego = 0
        self._sumo_total = 0
        self._min_distance: float | None = None
        self._min_ttc: float | None = None
        self._opposite_s = 0.0
        self._max_intrusion = 0.0
        self._intrusion_integral = 0.0
        self._max_accel = 0.0
        self._max_steer = 0.0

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
        road = self.road
        corners = footprint_corners(ego.x_m, ego.y_m, ego.psi_rad, self.ego_length_m,
                                    self.ego_width_m)
        ego_s, ego_d = self._to_road(corners)
        cos_h, sin_h = self._cos_h, self._sin_h
        # the same operations as Road.to_road, on Python floats (bit-identical, no numpy calls)
        ego_s_c = cos_h * (ego.x_m - road.origin_x_m) + sin_h * (ego.y_m - road.origin_y_m)
        ego_d_max, ego_d_min = max(ego_d), min(ego_d)  # lists: cheaper than np.max here

        intrusion = max(0.0, ego_d_max)
        if count_time:
            if intrusion > 0.0:
                self._opposite_s += self.step_s
            self._intrusion_integral += intrusion * self.step_s
        self._max_intrusion = max(self._max_intrusion, intrusion)
        self._max_accel = max(self._max_accel, abs(accel_mps2))
        self._max_steer = max(self._max_steer, abs(steer_rad))

        # Exact footprint distances (shapely) only for the vehicles that can be the nearest of
        # a figure or touch the ego: bounding and inscribed discs bound each distance from
        # below and above, and a vehicle whose lower bound exceeds the smallest upper bound
        # of its figure cannot change that figure's minimum. The exact values are unchanged.
        scan = self._scan(ego, ego_s_c, ego_d_min, ego_d_max, vehicles)
        gap_nearest = gap_lead = gap_onc = ttc = None
        touching: dict[str, bool] = {}  # vehicle id -> the ego's fault if it starts now
        exact = [c for c in scan if c.lower <= c.bound]
        if exact:
            # one construction call for all footprints; the same rings as shapely.Polygon
            polygons = shapely.polygons(np.stack([corners, *(c.corners for c in exact)]))
            dists = shapely.distance(polygons[0], polygons[1:])
            for c, dist in zip(exact, dists.tolist()):
                v = c.vehicle
                gap_nearest = dist if gap_nearest is None else min(gap_nearest, dist)
                if dist <= 0.0:
                    touching[v.vehicle_id] = intrusion > 0.0 or (
                        v.direction is Direction.SAME and c.ahead)
                if not c.ahead:
                    continue
                if v.direction is Direction.SAME:
                    gap_lead = dist if gap_lead is None else min(gap_lead, dist)
                else:
                    gap_onc = dist if gap_onc is None else min(gap_onc, dist)
        ego_s_max = max(ego_s)
        for c in scan:
            if not c.ttc_candidate:
                continue
            v = c.vehicle
            v_s, v_d = self._to_road(c.corners)
            lateral_gap = max(min(v_d) - ego_d_max, ego_d_min - max(v_d))
            closing = ego.v_mps + v.v_mps
            if lateral_gap <= self.ttc_lateral_margin_m:
                long_gap = max(0.0, min(v_s) - ego_s_max)
                t = long_gap / closing
                ttc = t if ttc is None else min(ttc, t)

        if gap_nearest is not None:
            self._min_distance = (
                gap_nearest if self._min_distance is None else min(self._min_distance, gap_nearest)
            )
        if ttc is not None:
            self._min_ttc = ttc if self._min_ttc is None else min(self._min_ttc, ttc)

        now_touching = set(touching)
        for vehicle_id in now_touching - self._open.keys():
            self._open[vehicle_id] = (time_s, touching[vehicle_id])
        for vehicle_id in list(self._open.keys() - now_touching):
            t0, fault = self._open.pop(vehicle_id)
            self._contacts.append(Contact(vehicle_id, t0, self._last_t_s, fault))
        self._last_t_s = time_s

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
            in_contact=tuple(sorted(now_touching)),
        )

    def _to_road(self, corners: np.ndarray) -> tuple[list[float], list[float]]:
        """Road.to_road of the corners on Python floats: the same operations (so values),
        without numpy's per-call cost on four points."""
        c, s = self._cos_h, self._sin_h
        ox, oy = self.road.origin_x_m, self.road.origin_y_m
        rel = [(x - ox, y - oy) for x, y in corners.tolist()]
        return [c * dx + s * dy for dx, dy in rel], [-s * dx + c * dy for dx, dy in rel]

    def _scan(self, ego: EgoState, ego_s_c: float, ego_d_min: float, ego_d_max: float,
              vehicles: Iterable[PerceivedVehicle]) -> list[_Candidate]:
        """Per vehicle: whether it is ahead, distance bounds, and whether it needs exact
        footprint checks (``lower <= bound``, set per figure) or a TTC (``ttc_candidate``)."""
        road = self.road
        cos_h, sin_h = self._cos_h, self._sin_h
        margin = self.ttc_lateral_margin_m
        scan: list[_Candidate] = []
        best = {None: math.inf, Direction.SAME: math.inf, Direction.ONCOMING: math.inf}
        for v in vehicles:
            centre = math.hypot(v.x_m - ego.x_m, v.y_m - ego.y_m)
            outer = 0.5 * math.hypot(v.length_m, v.width_m)
            lower = centre - self._ego_outer_m - outer - _BOUND_SLACK_M
            upper = max(0.0, centre - self._ego_inner_m - 0.5 * min(v.length_m, v.width_m)) \
                + _BOUND_SLACK_M
            dx, dy = v.x_m - road.origin_x_m, v.y_m - road.origin_y_m
            ahead = cos_h * dx + sin_h * dy > ego_s_c  # Road.to_road's station, exactly
            figure = v.direction if ahead else None
            best[None] = min(best[None], upper)
            if figure is not None:
                best[figure] = min(best[figure], upper)
            ttc = False
            if ahead and v.direction is Direction.ONCOMING and ego.v_mps + v.v_mps > 0.0:
                d_c = -sin_h * dx + cos_h * dy
                lateral_lower = max(d_c - outer - ego_d_max, ego_d_min - d_c - outer)
                ttc = lateral_lower - _BOUND_SLACK_M <= margin
            scan.append(_Candidate(v, ahead, lower, figure, ttc))
        for c in scan:
            c.bound = max(best[None], best[c.figure]) if c.figure is not None else best[None]
            if c.lower <= c.bound or c.ttc_candidate:
                v = c.vehicle
                c.corners = footprint_corners(v.x_m, v.y_m, v.psi_rad, v.length_m, v.width_m)
        return scan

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
        )
