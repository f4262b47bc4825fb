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
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.geometry import ObstacleShape, RoadVehicle, distance_to_convex, triangle_length_m
from overtake.snapshot import Road

_CULL_DISTANCE_M = 12.0  # obstacles farther than this from the region add < 1e-3 risk
_CULL_SLACK_M = 1e-6  # [m] far above the rounding of the hexagon's vertices
_TINY_M = 1e-12  # [m] keeps divisions finite where the result is replaced by inf anyway
_FIRST_SHELL_M = 0.5  # [m] width of the first shell beyond the area's nearest point (speed only)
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
    return _road_risk(d_m, road, ego.width_m, p)


def _road_risk(d_m: np.ndarray, road: Road, ego_width_m: float, p: RiskMapParams
               ) -> np.ndarray:
    half_w = 0.5 * ego_width_m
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


def may_be_near(veh: RoadVehicle, ego_v_mps: float, ego: VehicleParams, p: RiskMapParams,
                area_bounds: tuple[float, float, float, float]) -> bool:
    """False only if ``SafeSetQuery`` would cull this vehicle's obstacle shape for an area
    with these bounds, so the shape need not be built: every hexagon vertex lies within
    ``reach`` of the vehicle's centre, which bounds the box-to-box gap from below."""
    hl = 0.5 * p.polygon_inflation * veh.length_m + 0.5 * ego.length_m
    hw = 0.5 * p.polygon_inflation * veh.width_m + 0.5 * ego.width_m
    reach = max(hl + triangle_length_m(ego_v_mps, veh.v_mps, p), math.hypot(hl, hw)) \
        + _CULL_SLACK_M
    a0, b0, a1, b1 = area_bounds
    gap_s = max(veh.s_m - reach - a1, a0 - veh.s_m - reach, 0.0)
    gap_d = max(veh.d_m - reach - b1, b0 - veh.d_m - reach, 0.0)
    return not math.hypot(gap_s, gap_d) >= _CULL_DISTANCE_M + _CULL_SLACK_M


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
    def _bounds(self) -> tuple[float, float, float, float]:
        return self.area.bounds  # type: ignore[no-any-return]

    @cached_property
    def _near(self) -> list[ObstacleShape]:
        a0, b0, a1, b1 = self._bounds
        near = []
        for sh in self.shapes:  # box-to-box distance: a lower bound of the polygon distance
            xs, ys = sh.vertices.T.tolist()  # Python min/max: the same values, cheaper
            gap_s = max(min(xs) - a1, a0 - max(xs), 0.0)
            gap_d = max(min(ys) - b1, b0 - max(ys), 0.0)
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
        """Eq. (13): the safe lattice point of the area nearest the target (ties: the first in
        lattice order), or None. Exactly the brute-force argmin over ``full()``.

        Lattice points are taken in rings of growing squared distance to the target, and a
        ring is evaluated only if no earlier one held a safe point; within a ring the first
        minimum in lattice order wins, as over the full grid. Small areas (a lane band) are
        ranked whole (the nearest 48 points first, then 512, then the rest); large ones are
        searched in shells around the target that grow from the area's nearest point, so
        only lattice points near the answer are touched. Each point's risk is computed with
        the same operations as ``risk()`` (the road term per lattice row, from a cached
        table), so the result is the brute-force one.
        """
        if self.area.is_empty:
            return None
        p = self.params
        res, off, thr = p.grid_resolution_m, self.road.ego_lane_center_d, p.risk_threshold
        a0, b0, a1, b1 = self._bounds
        # integer lattice indices: the same values as _lattice's np.ceil / np.floor / arange
        i0, i1 = math.ceil(a0 / res), math.floor(a1 / res)
        j0, j1 = math.ceil((b0 - off) / res), math.floor((b1 - off) / res)
        if i1 < i0 or j1 < j0:
            return None
        ss = np.arange(i0, i1 + 1, dtype=float) * res
        dd = np.arange(j0, j1 + 1, dtype=float) * res + off
        road_u = _road_risk_rows(self.road, self.ego.width_m, p, j0, j1 - j0 + 1)
        # the obstacles only add risk, so rows whose road risk alone exceeds U_thr are unsafe
        open_rows = np.flatnonzero(road_u <= thr)
        if open_rows.size == 0:
            return None
        dd, road_u = dd[open_rows], road_u[open_rows]
        dd2 = (dd - target_d_m) ** 2  # dist2 = dd2[row] + ds2[col], as (s-ts)^2 + (d-td)^2
        ds2 = (ss - target_s_m) ** 2
        if self.area.area / (res * res) <= _FULL_EVALUATION_POINTS:
            rings = _rings_by_rank(dd2, ds2)
        else:
            farthest = max(math.hypot(x - target_s_m, y - target_d_m)
                           for x in (a0, a1) for y in (b0, b1))
            lower = self.area.distance(shapely.Point(target_s_m, target_d_m))
            rings = _rings_by_shell(ss, dd, dd2, ds2, target_s_m, target_d_m, lower, farthest,
                                    res)
        shapely.prepare(self.area)
        near = self._near
        obstacles = _Hexagons(np.stack([sh.vertices for sh in near])) if near else None
        for row, col, dist2 in rings:
            gs, gd = ss[col], dd[row]
            inside = shapely.contains_xy(self.area, gs, gd)
            if not inside.any():
                continue
            row, gs, gd, dist2 = row[inside], gs[inside], gd[inside], dist2[inside]
            u = road_u[row]
            if obstacles is not None:
                u = obstacles.add_risk(u, gs, gd, p)
            safe = np.minimum(u, p.risk_max) <= thr
            if safe.any():
                i = int(np.argmin(np.where(safe, dist2, np.inf)))
                return float(gs[i]), float(gd[i])
        return None


def _rings_by_rank(dd2: np.ndarray, ds2: np.ndarray) -> Iterator[tuple[np.ndarray, ...]]:
    """(rows, columns, squared distances) of the whole grid in rings of _RING_POINTS nearest
    points, each ring in lattice order."""
    ncol = ds2.size
    dist2 = (dd2[:, None] + ds2[None, :]).ravel()
    ranks = [k for k in _RING_POINTS if k < dist2.size]
    limits = np.partition(dist2, ranks)[ranks].tolist() if ranks else []
    below = -math.inf
    for limit in [*limits, math.inf]:
        ring = np.flatnonzero((dist2 > below) & (dist2 <= limit))
        below = limit
        if ring.size:
            row, col = np.divmod(ring, ncol)
            yield row, col, dist2[ring]


def _rings_by_shell(ss: np.ndarray, dd: np.ndarray, dd2: np.ndarray, ds2: np.ndarray,
                    target_s_m: float, target_d_m: float, lower: float, farthest: float,
                    res: float) -> Iterator[tuple[np.ndarray, ...]]:
    """The same, in shells (inner, radius] of growing width around the target (radius from
    the area's nearest point). Per lattice row only the columns within the radius are
    taken (padded by one lattice step against rounding; the exact squared distances
    decide), so the work follows the shell, not its bounding box."""
    excess = _FIRST_SHELL_M
    inner = -1.0
    radius = lower + excess
    while inner < farthest:
        r2 = radius * radius
        half = np.sqrt(np.maximum(r2 - dd2, 0.0)) + res
        lo = np.searchsorted(ss, target_s_m - half, "left")
        hi = np.searchsorted(ss, target_s_m + half, "right")
        hi[dd2 > r2 + 2.0 * radius * res + res * res] = 0  # rows beyond the radius
        counts = np.maximum(hi - lo, 0)
        total = int(counts.sum())
        if total:
            row = np.repeat(np.arange(dd2.size), counts)
            starts = np.cumsum(counts) - counts
            col = np.arange(total) - np.repeat(starts - lo, counts)
            dist2 = dd2[row] + ds2[col]
            shell = dist2 <= r2
            if inner > 0:
                shell &= dist2 > inner * inner
            if shell.any():
                yield row[shell], col[shell], dist2[shell]
        # grow the shell's width, not its radius: p_ref is often far outside R
        excess *= 2.0
        inner, radius = radius, lower + excess


_RING_POINTS = (48, 512, 4096)  # ring sizes (points nearest the target) before the rest


class _Hexagons:
    """``obstacle_risk`` of several convex obstacles at once, their edges stacked: per point
    and obstacle the same operations on the same values as ``distance_to_convex`` and
    ``obstacle_risk``, so the same results, with one set of numpy calls for all of them."""

    def __init__(self, vertices: np.ndarray) -> None:
        m, k, _ = vertices.shape  # obstacles, vertices each
        nxt = np.concatenate([vertices[:, 1:], vertices[:, :1]], axis=1)
        self.shape = (m, k)
        self.vx = vertices[:, :, 0].reshape(m * k, 1)
        self.vy = vertices[:, :, 1].reshape(m * k, 1)
        self.ex = (nxt[:, :, 0] - vertices[:, :, 0]).reshape(m * k, 1)
        self.ey = (nxt[:, :, 1] - vertices[:, :, 1]).reshape(m * k, 1)
        self.ee = self.ex * self.ex + self.ey * self.ey

    def add_risk(self, u: np.ndarray, px: np.ndarray, py: np.ndarray, p: RiskMapParams
                 ) -> np.ndarray:
        """u + each obstacle's risk at the points, added in obstacle order as risk() does."""
        m, k = self.shape
        ex, ey = self.ex, self.ey
        rx = px - self.vx
        ry = py - self.vy
        # minimum(maximum()) instead of clip: 3 us less; they differ only in the sign of a
        # zero t, which leaves dx * dx and dy * dy (and so the distance) unchanged
        t = np.minimum(np.maximum((rx * ex + ry * ey) / self.ee, 0.0), 1.0)
        dx = rx - t * ex
        dy = ry - t * ey
        dist = np.sqrt((dx * dx + dy * dy).reshape(m, k, -1).min(axis=1))
        # on the inner side of every edge of its obstacle: inside (distance 0)
        dist[(ex * ry - ey * rx).reshape(m, k, -1).min(axis=1) >= 0.0] = 0.0
        safe_d = np.maximum(dist, _TINY_M)
        r = p.yukawa_amplitude * np.exp(-p.yukawa_alpha_per_m * safe_d) / safe_d
        r[~(dist > 0.0)] = np.inf  # inside or on the boundary (and NaN, as np.where did)
        for j in range(m):
            u = u + r[j]
        return u


@lru_cache(maxsize=64)
def _road_risk_table(road: Road, ego_width_m: float, p: RiskMapParams) -> tuple[int, np.ndarray]:
    """road_risk at every lattice row from well beyond the right edge to beyond the left one:
    (index of the first row, risks)."""
    res, off = p.grid_resolution_m, road.ego_lane_center_d
    lo = math.floor((road.right_edge_d - ego_width_m - off) / res) - 2
    hi = math.ceil((road.left_edge_d + ego_width_m - off) / res) + 2
    rows = np.arange(lo, hi + 1, dtype=float)
    return lo, _road_risk(rows * res + off, road, ego_width_m, p)


def _road_risk_rows(road: Road, ego_width_m: float, p: RiskMapParams, first: int, count: int
                    ) -> np.ndarray:
    """road_risk at ``count`` lattice rows from row index ``first``, from the cached table;
    rows beyond it are past an edge (infinite risk, as road_risk gives there)."""
    lo, table = _road_risk_table(road, ego_width_m, p)
    i0, i1 = first - lo, first - lo + count
    if 0 <= i0 and i1 <= table.size:
        return table[i0:i1]
    out = np.full(count, np.inf)
    j0, j1 = max(i0, 0), min(i1, table.size)
    if j0 < j1:
        out[j0 - i0:j1 - i0] = table[j0:j1]
    return out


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
