"""The NMPC in a curved road's frame: the curvilinear bicycle with the path's curvature per
stage, on every backend."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from overtake.config import NmpcParams, VehicleParams
from overtake.dynamics import StateIndex, rk4
from overtake.nmpc import Nmpc

VEH = VehicleParams()
PAR = NmpcParams()
D_BOUNDS = (-3.5 + VEH.width_m / 2, 3.5 - VEH.width_m / 2)
X0 = np.array([0.0, -1.75, 0.0, 10.0])
X_REF = np.array([10.0, -1.75, 0.0, 10.0])
KAPPA = 1.0 / 150.0  # [1/m] a left bend of 150 m radius


@pytest.fixture(scope="module", params=["fatrop_c", "fatrop", "ipopt"])
def nmpc(request: pytest.FixtureRequest) -> Nmpc:
    return Nmpc(VEH, replace(PAR, backend=request.param))


def test_on_a_bend_the_plan_steers_into_it_and_keeps_the_lane(nmpc: Nmpc) -> None:
    nmpc.reset()
    res = nmpc.solve(X0, X_REF, [], D_BOUNDS,
                     curvature=np.full(PAR.horizon_steps, KAPPA))
    assert res.ok, res.solver_message
    # the lane centre on a left bend: radius R - d = 151.75 m, so tan(delta) ~ L / 151.75
    # once settled; the plan turns left and stays near the lane centre
    steady = math.atan(VEH.wheelbase_m / (1.0 / KAPPA + 1.75))
    assert res.inputs[-3:, 1].mean() == pytest.approx(steady, rel=0.35)
    assert np.abs(res.states[:, StateIndex.Y] + 1.75).max() < 0.1
    # the plan obeys the curvilinear model it was given
    for k in range(PAR.horizon_steps):
        nxt = rk4(res.states[k], res.inputs[k], VEH, PAR.step_s, curvature=KAPPA)
        np.testing.assert_allclose(nxt, res.states[k + 1], atol=1e-5)


def test_zero_curvature_gives_the_straight_plan(nmpc: Nmpc) -> None:
    nmpc.reset()
    straight = nmpc.solve(X0, X_REF, [], D_BOUNDS)
    nmpc.reset()
    zero = nmpc.solve(X0, X_REF, [], D_BOUNDS, curvature=np.zeros(PAR.horizon_steps))
    assert straight.ok and zero.ok
    np.testing.assert_allclose(zero.inputs, straight.inputs, atol=1e-6)
    np.testing.assert_allclose(zero.states, straight.states, atol=1e-6)
    # and a straight plan on the bend would leave the lane: the curvature matters
    nmpc.reset()
    bend = nmpc.solve(X0, X_REF, [], D_BOUNDS, curvature=np.full(PAR.horizon_steps, KAPPA))
    assert bend.inputs[:, 1].mean() > straight.inputs[:, 1].mean() + 0.005
