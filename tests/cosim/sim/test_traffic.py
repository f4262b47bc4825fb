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


def test_feed_hands_out_the_eager_arrivals_in_order_whatever_the_chunks() -> None:
    from cosim.sim.traffic import ArrivalFeed, iter_poisson_arrivals

    eager = poisson_arrivals(900, 15, 3, 600, flow_rngs(7)[1])
    # a feed over a practically endless flow: its first 600 s are the same vehicles
    feed = ArrivalFeed(iter_poisson_arrivals(900, 15, 3, 1e12, flow_rngs(7)[1]))
    got = []
    for t_s in (0.0, 0.05, 3.7, 3.7, 60.0, 61.2, 300.0, 599.999):
        chunk = feed.until(t_s)
        assert all(a.depart_s <= t_s for a in chunk)
        got += chunk
    assert tuple(got) == eager[:len(got)] and len(got) == len(eager)
    assert feed.handed_out == len(eager) and not feed.exhausted
    # a bounded flow runs dry at its duration
    short = ArrivalFeed(iter_poisson_arrivals(900, 15, 3, 600, flow_rngs(7)[1]))
    assert tuple(short.until(1e9)) == eager and short.exhausted
    assert ArrivalFeed(iter_poisson_arrivals(0, 15, 3, 600, flow_rngs(7)[1])).exhausted


def test_the_feed_draws_only_what_it_hands_out() -> None:
    from cosim.sim.traffic import ArrivalFeed, iter_poisson_arrivals

    rng = np.random.default_rng(3)
    feed = ArrivalFeed(iter_poisson_arrivals(3600, 15, 2, 1e12, rng))
    assert len(feed.until(100.0)) > 50
    # the stream has given exactly the draws of the arrivals so far plus one ahead: a fresh
    # stream drawing them in the same order lands in the same state
    ref = np.random.default_rng(3)
    n = feed.handed_out + 1
    for _ in range(n):
        ref.exponential(1.0)
        ref.normal(15, 2)
    assert rng.bit_generator.state == ref.bit_generator.state
