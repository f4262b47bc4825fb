"""The fast eq. (13) search (overtake.risk.search: its obstacle cull, windowed search, exact
shortcuts and caches), the cached road-risk rows and columns, the reachable area and the
obstacle shapes give exactly the plain results of overtake.risk.potential
(``brute_force_nearest``, ``road_risk``, ``obstacle_risk``, ...) on many random scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.geometry import RoadVehicle, distance_to_convex, obstacle_shape
from overtake.reachability import reachable_set
from overtake.risk.potential import (
    brute_force_nearest,
    nearest_of,
    obstacle_clearance_m,
    obstacle_risk,
    road_risk,
    safe_points,
    safe_reachable_area,
)
from overtake.risk.search import (
    SafeSetQuery,
    _columns,
    _far_table,
    _Hexagons,
    _open_rows,
    _road_risk_table,
    cull,
    may_be_near,
)
from overtake.snapshot import Direction, Road

EGO = VehicleParams()
RISK = RiskMapParams()
# The scenes pinned below were drawn for the paper's triangle law; under the default
# speed-scaled law the cull test's seed puts a lattice point 4e-4 below the threshold, where
# the dropped shapes' documented ~2e-3 flips it.
RISK_PAPER = RiskMapParams(triangle_model="paper")


def _oracle(query: SafeSetQuery, s_ref: float, d_ref: float) -> tuple[float, float] | None:
    """Eq. (13) by brute force over the query's area, with every one of its shapes."""
    return brute_force_nearest(query.area, query.road, list(query.shapes), query.ego,
                               query.params, s_ref, d_ref)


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


@pytest.mark.slow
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
                assert got == _oracle(query, s_ref, d_ref)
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
        kept = SafeSetQuery(area, road, shapes, EGO, RISK).near.shapes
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


def _scene(rng: np.random.Generator, road: Road, v: float, s0: float, d0: float, n: int
           ) -> tuple[RoadVehicle, ...]:
    """Vehicles around the ego, one of them often right ahead in its lane (a lead)."""
    vehicles = _vehicles(rng, s0, n)
    if rng.random() < 0.7:
        vehicles.append(RoadVehicle("lead", s0 + rng.uniform(4, 25), road.ego_lane_center_d,
                                    rng.normal(0, 0.03), rng.uniform(0, v + 1), 4.5, 1.8,
                                    Direction.SAME))
    return tuple(vehicles)


@pytest.mark.slow
def test_the_search_equals_the_brute_force_argmin_where_its_shortcuts_decide() -> None:
    """Targets right at the lead's clearance (where most points need the exact risk), in the
    area among the obstacles, ahead of it and beside it; bands, wide areas and the sensing
    disc at speed."""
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
                assert got == _oracle(query, s_ref, d_ref)
                found += got is not None
                empty += got is None
    assert found > 100 and empty > 20


@pytest.mark.slow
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
                assert query.nearest(s_ref, d_ref) == _oracle(query, s_ref, d_ref)
                checked += 1
    assert checked == 320


def test_a_point_the_far_distance_from_every_hexagon_is_safe() -> None:
    """What the screen calls far is safe by the risk itself, for any number of hexagons."""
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
    shapes = tuple(obstacle_shape(x, v, EGO, RISK_PAPER) for x in vehicles)
    area = safe_reachable_area(reachable_set(s0, -1.75, 0.0, v, EGO, 10, 0.1), s0, -1.75,
                               road, RISK_PAPER, 0.3)
    query = SafeSetQuery(area, road, shapes, EGO, RISK_PAPER)
    target = (413.9376475579439, -2.1054204735972872)
    assert query.nearest(*target) == _oracle(query, *target) == (414.1, -1.55)


@pytest.mark.slow
def test_a_shape_the_cull_drops_never_changes_the_answer() -> None:
    """The query drops obstacles 12 m from the area; the brute force keeps every one. Scenes
    with vehicles just beyond the cull distance (and some just within it, and some near):
    the same eq. (13) answers, and the same safe points for plots (``full``)."""
    import dataclasses

    RISK = RISK_PAPER  # noqa: N806 (the scenes were drawn for it)

    rng = np.random.default_rng(21)
    road = Road(0.0, 0.0, 0.0, 3.5)
    dropped = found = 0
    for _ in range(60):
        s0, v = float(rng.uniform(0, 500)), float(rng.uniform(0, 22))
        d0 = -1.75 + rng.normal(0, 0.3)
        reach = reachable_set(s0, d0, rng.normal(0, 0.05), v, EGO, 10, 0.1)
        band = None if rng.random() < 0.5 else 0.3
        area = safe_reachable_area(reach, s0, d0, road, RISK, band)
        if area.is_empty:
            continue
        a0, _, a1, _ = area.bounds
        vehicles = _vehicles(rng, s0, int(rng.integers(0, 3)))
        # hexagons whose vertex box is 11.9-13 m ahead of or behind the area's box
        for x in _vehicles(rng, 0.0, int(rng.integers(1, 5))):
            xs = obstacle_shape(x, v, EGO, RISK).vertices[:, 0]
            gap = rng.uniform(11.9, 13.0)
            shift = a1 + gap - xs.min() if rng.random() < 0.5 else a0 - gap - xs.max()
            vehicles.append(dataclasses.replace(x, s_m=x.s_m + shift))
        shapes = tuple(obstacle_shape(x, v, EGO, RISK) for x in vehicles)
        query = SafeSetQuery(area, road, shapes, EGO, RISK)
        dropped += len(shapes) - len(query.near.shapes)
        uncut = safe_points(area, road, list(shapes), EGO, RISK)  # the oracle's safe set
        assert query.full.s_m.tobytes() == uncut.s_m.tobytes()
        assert query.full.d_m.tobytes() == uncut.d_m.tobytes()
        for _ in range(4):
            s_ref = float(rng.uniform(a0 - 5.0, a1 + 30.0))
            d_ref = float(rng.choice([road.ego_lane_center_d, rng.uniform(-3, 3)]))
            got = SafeSetQuery(area, road, shapes, EGO, RISK).nearest(s_ref, d_ref)
            assert got == nearest_of(uncut, s_ref, d_ref)
            found += got is not None
    assert dropped > 100 and found > 150


def test_the_cull_keeps_the_shapes_near_the_area_in_order() -> None:
    """A shape is kept when its vertex box is nearer than 12 m to the area's box (as
    shapely measures box to box) and dropped when farther, the kept ones in order."""
    import dataclasses

    rng = np.random.default_rng(22)
    bounds = (100.0, -3.0, 118.5, 0.4)
    box = shapely.box(*bounds)
    vehicles = [dataclasses.replace(x, s_m=x.s_m + rng.uniform(-30, 30),
                                    d_m=x.d_m + rng.uniform(-15, 15))
                for x in _vehicles(rng, 110.0, 300)]
    shapes = tuple(obstacle_shape(x, 8.0, EGO, RISK) for x in vehicles)
    near = cull(shapes, bounds)
    gap = [box.distance(shapely.box(*shapely.MultiPoint(sh.vertices).bounds)) for sh in shapes]
    assert 20 < sum(g < 12.0 for g in gap) < 280
    kept = [i for i, sh in enumerate(shapes) if any(k is sh for k in near.shapes)]
    assert all(gap[i] < 12.0 + 1e-9 for i in kept)
    assert all(i in kept for i, g in enumerate(gap) if g < 12.0 - 1e-9)
    assert [shapes.index(sh) for sh in near.shapes] == kept  # in order, each once
    for sh, b in zip(near.shapes, near.boxes):
        assert (b.s_min_m, b.d_min_m, b.s_max_m, b.d_max_m) == shapely.MultiPoint(
            sh.vertices).bounds


def test_the_cached_columns_are_the_lattice_columns() -> None:
    """Column stations sliced from the cached blocks are np.arange(i0, i1 + 1) * res."""
    for res in (0.1, 0.25):
        for i0, i1 in ((0, 0), (-5, 7), (1000, 1100), (1023, 1024), (2040, 4100),
                       (-3000, -2990), (123456, 125000), (5, 4)):
            want = np.arange(i0, i1 + 1, dtype=float) * res
            assert _columns(res, i0, i1).tobytes() == want.tobytes()


def test_the_stacked_hexagons_give_each_obstacles_risk_bit_for_bit() -> None:
    """``_Hexagons.add_risk`` (all obstacles' edges in one array) equals the road risk plus
    ``obstacle_risk`` of each, added in order, also inside, on edges and on vertices."""
    rng = np.random.default_rng(23)
    for _ in range(30):
        shapes = [obstacle_shape(x, float(rng.uniform(0, 25)), EGO, RISK)
                  for x in _vehicles(rng, 0.0, int(rng.integers(1, 5)))]
        verts = np.concatenate([sh.vertices for sh in shapes])
        mids = 0.5 * (verts + np.roll(verts, 1, axis=0))
        pts = np.concatenate([rng.uniform([-20, -6], [40, 6], (400, 2)), verts, mids])
        u0 = rng.uniform(0, 5, len(pts))
        want = u0.copy()
        for sh in shapes:
            want = want + obstacle_risk(sh, pts[:, 0], pts[:, 1], RISK)
        hexagons = _Hexagons([tuple(sh.vertices.T.tolist()) for sh in shapes])
        got = hexagons.add_risk(u0, pts[:, 0], pts[:, 1], RISK)
        assert got.tobytes() == want.tobytes()
        assert np.isinf(got).any()  # some points inside


def test_the_distance_kernel_gives_the_first_written_distance() -> None:
    """``distance_to_convex`` through the shared kernel equals it as first written (with
    np.clip), bit for bit, inside, outside and on the boundary."""
    rng = np.random.default_rng(24)
    for x in _vehicles(rng, 0.0, 100):
        v = obstacle_shape(x, float(rng.uniform(0, 25)), EGO, RISK).vertices
        pts = np.concatenate([rng.uniform([-20, -6], [45, 6], (300, 2)), v,
                              0.5 * (v + np.roll(v, 1, axis=0))])
        px, py = pts[:, 0], pts[:, 1]
        ex = (np.concatenate([v[1:, 0], v[:1, 0]]) - v[:, 0])[:, None]
        ey = (np.concatenate([v[1:, 1], v[:1, 1]]) - v[:, 1])[:, None]
        rx, ry = px[None, :] - v[:, 0:1], py[None, :] - v[:, 1:2]
        t = np.clip((rx * ex + ry * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        dx, dy = rx - t * ex, ry - t * ey
        want = np.where(((ex * ry - ey * rx) >= 0.0).all(axis=0), 0.0,
                        np.sqrt((dx * dx + dy * dy).min(axis=0)))
        assert distance_to_convex(v, px, py).tobytes() == want.tobytes()
