"""Potential-field risk map and safe set S, Section III-B-1.

U(p) = U_road(p) + sum_i U_obs,i(p), clipped at ``risk_max``; S = {p in G : U(p) <= U_thr}.

- Road: for each edge, A / (exp(eta * e) - 1) with e the clearance between the ego's
  footprint side and that edge. It is exponential away from the edge and grows without
  bound as the footprint reaches it (infinite beyond).
- Obstacles: a Yukawa potential A * exp(-alpha d) / d of the distance d to the vehicle's
  configuration-space hexagon (inflated rectangle grown by the ego's half size, with the
  velocity triangles), infinite inside it.

Only the grid points that can matter are evaluated: those inside a region of interest
(the reachable set), on a lattice aligned to multiples of the resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.geometry import ObstacleShape, distance_to_convex
from overtake.snapshot import Road

_CULL_DISTANCE_M = 12.0  # obstacles farther than this from the region add < 1e-3 risk


@dataclass(frozen=True)
class SafeSet:
    s_m: np.ndarray  # (M,) road-frame station of safe points
    d_m: np.ndarray  # (M,) road-frame lateral offset of safe points
    evaluated: int  # grid points whose risk was computed

    @property
    def empty(self) -> bool:
        return self.s_m.size == 0


def obstacle_clearance_m(p: RiskMapParams) -> float:
    """Distance from an obstacle polygon at which its Yukawa potential alone equals the
    threshold (bisection: the potential decreases monotonically with distance)."""
    lo, hi = 1e-6, 100.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if p.yukawa_amplitude * np.exp(-p.yukawa_alpha_per_m * mid) / mid > p.risk_threshold:
            lo = mid
        else:
            hi = mid
    return hi


def road_risk(d_m: np.ndarray, road: Road, ego: VehicleParams, p: RiskMapParams) -> np.ndarray:
    half_w = 0.5 * ego.width_m
    risk = np.zeros_like(d_m, dtype=float)
    for clearance in (road.left_edge_d - (d_m + half_w), (d_m - half_w) - road.right_edge_d):
        with np.errstate(divide="ignore", over="ignore"):
            term = p.risk_max / np.expm1(p.road_eta_per_m * np.maximum(clearance, 0.0))
        risk = risk + np.where(clearance > 0.0, term, np.inf)
    return risk


def obstacle_risk(shape: ObstacleShape, s_m: np.ndarray, d_m: np.ndarray, p: RiskMapParams
                  ) -> np.ndarray:
    dist = distance_to_convex(shape.vertices, s_m, d_m)
    with np.errstate(divide="ignore"):
        return np.where(
            dist > 0.0,
            p.yukawa_amplitude * np.exp(-p.yukawa_alpha_per_m * dist) / dist,
            np.inf,
        )


def risk(s_m: np.ndarray, d_m: np.ndarray, road: Road, shapes: list[ObstacleShape],
         ego: VehicleParams, p: RiskMapParams) -> np.ndarray:
    """Total clipped risk U at road-frame points."""
    u = road_risk(d_m, road, ego, p)
    for shape in shapes:
        u = u + obstacle_risk(shape, s_m, d_m, p)
    return np.minimum(u, p.risk_max)


def grid_in(region: shapely.Geometry, resolution_m: float, d_offset_m: float = 0.0
            ) -> tuple[np.ndarray, np.ndarray]:
    """Lattice points inside a region: s on multiples of the resolution, d on multiples
    shifted by ``d_offset_m`` (so that the lane centre is a grid line)."""
    if region.is_empty:
        return np.empty(0), np.empty(0)
    s0, d0, s1, d1 = region.bounds
    ss = np.arange(np.ceil(s0 / resolution_m), np.floor(s1 / resolution_m) + 1) * resolution_m
    dd = np.arange(np.ceil((d0 - d_offset_m) / resolution_m),
                   np.floor((d1 - d_offset_m) / resolution_m) + 1) * resolution_m + d_offset_m
    gs, gd = np.meshgrid(ss, dd, indexing="xy")
    gs, gd = gs.ravel(), gd.ravel()
    shapely.prepare(region)
    keep = shapely.contains_xy(region, gs, gd)
    return gs[keep], gd[keep]


def safe_set(
    region: shapely.Geometry,
    ego_s_m: float,
    ego_d_m: float,
    road: Road,
    shapes: list[ObstacleShape],
    ego: VehicleParams,
    p: RiskMapParams,
) -> SafeSet:
    """S intersected with ``region``: grid points in the sensing disc with U <= threshold."""
    disc = shapely.Point(ego_s_m, ego_d_m).buffer(p.sensing_radius_m, quad_segs=32)
    area = region.intersection(disc)
    gs, gd = grid_in(area, p.grid_resolution_m, road.ego_lane_center_d)
    if gs.size == 0:
        return SafeSet(gs, gd, 0)
    bbox = shapely.box(*area.bounds)
    near = [sh for sh in shapes
            if shapely.distance(bbox, shapely.Polygon(sh.vertices)) < _CULL_DISTANCE_M]
    u = risk(gs, gd, road, near, ego, p)
    keep = u <= p.risk_threshold
    return SafeSet(gs[keep], gd[keep], int(gs.size))
