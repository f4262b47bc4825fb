"""The bends' speed cap (overtake.roadahead.curve_speed_cap_mps): a curve is met in time at
its curve speed, braking gently, and the planner drives a road built in code through it
within the comfort limits (no SUMO)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from overtake.config import BehaviourParams, PlannerConfig, VehicleParams
from overtake.dynamics import step_floats
from overtake.planner import Planner
from overtake.refpath import RefPath
from overtake.roadahead import curve_speed_cap_mps, curve_speed_min_mps
from overtake.snapshot import EgoState, Road, Snapshot

VEH = VehicleParams()
B = BehaviourParams()
DT = 0.1


def _road(x: np.ndarray, y: np.ndarray, limit_mps: float = 25.0) -> Road:
    n = len(x)
    path = RefPath.from_polyline(x, y, np.full(n, 3.5), np.full(n, limit_mps))
    return Road(0.0, 0.0, 0.0, 3.5, path.length_m, limit_mps, path)


def _arc_road(radius_m: float, straight_m: float = 300.0, angle_rad: float = math.pi / 2
              ) -> Road:
    """A straight, a left arc of ``radius_m`` turning ``angle_rad``, a straight."""
    a = np.linspace(0.0, angle_rad, int(radius_m * angle_rad) + 2)
    xs = np.concatenate([np.linspace(-straight_m, 0.0, 50)[:-1], radius_m * np.sin(a)])
    ys = np.concatenate([np.zeros(49), radius_m * (1.0 - np.cos(a))])
    ex, ey = xs[-1] + straight_m * np.cos(angle_rad), ys[-1] + straight_m * np.sin(angle_rad)
    return _road(np.append(xs, ex), np.append(ys, ey))


def test_a_straight_road_has_no_curve_speed() -> None:
    straight = Road(0.0, 0.0, 0.0, 3.5, 1000.0, 25.0)
    assert curve_speed_cap_mps(straight, 100.0, 20.0, VEH.length_m, B,
                               VEH.wheelbase_m) == math.inf
    assert curve_speed_min_mps(straight, 0.0, 500.0, B, VEH.wheelbase_m) == math.inf


def test_inside_an_arc_the_cap_is_its_curve_speed() -> None:
    road = _arc_road(50.0)
    mid = 300.0 + 50.0 * math.pi / 4  # [m] station of the arc's middle
    expected = math.sqrt(B.curve_lat_accel_mps2 * 50.0)  # 10 m/s
    cap = curve_speed_cap_mps(road, mid, expected, VEH.length_m, B, VEH.wheelbase_m)
    assert abs(cap - expected) < 0.02 * expected
    assert abs(curve_speed_min_mps(road, 0.0, 1000.0, B, VEH.wheelbase_m)
               - expected) < 0.02 * expected


def test_before_a_bend_the_cap_never_asks_for_harder_braking_than_the_limits() -> None:
    road = _arc_road(40.0)
    assert road.path is not None
    # the arc starts at 300 m: one station per path segment (its middle; segments of at most
    # 1 m) up to half a window in
    s_v = road.path.s_m
    stations = 0.5 * (s_v[:-1] + s_v[1:])
    stations = stations[stations < 300.0 + 0.5 * B.curve_window_m]
    caps = np.array([curve_speed_cap_mps(road, s, 0.0, VEH.length_m, B, VEH.wheelbase_m)
                     for s in stations])
    # falling towards the bend no faster than limit_decel_mps2 allows: from one segment to
    # the next, v^2 drops by at most 2 a ds, ds the length of the one the ego enters
    ds = np.diff(s_v)[1:stations.size]
    drop = -np.diff(caps ** 2) / ds
    assert drop.max() <= 2.0 * B.limit_decel_mps2 + 1e-6
    # half a window in, within 3 % of the arc's curve speed (the path's rounding of the
    # arc's start reaches 22 m into it: 2.2 % above; the twiced box's 7 m, within 2 %)
    assert caps[0] > 20.0 and caps[-1] < 1.03 * math.sqrt(B.curve_lat_accel_mps2 * 40.0)


def test_a_polyline_corner_is_rounded_over_the_window() -> None:
    # a 27 degree node between 45 m legs, as on an imported rural road: the path's own
    # rounding makes it an 11-13 m radius; the cap takes the window's mean curvature
    turn = math.radians(27.0)
    xs = np.array([-45.0, 0.0, 45.0 * math.cos(turn)])
    ys = np.array([0.0, 0.0, 45.0 * math.sin(turn)])
    road = _road(xs, ys)
    radius = B.curve_window_m / turn  # [m] 42 m
    expected = math.sqrt(B.curve_lat_accel_mps2 * radius)
    assert abs(curve_speed_min_mps(road, 0.0, 90.0, B, VEH.wheelbase_m)
               - expected) < 0.05 * expected
    assert np.abs(road.path.curvature_1pm).max() > 1.0 / 15.0  # what the frame itself has


def _drive(road: Road, config: PlannerConfig, s0: float, v0: float, duration_s: float
           ) -> tuple[np.ndarray, list]:
    planner = Planner(config)
    x0, y0 = road.to_world_point(s0, -1.75)
    x = np.array([x0, y0, road.heading_at_point(s0), v0])
    states, plans = [x], []
    for k in range(int(round(duration_s / DT))):
        s_ego, _ = road.to_road_point(float(x[0]), float(x[1]))
        plan = planner.step(Snapshot(k * DT, EgoState(*map(float, x)), road.at(s_ego), ()))
        plans.append(plan)
        x = step_floats(x, (plan.accel_mps2, plan.steer_rad), VEH, DT, 4)
        states.append(x)
    return np.array(states), plans


def _lat_accel(states: np.ndarray) -> np.ndarray:
    return states[:-1, 3] * np.diff(states[:, 2]) / DT


def test_the_planner_slows_for_a_tight_bend_within_the_comfort_limits() -> None:
    road = _arc_road(40.0, straight_m=150.0)
    config = replace(PlannerConfig(), behaviour=replace(B, desired_speed_mps=20.0))
    states, plans = _drive(road, config, 20.0, 20.0, 18.0)
    assert all(p.nmpc.ok for p in plans)
    assert np.abs(_lat_accel(states)).max() <= VEH.lat_accel_max_mps2 + 0.05
    assert min(p.accel_mps2 for p in plans) >= -2.0 * B.limit_decel_mps2
    # through the bend at about its curve speed, 8.9 m/s, and out of it faster again
    assert states[:, 3].min() < math.sqrt(B.curve_lat_accel_mps2 * 40.0) + 0.3
    assert states[-1, 3] > 12.0
    # without the cap the same bend is taken at 20 m/s: the NMPC's lateral limit alone
    # cannot hold it, the plan leaves the comfort limits
    free = replace(config, behaviour=replace(config.behaviour, keep_curve_speed=False))
    states_free, plans_free = _drive(road, free, 20.0, 20.0, 18.0)
    assert (np.abs(_lat_accel(states_free)).max() > VEH.lat_accel_max_mps2 + 0.05
            or not all(p.nmpc.ok for p in plans_free)
            or any(p.control_source.value != "nmpc" for p in plans_free))


def _s_bend(radius_m: float, straight_m: float = 150.0) -> Road:
    """A straight, a left quarter circle of ``radius_m``, at once a right one back to the
    first heading, a straight: the curvature reverses from +1/R to -1/R."""
    a = np.linspace(0.0, math.pi / 2, int(radius_m * math.pi / 2) + 2)
    x1, y1 = radius_m * np.sin(a), radius_m * (1.0 - np.cos(a))
    x2, y2 = x1[-1] + radius_m * (1.0 - np.cos(a[1:])), y1[-1] + radius_m * np.sin(a[1:])
    xs = np.concatenate([np.linspace(-straight_m, 0.0, 40)[:-1], x1, x2, [x2[-1] + straight_m]])
    ys = np.concatenate([np.zeros(39), y1, y2, [y2[-1]]])
    return _road(xs, ys)


def test_an_s_bend_is_met_slowly_enough_to_turn_the_wheel_through_it() -> None:
    # At 9 m radii the steady steering angle swings by 2 atan(L kappa) = 0.78 rad where the
    # curvature reverses; the lateral cap alone (sqrt(2 * 9) = 4.2 m/s, over its 20 m window
    # 5.3 m/s) left the NMPC's 0.3 rad/s too slow for it and the car drifted 1.3 m across
    # its lane. The steering-rate term caps the speed there at what curve_steer_rate_radps
    # turns the wheel through.
    road = _s_bend(9.0)
    reversal = 150.0 + 9.0 * math.pi / 2
    stations = np.arange(reversal - 10.0, reversal + 10.0, 0.5)
    b = replace(B, desired_speed_mps=15.0)
    no_rate = replace(b, curve_steer_rate_radps=10.0)
    cap = min(curve_speed_cap_mps(road, s, 0.0, VEH.length_m, b, VEH.wheelbase_m)
              for s in stations)
    lateral_only = min(curve_speed_cap_mps(road, s, 0.0, VEH.length_m, no_rate,
                                           VEH.wheelbase_m) for s in stations)
    assert cap < 0.6 * lateral_only
    offsets = {}
    for name, params in (("rate", b), ("lateral only", no_rate)):
        states, plans = _drive(road, replace(PlannerConfig(), behaviour=params), 20.0, 10.0,
                               30.0)
        assert all(p.nmpc.ok for p in plans)
        assert np.abs(_lat_accel(states)).max() <= VEH.lat_accel_max_mps2 + 0.05
        d = np.array([road.to_road_point(float(x[0]), float(x[1]))[1] for x in states])
        offsets[name] = np.abs(d - road.ego_lane_center_d).max()
        if name == "rate":  # through the whole bend, not stopped short of it
            assert road.to_road_point(float(states[-1][0]), float(states[-1][1]))[0] > 200.0
    assert offsets["rate"] < 0.3 < 1.0 < offsets["lateral only"]


def test_a_car_that_drifts_from_its_lane_band_in_a_tight_bend_does_not_stop_for_good() -> None:
    # A right hairpin of 7 m radius at the centre line drawn with points 2 m apart: the ego
    # lane's 5.25 m is tighter than the car turns (6.9 m), so it drifts to its lane's left
    # edge, where its reachable set no longer meets L's lane band. Braking to a stop there
    # (the empty-set fallback) left it standing for good; now it takes the nearest safe point
    # it can reach and drives on out of the bend.
    a = np.linspace(0.0, math.pi, 12)
    xs = np.concatenate([np.linspace(-100.0, 0.0, 30)[:-1], 7.0 * np.sin(a), [-100.0]])
    ys = np.concatenate([np.zeros(29), -7.0 * (1.0 - np.cos(a)), [-14.0]])
    road = _road(xs, ys)
    config = replace(PlannerConfig(), behaviour=replace(B, desired_speed_mps=10.0))
    states, plans = _drive(road, config, 20.0, 8.0, 40.0)
    end_s = road.to_road_point(float(states[-1][0]), float(states[-1][1]))[0]
    assert end_s > 100.0 + 7.0 * math.pi + 20.0  # out of the bend and on
    assert states[-1, 3] > 5.0
