"""An actuator that applies each input a few steps late (as faults.actuation_delay_steps
does), with and without the planner told of it (planner.nmpc.delay_compensation_steps):
closed loop on a bend built in code, no SUMO."""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np

from overtake.config import PlannerConfig
from overtake.dynamics import step_floats
from overtake.planner import Planner
from overtake.snapshot import EgoState, Snapshot
from tests.overtake.test_curve_speed import DT, VEH, B, _arc_road


def _drive(delay_steps: int, compensated: int, steps: int = 200) -> tuple[float, float, float]:
    """(max distance from the lane centre [m], max lateral acceleration [m/s^2], final
    station [m]) over a 60 m bend at 15 m/s."""
    road = _arc_road(60.0, straight_m=150.0)
    config = replace(PlannerConfig(), behaviour=replace(B, desired_speed_mps=15.0))
    planner = Planner(replace(config, nmpc=replace(config.nmpc,
                                                   delay_compensation_steps=compensated)))
    x0, y0 = road.to_world_point(20.0, -1.75)
    x = np.array([x0, y0, road.heading_at_point(20.0), 15.0])
    pipe: deque[tuple[float, float]] = deque([(0.0, 0.0)] * delay_steps)
    off, lat = [], []
    for k in range(steps):
        s, d = road.to_road_point(float(x[0]), float(x[1]))
        off.append(abs(d - road.ego_lane_center_d))
        plan = planner.step(Snapshot(k * DT, EgoState(*map(float, x)), road.at(s), ()))
        pipe.append((plan.accel_mps2, plan.steer_rad))
        after = step_floats(x, pipe.popleft(), VEH, DT, 4)
        lat.append(abs(after[3] * (after[2] - x[2]) / DT))
        x = after
    return max(off), max(lat), road.to_road_point(float(x[0]), float(x[1]))[0]


def test_a_planner_told_of_the_actuators_delay_drives_as_without_one() -> None:
    off0, lat0, end0 = _drive(0, 0)
    blind_off, blind_lat, _ = _drive(3, 0)
    told_off, told_lat, told_end = _drive(3, 3)
    # unaware, the 0.3 s delay makes it weave across the road beyond the comfort limit
    assert blind_off > 1.0 and blind_lat > VEH.lat_accel_max_mps2 + 1.0
    # aware, it keeps its lane within a few cm and the comfort limit, as far along
    assert told_off < 0.1 and told_lat <= VEH.lat_accel_max_mps2 + 0.05
    assert abs(told_end - end0) < 5.0 and off0 < 0.1 and lat0 <= VEH.lat_accel_max_mps2
