"""A SUMO-free closed loop for tests: the planner drives the numpy bicycle plant among
vehicles that move at constant speed along the road."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from overtake.dynamics import step as plant_step
from overtake.geometry import footprint
from overtake.plan import Plan
from overtake.planner import Planner
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road, Snapshot

ROAD = Road(origin_x_m=0.0, origin_y_m=0.0, heading_rad=0.0, lane_width_m=3.5, length_m=3000.0)


@dataclass
class MovingVehicle:
    vehicle_id: str
    s_m: float
    d_m: float
    v_mps: float  # along its own heading
    direction: Direction
    length_m: float = 4.5
    width_m: float = 1.8
    visible_from_s: float = 0.0  # [s] time it appears (models limited visibility)

    def at(self, t_s: float) -> tuple[float, float]:
        sign = 1.0 if self.direction is Direction.SAME else -1.0
        return self.s_m + sign * self.v_mps * t_s, self.d_m

    def perceived(self, t_s: float) -> PerceivedVehicle:
        s, d = self.at(t_s)
        psi = 0.0 if self.direction is Direction.SAME else math.pi
        return PerceivedVehicle(self.vehicle_id, s, d, psi, self.v_mps, self.length_m,
                                self.width_m, self.direction)


@dataclass
class LoopRecord:
    plans: list[Plan] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    min_gap_m: float = math.inf
    overlaps: int = 0

    @property
    def maneuvers(self) -> list[str]:
        seq: list[str] = []
        for p in self.plans:
            if not seq or seq[-1] != p.maneuver.value:
                seq.append(p.maneuver.value)
        return seq

    def first_time(self, state: str) -> float:
        return next(p.time_s for p in self.plans if p.maneuver.value == state)


def run_closed_loop(planner: Planner, others: list[MovingVehicle], duration_s: float,
                    ego_v0_mps: float = 10.0, ego_s0_m: float = 0.0,
                    visibility_m: float = 150.0) -> LoopRecord:
    veh = planner.config.vehicle
    dt = planner.config.nmpc.step_s
    x = np.array([ego_s0_m, ROAD.ego_lane_center_d, 0.0, ego_v0_mps])
    rec = LoopRecord()
    for k in range(int(round(duration_s / dt))):
        t = k * dt
        seen = tuple(
            o.perceived(t) for o in others
            if t >= o.visible_from_s and abs(o.at(t)[0] - x[0]) <= visibility_m
        )
        snap = Snapshot(t, EgoState(*x), ROAD, seen)
        plan = planner.step(snap)
        rec.plans.append(plan)
        x = plant_step(x, np.array([plan.accel_mps2, plan.steer_rad]), veh, dt, substeps=4)
        rec.states.append(x.copy())
        ego_fp = footprint(x[0], x[1], x[2], veh.length_m, veh.width_m)
        for o in others:
            s, d = o.at(t + dt)
            psi = 0.0 if o.direction is Direction.SAME else math.pi
            gap = ego_fp.distance(footprint(s, d, psi, o.length_m, o.width_m))
            rec.min_gap_m = min(rec.min_gap_m, gap)
            if gap <= 0.0:
                rec.overlaps += 1
    return rec
