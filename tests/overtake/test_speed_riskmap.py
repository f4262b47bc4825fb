"""SafeSetQuery.nearest (its windowed search, exact shortcuts and caches), the cached
road-risk rows, the reachable area and the obstacle shapes give exactly the brute-force or
first-written results (argmin over ``full()``, ``road_risk``, ...) on many random scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.geometry import RoadVehicle, obstacle_shape
from overtake.reachability import reachable_set
from overtake.riskmap import (
    SafeSet,
    SafeSetQuery,
    _open_rows,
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


def test_the_search_equals_the_brute_force_argmin_on_random_scenes() -> None:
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


def test_the_cached_open_rows_are_the_rows_road_risk_leaves_open() -> None:
    """Positions and road risks of the open rows of a band, from the cached row table, are
    np.arange positions and road_risk bit for bit; no open row gives None."""
    for lane in (3.0, 3.5):
        road = Road(5.0, -2.0, 0.3, lane)
        res, off = RISK.grid_resolution_m, road.ego_lane_center_d
        for first, count in ((-400, 900), (-60, 80), (-3, 7), (30, 5), (-700, 3), (2, 1)):
            positions = np.arange(first, first + count, dtype=float) * res + off
            want = road_risk(positions, road, EGO, RISK)
            is_open = want <= RISK.risk_threshold
            rows = _open_rows(road, EGO.width_m, RISK, first, first + count - 1)
            if not is_open.any():
                assert rows is None
                continue
            assert rows is not None
            assert rows.dd.tobytes() == positions[is_open].tobytes()
            assert rows.road_u.tobytes() == want[is_open].tobytes()
            assert rows.d_list == positions[is_open].tolist()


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


def test_the_one_point_frame_transforms_give_the_array_transforms_values() -> None:
    rng = np.random.default_rng(4)
    for heading in (0.0, 0.4, -2.5, math.pi):
        road = Road(17.25, -3.5, heading, 3.5)
        for u, w in rng.uniform(-3000, 3000, (500, 2)):
            s, d = road.to_road(u, w)
            assert road.to_road_point(u, w) == (float(s), float(d))
            x, y = road.to_world(u, w)
            assert road.to_world_point(u, w) == (float(x), float(y))


def _brute_force_nearest(query: SafeSetQuery, s_ref: float, d_ref: float
                         ) -> tuple[float, float] | None:
    """eq. (13) over the whole grid; a fresh query, so nothing is shared with the search."""
    fresh = SafeSetQuery(query.area, query.road, query.shapes, query.ego, query.params)
    return _argmin(fresh.full, s_ref, d_ref)


def _scene(rng: np.random.Generator, road: Road, v: float, s0: float, d0: float, n: int
           ) -> tuple[RoadVehicle, ...]:
    """Vehicles around the ego, one of them often right ahead in its lane (a lead)."""
    vehicles = _vehicles(rng, s0, n)
    if rng.random() < 0.7:
        vehicles.append(RoadVehicle("lead", s0 + rng.uniform(4, 25), road.ego_lane_center_d,
                                    rng.normal(0, 0.03), rng.uniform(0, v + 1), 4.5, 1.8,
                                    Direction.SAME))
    return tuple(vehicles)


def test_the_search_equals_the_brute_force_argmin_where_its_shortcuts_decide() -> None:
    """Targets right at the lead's clearance (where most points need the exact risk), in the
    area among the obstacles, ahead of it and beside it; bands, wide areas and the sensing
    disc at speed."""
    from overtake.riskmap import obstacle_clearance_m

    rng = np.random.default_rng(11)
    clearance = obstacle_clearance_m(RISK)
    found = empty = 0
    for _ in range(50):
        road = Road(0.0, 0.0, 0.0, float(rng.choice([3.0, 3.5])))
        lane = road.ego_lane_center_d
        s0, v = float(rng.uniform(0, 2500)), float(rng.choice([rng.uniform(0, 8), 24.0]))
        d0 = lane + rng.normal(0, 0.3)
        vehicles = _scene(rng, road, v, s0, d0, int(rng.integers(0, 7)))
        shapes = tuple(obstacle_shape(x, v, EGO, RISK) for x in vehicles)
        reach = reachable_set(s0, d0, rng.normal(0, 0.05), v, EGO, 10, 0.1)
        targets = [(s0 + rng.uniform(-15, 60), float(rng.uniform(-4, 4)))]
        targets += [(sh.rear_vertex[0] - clearance + rng.normal(0, 0.05), lane)
                    for sh in shapes if sh.vehicle.vehicle_id == "lead"]
        for band in (None, 0.3):
            query = SafeSetQuery(safe_reachable_area(reach, s0, d0, road, RISK, band), road,
                                 shapes, EGO, RISK)
            if not query.area.is_empty:  # and in the area, near the obstacles
                a0, _, a1, _ = query.area.bounds
                targets += [(float(rng.uniform(a0, a1)), lane + rng.uniform(-0.5, 0.5))
                            for _ in range(2)]
            for s_ref, d_ref in targets:
                got = SafeSetQuery(query.area, road, shapes, EGO, RISK).nearest(s_ref, d_ref)
                assert got == _brute_force_nearest(query, s_ref, d_ref)
                found += got is not None
                empty += got is None
    assert found > 100 and empty > 20


def test_without_its_shortcuts_the_search_still_equals_the_brute_force_argmin() -> None:
    """Shapes not known convex, or a potential too weak on contact, switch the shortcuts
    off; other thresholds change what is far. The answers stay exact."""
    import dataclasses

    rng = np.random.default_rng(12)
    variants = [RiskMapParams(yukawa_amplitude=1e-12), RiskMapParams(risk_threshold=99.0),
                RiskMapParams(risk_threshold=2.0)]
    checked = 0
    for _ in range(40):
        road = Road(0.0, 0.0, 0.0, 3.5)
        s0, v = float(rng.uniform(0, 500)), float(rng.uniform(0, 15))
        vehicles = _scene(rng, road, v, s0, -1.75, int(rng.integers(1, 5)))
        reach = reachable_set(s0, -1.75, 0.0, v, EGO, 10, 0.1)
        for params in (RISK, *variants):
            shapes = tuple(obstacle_shape(x, v, EGO, params) for x in vehicles)
            if params is RISK:
                shapes = tuple(dataclasses.replace(sh, convex=False) for sh in shapes)
            for band in (None, 0.3):
                area = safe_reachable_area(reach, s0, -1.75, road, params, band)
                query = SafeSetQuery(area, road, shapes, EGO, params)
                s_ref, d_ref = s0 + rng.uniform(-5, 30), float(rng.uniform(-3, 1))
                assert query.nearest(s_ref, d_ref) == _brute_force_nearest(query, s_ref, d_ref)
                checked += 1
    assert checked == 320


def test_a_point_the_far_distance_from_every_hexagon_is_safe() -> None:
    """What the screen calls far is safe by the risk itself, for any number of hexagons."""
    from overtake.riskmap import _far_table, _road_risk_table

    road = Road(0.0, 0.0, 0.0, 3.5)
    lo, table = _road_risk_table(road, EGO.width_m, RISK)
    for active, ignored in ((1, 0), (2, 0), (3, 1), (5, 2)):
        far = _far_table(road, EGO.width_m, RISK, active, ignored)
        rows = np.flatnonzero(np.isfinite(far))
        assert rows.size > 20
        # the potential at exactly D (and at the ignore distance) summed with the road's
        d = far[rows]
        u = table[rows] + active * RISK.yukawa_amplitude * np.exp(
            -RISK.yukawa_alpha_per_m * d) / d
        u += ignored * RISK.yukawa_amplitude * np.exp(-RISK.yukawa_alpha_per_m * 6.0) / 6.0
        assert (u <= RISK.risk_threshold).all()
        assert np.isinf(far[~np.isfinite(table)]).all()  # past an edge: never far


def test_obstacle_shapes_are_convex_counter_clockwise_hexagons() -> None:
    rng = np.random.default_rng(13)
    for x in _vehicles(rng, 100.0, 200):
        sh = obstacle_shape(x, float(rng.uniform(0, 25)), EGO, RISK)
        poly = shapely.Polygon(sh.vertices)
        assert sh.convex and poly.is_valid and poly.exterior.is_ccw
        assert poly.convex_hull.area == pytest.approx(poly.area, rel=1e-12)
        assert len(shapely.get_coordinates(poly.convex_hull)) == 7  # all six are corners


def _reference_area(region: shapely.Geometry, ego_s: float, ego_d: float, road: Road,
                    p: RiskMapParams, band: float | None) -> shapely.Geometry:
    """safe_reachable_area as first written: the sensing disc tested vertex by vertex."""
    ring = shapely.get_coordinates(region)
    area = region
    if np.hypot(ring[:, 0] - ego_s, ring[:, 1] - ego_d).max() > p.sensing_radius_m:
        area = region.intersection(
            shapely.Point(ego_s, ego_d).buffer(p.sensing_radius_m, quad_segs=32))
    if band is not None:
        c, half = road.ego_lane_center_d, band + 1e-6
        a0, _, a1, _ = area.bounds
        area = shapely.clip_by_rect(area, a0 - 1.0, c - half, a1 + 1.0, c + half)
    return area


def test_the_safe_reachable_area_is_the_one_of_the_vertex_by_vertex_disc_test() -> None:
    rng = np.random.default_rng(15)
    road = Road(0.0, 0.0, 0.0, 3.5)
    for v in np.linspace(0.0, 30.0, 61):
        s0, d0 = float(rng.uniform(0, 500)), -1.75 + rng.normal(0, 0.5)
        reach = reachable_set(s0, d0, rng.normal(0, 0.3), float(v), EGO, 10, 0.1)
        for band in (None, 0.3, 1.0):
            got = safe_reachable_area(reach, s0, d0, road, RISK, band)
            want = _reference_area(reach, s0, d0, road, RISK, band)
            assert shapely.to_wkb(got) == shapely.to_wkb(want)


def test_a_nearer_point_beyond_the_first_window_beats_the_one_found_in_it() -> None:
    """Obstacles block the lattice near the target: the first window's best lies in a
    corner, farther than the window reaches, and a point beyond the window is nearer."""
    road = Road(0.0, 0.0, 0.0, 3.5)
    s0, v = 407.83448285952903, 5.123174615439636
    vehicles = (
        RoadVehicle("v0", 399.5272536961267, 1.2347981211304253, 3.0540072589986393,
                    6.422919866037602, 5.422786567502365, 1.939490372022818,
                    Direction.ONCOMING),
        RoadVehicle("v1", 404.20313571185864, -1.494121236332643, -0.06667507946747074,
                    9.115705225224719, 5.295813965986595, 1.994157013444241, Direction.SAME),
        RoadVehicle("lead", 431.5348215153325, -1.75, 0.027544820824963855,
                    0.20053651419157917, 4.5, 1.8, Direction.SAME))
    shapes = tuple(obstacle_shape(x, v, EGO, RISK) for x in vehicles)
    area = safe_reachable_area(reachable_set(s0, -1.75, 0.0, v, EGO, 10, 0.1), s0, -1.75,
                               road, RISK, 0.3)
    query = SafeSetQuery(area, road, shapes, EGO, RISK)
    target = (413.9376475579439, -2.1054204735972872)
    assert query.nearest(*target) == _brute_force_nearest(query, *target) == (414.1, -1.55)
