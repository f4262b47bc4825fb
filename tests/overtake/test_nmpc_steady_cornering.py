"""The steady-cornering cost of a curved road's free solves (NmpcParams.steady_cornering_cost):
on a circle, in the circle's own curvilinear frame (the NMPC's model is then the plant)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from overtake.config import NmpcParams, VehicleParams
from overtake.dynamics import InputIndex, StateIndex, rk4
from overtake.nmpc import Nmpc, Obstacle

VEH = VehicleParams()
PAR = NmpcParams()
D_BOUNDS = (-3.5 + VEH.width_m / 2, 3.5 - VEH.width_m / 2)
KAPPA = 1.0 / 150.0  # [1/m] a left bend of 150 m radius
LANE_D = -1.75  # [m] the right lane's centre
V = 14.0  # [m/s]
CURVATURE = np.full(PAR.horizon_steps, KAPPA)
# the kinematic bicycle on the lane centre's circle (radius 151.75 m): sin(beta) = l_r / R,
# tan(delta) = L tan(beta) / l_r, and the heading relative to the road -beta
STEADY_DELTA = math.atan(VEH.wheelbase_m * KAPPA / (1.0 - KAPPA * LANE_D))  # [rad]
STEADY_BETA = math.atan(VEH.l_r_m * KAPPA / (1.0 - KAPPA * LANE_D))  # [rad]
X_STEADY = np.array([0.0, LANE_D, -STEADY_BETA, V])
U_STEADY = np.array([0.0, STEADY_DELTA])


def lane_keeping_ref(x: np.ndarray) -> np.ndarray:
    return np.array([x[StateIndex.X] + 10.0, LANE_D, 0.0, V])


@pytest.mark.parametrize("backend", ["fatrop_c", "fatrop", "ipopt"])
def test_on_a_circle_the_free_plan_holds_the_steady_cornering_angle_on_the_lane_centre(
        backend: str) -> None:
    nmpc = Nmpc(VEH, replace(PAR, backend=backend))
    res = nmpc.solve(X_STEADY, lane_keeping_ref(X_STEADY), [], D_BOUNDS, u_prev=U_STEADY,
                     curvature=CURVATURE)
    assert res.ok, res.solver_message
    # the steady state costs nothing: the plan is it, to the solver's tolerance
    assert np.abs(res.inputs[:, InputIndex.DELTA] - STEADY_DELTA).max() < 1e-4
    assert np.abs(res.states[:, StateIndex.Y] - LANE_D).max() < 1e-4
    assert np.abs(res.states[:, StateIndex.PSI] + STEADY_BETA).max() < 1e-4


def test_without_the_cost_the_free_plan_trades_steering_against_the_lane_centre() -> None:
    nmpc = Nmpc(VEH, replace(PAR, backend="fatrop", steady_cornering_cost=False))
    res = nmpc.solve(X_STEADY, lane_keeping_ref(X_STEADY), [], D_BOUNDS, u_prev=U_STEADY,
                     curvature=CURVATURE)
    assert res.ok, res.solver_message
    # steering and heading weighed against 0: less steering, so the plan drifts outwards
    assert np.abs(res.inputs[:, InputIndex.DELTA] - STEADY_DELTA).max() > 1e-3
    assert np.abs(res.states[:, StateIndex.Y] - LANE_D).max() > 5e-3


def closed_loop_iterations(steady: bool, steps: int = 12) -> list[int]:
    """Interpreted FATROP's iterations per solve, lane keeping on the circle from its steady
    state, the plan's first input applied to the curvilinear model each step."""
    nmpc = Nmpc(VEH, replace(PAR, backend="fatrop", steady_cornering_cost=steady))
    x, u = X_STEADY.copy(), U_STEADY.copy()
    iterations = []
    for _ in range(steps):
        res = nmpc.solve(x, lane_keeping_ref(x), [], D_BOUNDS, u_prev=u, curvature=CURVATURE)
        assert res.ok, res.solver_message
        iterations.append(res.iterations)
        u = res.inputs[0]
        x = rk4(x, u, VEH, PAR.step_s, curvature=KAPPA)
    return iterations


def test_in_steady_cornering_the_warm_started_free_solves_take_fatrops_minimum() -> None:
    # the first solve starts cold (coasting straight); every later one from the shifted plan,
    # which is then the optimum: FATROP's fewest iterations, as on a straight road (2 at the
    # default solver_tol of 1e-4; 3 at 1e-6)
    assert set(closed_loop_iterations(steady=True)[1:]) == {2}
    # weighed against 0 instead, the optimum is not the last plan shifted
    assert min(closed_loop_iterations(steady=False)[1:]) > 2


@pytest.mark.parametrize("backend", ["fatrop", "ipopt"])
def test_with_an_obstacle_in_range_the_steady_cornering_cost_is_off(backend: str) -> None:
    # a car ahead in the lane, far enough not to bind: the plan is the cost-off plan's
    car = Obstacle(s_m=45.0, d_m=LANE_D, psi_rad=0.0, v_mps=V, a_m=5.5, b_m=2.3)
    on = Nmpc(VEH, replace(PAR, backend=backend))
    off = Nmpc(VEH, replace(PAR, backend=backend, steady_cornering_cost=False))
    # a free solve first: its weight must not stay with the solver's parameters
    assert on.solve(X_STEADY, lane_keeping_ref(X_STEADY), [], D_BOUNDS, u_prev=U_STEADY,
                    curvature=CURVATURE).ok
    on.reset()
    plans = [n.solve(X_STEADY, lane_keeping_ref(X_STEADY), [car], D_BOUNDS, u_prev=U_STEADY,
                     curvature=CURVATURE) for n in (on, off)]
    assert all(p.ok for p in plans)
    np.testing.assert_allclose(plans[0].inputs, plans[1].inputs, atol=1e-9)
    np.testing.assert_allclose(plans[0].states, plans[1].states, atol=1e-9)
    # and the plan with the car is not the steady one (the cost against 0 trades)
    assert np.abs(plans[0].inputs[:, InputIndex.DELTA] - STEADY_DELTA).max() > 1e-3


def test_in_a_bend_sharper_than_the_limit_the_steady_cornering_cost_is_off() -> None:
    # a 10 m radius (0.1 1/m, beyond steady_cornering_max_curvature_1pm's 0.05): the
    # steady heading would turn the body by ~0.2 rad against the road, its corner farther out
    sharp = np.full(PAR.horizon_steps, 0.1)
    assert PAR.steady_cornering_max_curvature_1pm < 0.1
    x0 = np.array([0.0, LANE_D, 0.0, 5.0])
    ref = np.array([10.0, LANE_D, 0.0, 5.0])
    on = Nmpc(VEH, replace(PAR, backend="fatrop"))
    off = Nmpc(VEH, replace(PAR, backend="fatrop", steady_cornering_cost=False))
    plans = [n.solve(x0, ref, [], D_BOUNDS, curvature=sharp) for n in (on, off)]
    assert all(p.ok for p in plans)
    np.testing.assert_allclose(plans[0].inputs, plans[1].inputs, atol=1e-9)
    # raised above the bend's curvature, the cost applies: another plan
    above = Nmpc(VEH, replace(PAR, backend="fatrop", steady_cornering_max_curvature_1pm=0.2))
    steady = above.solve(x0, ref, [], D_BOUNDS, curvature=sharp)
    assert steady.ok
    assert np.abs(steady.inputs - plans[1].inputs).max() > 1e-3
