"""The bounded SafetyMonitor (exact shapely checks only where a figure can change, corners
only where they are needed, in reused buffers) gives the same figures, bit for bit, as
checking every footprint exactly (the reference below)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from cosim.sim.safety import SafetyMonitor, _Footprints, _rect_row
from overtake.geometry import rectangle
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road

L, W = 4.8, 1.9


def _reference(road: Road, ego: EgoState, vehicles: list[PerceivedVehicle],
               margin: float = 0.5) -> tuple:
    """Every footprint checked exactly: (gap_nearest, gap_lead, gap_onc, ttc, touching)."""
    corners = rectangle(ego.x_m, ego.y_m, ego.psi_rad, L, W)
    ego_fp = shapely.Polygon(corners)
    ego_s, ego_d = road.to_road(corners[:, 0], corners[:, 1])
    ego_s_c = float(road.to_road(ego.x_m, ego.y_m)[0])
    intrusion = max(0.0, float(np.max(ego_d)))
    gap_nearest = gap_lead = gap_onc = ttc = None
    touching = {}
    for v in vehicles:
        v_corners = rectangle(v.x_m, v.y_m, v.psi_rad, v.length_m, v.width_m)
        dist = float(ego_fp.distance(shapely.Polygon(v_corners)))
        gap_nearest = dist if gap_nearest is None else min(gap_nearest, dist)
        ahead = float(road.to_road(v.x_m, v.y_m)[0]) > ego_s_c
        if dist <= 0.0:
            touching[v.vehicle_id] = intrusion > 0.0 or (v.direction is Direction.SAME and ahead)
        if not ahead:
            continue
        if v.direction is Direction.SAME:
            gap_lead = dist if gap_lead is None else min(gap_lead, dist)
            continue
        gap_onc = dist if gap_onc is None else min(gap_onc, dist)
        v_s, v_d = road.to_road(v_corners[:, 0], v_corners[:, 1])
        lateral_gap = max(float(np.min(v_d)) - float(np.max(ego_d)),
                          float(np.min(ego_d)) - float(np.max(v_d)))
        closing = ego.v_mps + v.v_mps
        if lateral_gap <= margin and closing > 0.0:
            t = max(0.0, float(np.min(v_s)) - float(np.max(ego_s))) / closing
            ttc = t if ttc is None else min(ttc, t)
    return gap_nearest, gap_lead, gap_onc, ttc, touching, intrusion


def _scene(rng: np.random.Generator, road: Road, k: int) -> tuple:
    s0 = rng.uniform(0.0, 2900.0)
    d0 = rng.uniform(-3.0, 3.0)
    ex, ey = road.to_world(s0, d0)
    ego = EgoState(float(ex), float(ey), road.heading_rad + rng.normal(0.0, 0.3),
                   float(rng.uniform(0.0, 20.0)))
    vehicles = []
    for i in range(k):
        scale = rng.choice([3.0, 8.0, 40.0, 400.0])
        s, d = s0 + rng.normal(0.0, scale), rng.choice([-1.75, 1.75]) + rng.normal(0.0, 0.8)
        x, y = road.to_world(s, d)
        oncoming = bool(rng.random() < 0.5)
        psi = road.heading_rad + (math.pi if oncoming else 0.0) + rng.normal(0.0, 0.2)
        vehicles.append(PerceivedVehicle(
            f"v{i}", float(x), float(y), psi, float(rng.uniform(-1.0, 25.0)),
            float(rng.uniform(3.0, 12.0)), float(rng.uniform(1.5, 2.6)),
            Direction.ONCOMING if oncoming else Direction.SAME))
    return ego, vehicles


def _assert_exact(monitor: SafetyMonitor, road: Road, step: int, ego: EgoState,
                  vehicles: list[PerceivedVehicle]) -> None:
    got = monitor.update(step * 0.1, ego, vehicles)
    gap_nearest, gap_lead, gap_onc, ttc, touching, intrusion = _reference(road, ego, vehicles)
    assert (got.gap_nearest_m, got.gap_lead_m, got.gap_oncoming_m, got.ttc_oncoming_s,
            got.intrusion_m) == (gap_nearest, gap_lead, gap_onc, ttc, intrusion)
    assert got.in_contact == tuple(sorted(touching))


@pytest.mark.slow
def test_bounded_checks_match_exact_checks_bit_for_bit() -> None:
    rng = np.random.default_rng(2026)
    for heading in (0.0, 0.7, -2.9):
        road = Road(origin_x_m=120.5, origin_y_m=-33.25, heading_rad=heading)
        monitor = SafetyMonitor(road, L, W, 0.1)
        for step in range(1500):
            ego, vehicles = _scene(rng, road, int(rng.integers(0, 12)))
            _assert_exact(monitor, road, step, ego, vehicles)


def test_footprint_corners_and_polygons_are_rectangles_bit_for_bit() -> None:
    # rectangle's matmul may round like fused multiply-adds: the batch must match it exactly
    rng = np.random.default_rng(7)
    for n in range(1, 13):
        footprints = _Footprints(n, (n + 1) // 2)
        for _ in range(200):
            poses = [(float(rng.uniform(-5e3, 5e3)), float(rng.uniform(-5e3, 5e3)),
                      float(rng.uniform(-7.0, 7.0)), float(rng.uniform(0.1, 20.0)),
                      float(rng.uniform(0.1, 4.0))) for _ in range(n)]
            rows: list[float] = []
            for x, y, psi, length, width in poses:
                rows += _rect_row(x, y, math.cos(psi), math.sin(psi), 0.5 * length, 0.5 * width)
            corners = footprints.compute(rows)
            expected = np.stack([rectangle(*pose) for pose in poses])
            assert corners == expected.reshape(n, 8).tolist()
            polygons = shapely.polygons(expected[:footprints.m])
            assert (shapely.get_coordinates(footprints.polygons).tobytes()
                    == shapely.get_coordinates(polygons).tobytes())


def test_dense_traffic_around_the_ego_matches_exact_checks() -> None:
    # many vehicles within a few metres: many exact distances in one shapely call, contacts
    rng = np.random.default_rng(11)
    road = Road(origin_x_m=-7.0, origin_y_m=3.0, heading_rad=0.3)
    monitor = SafetyMonitor(road, L, W, 0.1)
    for step in range(300):
        ego, vehicles = _scene(rng, road, 0)
        s0, d0 = road.to_road(ego.x_m, ego.y_m)
        for i in range(int(rng.integers(4, 20))):
            x, y = road.to_world(s0 + rng.normal(0.0, 6.0), d0 + rng.normal(0.0, 3.0))
            oncoming = bool(rng.random() < 0.5)
            vehicles.append(PerceivedVehicle(
                f"d{i}", float(x), float(y), float(rng.uniform(-math.pi, math.pi)),
                float(rng.uniform(0.0, 20.0)), float(rng.uniform(3.0, 8.0)), 1.8,
                Direction.ONCOMING if oncoming else Direction.SAME))
        _assert_exact(monitor, road, step, ego, vehicles)


def test_ttc_of_an_oncoming_car_far_ahead_in_the_ego_path_matches_exact_checks() -> None:
    # nearer cars set every gap, so only the TTC needs the far car's corners
    road = Road(origin_x_m=0.0, origin_y_m=0.0, heading_rad=0.0)
    monitor = SafetyMonitor(road, L, W, 0.1)
    near = [PerceivedVehicle("lead", 20.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME),
            PerceivedVehicle("passing", 60.0, 1.75, math.pi, 20.0, 4.5, 1.8, Direction.ONCOMING)]
    for step, (d_far, psi) in enumerate([(-1.75, math.pi), (-0.4, math.pi + 0.1),
                                         (0.9, math.pi), (1.75, math.pi), (3.0, 2.0)]):
        far = PerceivedVehicle("far", 600.0, d_far, psi, 20.0, 4.5, 1.8, Direction.ONCOMING)
        _assert_exact(monitor, road, step, EgoState(0.0, -1.75, 0.05, 15.0), [*near, far])
    far = PerceivedVehicle("far", 600.0, -1.75, math.pi, 20.0, 4.5, 1.8, Direction.ONCOMING)
    got = monitor.update(9.9, EgoState(0.0, -1.75, 0.0, 15.0), [*near, far])
    assert got.ttc_oncoming_s == pytest.approx((600.0 - 2.25 - 2.4) / 35.0)
    # the passing car's corner, 1.65 m across from the ego's
    assert got.gap_oncoming_m == pytest.approx(math.hypot(60.0 - 2.25 - 2.4, 1.65))


def test_zero_length_vehicle_matches_exact_checks() -> None:
    # its ring closes on its own: shapely keeps it at four points
    road = Road(origin_x_m=0.0, origin_y_m=0.0, heading_rad=0.0)
    monitor = SafetyMonitor(road, L, W, 0.1)
    ego = EgoState(0.0, -1.75, 0.1, 10.0)
    for step, x in enumerate([1.0, 2.0, 2.5, 3.0, 8.0]):
        _assert_exact(monitor, road, step, ego, [
            PerceivedVehicle("dot", x, -1.75, 0.3, 0.0, 0.0, 1.0, Direction.SAME),
            PerceivedVehicle("car", 9.0, -1.0, 0.0, 0.0, 4.5, 1.8, Direction.SAME)])


def test_vehicles_given_as_a_generator_count_as_the_same_list() -> None:
    rng = np.random.default_rng(3)
    road = Road(origin_x_m=0.0, origin_y_m=0.0, heading_rad=1.1)
    from_list, from_generator = SafetyMonitor(road, L, W, 0.1), SafetyMonitor(road, L, W, 0.1)
    for step in range(200):
        ego, vehicles = _scene(rng, road, int(rng.integers(0, 8)))
        assert (from_generator.update(step * 0.1, ego, (v for v in vehicles))
                == from_list.update(step * 0.1, ego, vehicles))
    assert from_generator.summary() == from_list.summary()
