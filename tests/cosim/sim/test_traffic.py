"""Seeded Poisson arrivals (pure numpy)."""

from __future__ import annotations

import numpy as np

from cosim.sim.traffic import MIN_FLOW_SPEED_MPS, flow_rngs, poisson_arrivals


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


def test_prefill_is_stationary_traffic_with_safe_gaps() -> None:
    from cosim.sim.traffic import Occupant, prefill, prefill_rngs, safe_gap_m

    lane_m, length_m = 3000.0, 4.5
    ego = Occupant(front_pos_m=1000.0, length_m=4.8, speed_mps=0.0)
    counts = []
    for seed in range(20):
        cars = prefill(300.0, 15.0, 2.0, lane_m, length_m, prefill_rngs(seed)[1], (ego,))
        assert cars == prefill(300.0, 15.0, 2.0, lane_m, length_m, prefill_rngs(seed)[1], (ego,))
        fronts = [c.front_pos_m for c in cars]
        assert fronts == sorted(fronts, reverse=True)
        assert all(length_m <= f <= lane_m for f in fronts)
        everyone = sorted([(c.front_pos_m, length_m, c.speed_mps) for c in cars]
                          + [(ego.front_pos_m, ego.length_m, ego.speed_mps)], reverse=True)
        for (f_lead, l_lead, v_lead), (f_fol, _, v_fol) in zip(everyone, everyone[1:]):
            assert f_lead - l_lead - f_fol >= safe_gap_m(v_fol, v_lead) - 1e-9
        counts.append(len(cars))
    # density q / v = 300 veh/h / 15 m/s = 5.6 veh/km: ~16.7 on 3 km (a few lost near the ego)
    assert 14.0 < np.mean(counts) < 18.0
    assert prefill(0.0, 15.0, 2.0, lane_m, length_m, prefill_rngs(0)[1]) == ()
