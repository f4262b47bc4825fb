"""Seeded Poisson arrivals (pure numpy)."""

from __future__ import annotations

import numpy as np

from cosim.traffic import MIN_FLOW_SPEED_MPS, flow_rngs, poisson_arrivals


def test_same_seed_same_arrivals() -> None:
    a = poisson_arrivals(600, 15, 3, 300, flow_rngs(4)[1])
    b = poisson_arrivals(600, 15, 3, 300, flow_rngs(4)[1])
    c = poisson_arrivals(600, 15, 3, 300, flow_rngs(5)[1])
    assert a == b
    assert a != c


def test_rate_interarrival_and_speeds() -> None:
    arrivals = poisson_arrivals(720, 15, 2, 3600 * 5, np.random.default_rng(0))
    times = np.array([a.depart_s for a in arrivals])
    assert np.all(np.diff(times) > 0) and times[-1] < 3600 * 5
    assert abs(len(arrivals) / 5 - 720) < 720 * 0.05  # Poisson: sd ~ sqrt(3600) per 5 h
    assert abs(np.mean(np.diff(times)) - 5.0) < 0.25
    speeds = np.array([a.speed_mps for a in arrivals])
    assert abs(speeds.mean() - 15) < 0.2 and abs(speeds.std() - 2) < 0.2


def test_speeds_clipped_and_zero_flow() -> None:
    arrivals = poisson_arrivals(3600, 0.5, 5, 600, np.random.default_rng(1))
    assert min(a.speed_mps for a in arrivals) == MIN_FLOW_SPEED_MPS
    assert poisson_arrivals(0, 10, 1, 600, np.random.default_rng(1)) == ()


def test_flow_streams_are_independent() -> None:
    same, oncoming = flow_rngs(0)
    a = poisson_arrivals(600, 15, 3, 300, same)
    b = poisson_arrivals(600, 15, 3, 300, oncoming)
    assert a != b
    # The oncoming stream does not depend on how much the same-direction one consumed.
    _, oncoming_again = flow_rngs(0)
    assert poisson_arrivals(600, 15, 3, 300, oncoming_again) == b
