"""The ring search of SafeSetQuery.nearest and its cached road-risk rows give exactly the
brute-force results (argmin over ``full()``, ``road_risk``) on many random scenes."""

from __future__ import annotations

import math

import numpy as np

from overtake.config import RiskMapParams, VehicleParams
from overtake.geometry import RoadVehicle, obstacle_shape
from overtake.reachability import reachable_set
from overtake.riskmap import (
    SafeSet,
    SafeSetQuery,
    _road_risk_rows,
    road_risk,
    safe_reachable_area,
)
from overtake.snapshot import Direction, Road

EGO = VehicleParams()
RISK = RiskMapParams()


def _argmin(safe: SafeSet, s_ref: float, d_ref: float) -> tuple[float, float] | None:
    if safe.empty:
        return None
    i = int(np.argmin((safe.s_m - s_ref) ** 2 + (safe.d_m - d_ref) ** 2))
    return float(safe.s_m[i]), float(safe.d_m[i])


def _vehicles(rng: np.random.Generator, s0: float, n: int) -> list[RoadVehicle]:
    out = []
    for i in range(n):
        same = rng.random() < 0.5
        out.append(RoadVehicle(
            f"v{i}", s0 + rng.uniform(-12, 25), (-1.75 if same else 1.75) + rng.normal(0, 0.4),
            rng.normal(0, 0.08) + (0.0 if same else math.pi), rng.uniform(0, 20),
            rng.uniform(3.5, 12.0), rng.uniform(1.6, 2.6),
            Direction.SAME if same else Direction.ONCOMING))
    return out


def test_ring_search_equals_the_brute_force_argmin() -> None:
    rng = np.random.default_rng(7)
    found = empty = 0
    for _ in range(120):
        road = Road(0.0, 0.0, 0.0, float(rng.choice([3.0, 3.5, 3.75])))
        s0, d0 = float(rng.uniform(0, 500)), road.ego_lane_center_d + rng.normal(0, 0.6)
        v = float(rng.uniform(0, 22))
        shapes = tuple(obstacle_shape(x, v, EGO, RISK) for x in _vehicles(
            rng, s0, int(rng.integers(0, 5))))
        reach = reachable_set(s0, d0, rng.normal(0, 0.1), v, EGO, 10, 0.1)
        for band in (None, 0.3, 1.0):
            query = SafeSetQuery(safe_reachable_area(reach, s0, d0, road, RISK, band), road,
                                 shapes, EGO, RISK)
            for _ in range(3):
                s_ref = s0 + rng.uniform(-10, 60)
                d_ref = float(rng.choice([road.ego_lane_center_d, rng.uniform(-4, 4)]))
                fresh = SafeSetQuery(query.area, road, shapes, EGO, RISK)
                got = fresh.nearest(s_ref, d_ref)
                assert got == _argmin(query.full, s_ref, d_ref)
                found += got is not None
                empty += got is None
    assert found > 100 and empty > 20  # both outcomes exercised


def test_cached_road_risk_rows_equal_road_risk() -> None:
    for lane in (3.0, 3.5):
        road = Road(5.0, -2.0, 0.3, lane)
        res, off = RISK.grid_resolution_m, road.ego_lane_center_d
        for first, count in ((-400, 900), (-60, 80), (-3, 7), (30, 5), (-700, 3)):
            rows = np.arange(first, first + count, dtype=float)
            want = road_risk(rows * res + off, road, EGO, RISK)
            got = _road_risk_rows(road, EGO.width_m, RISK, first, count)
            assert got.tobytes() == want.tobytes()


def test_the_pre_cull_never_drops_a_shape_the_query_keeps() -> None:
    from overtake.riskmap import may_be_near

    rng = np.random.default_rng(3)
    road = Road(0.0, 0.0, 0.0, 3.5)
    dropped = 0
    for _ in range(300):
        s0, v = float(rng.uniform(0, 500)), float(rng.uniform(0, 22))
        reach = reachable_set(s0, -1.75, rng.normal(0, 0.1), v, EGO, 10, 0.1)
        area = safe_reachable_area(reach, s0, -1.75, road, RISK,
                                   None if rng.random() < 0.5 else 0.3)
        vehicles = _vehicles(rng, s0 + rng.uniform(-40, 40), 6)
        shapes = tuple(obstacle_shape(x, v, EGO, RISK) for x in vehicles)
        kept = SafeSetQuery(area, road, shapes, EGO, RISK)._near
        for x, shape in zip(vehicles, shapes):
            if not may_be_near(x, v, EGO, RISK, area.bounds):
                dropped += 1
                assert all(sh is not shape for sh in kept)
    assert dropped > 100


def test_to_road_point_equals_road_to_road() -> None:
    from overtake.geometry import to_road_point

    rng = np.random.default_rng(4)
    for heading in (0.0, 0.4, -2.5, math.pi):
        road = Road(17.25, -3.5, heading, 3.5)
        for x, y in rng.uniform(-3000, 3000, (500, 2)):
            s, d = road.to_road(x, y)
            assert to_road_point(road, x, y) == (float(s), float(d))


def test_to_world_point_equals_road_to_world() -> None:
    from overtake.geometry import to_world_point

    rng = np.random.default_rng(5)
    for heading in (0.0, 0.4, -2.5, math.pi):
        road = Road(17.25, -3.5, heading, 3.5)
        for s, d in rng.uniform(-3000, 3000, (500, 2)):
            x, y = road.to_world(s, d)
            assert to_world_point(road, s, d) == (float(x), float(y))
