"""Drivable motion in the NMPC: every backend's plan respects the lateral-acceleration,
steering-rate and jerk limits (stage 0 against the input applied last step included), the
state-aware relaxation keeps stage 0 feasible, and the lane-change time the behaviour layer
assumes is what the limits allow."""

import math

import numpy as np
import pytest

from overtake.behaviour import lane_change_time_s
from overtake.config import NmpcParams, VehicleParams
from overtake.dynamics import InputIndex, StateIndex
from overtake.geometry import RoadVehicle
from overtake.nmpc import (
    MotionLimits,
    Nmpc,
    PathRow,
    ellipse_for,
    lat_accel_mps2,
    motion_limits,
    path_bounds,
)
from overtake.snapshot import Direction

VEH = VehicleParams()
PAR = NmpcParams()
DT = PAR.step_s
N = PAR.horizon_steps
D_BOUNDS = (-3.5 + VEH.width_m / 2, 3.5 - VEH.width_m / 2)
TOL = 1e-4  # [m/s^2, rad/s, m/s^3] the solvers stop at 1e-6; feasibility_tol is 1e-5
BACKENDS = ("ipopt", "fatrop", "fatrop_c")
# no limit in effect (finite: an infinite bound would change the compiled solver's later solves)
UNLIMITED = MotionLimits(1e3, 1e4, 1e4, 1e3)


@pytest.fixture(scope="module")
def solvers() -> dict[str, Nmpc]:
    return {name: Nmpc(VEH, NmpcParams(backend=name)) for name in BACKENDS}


def _violations(x0: np.ndarray, u_prev: np.ndarray, states: np.ndarray, inputs: np.ndarray,
                limits: MotionLimits) -> dict[str, float]:
    """How far the plan exceeds each limit (<= 0: within), against the state-aware bounds."""
    lo, hi = path_bounds(x0, u_prev, limits, VEH, N, DT)
    u = np.vstack([u_prev, inputs])
    jerk = np.diff(u[:, InputIndex.A]) / DT
    rate = np.diff(u[:, InputIndex.DELTA]) / DT
    delta = inputs[:, InputIndex.DELTA]
    lat_start = lat_accel_mps2(states[:-1, StateIndex.V], delta, VEH)
    lat_end = lat_accel_mps2(states[1:, StateIndex.V], delta, VEH)
    out = {}
    for name, value, row in (("jerk", jerk, PathRow.JERK), ("steer_rate", rate, PathRow.STEER_RATE),
                             ("lat_start", lat_start, PathRow.LAT_START),
                             ("lat_end", lat_end, PathRow.LAT_END)):
        out[name] = float(max((value - hi[:, row]).max(), (lo[:, row] - value).max()))
    return out


def _random_problem(rng: np.random.Generator):
    v0 = rng.uniform(2.0, 25.0)
    x0 = np.array([0.0, rng.uniform(-2.2, 1.5), rng.uniform(-0.1, 0.1), v0])
    # previous inputs inside the limits at v0 (the ones a limited plan leaves behind)
    delta_ok = math.atan(VEH.lat_accel_max_mps2 * VEH.wheelbase_m / v0**2)
    u_prev = np.array([rng.uniform(-3.0, 3.0), rng.uniform(-delta_ok, delta_ok)])
    x_ref = np.array([v0 + rng.uniform(5.0, 25.0), rng.uniform(-1.75, 1.75), 0.0,
                      rng.uniform(0.0, 25.0)])
    obstacles = []
    if rng.random() < 0.7:
        lead = RoadVehicle("lead", rng.uniform(12.0, 30.0), -1.75, 0.0, rng.uniform(0.0, v0),
                           4.5, 1.8, Direction.SAME)
        obstacles.append(ellipse_for(lead, VEH, PAR))
    if rng.random() < 0.5:
        onc = RoadVehicle("onc", rng.uniform(50.0, 90.0), 1.75, math.pi, rng.uniform(5.0, 20.0),
                          4.5, 1.8, Direction.ONCOMING)
        obstacles.append(ellipse_for(onc, VEH, PAR))
    abort = rng.random() < 0.3
    return x0, u_prev, x_ref, obstacles, motion_limits(VEH, abort=abort)


def test_every_backend_plans_within_the_limits_over_random_states_and_scenes(solvers):
    rng = np.random.default_rng(7)
    problems = [_random_problem(rng) for _ in range(40)]
    for name, nmpc in solvers.items():
        solved = 0
        for x0, u_prev, x_ref, obstacles, limits in problems:
            nmpc.reset()  # each problem on its own: cold start
            res = nmpc.solve(x0, x_ref, obstacles, D_BOUNDS, u_prev=u_prev, limits=limits)
            if not res.ok:  # a scene may leave no plan within the limits; never used then
                continue
            solved += 1
            worst = _violations(x0, u_prev, res.states, res.inputs, limits)
            assert max(worst.values()) <= TOL, (name, worst, x0, u_prev)
        assert solved >= 30, (name, solved)


def test_a_limit_dropped_from_any_backend_shows_on_a_problem_the_unlimited_optimum_violates(
        solvers):
    # from rest-like inputs at speed, a reference far to the left and much faster: the
    # unconstrained optimum steers and accelerates at once
    x0 = np.array([0.0, -1.75, 0.0, 12.0])
    u_prev = np.zeros(2)
    x_ref = np.array([20.0, 1.75, 0.0, 25.0])
    limits = motion_limits(VEH)
    free = solvers["ipopt"]
    free.reset()
    loose = free.solve(x0, x_ref, [], D_BOUNDS, u_prev=u_prev, limits=UNLIMITED)
    assert loose.ok
    unlimited = _violations(x0, u_prev, loose.states, loose.inputs, limits)
    assert min(unlimited.values()) > 0.1, unlimited  # every limit would be exceeded
    plans = {}
    for name, nmpc in solvers.items():
        nmpc.reset()
        res = nmpc.solve(x0, x_ref, [], D_BOUNDS, u_prev=u_prev, limits=limits)
        assert res.ok, (name, res.solver_message)
        worst = _violations(x0, u_prev, res.states, res.inputs, limits)
        assert max(worst.values()) <= TOL, (name, worst)
        plans[name] = res.inputs
    for name in ("fatrop", "fatrop_c"):  # the same NLP: the same plan
        np.testing.assert_allclose(plans[name], plans["ipopt"], atol=1e-3)


def test_the_aborts_limits_are_a_per_solve_choice(solvers):
    nmpc = solvers["fatrop_c"]
    x0 = np.array([0.0, 1.0, 0.0, 10.0])
    x_ref = np.array([10.0, -1.75, 0.0, 0.0])  # back into the lane and stop: brake and steer
    plans = {}
    for abort in (False, True):
        nmpc.reset()
        res = nmpc.solve(x0, x_ref, [], D_BOUNDS, u_prev=np.zeros(2),
                         limits=motion_limits(VEH, abort=abort))
        assert res.ok
        plans[abort] = res
    lat = {k: np.abs(lat_accel_mps2(r.states[:-1, StateIndex.V], r.inputs[:, 1], VEH)).max()
           for k, r in plans.items()}
    brake_jerk = {k: -np.diff(np.r_[0.0, r.inputs[:, 0]]).min() / DT for k, r in plans.items()}
    assert lat[False] <= VEH.lat_accel_max_mps2 + TOL
    assert brake_jerk[False] <= VEH.jerk_max_mps3 + TOL
    # the abort uses the room it is given: more lateral acceleration, faster braking
    assert lat[True] > VEH.lat_accel_max_mps2 + 0.1
    assert VEH.jerk_max_mps3 + 0.1 < brake_jerk[True] <= VEH.jerk_brake_abort_mps3 + TOL


@pytest.mark.parametrize("x0,u_prev", [
    # after the braking fallback at speed: full braking, steering over the lateral limit
    (np.array([0.0, -1.75, 0.0, 15.0]), np.array([VEH.a_min_mps2, 0.1])),
    # braking hard just before standstill: the jerk limit alone would take v below 0
    (np.array([0.0, -1.75, 0.0, 0.8]), np.array([VEH.a_min_mps2, 0.0])),
    # accelerating hard at the top speed
    (np.array([0.0, -1.75, 0.0, VEH.v_max_mps - 0.2]), np.array([VEH.a_max_mps2, 0.0])),
])
def test_stage_0_stays_feasible_from_a_state_the_limits_do_not_allow(solvers, x0, u_prev):
    limits = motion_limits(VEH)
    lo, hi = path_bounds(x0, u_prev, limits, VEH, N, DT)
    assert (hi[:, PathRow.LAT_START] >= limits.lat_accel_mps2).all()  # relaxed, never tighter
    assert (hi[:, PathRow.JERK] >= limits.jerk_up_mps3).all()
    for name, nmpc in solvers.items():
        nmpc.reset()
        res = nmpc.solve(x0, np.array([20.0, -1.75, 0.0, 10.0]), [], D_BOUNDS, u_prev=u_prev,
                         limits=limits)
        assert res.ok, (name, res.solver_message)
        worst = _violations(x0, u_prev, res.states, res.inputs, limits)
        assert max(worst.values()) <= TOL, (name, worst)


def test_the_relaxation_is_only_as_large_as_the_state_needs():
    x0 = np.array([0.0, -1.75, 0.0, 10.0])
    lo, hi = path_bounds(x0, np.array([0.0, 0.0]), motion_limits(VEH), VEH, N, DT)
    np.testing.assert_allclose(hi[:, PathRow.LAT_START], VEH.lat_accel_max_mps2)
    np.testing.assert_allclose(hi[:, PathRow.JERK], VEH.jerk_max_mps3)
    np.testing.assert_allclose(-lo[:, PathRow.JERK], VEH.jerk_max_mps3)
    np.testing.assert_allclose(hi[:, PathRow.STEER_RATE], VEH.steer_rate_max_radps)
    # a steering angle over the limit: relaxed at first, back to the limit once the
    # steering rate could have taken it out
    lo, hi = path_bounds(x0, np.array([0.0, 0.2]), motion_limits(VEH), VEH, N, DT)
    assert hi[0, PathRow.LAT_START] > VEH.lat_accel_max_mps2
    assert hi[-1, PathRow.LAT_START] == VEH.lat_accel_max_mps2
    assert (np.diff(hi[:, PathRow.LAT_START]) <= 1e-9).all()  # it only ever shrinks


def test_the_lane_change_time_is_a_jerk_limited_move_of_one_width():
    """Integrate the lateral profile the formula assumes: it covers the width, ends at rest
    laterally, and never exceeds the lateral acceleration or jerk the limits give."""
    for v in (5.0, 8.0, 15.0, 25.0):
        acc = min(VEH.lat_accel_max_mps2, v * v * math.tan(VEH.delta_max_rad) / VEH.wheelbase_m)
        jerk = v * v * VEH.steer_rate_max_radps / VEH.wheelbase_m
        t_total = lane_change_time_s(3.5, v, VEH.lat_accel_max_mps2, VEH)
        # the fastest profile within (acc, jerk) in t_total: bang-bang jerk, one quarter up
        h = 1e-4
        y = w = a = 0.0
        t = 0.0
        while t < t_total - 1e-12:
            # accelerate in the first half, decelerate in the second (mirrored)
            target = acc if t < 0.5 * t_total else -acc
            remaining = (0.5 * t_total - t) if t < 0.5 * t_total else (t_total - t)
            # start ramping back to 0 once the ramp takes the time left in this half
            if abs(a) / jerk >= remaining - 1e-9:
                target = 0.0
            a += float(np.clip(target - a, -jerk * h, jerk * h))
            w += a * h
            y += w * h
            t += h
        assert y == pytest.approx(3.5, rel=2e-3), v
        assert abs(w) < 2e-3 * 3.5, v
    # slower, narrower, or with less lateral acceleration allowed: longer / shorter as physics
    assert (lane_change_time_s(3.5, 5.0, 3.0, VEH) > lane_change_time_s(3.5, 10.0, 3.0, VEH)
            > lane_change_time_s(3.5, 25.0, 3.0, VEH))
    assert lane_change_time_s(3.5, 25.0, 3.0, VEH) > lane_change_time_s(3.5, 25.0, 5.0, VEH)
    assert lane_change_time_s(2.0, 10.0, 3.0, VEH) < lane_change_time_s(3.5, 10.0, 3.0, VEH)
    assert math.isinf(lane_change_time_s(3.5, 0.0, 3.0, VEH))
    # fast: the jerk limit is irrelevant, bang-bang lateral acceleration 2 sqrt(w / a)
    assert lane_change_time_s(3.5, 25.0, 3.0, VEH) == pytest.approx(2.0 * math.sqrt(3.5 / 3.0),
                                                                     rel=0.05)


def test_the_limited_nmpc_changes_lane_within_the_time_the_behaviour_layer_assumes(solvers):
    """Closed loop, one lane width at constant speed: the NMPC's centre is within 0.1 m of
    the other lane's centre no later than ``lane_change_time_s`` says, so the abortability
    check is never optimistic about the move back. (It is pessimistic: the kinematic
    bicycle's side slip moves it sideways without lateral acceleration; measured 2.1 s
    against 3.8 s at 5 m/s, 1.8 s against 2.2 s at 25 m/s.)"""
    from overtake.dynamics import step

    nmpc = solvers["fatrop_c"]
    for v in (5.0, 8.0, 15.0, 25.0):
        for abort in (False, True):
            limits = motion_limits(VEH, abort=abort)
            nmpc.reset()
            x = np.array([0.0, -1.75, 0.0, v])
            u = np.zeros(2)
            t_reached = None
            for k in range(60):
                res = nmpc.solve(x, np.array([x[0] + max(20.0, 2.0 * v), 1.75, 0.0, v]), [],
                                 D_BOUNDS, u_prev=u, limits=limits)
                assert res.ok
                u = res.inputs[0]
                x = step(x, u, VEH, DT, substeps=4)
                if abs(x[StateIndex.Y] - 1.75) < 0.1:
                    t_reached = (k + 1) * DT
                    break
            assert t_reached is not None
            assert t_reached <= lane_change_time_s(3.5, v, limits.lat_accel_mps2, VEH), (v, abort)
