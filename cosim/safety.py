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

from collections.abc import Iterable
from dataclasses import dataclass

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
        ego_fp = shapely.Polygon(corners)
        ego_s, ego_d = road.to_road(corners[:, 0], corners[:, 1])
        ego_s_c, _ = road.to_road(ego.x_m, ego.y_m)
        ego_s_c = float(ego_s_c)

        intrusion = max(0.0, float(np.max(ego_d)))
        if count_time:
            if intrusion > 0.0:
                self._opposite_s += self.step_s
            self._intrusion_integral += intrusion * self.step_s
        self._max_intrusion = max(self._max_intrusion, intrusion)
        self._max_accel = max(self._max_accel, abs(accel_mps2))
        self._max_steer = max(self._max_steer, abs(steer_rad))

        gap_nearest = gap_lead = gap_onc = ttc = None
        touching: dict[str, bool] = {}  # vehicle id -> the ego's fault if it starts now
        for v in vehicles:
            v_corners = footprint_corners(v.x_m, v.y_m, v.psi_rad, v.length_m, v.width_m)
            dist = float(ego_fp.distance(shapely.Polygon(v_corners)))
            gap_nearest = dist if gap_nearest is None else min(gap_nearest, dist)
            v_s_c, _ = road.to_road(v.x_m, v.y_m)
            ahead = float(v_s_c) > ego_s_c
            if dist <= 0.0:
                touching[v.vehicle_id] = intrusion > 0.0 or (
                    v.direction is Direction.SAME and ahead)
            if not ahead:
                continue
            if v.direction is Direction.SAME:
                gap_lead = dist if gap_lead is None else min(gap_lead, dist)
                continue
            gap_onc = dist if gap_onc is None else min(gap_onc, dist)
            v_s, v_d = road.to_road(v_corners[:, 0], v_corners[:, 1])
            lateral_gap = max(float(np.min(v_d)) - float(np.max(ego_d)),
                              float(np.min(ego_d)) - float(np.max(v_d)))
            closing = ego.v_mps + v.v_mps
            if lateral_gap <= self.ttc_lateral_margin_m and closing > 0.0:
                long_gap = max(0.0, float(np.min(v_s)) - float(np.max(ego_s)))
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
