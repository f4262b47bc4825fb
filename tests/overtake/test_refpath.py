"""The curved reference path and its curvilinear frame (overtake.refpath)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from overtake.refpath import SMOOTH_KNOT_M, SMOOTH_REACH_M, RefPath
from overtake.snapshot import Road


def _arc(radius_m: float, angle_rad: float, n: int = 300) -> RefPath:
    th = np.linspace(0.0, angle_rad, n)
    return RefPath.from_polyline(radius_m * np.sin(th), radius_m * (1.0 - np.cos(th)),
                                 np.full(n, 3.5), np.full(n, 25.0))


def _winding() -> RefPath:
    """Straight, left bend, right bend: curvature of both signs and changes of it."""
    s = np.linspace(0.0, 600.0, 601)
    kappa = np.where(s < 100, 0.0, np.where(s < 300, 1 / 150.0, np.where(s < 450, -1 / 120.0,
                                                                          0.0)))
    theta = np.concatenate([[0.0], np.cumsum(kappa[:-1])])
    x = np.concatenate([[0.0], np.cumsum(np.cos(theta[:-1]))])
    y = np.concatenate([[0.0], np.cumsum(np.sin(theta[:-1]))])
    return RefPath.from_polyline(x, y, np.full(s.size, 3.5), np.full(s.size, 25.0))


def test_projection_round_trip_on_a_winding_path() -> None:
    path = _winding()
    rng = np.random.default_rng(0)
    s = rng.uniform(0.0, path.length_m, 2000)
    d = rng.uniform(-7.0, 7.0, 2000)  # both lanes and beyond, on both sides of the bends
    x, y = path.to_world(s, d)
    s2, d2 = path.to_road(x, y)
    assert np.abs(s2 - s).max() < 1e-9 and np.abs(d2 - d).max() < 1e-9
    # the scalar methods give the same
    for i in range(0, 2000, 97):
        assert path.to_road_point(x[i], y[i]) == pytest.approx((s2[i], d2[i]), abs=1e-9)
        assert path.to_world_point(s[i], d[i]) == pytest.approx((x[i], y[i]), abs=1e-9)


def test_circle_arc_curvature_heading_and_offsets() -> None:
    radius = 100.0
    path = _arc(radius, 1.5)
    assert path.length_m == pytest.approx(radius * 1.5, rel=1e-3)
    # away from the ends (within the rounding's reach of one it meets the polyline's
    # straight extension): 1/R within 0.1 %
    s_mid = 0.5 * (path.s_m[:-1] + path.s_m[1:])
    reach = SMOOTH_REACH_M
    mid = path.curvature_1pm[(s_mid > reach) & (s_mid < path.length_m - reach)]
    assert np.abs(mid - 1.0 / radius).max() < 1e-3 / radius
    s = np.array([20.0, 75.0, 130.0])
    assert path.heading_at(s) == pytest.approx(s / radius, abs=1e-3)
    # d is the distance from the arc: a point at radius R - d from the centre (0, R)
    x, y = path.to_world(s, np.array([3.0, -2.0, 5.0]))
    assert np.hypot(x, y - radius) == pytest.approx(radius - np.array([3.0, -2.0, 5.0]),
                                                    abs=2e-3)


def test_a_straight_path_gives_the_straight_roads_frame() -> None:
    heading = math.radians(30.0)
    road = Road(10.0, -5.0, heading, 3.5, 500.0)
    xs, ys = road.to_world(np.array([0.0, 500.0]), np.zeros(2))
    curved = Road(10.0, -5.0, heading, 3.5, 500.0,
                  path=RefPath.from_polyline(xs, ys, np.full(2, 3.5), np.full(2, 25.0)))
    rng = np.random.default_rng(1)
    px, py = rng.uniform(-50, 500, 300), rng.uniform(-50, 300, 300)
    for a, b in zip(road.to_road(px, py), curved.to_road(px, py)):
        assert np.abs(np.asarray(a) - np.asarray(b)).max() < 1e-8
    assert curved.heading_at_point(123.0) == pytest.approx(heading, abs=1e-12)
    assert float(curved.curvature_at(np.array([42.0]))[0]) == pytest.approx(0.0, abs=1e-12)


def test_a_straight_road_has_no_path_and_keeps_its_values() -> None:
    """The straight road is today's: no path, the heading and zero curvature everywhere, and
    ``at`` returns the same object (nothing per station to change)."""
    road = Road(0.0, 0.0, 0.25, 3.5, 3000.0, 20.0)
    assert road.straight and road.at(1234.0) is road
    assert road.heading_at_point(10.0) == 0.25
    assert not road.curvature_at(np.arange(5.0)).any()


def test_per_station_width_and_limit() -> None:
    x = np.array([0.0, 100.0, 200.0, 300.0])
    path = RefPath.from_polyline(x, np.zeros(4), np.array([3.5, 3.0, 3.0, 3.0]),
                                 np.array([25.0, 25.0, 16.0, 16.0]))
    road = Road(0.0, 0.0, 0.0, 3.5, 300.0, 25.0, path=path)
    assert road.at(50.0).lane_width_m == 3.5 and road.at(150.0).lane_width_m == 3.0
    assert road.at(150.0).speed_limit_mps == 25.0 and road.at(250.0).speed_limit_mps == 16.0
    assert road.at(250.0).right_edge_d == -3.0


def _kinked(rng: np.random.Generator, n: int, x0: float, y0: float, h0: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """A polyline like an OSM road: nodes 3-40 m apart, each turning by up to 45 degrees."""
    seg = rng.uniform(3.0, 40.0, n)
    heading = h0 + np.cumsum(rng.uniform(-0.8, 0.8, n))
    return (np.concatenate([[x0], x0 + np.cumsum(seg * np.cos(heading))]),
            np.concatenate([[y0], y0 + np.cumsum(seg * np.sin(heading))]))


def test_an_edge_has_the_same_path_whichever_polyline_holds_it() -> None:
    """An edge's stretch of the path (x, y, curvature) does not depend on where the polyline
    starts: the path of the edge alone and of a route holding it (2.37 m of other road
    first, so that no 1 m grid over the whole route falls on the edge's nodes) agree to
    1e-9 m, away from the edge's ends by the rounding's reach."""
    rng = np.random.default_rng(3)
    ex, ey = _kinked(rng, 30, 0.0, 0.0, 0.3)
    before_x, before_y = np.array([-2.37 * math.cos(0.2) - 30.0, -2.37 * math.cos(0.2)]), \
        np.array([-2.37 * math.sin(0.2) - 4.0, -2.37 * math.sin(0.2)])
    ax, ay = _kinked(rng, 5, ex[-1], ey[-1], 1.0)
    rx = np.concatenate([before_x, ex, ax[1:]])
    ry = np.concatenate([before_y, ey, ay[1:]])
    alone = RefPath.from_polyline(ex, ey, np.full(ex.size, 3.2), np.full(ex.size, 25.0))
    route = RefPath.from_polyline(rx, ry, np.full(rx.size, 3.2), np.full(rx.size, 25.0))
    reach = SMOOTH_REACH_M  # [m] a node moves the path that far from it
    inner = (alone.s_m > reach) & (alone.s_m < alone.length_m - reach)
    # the route's vertices on that stretch: the first one inside, as many as the edge has
    first = int(np.argmin(np.hypot(route.x_m - alone.x_m[inner][0],
                                   route.y_m - alone.y_m[inner][0])))
    count = int(inner.sum())
    sl = slice(first, first + count)
    assert np.abs(route.x_m[sl] - alone.x_m[inner]).max() < 1e-9
    assert np.abs(route.y_m[sl] - alone.y_m[inner]).max() < 1e-9
    # the curvature of a segment comes from its vertices' headings, which take in the
    # segments beside it: those whose neighbours are on the stretch too
    seg = np.flatnonzero(inner[:-1] & inner[1:])[1:-1]
    assert np.abs(route.curvature_1pm[seg - seg[0] + first + 1]
                  - alone.curvature_1pm[seg]).max() < 1e-9
    assert np.abs(alone.curvature_1pm[seg]).max() > 0.1  # tight corners are on it
    # the nodes are vertices (each one within its rounding of the polyline's corner)
    for x, y in zip(ex[1:-1], ey[1:-1]):
        assert np.hypot(alone.x_m - x, alone.y_m - y).min() < 0.6


def test_a_lone_corner_is_rounded_by_the_kernels_bump_at_the_node() -> None:
    """A 45 degree node between long legs: the path passes c H(0) inside it (c = 2 sin of
    half the turn), whatever the length of the leg before it; H(0) = h (2 G_4(2) - G_8(4)),
    G_n the cardinal B-spline's second antiderivative, here from its truncated powers in
    exact integers."""
    turn = math.radians(45.0)
    c = 2.0 * math.sin(0.5 * turn)
    g4 = (2 ** 5 - 4 * 1 ** 5) / math.factorial(5)
    g8 = (4 ** 9 - 8 * 3 ** 9 + 28 * 2 ** 9 - 56 * 1 ** 9) / math.factorial(9)
    inside_m = SMOOTH_KNOT_M * (2.0 * g4 - g8)  # 0.76 m at 5.5 m knots
    for leg in (50.0, 50.37, 51.5):
        xs = np.array([-leg, 0.0, 40.0 * math.cos(turn)])
        ys = np.array([0.0, 0.0, 40.0 * math.sin(turn)])
        path = RefPath.from_polyline(xs, ys, np.full(3, 3.5), np.full(3, 25.0))
        assert np.hypot(path.x_m, path.y_m).min() == pytest.approx(c * inside_m, abs=1e-12)
        # the vertex at the node: inside the corner along its bisector
        i = int(np.argmin(np.hypot(path.x_m, path.y_m)))
        assert math.atan2(path.y_m[i], path.x_m[i]) == pytest.approx(
            0.5 * (math.pi + turn), abs=1e-12)


def test_a_bend_drawn_with_nodes_10_m_apart_keeps_its_curvatures_sign() -> None:
    """Nodes every 10 m on a circle of 180 m radius (as curvy_road.osm draws its bends): the
    path's curvature stays between 0.6 and 1.4 times 1/R and changes by less than 0.25 / R
    from one 1 m segment to the next. The twiced box over +-3.5 m that rounded the corners
    before ran from -0.64 to 1.74 / R, jumps of 1.2 / R at each node's +-3.5 m: every 10 m the
    frame turned the other way for a few metres, a new ripple for the NMPC every step."""
    radius = 180.0
    th = np.arange(0.0, 300.0 / radius, 10.0 / radius)
    x = np.concatenate([[-100.0], radius * np.sin(th)])
    y = np.concatenate([[0.0], radius * (1.0 - np.cos(th))])
    path = RefPath.from_polyline(x, y, np.full(x.size, 3.2), np.full(x.size, 20.0))
    s_mid = 0.5 * (path.s_m[:-1] + path.s_m[1:])
    bend = path.curvature_1pm[(s_mid > 100.0 + SMOOTH_REACH_M)
                              & (s_mid < path.length_m - SMOOTH_REACH_M)] * radius
    assert bend.min() > 0.6 and bend.max() < 1.4
    assert np.abs(np.diff(bend)).max() < 0.25


def test_to_world_xy_is_to_world_bit_for_bit() -> None:
    """The float loop for a plan's few points gives numpy's values exactly, beyond the ends
    and on vertices too; longer arrays take the numpy path."""
    path = _winding()
    rng = np.random.default_rng(7)
    for n in (0, 1, 5, 11, 16, 17, 40):
        s = rng.uniform(-20.0, path.length_m + 20.0, n)
        s[: n // 4] = path.s_m[rng.integers(0, path.s_m.size, n // 4)]
        d = rng.uniform(-5.0, 5.0, n)
        x, y = path.to_world(s, d)
        assert np.array_equal(path.to_world_xy(s, d), np.column_stack([x, y]))


def test_heading_at_stations_is_numpys_interp_bit_for_bit() -> None:
    path = _winding()
    rng = np.random.default_rng(3)
    s = rng.uniform(-20.0, path.length_m + 20.0, 3000)  # beyond the ends too: held
    s[::7] = path.s_m[rng.integers(0, path.s_m.size, s[::7].size)]  # on vertices
    assert path.heading_at_stations(s.tolist()) == path.heading_at(s).tolist()


@pytest.mark.parametrize("path", [_winding(), _arc(12.0, 3.0)], ids=["winding", "hairpin"])
def test_corners_found_from_their_centres_station_project_as_the_search_does(
        path: RefPath) -> None:
    # to_road_points_near walks from the hint's segment; its answers must be the nearest-
    # vertex search's to the bit, on vertex normals (where two segments meet) as well
    rng = np.random.default_rng(4)
    for k in range(4000):
        s = rng.uniform(-5.0, path.length_m + 5.0)
        if k % 4 == 0:
            s = float(path.s_m[rng.integers(0, path.s_m.size)])
        d = rng.uniform(-5.5, 5.5)
        x, y = path.to_world_point(s, d)
        path._memo.clear()
        expected = path._project_point(x, y)
        path._memo.clear()
        got = path.to_road_points_near([x, y], s + rng.uniform(-3.0, 3.0))
        assert (got[0][0], got[1][0]) == expected
