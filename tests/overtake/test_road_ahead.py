"""Lane width and speed limit per station (overtake.roadahead): the NMPC's road-edge bounds
per stage, the speed cap for a limit change ahead, and the planner driving through both on
a road built in code (no SUMO)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from overtake.behaviour import (
    EgoRoadState,
    Scene,
    build_scene,
    pass_speed_cap_mps,
    phantom_arrival_s,
    remaining_pass_time_s,
)
from overtake.config import BehaviourParams, PlannerConfig, RiskMapParams, VehicleParams
from overtake.dynamics import step_floats
from overtake.fsm import Maneuver
from overtake.geometry import RoadVehicle, rectangle
from overtake.planner import Planner
from overtake.refpath import RefPath
from overtake.roadahead import speed_cap_mps, stage_d_bounds, varies
from overtake.snapshot import Direction, EgoState, Road, Snapshot

VEH = VehicleParams()
B = BehaviourParams()
N, DT = 10, 0.1
HALF_W = 0.5 * VEH.width_m


def _road(widths: list[tuple[float, float]], limits: list[tuple[float, float]],
          length_m: float = 1500.0) -> Road:
    """A straight road along world x (so d = world y) whose lane width and limit change at
    the given stations: [(from_s, value), ...]."""
    s = np.arange(0.0, length_m + 0.5, 1.0)

    def profile(steps: list[tuple[float, float]]) -> np.ndarray:
        out = np.empty_like(s)
        for start, value in steps:
            out[s >= start] = value
        return out

    path = RefPath.with_headings(s, np.zeros_like(s), profile(widths), profile(limits))
    return Road(0.0, 0.0, 0.0, float(path.lane_width_m[0]), path.length_m,
                float(path.speed_limit_mps[0]), path)


NARROWING = _road([(0.0, 3.5), (100.0, 2.5)], [(0.0, 25.0)])


def test_a_road_of_one_width_keeps_the_single_pair_of_bounds() -> None:
    straight = Road(0.0, 0.0, 0.0, lane_width_m=3.5)
    uniform = _road([(0.0, 3.2)], [(0.0, 20.0)])
    assert not varies(straight) and not varies(uniform)
    assert stage_d_bounds(straight, 50.0, 10.0, VEH, N, DT) == (-3.5 + HALF_W, 3.5 - HALF_W)
    assert stage_d_bounds(uniform, 50.0, 10.0, VEH, N, DT) == (-3.2 + HALF_W, 3.2 - HALF_W)
    limits_only = _road([(0.0, 3.2)], [(0.0, 20.0), (60.0, 15.0)])  # as the curvy net
    assert varies(limits_only)
    assert stage_d_bounds(limits_only, 50.0, 10.0, VEH, N, DT) == (-3.2 + HALF_W, 3.2 - HALF_W)


def test_the_bounds_of_each_stage_follow_the_width_where_the_footprint_can_be() -> None:
    s0, v0 = 90.0, 10.0
    lo, hi = stage_d_bounds(NARROWING.at(s0), s0, v0, VEH, N, DT)
    assert lo.shape == hi.shape == (N + 1,)
    t = np.arange(N + 1) * DT
    # the farthest the front can be by stage k: full throttle from v0
    front_max = s0 + v0 * t + 0.5 * VEH.a_max_mps2 * t * t + 0.5 * VEH.length_m
    narrow = front_max >= 100.0
    assert narrow.any() and not narrow.all()  # the narrowing comes into the horizon
    np.testing.assert_allclose(lo[~narrow], -3.5 + HALF_W)
    np.testing.assert_allclose(lo[narrow], -2.5 + HALF_W)
    np.testing.assert_allclose(hi, -lo)  # the opposite lane is as wide as the ego's
    # the whole horizon in the narrow part once the rear can no longer be behind it
    lo_in, _ = stage_d_bounds(NARROWING.at(110.0), 110.0, v0, VEH, N, DT)
    np.testing.assert_allclose(lo_in, -2.5 + HALF_W)


def test_a_lower_limit_ahead_is_met_braking_gently_and_a_higher_one_waits() -> None:
    road = _road([(0.0, 3.5)], [(0.0, 25.0), (300.0, 15.0), (500.0, 25.0)])
    a, margin = B.limit_decel_mps2, B.limit_margin_s * 15.0
    assert speed_cap_mps(road, 0.0, B) == 25.0  # far ahead: the limit here
    for s in (200.0, 250.0, 280.0):
        assert speed_cap_mps(road, s, B) == pytest.approx(
            min(25.0, math.sqrt(15.0**2 + 2.0 * a * max(300.0 - margin - s, 0.0))))
    assert speed_cap_mps(road, 300.0 - margin, B) == 15.0  # there margin_s early
    assert speed_cap_mps(road, 499.9, B) == 15.0  # no speeding up before 500
    assert speed_cap_mps(road, 500.0, B) == 25.0
    assert speed_cap_mps(NARROWING, 50.0, B) == 25.0


def _drive(road: Road, config: PlannerConfig, s0: float, v0: float, duration_s: float
           ) -> tuple[list[np.ndarray], list]:
    """The planner on ``road`` with no traffic, the kinematic plant driving it."""
    planner = Planner(config)
    x = np.array([s0, -0.5 * road.at(s0).lane_width_m, 0.0, v0])
    states, plans = [x], []
    for k in range(int(round(duration_s / DT))):
        s_ego = float(x[0])
        snap = Snapshot(k * DT, EgoState(*map(float, x)), road.at(s_ego), ())
        plan = planner.step(snap)
        plans.append(plan)
        x = step_floats(x, (plan.accel_mps2, plan.steer_rad), VEH, DT, 4)
        states.append(x)
    return states, plans


def _off_lane_m(road: Road, s_m: float, d_m: float, psi_rad: float) -> float:
    """[m] how far the footprint's corners are beyond the ego lane's right edge or the
    opposite lane's left edge where each corner is (> 0: outside)."""
    corners = rectangle(s_m, d_m, psi_rad, VEH.length_m, VEH.width_m)
    return max(max(-road.at(cs).lane_width_m - cd, cd - road.at(cs).lane_width_m)
               for cs, cd in np.asarray(corners).tolist())


def test_the_planned_footprint_stays_inside_a_narrowing_lane(monkeypatch) -> None:
    # the wide lane's centre is 0.15 m beyond where the narrow lane allows the ego's centre
    states, plans = _drive(NARROWING, PlannerConfig(), 40.0, 12.0, 8.0)
    assert all(p.nmpc.ok for p in plans)
    worst_plan = max(_off_lane_m(NARROWING, xy[0], xy[1], psi)
                     for p in plans for xy, psi in zip(p.predicted_xy, p.predicted_psi_rad))
    worst_driven = max(_off_lane_m(NARROWING, x[0], x[1], x[2]) for x in states)
    # the bounds take the centre's half width; the heading adds L/2 |sin psi| (a few cm)
    assert worst_plan <= 0.02 and worst_driven <= 0.02
    assert states[-1][0] > 120.0  # it drove through, and then as on a 2.5 m lane throughout
    narrow, _ = _drive(Road(0.0, 0.0, 0.0, lane_width_m=2.5), PlannerConfig(), 40.0, 12.0, 4.0)
    assert abs(states[-1][1] - narrow[-1][1]) < 0.02

    # the ego station's width for the whole horizon: over the edge, and plans that fail
    def one_pair(road: Road, *_: object) -> tuple[float, float]:
        return road.right_edge_d + HALF_W, road.left_edge_d - HALF_W

    monkeypatch.setattr("overtake.planner.roadahead.stage_d_bounds", one_pair)
    states, plans = _drive(NARROWING, PlannerConfig(), 40.0, 12.0, 8.0)
    assert max(_off_lane_m(NARROWING, x[0], x[1], x[2]) for x in states) > 0.1
    assert not all(p.nmpc.ok for p in plans)


def test_the_ego_is_at_the_lower_limit_when_its_front_reaches_it() -> None:
    road = _road([(0.0, 3.5)], [(0.0, 25.0), (250.0, 15.0), (400.0, 25.0)])
    config = replace(PlannerConfig(), behaviour=replace(B, desired_speed_mps=22.0))
    states, plans = _drive(road, config, 50.0, 22.0, 25.0)
    front = np.array([x[0] for x in states]) + 0.5 * VEH.length_m
    v = np.array([x[3] for x in states])
    at_drop = int(np.argmax(front >= 250.0))
    at_rise = int(np.argmax(front >= 400.0))
    assert 0 < at_drop < at_rise < len(states) - 20
    assert v[at_drop] <= 15.0 + 0.1
    assert v[at_drop:at_rise].max() <= 15.0 + 0.1  # no speeding up before 400
    assert v[-1] > 19.0  # and up again after it
    accel = np.array([p.accel_mps2 for p in plans])
    # comfortably: about the deceleration of the cap's curve, the comfort jerk limit
    assert accel[:at_drop].min() >= -1.5 * B.limit_decel_mps2
    assert np.abs(np.diff(accel)).max() / DT <= VEH.jerk_max_mps3 + 1e-6
    # the same run without the limits keeps its desired speed
    free = replace(config, behaviour=replace(config.behaviour, keep_speed_limit=False))
    states_free, _ = _drive(road, free, 50.0, 22.0, 8.0)
    assert min(x[3] for x in states_free) > 21.5


def _pass_scene(road: Road, ego_s: float, visibility_m: float = math.inf) -> Scene:
    """The ego following a 12 m/s lead, settled, 30 m behind it."""
    ego = EgoRoadState(ego_s, -1.75, 0.0, 12.0)
    lead = RoadVehicle("lead", ego_s + 30.0, -1.75, 0.0, 12.0, 4.5, 1.8, Direction.SAME)
    return build_scene(Maneuver.FOLLOW, "lead", ego, road.at(ego_s), (lead,), VEH,
                       RiskMapParams(), visibility_m=visibility_m, b=B)


def test_the_pass_prediction_takes_the_lowest_limit_along_the_pass() -> None:
    fast = replace(B, desired_speed_mps=22.0)
    road = _road([(0.0, 3.5)], [(0.0, 25.0), (600.0, 16.0)])
    far = _pass_scene(road, 100.0)  # the pass ends long before the drop
    assert pass_speed_cap_mps(far, VEH, fast) == 25.0
    near = _pass_scene(road, 450.0)  # the drop is within the pass
    cap = pass_speed_cap_mps(near, VEH, fast)
    assert cap == 16.0
    # a slower pass: longer than predicted at the desired speed
    t_free = remaining_pass_time_s(near, VEH, fast)
    t_capped = remaining_pass_time_s(replace(near, pass_speed_cap_mps=cap), VEH, fast)
    assert t_capped > t_free
    # where the limit is the ego's own the cap is that limit (as on a road of one limit)
    assert pass_speed_cap_mps(_pass_scene(NARROWING, 100.0), VEH, fast) == 25.0


def test_an_unseen_oncoming_car_drives_the_highest_limit_on_its_way() -> None:
    # 15 m/s at the ego, 25 m/s from 150 m on: the car beyond 200 m of sight comes at 25
    road = _road([(0.0, 3.5)], [(0.0, 15.0), (150.0, 25.0)])
    scene = _pass_scene(road, 0.0, visibility_m=200.0)
    assert scene.road.speed_limit_mps == 15.0
    gap = 200.0 - 0.5 * B.unseen_oncoming_length_m - 0.5 * VEH.length_m
    assert phantom_arrival_s(scene, 12.0, VEH, B) == pytest.approx(gap / (12.0 + 25.0))
    # all of its way at 15 m/s: the limit there
    short = _pass_scene(road, 0.0, visibility_m=100.0)
    gap = 100.0 - 0.5 * B.unseen_oncoming_length_m - 0.5 * VEH.length_m
    assert phantom_arrival_s(short, 12.0, VEH, B) == pytest.approx(gap / (12.0 + 15.0))
