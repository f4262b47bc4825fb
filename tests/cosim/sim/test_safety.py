"""Footprint safety metrics on tiny hand-made scenes (no SUMO)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.sim.safety import SafetyMonitor
from cosim.sim.world import SumoCollision
from overtake.geometry import footprint
from overtake.geometry import rectangle as footprint_corners
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road

ROAD = Road(origin_x_m=0.0, origin_y_m=0.0, heading_rad=0.0)
DT = 0.1
L, W = 4.8, 1.9


def _veh(vid: str, x: float, y: float, psi: float = 0.0, v: float = 0.0,
         length: float = 4.0, width: float = 2.0,
         direction: Direction = Direction.SAME) -> PerceivedVehicle:
    return PerceivedVehicle(vid, x, y, psi, v, length, width, direction)


def _monitor() -> SafetyMonitor:
    return SafetyMonitor(ROAD, L, W, DT)


def test_footprint_corners_rotated() -> None:
    corners = footprint_corners(1.0, 2.0, math.pi / 2, 4.0, 2.0)
    xs, ys = corners[:, 0], corners[:, 1]
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == pytest.approx((0.0, 2.0, 0.0, 4.0))
    assert footprint(0, 0, 0.3, 4.0, 2.0).area == pytest.approx(8.0)


def test_overlap_counted_once_per_contact() -> None:
    m = _monitor()
    ego = EgoState(0.0, -1.75, 0.0, 0.0)
    # x of the other car per step: overlap (|dx| < 4.4) for steps 1-3, apart, overlap again 6-7
    xs = [10.0, 4.0, 2.0, 0.0, 9.0, 9.0, 3.0, 1.0, 9.0]
    for k, x in enumerate(xs):
        step = m.update(k * DT, ego, [_veh("car", x, -1.75)])
        assert (step.in_contact == ("car",)) == (abs(x) < 4.4)
    s = m.summary()
    assert s.collisions == 2
    assert [(c.vehicle_id, c.t_start_s, c.t_end_s) for c in s.contacts] == [
        ("car", pytest.approx(0.1), pytest.approx(0.3)),
        ("car", pytest.approx(0.6), pytest.approx(0.7)),
    ]
    assert s.min_distance_m == 0.0


def test_contact_still_open_at_the_end_is_counted() -> None:
    m = _monitor()
    ego = EgoState(0.0, -1.75, 0.0, 0.0)
    for k in range(3):
        m.update(k * DT, ego, [_veh("a", 1.0, -1.75), _veh("b", 30.0, -1.75)])
    s = m.summary()
    assert s.collisions == 1 and s.contacts[0].vehicle_id == "a"


def test_distance_exact_for_axis_aligned_boxes() -> None:
    m = _monitor()
    ego = EgoState(0.0, -1.75, 0.0, 5.0)
    step = m.update(0.0, ego, [_veh("ahead", 10.0, -1.75)])
    assert step.gap_nearest_m == pytest.approx(10.0 - 2.4 - 2.0)
    assert step.gap_lead_m == pytest.approx(5.6)
    assert step.gap_oncoming_m is None
    step = m.update(0.1, ego, [_veh("diag", 10.0, 5.0)])
    dy = (5.0 - 1.0) - (-1.75 + 0.95)
    assert step.gap_nearest_m == pytest.approx(math.hypot(5.6, dy))
    assert m.summary().min_distance_m == pytest.approx(5.6)


def test_no_vehicles_gives_none() -> None:
    m = _monitor()
    m.update(0.0, EgoState(0.0, -1.75, 0.0, 5.0), [])
    s = m.summary()
    assert s.min_distance_m is None and s.min_ttc_oncoming_s is None
    assert s.collisions == 0 and s.time_in_opposite_lane_s == 0.0


def test_intrusion_of_a_footprint_straddling_the_centre_line() -> None:
    m = _monitor()
    ego = EgoState(0.0, -0.5, 0.0, 10.0)  # footprint d in [-1.45, 0.45]
    for k in range(5):
        step = m.update(k * DT, ego, [], accel_mps2=-3.0 if k == 2 else 1.0, steer_rad=0.1)
        assert step.intrusion_m == pytest.approx(0.45)
    # back in lane: no more time or intrusion
    m.update(0.5, EgoState(0.0, -1.75, 0.0, 10.0), [])
    s = m.summary()
    assert s.time_in_opposite_lane_s == pytest.approx(0.5)
    assert s.max_intrusion_m == pytest.approx(0.45)
    assert s.intrusion_integral_m_s == pytest.approx(0.45 * 0.5)
    assert s.max_abs_accel_mps2 == 3.0 and s.max_abs_steer_rad == 0.1


def test_intrusion_of_a_rotated_footprint() -> None:
    m = _monitor()
    psi = 0.2
    m.update(0.0, EgoState(0.0, -1.75, psi, 10.0), [])
    corner_d = -1.75 + 0.5 * L * math.sin(psi) + 0.5 * W * math.cos(psi)
    assert m.summary().max_intrusion_m == pytest.approx(max(0.0, corner_d))


def test_initial_state_does_not_count_time() -> None:
    m = _monitor()
    m.update(0.0, EgoState(0.0, 0.0, 0.0, 0.0), [], count_time=False)
    s = m.summary()
    assert s.time_in_opposite_lane_s == 0.0 and s.max_intrusion_m == pytest.approx(0.95)


def test_road_frame_is_used_for_a_rotated_road() -> None:
    road = Road(origin_x_m=5.0, origin_y_m=5.0, heading_rad=math.pi / 2)  # northbound
    m = SafetyMonitor(road, L, W, DT)
    # centre line x = 5; the ego lane is to the right (x > 5); d > 0 is x < 5
    m.update(0.0, EgoState(5.5, 20.0, math.pi / 2, 10.0), [])
    assert m.summary().max_intrusion_m == pytest.approx(0.45)


def test_ttc_for_a_head_on_approach() -> None:
    m = _monitor()
    ego = EgoState(0.0, 1.75, 0.0, 10.0)  # in the opposite lane
    onc = _veh("onc", 100.0, 1.75, math.pi, 15.0, 4.5, 1.8, Direction.ONCOMING)
    step = m.update(0.0, ego, [onc])
    gap = 100.0 - 2.4 - 2.25
    assert step.ttc_oncoming_s == pytest.approx(gap / 25.0)
    assert step.gap_oncoming_m == pytest.approx(gap)
    assert m.summary().min_ttc_oncoming_s == pytest.approx(gap / 25.0)


def test_no_ttc_when_in_own_lane_or_passed() -> None:
    m = _monitor()
    onc = _veh("onc", 50.0, 1.75, math.pi, 15.0, 4.5, 1.8, Direction.ONCOMING)
    step = m.update(0.0, EgoState(0.0, -1.75, 0.0, 10.0), [onc])
    assert step.ttc_oncoming_s is None  # 3.5 m apart laterally: 1.85 m clear > 0.5 m margin
    behind = _veh("onc", -20.0, 1.75, math.pi, 15.0, 4.5, 1.8, Direction.ONCOMING)
    step = m.update(0.1, EgoState(0.0, 1.75, 0.0, 10.0), [behind])
    assert step.ttc_oncoming_s is None and step.gap_oncoming_m is None
    assert m.summary().min_ttc_oncoming_s is None


def test_ttc_lateral_margin() -> None:
    onc = _veh("onc", 50.0, 1.75, math.pi, 15.0, 4.5, 1.8, Direction.ONCOMING)
    # ego footprint top at d = -0.2 + 0.95 = 0.75; oncoming bottom at 0.85: 0.1 m clear
    near = SafetyMonitor(ROAD, L, W, DT, ttc_lateral_margin_m=0.2)
    assert near.update(0.0, EgoState(0.0, -0.2, 0.0, 10.0), [onc]).ttc_oncoming_s is not None
    strict = SafetyMonitor(ROAD, L, W, DT, ttc_lateral_margin_m=0.05)
    assert strict.update(0.0, EgoState(0.0, -0.2, 0.0, 10.0), [onc]).ttc_oncoming_s is None


def test_sumo_collisions_counted_per_distinct_contact() -> None:
    m = _monitor()
    ego = EgoState(0.0, -1.75, 0.0, 0.0)
    hit = SumoCollision("onc", "ego", "collision", "westbound_0", 10.0)
    other = SumoCollision("a", "b", "collision", "eastbound_0", 5.0)
    sequence = [[hit], [hit], [hit, other], [], [hit]]
    for k, cols in enumerate(sequence):
        m.update(k * DT, ego, [], sumo_collisions=cols)
    s = m.summary()
    assert s.sumo_collisions_ego == 2
    assert s.sumo_collisions_total == 3


def test_off_road_counts_each_corner_against_the_width_at_its_station() -> None:
    """A lane narrowing from 3.5 to 2.5 m at station 100: with the ego's centre 1 m before it
    at d = -2.0, its front corners (2.4 m ahead, 2.95 m right of the centre line) are 0.45 m
    beyond the narrow lane's edge, though inside the wide lane at the centre's station."""
    from overtake.refpath import RefPath

    x = np.array([0.0, 100.0, 300.0])
    path = RefPath.from_polyline(x, np.zeros(3), np.array([3.5, 2.5, 2.5]),
                                 np.full(3, 25.0))
    road = Road(0.0, 0.0, 0.0, 3.5, 300.0, 25.0, path=path)
    m = SafetyMonitor(road, L, W, DT)
    m.update(0.0, EgoState(99.0, -2.0, 0.0, 10.0), [], count_time=False)
    assert m.summary().max_off_road_m == pytest.approx(2.0 + 0.5 * W - 2.5, abs=1e-9)
    # in the wide stretch, the same offset is on the road
    wide = SafetyMonitor(road, L, W, DT)
    wide.update(0.0, EgoState(50.0, -2.0, 0.0, 10.0), [], count_time=False)
    assert wide.summary().max_off_road_m <= 0.0
