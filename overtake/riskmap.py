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

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.geometry import ObstacleShape, distance_to_convex
from overtake.snapshot import Road

_CULL_DISTANCE_M = 12.0  # obstacles farther than this from the region add < 1e-3 risk
_TINY_M = 1e-12  # [m] keeps divisions finite where the result is replaced by inf anyway
_FIRST_SHELL_M = 1.0  # [m] radius beyond the area's nearest point searched first
_FULL_EVALUATION_POINTS = 1500  # areas with fewer lattice points are evaluated in one pass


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
        # clamping away from 0 (and from overflow) avoids np.errstate, which is slow
        e = np.clip(clearance, _TINY_M, 100.0)
        risk = risk + np.where(clearance > 0.0, p.risk_max / np.expm1(p.road_eta_per_m * e),
                               np.inf)
    return risk


def obstacle_risk(shape: ObstacleShape, s_m: np.ndarray, d_m: np.ndarray, p: RiskMapParams
                  ) -> np.ndarray:
    dist = distance_to_convex(shape.vertices, s_m, d_m)
    safe_d = np.maximum(dist, _TINY_M)
    return np.where(dist > 0.0,
                    p.yukawa_amplitude * np.exp(-p.yukawa_alpha_per_m * safe_d) / safe_d, np.inf)


def risk(s_m: np.ndarray, d_m: np.ndarray, road: Road, shapes: list[ObstacleShape],
         ego: VehicleParams, p: RiskMapParams) -> np.ndarray:
    """Total clipped risk U at road-frame points."""
    u = road_risk(d_m, road, ego, p)
    for shape in shapes:
        u = u + obstacle_risk(shape, s_m, d_m, p)
    return np.minimum(u, p.risk_max)


@dataclass(frozen=True)
class SafeSetQuery:
    """S restricted to an area (R, the sensing disc and any lane band): evaluated on demand.

    ``nearest`` finds eq. (13)'s argmin without evaluating the whole grid: it grows a disc
    around the target and evaluates only lattice points inside it, until one is safe. Every
    point nearer than that one was evaluated and found unsafe, and ties are broken by the
    lattice order exactly as over the full grid, so the result equals the brute-force argmin
    over ``full()`` (a test checks it). ``full()`` (for plots) evaluates everything once.
    """

    area: shapely.Geometry
    road: Road
    shapes: tuple[ObstacleShape, ...]
    ego: VehicleParams
    params: RiskMapParams

    def _lattice(self, bounds: tuple[float, float, float, float]) -> tuple:
        res, off = self.params.grid_resolution_m, self.road.ego_lane_center_d
        s0, d0, s1, d1 = bounds
        ss = np.arange(np.ceil(s0 / res), np.floor(s1 / res) + 1) * res
        dd = np.arange(np.ceil((d0 - off) / res), np.floor((d1 - off) / res) + 1) * res + off
        gs, gd = np.meshgrid(ss, dd, indexing="xy")
        return gs.ravel(), gd.ravel()

    def _risk(self, gs: np.ndarray, gd: np.ndarray) -> np.ndarray:
        return risk(gs, gd, self.road, self._near, self.ego, self.params)

    @cached_property
    def _near(self) -> list[ObstacleShape]:
        a0, b0, a1, b1 = self.area.bounds
        near = []
        for sh in self.shapes:  # box-to-box distance: a lower bound of the polygon distance
            v = sh.vertices
            gap_s = max(v[:, 0].min() - a1, a0 - v[:, 0].max(), 0.0)
            gap_d = max(v[:, 1].min() - b1, b0 - v[:, 1].max(), 0.0)
            if math.hypot(gap_s, gap_d) < _CULL_DISTANCE_M:
                near.append(sh)
        return near

    @cached_property
    def full(self) -> SafeSet:
        if self.area.is_empty:
            return SafeSet(np.empty(0), np.empty(0), 0)
        gs, gd = self._lattice(self.area.bounds)
        shapely.prepare(self.area)
        inside = shapely.contains_xy(self.area, gs, gd)
        gs, gd = gs[inside], gd[inside]
        keep = self._risk(gs, gd) <= self.params.risk_threshold
        return SafeSet(gs[keep], gd[keep], int(gs.size))

    def nearest(self, target_s_m: float, target_d_m: float) -> tuple[float, float] | None:
        if self.area.is_empty:
            return None
        res = self.params.grid_resolution_m
        if self.area.area / (res * res) <= _FULL_EVALUATION_POINTS:
            # small area (a lane band): one pass over everything beats several shells
            full = self.full
            if full.empty:
                return None
            i = int(np.argmin((full.s_m - target_s_m) ** 2 + (full.d_m - target_d_m) ** 2))
            return float(full.s_m[i]), float(full.d_m[i])
        target = shapely.Point(target_s_m, target_d_m)
        shapely.prepare(self.area)
        a0, b0, a1, b1 = self.area.bounds
        farthest = max(math.hypot(x - target_s_m, y - target_d_m)
                       for x in (a0, a1) for y in (b0, b1))
        inner = -1.0
        lower = self.area.distance(target)  # no point of the area is nearer than this
        excess = _FIRST_SHELL_M
        radius = lower + excess
        while inner < farthest:
            box = (max(a0, target_s_m - radius), max(b0, target_d_m - radius),
                   min(a1, target_s_m + radius), min(b1, target_d_m + radius))
            gs, gd = self._lattice(box)
            dist2 = (gs - target_s_m) ** 2 + (gd - target_d_m) ** 2
            shell = (dist2 <= radius * radius) & (dist2 > inner * inner if inner > 0 else True)
            gs, gd, dist2 = gs[shell], gd[shell], dist2[shell]
            inside = shapely.contains_xy(self.area, gs, gd)
            gs, gd, dist2 = gs[inside], gd[inside], dist2[inside]
            if gs.size:
                safe = self._risk(gs, gd) <= self.params.risk_threshold
                if safe.any():
                    i = int(np.argmin(np.where(safe, dist2, np.inf)))
                    return float(gs[i]), float(gd[i])
            # grow the shell's width, not its radius: p_ref is often far outside R
            excess *= 2.0
            inner, radius = radius, lower + excess
        return None


def safe_reachable_area(region: shapely.Geometry, ego_s_m: float, ego_d_m: float,
                        road: Road, p: RiskMapParams, lane_band_m: float | None = None
                        ) -> shapely.Geometry:
    """R intersected with the sensing disc G, and with a band around the ego-lane centre."""
    ring = shapely.get_coordinates(region)
    reach_m = np.hypot(ring[:, 0] - ego_s_m, ring[:, 1] - ego_d_m).max()
    area = region
    if reach_m > p.sensing_radius_m:  # at low speed R lies inside G: skip the intersection
        area = region.intersection(
            shapely.Point(ego_s_m, ego_d_m).buffer(p.sensing_radius_m, quad_segs=32))
    if lane_band_m is not None:
        c, half = road.ego_lane_center_d, lane_band_m + 1e-6
        a0, _, a1, _ = area.bounds
        area = shapely.clip_by_rect(area, a0 - 1.0, c - half, a1 + 1.0, c + half)
    return area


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
    area = safe_reachable_area(region, ego_s_m, ego_d_m, road, p)
    return SafeSetQuery(area, road, tuple(shapes), ego, p).full
