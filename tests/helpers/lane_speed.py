"""A test-double planner for runs through the runner: P-controllers to a lane centre and a
speed on a fixed schedule of manoeuvres (the real planner is not needed there)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from overtake.config import PlannerConfig
from overtake.fsm import Maneuver
from overtake.snapshot import Snapshot


@dataclass(frozen=True)
class FakePlan:
    """The Plan fields the runner uses."""

    accel_mps2: float
    steer_rad: float
    maneuver: Maneuver
    p_ref_xy: tuple[float, float]
    p_interim_xy: tuple[float, float]
    nmpc: Any
    timings_ms: dict[str, float] = field(default_factory=dict)
    control_source: str = "nmpc"


class LaneSpeedPlanner:
    """P-controllers to a lane centre and a speed, on a fixed schedule of manoeuvres.

    ``schedule``: (t_start_s, maneuver, lane) with lane "ego" or "opposite". The NMPC result
    it reports is ok before t = 1 s only, with solve time 1 ms + t, so the runner's NMPC
    bookkeeping has known counts.
    """

    def __init__(self, config: PlannerConfig, speed_mps: float = 10.0,
                 schedule: tuple[tuple[float, str, str], ...] = ((0.0, "L", "ego"),)) -> None:
        self.config = config
        self.speed_mps = speed_mps
        self.schedule = schedule
        self.snapshots: list[Snapshot] = []

    def step(self, snap: Snapshot) -> FakePlan:
        self.snapshots.append(snap)
        road, ego = snap.road, snap.ego
        _, maneuver, lane = [entry for entry in self.schedule if entry[0] <= snap.time_s][-1]
        d_target = road.opposite_lane_center_d if lane == "opposite" else road.ego_lane_center_d
        s, d = road.to_road(ego.x_m, ego.y_m)
        heading_error = math.atan2(float(d_target - d), 15.0) - (ego.psi_rad - road.heading_rad)
        vp = self.config.vehicle
        steer = float(np.clip(2.0 * heading_error, -vp.delta_max_rad, vp.delta_max_rad))
        accel = float(np.clip(1.0 * (self.speed_mps - ego.v_mps), vp.a_min_mps2, vp.a_max_mps2))
        ref = road.to_world(float(s) + 30.0, d_target)
        return FakePlan(
            accel_mps2=accel, steer_rad=steer, maneuver=Maneuver(maneuver),
            p_ref_xy=(float(ref[0]), float(ref[1])), p_interim_xy=(float(ref[0]), float(ref[1])),
            nmpc=SimpleNamespace(ok=snap.time_s < 1.0, solve_time_ms=1.0 + snap.time_s),
            timings_ms={"fsm": 0.01, "nmpc": 0.5},
        )
