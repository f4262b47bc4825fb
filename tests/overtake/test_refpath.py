"""The curved reference path and its curvilinear frame (overtake.refpath)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from overtake.refpath import RefPath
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
    # away from the ends (where the smoothing window shrinks): 1/R within 0.1 %
    mid = path.curvature_1pm[10:-10]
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
