"""Risk map, safe set, reachable set and the intermediate reference (eq. 13)."""

import math

import numpy as np
import pytest
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.dynamics import step
from overtake.geometry import RoadVehicle, footprint, obstacle_shape, triangle_length_m
from overtake.reachability import reachable_set
from overtake.risk.potential import (
    brute_force_nearest,
    risk,
    road_risk,
    safe_reachable_area,
    safe_set,
)
from overtake.risk.search import SafeSetQuery
from overtake.snapshot import Direction, Road

EGO = VehicleParams()
RISK = RiskMapParams()
ROAD = Road(0.0, 0.0, 0.0, 3.5)


def _scene_vehicles(rng: np.random.Generator, n: int) -> list[RoadVehicle]:
    out = []
    for i in range(n):
        same = rng.random() < 0.5
        out.append(RoadVehicle(
            f"v{i}", rng.uniform(-15, 15), -1.75 + rng.normal(0, 0.3) if same else 1.75,
            rng.normal(0, 0.05) + (0.0 if same else math.pi), rng.uniform(0, 20),
            rng.uniform(3.5, 6.0), rng.uniform(1.6, 2.2),
            Direction.SAME if same else Direction.ONCOMING))
    return out


@pytest.mark.parametrize("seed", range(5))
def test_the_safe_set_excludes_every_footprint_and_everything_beyond_the_road_edges(seed):
    rng = np.random.default_rng(seed)
    vehicles = _scene_vehicles(rng, 3)
    ego_v = rng.uniform(0, 20)
    shapes = [obstacle_shape(v, ego_v, EGO, RISK) for v in vehicles]
    region = shapely.box(-20, -6, 20, 6)
    params = RiskMapParams(grid_resolution_m=0.25)
    safe = safe_set(region, 0.0, -1.75, ROAD, shapes, EGO, params)
    assert not safe.empty
    obstacles = [footprint(v.s_m, v.d_m, v.psi_rad, v.length_m, v.width_m) for v in vehicles]
    for s, d in zip(safe.s_m, safe.d_m):
        ego_fp = footprint(s, d, 0.0, EGO.length_m, EGO.width_m)
        assert all(not ego_fp.intersects(o) for o in obstacles)
        lo, hi = ego_fp.bounds[1], ego_fp.bounds[3]
        assert ROAD.right_edge_d < lo and hi < ROAD.left_edge_d
    assert all(math.hypot(s, d + 1.75) <= params.sensing_radius_m + 1e-9
               for s, d in zip(safe.s_m, safe.d_m))


def test_the_road_potential_grows_without_bound_towards_the_edges():
    edge_for_centre = ROAD.right_edge_d + 0.5 * EGO.width_m
    d = np.linspace(-1.75, edge_for_centre + 1e-9, 50)
    u = road_risk(d, ROAD, EGO, RISK)
    assert np.all(np.diff(u) > 0)
    assert u[-1] > 1e9
    assert np.isinf(road_risk(np.array([edge_for_centre - 0.01, 5.0]), ROAD, EGO, RISK)).all()


def test_velocity_triangles_lengthen_with_ego_and_obstacle_speed():
    lengths = [triangle_length_m(v, 5.0, RISK) for v in (2.0, 5.0, 10.0, 20.0)]
    assert all(b > a for a, b in zip(lengths, lengths[1:]))
    assert triangle_length_m(10.0, 15.0, RISK) > triangle_length_m(10.0, 5.0, RISK)
    assert triangle_length_m(1e3, 1e3, RISK) == RISK.triangle_max_m


def test_a_faster_ego_keeps_a_longer_unsafe_zone_behind_the_lead():
    lead = RoadVehicle("lead", 0.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    s = np.linspace(-30, 0, 3001)
    d = np.full_like(s, -1.75)

    def unsafe_from(ego_v: float) -> float:
        u = risk(s, d, ROAD, [obstacle_shape(lead, ego_v, EGO, RISK)], EGO, RISK)
        return float(s[u > RISK.risk_threshold].min())

    assert unsafe_from(20.0) < unsafe_from(10.0) < unsafe_from(5.0)


@pytest.mark.parametrize("v0", [0.0, 2.0, 5.0, 7.37, 10.0, 13.81, 20.0, 24.26, 30.0])
def test_the_reachable_set_contains_what_random_admissible_inputs_reach(v0):
    rng = np.random.default_rng(int(v0 * 10))
    n, dt, m = 10, 0.1, 3000
    reach = reachable_set(0.0, 0.0, 0.0, v0, EGO, n, dt)
    uniform = (rng.uniform(EGO.a_min_mps2, EGO.a_max_mps2, (n, m)),
               rng.uniform(-EGO.delta_max_rad, EGO.delta_max_rad, (n, m)))
    bang = (rng.choice([EGO.a_min_mps2, EGO.a_max_mps2], (n, m)),
            rng.choice([-EGO.delta_max_rad, EGO.delta_max_rad], (n, m)))
    for acc, steer in (uniform, bang):
        x = np.zeros((4, m))
        x[3] = v0
        for k in range(n):
            x = step(x, np.stack([acc[k], steer[k]]), EGO, dt, substeps=4)
        assert shapely.contains_xy(reach.buffer(1e-6), x[0], x[1]).all()


def test_the_reachable_set_moves_and_turns_with_the_ego():
    base = reachable_set(0.0, 0.0, 0.0, 10.0, EGO, 10, 0.1)
    moved = reachable_set(100.0, 5.0, math.pi / 2, 10.0, EGO, 10, 0.1)
    assert moved.area == pytest.approx(base.area, rel=1e-9)
    c = moved.centroid
    assert c.y > 5.0 + 5.0 and abs(c.x - 100.0) < 1.0


@pytest.mark.parametrize("seed", range(8))
def test_the_intermediate_point_is_the_brute_force_argmin_over_the_safe_reachable_set(seed):
    rng = np.random.default_rng(100 + seed)
    ego_v = rng.uniform(0, 20)
    vehicles = _scene_vehicles(rng, 3)
    shapes = tuple(obstacle_shape(v, ego_v, EGO, RISK) for v in vehicles)
    reach = reachable_set(0.0, -1.75, rng.normal(0, 0.1), ego_v, EGO, 10, 0.1)
    for band in (None, 0.3):
        area = safe_reachable_area(reach, 0.0, -1.75, ROAD, RISK, band)
        query = SafeSetQuery(area, ROAD, shapes, EGO, RISK)
        for _ in range(5):
            s_ref, d_ref = rng.uniform(-20, 40), rng.uniform(-3, 3)
            got = query.nearest(s_ref, d_ref)
            assert got == brute_force_nearest(area, ROAD, list(shapes), EGO, RISK, s_ref, d_ref)
            if got is not None:
                assert shapely.contains_xy(area, *got)
                assert risk(np.array([got[0]]), np.array([got[1]]), ROAD, list(shapes), EGO,
                            RISK)[0] <= RISK.risk_threshold


def test_an_empty_safe_reachable_set_gives_no_intermediate_point():
    boxed_in = [RoadVehicle("a", 8.0, -1.75, 0.0, 0.0, 30.0, 7.0, Direction.SAME)]
    shapes = tuple(obstacle_shape(v, 10.0, EGO, RISK) for v in boxed_in)
    reach = reachable_set(0.0, -1.75, 0.0, 10.0, EGO, 10, 0.1)
    query = SafeSetQuery(safe_reachable_area(reach, 0.0, -1.75, ROAD, RISK), ROAD, shapes,
                         EGO, RISK)
    assert query.full.empty
    assert query.nearest(30.0, -1.75) is None
