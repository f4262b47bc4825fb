"""The bicycle model: one definition, analytic checks, CasADi and numpy agree."""

import math

import numpy as np
import pytest

from overtake.config import VehicleParams
from overtake.dynamics import InputIndex, StateIndex, casadi_discrete, step

P = VehicleParams()


def test_straight_driving_at_constant_acceleration_matches_the_analytic_solution():
    x = np.array([0.0, 1.0, 0.3, 5.0])
    a, dt, n = 1.5, 0.1, 30
    for _ in range(n):
        x = step(x, [a, 0.0], P, dt)
    t = n * dt
    dist = 5.0 * t + 0.5 * a * t * t
    assert x[StateIndex.X] == pytest.approx(dist * math.cos(0.3), abs=1e-9)
    assert x[StateIndex.Y] == pytest.approx(1.0 + dist * math.sin(0.3), abs=1e-9)
    assert x[StateIndex.PSI] == pytest.approx(0.3)
    assert x[StateIndex.V] == pytest.approx(5.0 + a * t)


@pytest.mark.parametrize("delta", [0.1, -0.3, P.delta_max_rad])
def test_a_constant_turn_follows_the_analytic_circle(delta):
    v, psi0 = 8.0, 0.2
    beta = math.atan(P.l_r_m / P.wheelbase_m * math.tan(delta))
    omega = v / P.wheelbase_m * math.cos(beta) * math.tan(delta)
    radius = v / omega
    x = np.array([0.0, 0.0, psi0, v])
    dt, n = 0.1, 20
    for _ in range(n):
        x = step(x, [0.0, delta], P, dt)
    t = n * dt
    th0, th1 = psi0 + beta, psi0 + beta + omega * t
    assert x[StateIndex.X] == pytest.approx(radius * (math.sin(th1) - math.sin(th0)), abs=1e-5)
    assert x[StateIndex.Y] == pytest.approx(-radius * (math.cos(th1) - math.cos(th0)), abs=1e-5)
    assert x[StateIndex.PSI] == pytest.approx(psi0 + omega * t, abs=1e-9)


def test_casadi_and_numpy_integrate_the_same_equations():
    f = casadi_discrete(P, 0.1)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = np.array([*rng.normal(size=3), rng.uniform(1, 20)])
        u = np.array([rng.uniform(P.a_min_mps2, P.a_max_mps2) * 0.1,
                      rng.uniform(-P.delta_max_rad, P.delta_max_rad)])
        np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), step(x, u, P, 0.1), atol=1e-12)


def test_a_braking_car_stops_and_never_reverses():
    x = np.array([0.0, 0.0, 0.0, 1.0])
    for _ in range(20):
        x = step(x, [P.a_min_mps2, 0.0], P, 0.1)
        assert x[StateIndex.V] >= 0.0
    assert x[StateIndex.V] == 0.0
    assert x[StateIndex.X] == pytest.approx(1.0**2 / (2 * -P.a_min_mps2), abs=1e-9)


def test_indices_are_named():
    assert [i.name for i in StateIndex] == ["X", "Y", "PSI", "V"]
    assert [i.name for i in InputIndex] == ["A", "DELTA"]
