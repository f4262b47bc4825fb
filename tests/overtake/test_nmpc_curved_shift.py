"""The warm start's last stage in a curved road's frame (``Nmpc._shift`` with a curvature)."""

from __future__ import annotations

import numpy as np

from overtake import dynamics
from overtake.config import VehicleParams


def test_the_float_step_is_the_curvilinear_rk4_step() -> None:
    """The float copy of the curvilinear model agrees with ``dynamics.rk4`` (which the
    NMPC's model is built from) on both bend directions, off the path and at speed."""
    veh = VehicleParams()
    rng = np.random.default_rng(5)
    for _ in range(200):
        state = np.array([rng.uniform(0, 500), rng.uniform(-3, 3), rng.uniform(-0.3, 0.3),
                          rng.uniform(0, 25)])
        control = (float(rng.uniform(-6, 3)), float(rng.uniform(-0.4, 0.4)))
        kappa = float(rng.uniform(-0.1, 0.1))
        want = dynamics.rk4(state, np.array(control), veh, 0.1, curvature=kappa)
        got = dynamics.curvilinear_step_floats(state, control, kappa, veh, 0.1)
        assert np.abs(np.asarray(got) - want).max() < 1e-12


def test_a_steady_corner_stays_on_its_circle() -> None:
    """At the steady steering angle of a bend, relative heading -beta and the lane's offset,
    the step keeps d and the relative heading (the plain model would turn the heading by
    kappa v dt against the frame)."""
    veh = VehicleParams()
    kappa, d, v = 1.0 / 200.0, -1.6, 14.0
    lane = kappa / (1.0 - kappa * d)
    delta = float(np.arctan(veh.wheelbase_m * lane / np.sqrt(
        1.0 - (veh.l_r_m * lane) ** 2)))  # tan(delta) cos(beta) / L = lane curvature
    beta = float(np.arctan(veh.l_r_m / veh.wheelbase_m * np.tan(delta)))
    out = dynamics.curvilinear_step_floats(np.array([10.0, d, -beta, v]), (0.0, delta), kappa,
                                           veh, 0.1)
    assert abs(out[1] - d) < 1e-9 and abs(out[2] + beta) < 1e-9
    plain = dynamics.step_floats(np.array([10.0, d, -beta, v]), (0.0, delta), veh, 0.1, 1)
    assert abs(plain[2] - (-beta + v * lane * 0.1)) < 1e-12
