"""Eq. (13) found fast: ``SafeSetQuery.nearest`` gives ``potential.brute_force_nearest``'s
answer, bit for bit, while evaluating the risk at few lattice points.

- Cull: obstacles whose hexagon's vertex box is 12 m from the area's box are dropped
  (``cull``; ``may_be_near`` lets the planner skip building them at all).
- Search: lattice points are evaluated in growing windows or shells around the target until
  the best safe point is nearer than every point not yet evaluated; ties are broken by the
  lattice order, as over the whole lattice.
- Shortcuts (``_Screen``): most points are decided exactly without their risk (inside a
  hexagon; far from all), the rest by the same floating-point operations as
  ``potential.risk`` (the road term per lattice row, from a cached table).

The tests in tests/overtake/test_speed_riskmap.py pin each of these against the plain
definitions in ``potential``.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import NamedTuple, cast

import numpy as np
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.floats import same_float
from overtake.geometry import (
    ObstacleShape,
    RoadVehicle,
    edge_distances_sq,
    hexagon_half_sizes,
)
from overtake.risk.potential import (
    TINY_M,
    SafeSet,
    road_risk_for_width,
    safe_points,
    yukawa,
)
from overtake.snapshot import Road

_CULL_DISTANCE_M = 12.0  # obstacles farther than this from the area add ~2e-3 risk at most
_CULL_SLACK_M = 1e-6  # [m] far above the rounding of the hexagon's vertices


def may_be_near(veh: RoadVehicle, ego_v_mps: float, ego: VehicleParams, p: RiskMapParams,
                area_bounds: tuple[float, float, float, float]) -> bool:
    """False only if ``cull`` would drop this vehicle's obstacle shape for an area
    with these bounds, so the shape need not be built: every hexagon vertex lies within
    ``reach`` of the vehicle's centre, which bounds the box-to-box gap from below."""
    hl, hw, tri = hexagon_half_sizes(veh, ego_v_mps, ego, p)
    reach = max(hl + tri, math.hypot(hl, hw)) + _CULL_SLACK_M
    a0, b0, a1, b1 = area_bounds
    s, d = veh.s_m, veh.d_m
    gap_s = max(s - reach - a1, a0 - s - reach, 0.0)
    gap_d = max(d - reach - b1, b0 - d - reach, 0.0)
    return not math.hypot(gap_s, gap_d) >= _CULL_DISTANCE_M + _CULL_SLACK_M


class HexagonBox(NamedTuple):
    """An obstacle hexagon's vertex box [m] and its vertices (as Python floats: cheaper
    than numpy for a few values, and the same values)."""

    s_min_m: float
    s_max_m: float
    d_min_m: float
    d_max_m: float
    xs: list[float]  # [m] vertex stations, counter-clockwise
    ys: list[float]  # [m] vertex lateral offsets


@dataclass(frozen=True)
class NearShapes:
    """The shapes the cull keeps for an area, in their order, with their vertex boxes."""

    shapes: list[ObstacleShape]
    boxes: list[HexagonBox]


def cull(shapes: tuple[ObstacleShape, ...], bounds: tuple[float, float, float, float]
         ) -> NearShapes:
    """The shapes whose vertex box lies within _CULL_DISTANCE_M of the area's box
    ``bounds`` = (s0, d0, s1, d1): the box-to-box distance is a lower bound of the
    distance from every lattice point of the area to the hexagon."""
    a0, b0, a1, b1 = bounds
    near, boxes = [], []
    for sh in shapes:
        xs, ys = sh.vertices.T.tolist()  # Python min/max: the same values, cheaper
        x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
        gap_s = max(x0 - a1, a0 - x1, 0.0)
        gap_d = max(y0 - b1, b0 - y1, 0.0)
        if math.hypot(gap_s, gap_d) < _CULL_DISTANCE_M:
            near.append(sh)
            boxes.append(HexagonBox(x0, x1, y0, y1, xs, ys))
    return NearShapes(near, boxes)


@dataclass(frozen=True)
class SafeSetQuery:
    """S restricted to an area (R, the sensing disc and any lane band): evaluated on demand.

    ``nearest`` finds eq. (13)'s argmin without evaluating the whole grid: it evaluates
    lattice points in growing neighbourhoods of the target until the best safe point is
    nearer than every point not yet evaluated, and ties are broken by the lattice order
    exactly as over the full grid, so the result equals ``potential.brute_force_nearest``
    (tests check it). ``full`` (for plots) evaluates the culled shapes' risk everywhere.
    """

    area: shapely.Geometry
    road: Road
    shapes: tuple[ObstacleShape, ...]
    ego: VehicleParams
    params: RiskMapParams
    # area.bounds if the caller has it already (the same tuple; None: computed here)
    area_bounds: tuple[float, float, float, float] | None = None

    # cached by hand: functools.cached_property takes a lock per access on Python 3.11
    @property
    def _bounds(self) -> tuple[float, float, float, float]:
        cache = self.__dict__
        if "_bounds_value" not in cache:
            cache["_bounds_value"] = (self.area.bounds if self.area_bounds is None
                                      else self.area_bounds)
        return cache["_bounds_value"]

    @property
    def near(self) -> NearShapes:
        """The shapes the cull keeps for this area (computed once)."""
        cache = self.__dict__
        if "_near_value" not in cache:
            cache["_near_value"] = cull(self.shapes, self._bounds)
        return cache["_near_value"]

    @cached_property
    def full(self) -> SafeSet:
        """Every safe lattice point of the area (the near shapes' risk), for plots."""
        return safe_points(self.area, self.road, self.near.shapes, self.ego, self.params)

    def nearest(self, target_s_m: float, target_d_m: float) -> tuple[float, float] | None:
        """Eq. (13): the safe lattice point of the area nearest the target (ties: the first in
        lattice order), or None. Exactly ``potential.brute_force_nearest``.

        A lattice of a few rows (a lane band) is evaluated in windows (a row range x a
        column range) holding every point within a distance r of the target, r growing
        from the area's nearest point: first a thin one, then (small lattices) all, else
        eight times the reach. Once a safe point at squared distance B is found, a window
        for r^2 = B holds every point that could beat it (those at B too), so after it the
        best safe point found is the answer. Taller lattices are searched in shells around
        the target growing from the area's nearest point, which follow the disc rather than
        its box; the first shell holding a safe point holds the answer. Ties go to the
        first in lattice order, as over the full grid. Safety is decided as ``potential.risk``
        decides it: most points by the exact shortcuts of ``_Screen``, the rest with the
        same operations as ``potential.risk`` (the road term per lattice row, from a cached table).
        """
        area = self.area
        if area.is_empty:
            return None
        p = self.params
        res, off = p.grid_resolution_m, self.road.ego_lane_center_d
        a0, b0, a1, b1 = self._bounds
        # integer lattice indices: the same values as potential.lattice's ceil / floor / arange
        i0, i1 = math.ceil(a0 / res), math.floor(a1 / res)
        j0, j1 = math.ceil((b0 - off) / res), math.floor((b1 - off) / res)
        if i1 < i0 or j1 < j0:
            return None
        rows = _open_rows(self.road, self.ego.width_m, p, j0, j1)
        if rows is None:  # the obstacles only add risk: rows unsafe by road risk alone stay so
            return None
        ss = _columns(res, i0, i1)
        grid = _Lattice(ss, i0, res, rows)
        near = self.near
        screen = _Screen(near, grid, p) if near.shapes else None
        search = _Search(area, grid, target_s_m, target_d_m, screen, p)
        ts, td = float(target_s_m), float(target_d_m)
        if rows.dd.size > _WINDOW_ROWS:  # rings (r_prev, r] of the disc, not of its box
            farthest = max(math.hypot(x - ts, y - td) for x in (a0, a1) for y in (b0, b1))
            lower = float(shapely.distance(area, shapely.points(ts, td)))  # = area.distance(Point)
            excess, inner2 = _FIRST_SHELL_M, -1.0
            while True:
                radius = lower + excess
                best = search.evaluate(search.window(radius), disc=(radius * radius, inner2))
                if best is not None:
                    return float(ss[best[2]]), float(rows.dd[best[1]])
                if radius > farthest + res:  # every lattice point evaluated (with margin)
                    return None
                # grow the ring's width beyond the area's nearest point, not its radius:
                # p_ref is often far outside R
                excess *= 2.0
                inner2 = radius * radius
        # any lower bound of the lattice points' distance will do: the box's is the area's
        # but near its rounded ends (a band)
        lower = math.hypot(max(a0 - ts, ts - a1, 0.0), max(b0 - td, td - b1, 0.0))
        whole = (0, rows.dd.size, 0, ss.size)
        excess = _FIRST_WINDOW_M
        done = (0, 0, 0, 0)
        while True:
            window = search.window(lower + excess)
            best = search.evaluate(window, done=done)
            done = window
            if best is not None:
                if best[0] > (lower + excess) ** 2 and window != whole:
                    rival = search.evaluate(search.window(math.sqrt(best[0])), done=done)
                    if rival is not None and rival < best:
                        best = rival
                return float(ss[best[2]]), float(rows.dd[best[1]])
            if window == whole:
                return None
            if rows.dd.size * ss.size <= _WHOLE_LATTICE_POINTS:
                excess = math.inf
            else:  # grow the reach beyond the area's nearest point: p_ref is often far outside R
                excess *= 8.0


_WINDOW_ROWS = 16  # lattices of at most this many open rows are searched in windows
_FIRST_WINDOW_M = 0.35  # [m] reach of the first window beyond the area's nearest point
_WHOLE_LATTICE_POINTS = 4096  # smaller lattices are evaluated whole after the first window
_FIRST_SHELL_M = 0.5  # [m] width of the first shell beyond the area's nearest point
_DIRECT_POINTS = 160  # windows up to this size get the exact risk at every point


class _RowTable:
    """Every lattice row of ``_road_risk_table`` (one road, ego width and parameters):
    position, road risk and, per hexagon count, the far distance; queries take slices."""

    def __init__(self, road: Road, ego_width_m: float, p: RiskMapParams) -> None:
        self.lo, self.road_u = _road_risk_table(road, ego_width_m, p)
        self.road_u.setflags(write=False)  # cached, and shared by every query
        # the same values as np.arange(j0, j1 + 1, dtype=float) * res + off, row by row
        self.dd = (np.arange(self.lo, self.lo + self.road_u.size) * p.grid_resolution_m
                   + road.ego_lane_center_d)
        self.dd.setflags(write=False)
        self.d_list = self.dd.tolist()
        is_open = self.road_u <= p.risk_threshold
        self.open_list = np.flatnonzero(is_open).tolist()
        self._key = (road, ego_width_m, p)
        self._far: dict[tuple[int, int], tuple] = {}
        self.rows: dict[tuple[int, int], _Rows | None] = {}  # _open_rows by (j0, j1)

    def far(self, active: int, ignored: int) -> tuple[np.ndarray, np.ndarray, list[int], float]:
        """Per row ``_far_table`` D for ``active`` and ``ignored`` hexagons: (D * (1 + 1e-9),
        whether D is finite, how many rows before each are not, the largest finite D)."""
        out = self._far.get((active, ignored))
        if out is None:
            far_m = _far_table(*self._key, active, ignored)
            finite = np.isfinite(far_m)
            finite.setflags(write=False)
            scaled = far_m * (1.0 + 1e-9)
            scaled.setflags(write=False)
            not_before = [0]
            for f in finite.tolist():
                not_before.append(not_before[-1] + (not f))
            reach = float(far_m[finite].max()) if finite.any() else math.inf
            out = self._far[(active, ignored)] = (scaled, finite, not_before, reach)
        return out


@lru_cache(maxsize=16)
def _row_table(road: Road, ego_width_m: float, p: RiskMapParams) -> _RowTable:
    return _RowTable(road, ego_width_m, p)


class _Rows:
    """The open lattice rows of a band of rows j0..j1: those whose road risk alone is
    <= U_thr (the others stay unsafe whatever the obstacles add), as rows of the table
    (a run of them, as the road risk is convex across the road, or else any selection)."""

    def __init__(self, table: _RowTable, sel: slice | np.ndarray) -> None:
        self.table, self.sel = table, sel
        self.dd = table.dd[sel]
        self.road_u = table.road_u[sel]
        self.d_list = table.d_list[sel] if isinstance(sel, slice) else self.dd.tolist()
        self._dd2: tuple[float, np.ndarray] | None = None

    def dd2(self, target_d_m: float) -> np.ndarray:
        """(dd - target_d_m) ** 2, kept for the last target (a lane's centre, mostly)."""
        last = self._dd2
        if last is None or not same_float(last[0], target_d_m):
            d2 = (self.dd - target_d_m) ** 2
            d2.setflags(write=False)
            self._dd2 = last = (target_d_m, d2)
        return last[1]

    def far(self, active: int, ignored: int) -> tuple[np.ndarray, np.ndarray, bool, float]:
        """Per row ``_far_table`` D for ``active`` and ``ignored`` hexagons: (D * (1 + 1e-9),
        whether D is finite, whether all are, the largest finite D in the table (inf if
        none: a bound for these rows))."""
        scaled, finite, not_before, reach = self.table.far(active, ignored)
        sel = self.sel
        if isinstance(sel, slice):
            return scaled[sel], finite[sel], not_before[sel.stop] == not_before[sel.start], reach
        return scaled[sel], finite[sel], bool(finite[sel].all()), reach


# road, ego width, params and table of the last _row_table lookup: a frozen Road and
# RiskMapParams hash all their fields, per query, to find the same table every step
_last_table: list = [None, 0.0, None, None]


def _open_rows(road: Road, ego_width_m: float, p: RiskMapParams, j0: int, j1: int
               ) -> _Rows | None:
    """The open rows among lattice rows j0..j1, or None if there are none (the same
    object for the same rows of the same table: a lane band's, every step)."""
    last = _last_table
    if last[0] is road and last[2] is p and last[1] == ego_width_m:
        table = last[3]  # the last query's objects: _row_table's answer without hashing them
    else:
        table = _row_table(road, ego_width_m, p)
        _last_table[:] = (road, ego_width_m, p, table)
    key = (j0, j1)
    memo = table.rows
    if key not in memo:
        if len(memo) >= 64:
            memo.clear()
        memo[key] = _select_rows(table, j0, j1)
    return memo[key]


def _select_rows(table: _RowTable, j0: int, j1: int) -> _Rows | None:
    # table rows of j0..j1 (beyond the table the road risk is infinite: not open)
    a, b = max(j0 - table.lo, 0), min(j1 + 1 - table.lo, len(table.d_list))
    opened = table.open_list
    lo, hi = bisect.bisect_left(opened, a), bisect.bisect_left(opened, b)
    if lo >= hi:
        return None
    first, last = opened[lo], opened[hi - 1]
    if last - first + 1 == hi - lo:
        return _Rows(table, slice(first, last + 1))
    return _Rows(table, np.array(opened[lo:hi]))


_COLUMN_BLOCK = 1024


@lru_cache(maxsize=64)
def _column_table(res: float, base: int) -> np.ndarray:
    table = np.arange(base, base + 2 * _COLUMN_BLOCK, dtype=float) * res
    table.setflags(write=False)  # shared by every query
    return table


def _columns(res: float, i0: int, i1: int) -> np.ndarray:
    """np.arange(i0, i1 + 1, dtype=float) * res (the same values: each is float(i) * res),
    sliced from a cached table where it fits."""
    base = i0 // _COLUMN_BLOCK * _COLUMN_BLOCK
    if i1 < base + 2 * _COLUMN_BLOCK:
        return _column_table(res, base)[i0 - base:i1 - base + 1]
    return np.arange(i0, i1 + 1, dtype=float) * res


class _Lattice:
    """The lattice of a query: its columns' stations ``ss`` (ss[c] = float(i0 + c) * res,
    lattice columns i0..) and its open rows."""

    __slots__ = ("ss", "i0", "res", "rows")

    def __init__(self, ss: np.ndarray, i0: int, res: float, rows: _Rows) -> None:
        self.ss, self.i0, self.res, self.rows = ss, i0, res, rows

    def s_at(self, col: int) -> float:
        """ss[col] by the same arithmetic, without indexing the array."""
        return (self.i0 + col) * self.res


class _Search:
    """The open rows x columns of a query, evaluated in windows."""

    def __init__(self, area: shapely.Geometry, grid: _Lattice, target_s_m: float,
                 target_d_m: float, screen: _Screen | None, p: RiskMapParams) -> None:
        self.area, self.screen, self.params = area, screen, p
        self.grid, self.ss, self.rows = grid, grid.ss, grid.rows
        self.dd2 = grid.rows.dd2(target_d_m)  # dist2 = dd2[row] + ds2[col]
        self.ds2 = (grid.ss - target_s_m) ** 2
        self.ts, self.td = float(target_s_m), float(target_d_m)
        self.res, self.i0 = grid.res, grid.i0
        shapely.prepare(area)

    def window(self, radius: float) -> tuple[int, int, int, int]:
        """(row_lo, row_hi, col_lo, col_hi): the rows and columns within ``radius`` of the
        target, padded by a lattice step (far above any rounding)."""
        reach = radius + self.res
        if not math.isfinite(reach):
            return (0, self.rows.dd.size, 0, self.ss.size)
        ts, td, res = self.ts, self.td, self.res
        c_lo = max(math.floor((ts - reach) / res) - self.i0, 0)
        c_hi = min(math.ceil((ts + reach) / res) - self.i0 + 1, self.ss.size)
        r_lo = bisect.bisect_left(self.rows.d_list, td - reach)
        r_hi = bisect.bisect_right(self.rows.d_list, td + reach)
        if c_hi <= c_lo or r_hi <= r_lo:
            return (0, 0, 0, 0)
        return (r_lo, r_hi, c_lo, c_hi)

    def evaluate(self, window: tuple[int, int, int, int],
                 done: tuple[int, int, int, int] = (0, 0, 0, 0),
                 disc: tuple[float, float] | None = None) -> tuple[float, int, int] | None:
        """(dist2, row, column) of the safe point of the area with the least (dist2, lattice
        order) among those in ``window`` but not in ``done``, and (``disc`` = (r2, inner2))
        with inner2 < dist2 <= r2; or None."""
        r_lo, r_hi, c_lo, c_hi = window
        if r_hi <= r_lo or c_hi <= c_lo:
            return None
        nr, nc = r_hi - r_lo, c_hi - c_lo
        screen = self.screen
        blocked: np.ndarray | None = None
        far: np.ndarray | None = None
        if screen is not None and not screen.enabled:
            far = np.zeros((nr, nc), dtype=bool)  # every point undecided
        elif screen is not None:
            box = (self.grid.s_at(c_lo), self.grid.s_at(c_hi - 1), self.rows.d_list[r_lo],
                   self.rows.d_list[r_hi - 1])
            tested = screen.tested(box)
            if tested and screen.covers(tested, box):
                return None  # inside a hexagon, every point
            if tested or not screen.finite_rows(r_lo, r_hi):
                if disc is None and nr * nc <= _DIRECT_POINTS:
                    return self._direct(window, done)
                blocked, far = screen.window(window, tested)
        dist2 = self.dd2[r_lo:r_hi, None] + self.ds2[c_lo:c_hi]
        skip = blocked
        if disc is not None:
            ring = dist2 > disc[0]
            if disc[1] >= 0.0:
                ring |= dist2 <= disc[1]
            skip = ring if skip is None else skip | ring
        q0, q1, p0, p1 = done
        if q1 > q0:  # evaluated already
            if skip is None:
                skip = np.zeros((nr, nc), dtype=bool)
            elif skip is blocked:
                skip = skip.copy()
            skip[q0 - r_lo:q1 - r_lo, p0 - c_lo:p1 - c_lo] = True
        if skip is not None:
            cand = (~skip).ravel().nonzero()[0]  # row-major: lattice order
            if cand.size == 0:
                return None
            row, col = np.divmod(cand, nc)
            row += r_lo
            col += c_lo
            return self._best(row, col, dist2.ravel()[cand],
                              None if far is None else far.ravel()[cand])
        # the whole window, without index arrays while nothing is undecided
        inside = shapely.contains_xy(self.area, self.ss[c_lo:c_hi],
                                     self.rows.dd[r_lo:r_hi, None])
        if far is not None and (inside & ~far).any():
            cand = inside.ravel().nonzero()[0]
            row, col = np.divmod(cand, nc)
            return self._best(row + r_lo, col + c_lo, dist2.ravel()[cand],
                              far.ravel()[cand], inside=True)
        if not inside.any():
            return None
        i = int(np.where(inside, dist2, np.inf).argmin())  # the method: no np.argmin wrapper
        r, c = divmod(i, nc)
        return dist2.item(i), r_lo + r, c_lo + c

    def _direct(self, window: tuple[int, int, int, int], done: tuple[int, int, int, int]
                ) -> tuple[float, int, int] | None:
        """``evaluate`` for a small window: the exact risk at all its points costs no more
        than the screen."""
        r_lo, r_hi, c_lo, c_hi = window
        dist2 = self.dd2[r_lo:r_hi, None] + self.ds2[c_lo:c_hi]
        safe = shapely.contains_xy(self.area, self.ss[c_lo:c_hi], self.rows.dd[r_lo:r_hi, None])
        safe &= self.screen.direct_safe(window)  # type: ignore[union-attr]
        q0, q1, p0, p1 = done
        if q1 > q0:  # evaluated already
            safe[q0 - r_lo:q1 - r_lo, p0 - c_lo:p1 - c_lo] = False
        if not safe.any():
            return None
        i = int(np.where(safe, dist2, np.inf).argmin())
        r, c = divmod(i, c_hi - c_lo)
        return dist2.item(i), r_lo + r, c_lo + c

    def _best(self, row: np.ndarray, col: np.ndarray, dist2: np.ndarray,
              far: np.ndarray | None, inside: bool = False) -> tuple[float, int, int] | None:
        """(dist2, row, column) of the least (dist2, order) safe point of the area among
        unblocked points; ``far``: those known safe if in the area (None: all, when no
        obstacle is near); ``inside``: all are known in the area."""
        if inside:
            safe = far.copy()  # type: ignore[union-attr]
            undecided = ~far  # type: ignore[operator]
        else:
            inside_area = shapely.contains_xy(self.area, self.ss[col], self.rows.dd[row])
            if far is None:
                safe, undecided = inside_area, None
            else:
                safe = inside_area & far
                undecided = inside_area & ~far
        if undecided is not None and undecided.any():
            best = dist2[safe].min() if safe.any() else np.inf
            check = (undecided & (dist2 <= best)).nonzero()[0]  # those that could beat it
            if check.size:
                safe[check] = self.screen.exact_safe(row[check], col[check])  # type: ignore[union-attr]
        if not safe.any():
            return None
        i = int(np.where(safe, dist2, np.inf).argmin())
        return dist2.item(i), int(row[i]), int(col[i])


class _Hexagons:
    """``potential.obstacle_risk`` of several convex obstacles at once, their edges stacked:
    per point and obstacle the same operations on the same values (the kernel
    ``edge_distances_sq``, then ``yukawa``), so the same results, with one set of numpy calls
    for all of them."""

    def __init__(self, polygons: list[tuple[list[float], list[float]]]) -> None:
        """``polygons``: each obstacle's vertex coordinates (xs, ys), all of one length."""
        k = len(polygons[0][0])
        if any(len(xs) != k for xs, _ in polygons):
            raise ValueError("all obstacles need the same number of vertices")
        columns: list[list[float]] = [[], [], [], [], []]
        vx, vy, ex, ey, ee = columns
        # each vertex to the next of its obstacle, in Python floats: the same rounded
        # operations as on numpy arrays, without a dozen small array calls
        for xs, ys in polygons:
            for i in range(k):
                j = i + 1 if i + 1 < k else 0
                dx, dy = xs[j] - xs[i], ys[j] - ys[i]
                vx.append(xs[i])
                vy.append(ys[i])
                ex.append(dx)
                ey.append(dy)
                ee.append(dx * dx + dy * dy)
        self.shape = (len(polygons), k)
        # (m * k, 1) columns and, for (edges, rows, columns) arrays, (m * k, 1, 1) ones
        self.columns = np.array(columns)[:, :, None]
        self.vx, self.vy, self.ex, self.ey, self.ee = self.columns
        self.blocks = self.columns[:, :, :, None]

    def add_risk(self, u: np.ndarray, px: np.ndarray, py: np.ndarray, p: RiskMapParams,
                 outside: bool = False) -> np.ndarray:
        """u + each obstacle's risk at the points, added in obstacle order as potential.risk does.
        ``outside``: the caller knows no point is inside an obstacle by the inside test
        below and only compares the result with U_thr, which the potential on contact
        exceeds, so neither correction to infinity changes that comparison."""
        m, k = self.shape
        ex, ey = self.ex, self.ey
        rx, ry, dist2 = edge_distances_sq(self.vx, self.vy, ex, ey, self.ee, px, py)
        dist = np.sqrt(dist2.reshape(m, k, -1).min(axis=1))
        if not outside:
            # on the inner side of every edge of its obstacle: inside (distance 0)
            dist[(ex * ry - ey * rx).reshape(m, k, -1).min(axis=1) >= 0.0] = 0.0
        r = yukawa(np.maximum(dist, TINY_M), p)
        if not outside:
            r[~(dist > 0.0)] = np.inf  # inside or on the boundary (and NaN, as np.where did)
        for j in range(m):
            u = u + r[j]
        return u


class _Screen:
    """Decides most lattice points without their exact risk, exactly as the risk would.

    - Inside a hexagon by the exact test (``ex * ry - ey * rx >= 0`` on every edge, which
      for finite values is ``ex * ry >= ey * rx``; the two products depend only on the row
      and only on the column, so they are tabulated once): infinite risk, unsafe.
    - At least the row's ``_far_table`` distance D from every hexagon (outside the line of
      some edge by D: convex hexagons, so a lower bound of the distance): safe, as the
      rounded sum road + sum_i U_obs,i is then at most the same rounded sum with each term
      replaced by an upper bound of the potential at D, which is <= U_thr. The test is
      ``ey * rx >= ex * ry + D * |e| (1 + 1e-9)``, far above the rounding of both sides.
      Hexagons whose vertex box is _IGNORE_M from the lattice's are bounded by the
      potential there and never tested; those D from a whole window need no test there.
    - Otherwise undecided: ``exact_safe`` (the risk itself) for those that matter.
    The shortcuts need finite convex CCW hexagons (``ObstacleShape.convex``), U_thr below
    the clip, and a potential that decreases with distance and exceeds twice U_thr within
    a micrometre (``_contact_risk``); without them every point of the area is undecided.
    """

    def __init__(self, near: NearShapes, grid: _Lattice, p: RiskMapParams) -> None:
        boxes = near.boxes
        m = len(boxes)
        ss, rows = grid.ss, grid.rows
        self.grid, self.ss, self.rows, self.params = grid, ss, rows, p
        self.all_boxes, self.k, self.m = boxes, len(boxes[0].xs), m
        self._hexagons: _Hexagons | None = None
        self.enabled = _shortcuts_hold_for(p) and all(sh.convex for sh in near.shapes)
        if not self.enabled:
            return
        s0, s1, d0, d1 = float(ss[0]), float(ss[-1]), rows.d_list[0], rows.d_list[-1]
        self.active = [j for j, box in enumerate(boxes)
                       if not _box_gap(box, s0, s1, d0, d1) >= _IGNORE_M]
        self.boxes = [boxes[j] for j in self.active]
        # reach: a hexagon this far from a window is far from all its points (where a row
        # can be far at all; ``finite``)
        self.far_scaled, self.finite, self.all_finite, self.reach = rows.far(
            len(self.active), m - len(self.active))
        self._tables: tuple[np.ndarray, ...] | None = None

    @property
    def hexagons(self) -> _Hexagons:
        """All hexagons' edges, for the exact risk (built when first needed)."""
        if self._hexagons is None:
            self._hexagons = _Hexagons([(b.xs, b.ys) for b in self.all_boxes])
        return self._hexagons

    def tables(self) -> tuple[np.ndarray, ...]:
        """(ex * ry per edge and row, ey * rx per edge and column, the far test's level per
        edge and row) of the active hexagons, as the exact test computes the products."""
        if self._tables is None:
            h, k, m = self.hexagons, self.k, self.m
            if len(self.active) == m:
                vx, vy, ex, ey, ee = h.vx, h.vy, h.ex, h.ey, h.ee
            else:
                e = np.concatenate([np.arange(j * k, j * k + k) for j in self.active])
                vx, vy, ex, ey, ee = h.vx[e], h.vy[e], h.ex[e], h.ey[e], h.ee[e]
            ex_ry = ex * (self.rows.dd - vy)
            # every edge is over a centimetre long (ObstacleShape.convex)
            self._tables = (ex_ry, ey * (self.ss - vx), ex_ry + np.sqrt(ee) * self.far_scaled)
        return self._tables

    def tested(self, box: tuple[float, float, float, float]) -> list[int]:
        """Active hexagons that may block, or be near, some point of the box (the others
        are at least ``reach`` from all of it)."""
        return [j for j, b in enumerate(self.boxes) if not _box_gap(b, *box) >= self.reach]

    def finite_rows(self, r_lo: int, r_hi: int) -> bool:
        """Whether every row from r_lo to r_hi can be far at all."""
        return self.all_finite or bool(self.finite[r_lo:r_hi].all())

    def window(self, window: tuple[int, int, int, int], tested: list[int]
               ) -> tuple[np.ndarray | None, np.ndarray]:
        """(blocked, far) masks of the window's rows x columns (blocked None: no point is),
        testing the ``tested`` hexagons (the others are far from the whole window)."""
        r_lo, r_hi, c_lo, c_hi = window
        nr, nc = r_hi - r_lo, c_hi - c_lo
        finite = self.finite[r_lo:r_hi, None]
        if not tested:
            return None, np.repeat(finite, nc, axis=1)
        m, k = len(tested), self.k
        edges = _edge_index(tested, len(self.boxes), k)
        ex_ry, ey_rx, level = self.tables()
        b = ey_rx[edges, None, c_lo:c_hi]  # (edges, 1, columns)
        # (m, rows, columns) boolean arrays (numpy's stubs say "or a bool")
        blocked = cast(np.ndarray, (ex_ry[edges, r_lo:r_hi, None] >= b).reshape(
            m, k, nr, nc).all(axis=1))
        near = cast(np.ndarray, (b >= level[edges, r_lo:r_hi, None]).reshape(
            m, k, nr, nc).any(axis=1))
        far = cast(np.ndarray, near.all(axis=0) if m > 1 else near[0])
        return cast(np.ndarray, blocked.any(axis=0) if m > 1 else blocked[0]), far & finite

    def covers(self, tested: list[int], box: tuple[float, float, float, float]) -> bool:
        """Whether one of the ``tested`` hexagons holds the whole box with a margin, so that
        the exact inside test finds every lattice point of the box inside: the test is
        affine in the point, so its least value over the box is at a corner, and 1e-6 is
        far above its rounding."""
        s0, s1, d0, d1 = box
        for j in tested:
            x0, x1, y0, y1, xs, ys = self.boxes[j]
            if not (x0 < s0 and s1 < x1 and y0 < d0 and d1 < y1):
                continue
            k = len(xs)
            if all((xs[(i + 1) % k] - xs[i]) * (d - ys[i]) - (ys[(i + 1) % k] - ys[i]) * (c - xs[i])
                   >= 1e-6 for i in range(k) for c in (s0, s1) for d in (d0, d1)):
                return True
        return False

    def direct_safe(self, window: tuple[int, int, int, int]) -> np.ndarray:
        """U <= U_thr and outside every hexagon (by the exact test) at the window's rows x
        columns, U computed as ``potential.risk`` does: the same operations as
        ``_Hexagons.add_risk`` on the same values, arranged as (edges, rows, columns)."""
        r_lo, r_hi, c_lo, c_hi = window
        h, p = self.hexagons, self.params
        m, k = h.shape
        vx, vy, ex, ey, ee = h.blocks
        # rx: (edges, 1, columns), ry: (edges, rows, 1)
        rx, ry, dist2 = edge_distances_sq(vx, vy, ex, ey, ee, self.ss[c_lo:c_hi],
                                          self.rows.dd[r_lo:r_hi, None])
        nr, nc = r_hi - r_lo, c_hi - c_lo
        dist = np.sqrt(dist2.reshape(m, k, nr, nc).min(axis=1))
        r = yukawa(np.maximum(dist, TINY_M), p)
        u = self.rows.road_u[r_lo:r_hi, None]
        for j in range(m):
            u = u + r[j]
        # U_thr < U_max, and near contact the potential exceeds U_thr (``enabled``): the
        # exact risk's corrections to infinity change nothing here but inside a hexagon
        safe = u <= p.risk_threshold
        # only a hexagon whose vertex box meets the window's can hold a point by the exact
        # test that is not within rounding of it (where the potential decides alike)
        s0, s1 = self.grid.s_at(c_lo), self.grid.s_at(c_hi - 1)
        d0, d1 = self.rows.d_list[r_lo], self.rows.d_list[r_hi - 1]
        hit = [j for j, b in enumerate(self.all_boxes)
               if b.s_min_m <= s1 and s0 <= b.s_max_m and b.d_min_m <= d1 and d0 <= b.d_max_m]
        if hit:
            e = _edge_index(hit, m, k)
            inside = (ex[e] * ry[e] >= ey[e] * rx[e]).reshape(len(hit), k, nr, nc).all(axis=1)
            safe &= ~(inside.any(axis=0) if len(hit) > 1 else inside[0])
        return safe

    def exact_safe(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """min(U, U_max) <= U_thr at unblocked points, U computed as ``potential.risk`` does (with
        the shortcuts enabled U_thr < U_max, so that is U <= U_thr)."""
        p, rows = self.params, self.rows
        u = self.hexagons.add_risk(rows.road_u[row], self.ss[col], rows.dd[row], p,
                                   outside=self.enabled)
        if not self.enabled:
            u = np.minimum(u, p.risk_max)
        return u <= p.risk_threshold


def _edge_index(which: list[int], count: int, k: int) -> slice | np.ndarray:
    """Index of the stacked edges (k each) of polygons ``which`` among ``count``."""
    if len(which) == count:
        return slice(None)
    if len(which) == 1:
        return slice(which[0] * k, which[0] * k + k)
    return np.concatenate([np.arange(j * k, j * k + k) for j in which])


def _box_gap(box: HexagonBox, s0: float, s1: float, d0: float, d1: float) -> float:
    """Distance between a hexagon's vertex box and [s0, s1] x [d0, d1]."""
    x0, x1, y0, y1 = box.s_min_m, box.s_max_m, box.d_min_m, box.d_max_m
    return math.hypot(max(x0 - s1, s0 - x1, 0.0), max(y0 - d1, d0 - y1, 0.0))


_last_shortcuts: list = [None, False]  # params and answer of the last _shortcuts_hold


def _shortcuts_hold_for(p: RiskMapParams) -> bool:
    """``_shortcuts_hold(p)``, the last answer again for the same object (no hashing)."""
    last = _last_shortcuts
    if last[0] is not p:
        last[:] = (p, _shortcuts_hold(p))
    return last[1]


@lru_cache(maxsize=16)
def _shortcuts_hold(p: RiskMapParams) -> bool:
    """Whether the potential permits ``_Screen``'s shortcuts (see there)."""
    return (p.risk_threshold < p.risk_max and p.yukawa_amplitude > 0.0
            and p.yukawa_alpha_per_m > 0.0 and _contact_risk(p) > 2.0 * p.risk_threshold)


def _contact_risk(p: RiskMapParams) -> float:
    """A lower bound of the potential within a micrometre, as ``obstacle_risk`` computes it
    (the exact inside test can err only that close to a hexagon: rounding over edges of a
    centimetre to a kilometre, ``ObstacleShape.convex``)."""
    return p.yukawa_amplitude * math.exp(-p.yukawa_alpha_per_m * 1e-6) / 1e-6


_FAR_CANDIDATES_M = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.1, 1.2,
                     1.3, 1.4, 1.6, 1.8, 2.0, 2.3, 2.6, 3.0, 3.5, 4.0, 5.0, 6.0)
_IGNORE_M = 6.0  # [m] hexagons this far from the lattice are bounded, never tested
_BOUND_SLACK_M = 1e-6  # [m] far above the rounding of computed distances (~1e-12 m here)


@lru_cache(maxsize=64)
def _far_table(road: Road, ego_width_m: float, p: RiskMapParams, active: int, ignored: int
               ) -> np.ndarray:
    """Per row of ``_road_risk_table``: the least candidate distance D such that a point D
    from each of ``active`` hexagons and _IGNORE_M from ``ignored`` more is safe whatever
    their exact risks (inf if none is): road risk plus upper bounds of the potentials,
    grown by 1e-12 to cover the rounding of a sum in any order, stays <= U_thr."""
    _, table = _road_risk_table(road, ego_width_m, p)
    cand = np.array(_FAR_CANDIDATES_M)

    def bound(d: np.ndarray) -> np.ndarray:
        # the potential decreases with distance; 1e-9 covers the rounding of exp and of
        # the exact evaluation
        d = d - _BOUND_SLACK_M
        return yukawa(d, p) * (1.0 + 1e-9)

    rest = ignored * bound(np.array([_IGNORE_M]))
    u = (table[:, None] + active * bound(cand)[None, :] + rest) * (1.0 + 1e-12)
    ok = u <= p.risk_threshold
    return np.where(ok.any(axis=1), cand[ok.argmax(axis=1)], np.inf)


@lru_cache(maxsize=64)
def _road_risk_table(road: Road, ego_width_m: float, p: RiskMapParams) -> tuple[int, np.ndarray]:
    """road_risk at every lattice row from well beyond the right edge to beyond the left one:
    (index of the first row, risks)."""
    res, off = p.grid_resolution_m, road.ego_lane_center_d
    lo = math.floor((road.right_edge_d - ego_width_m - off) / res) - 2
    hi = math.ceil((road.left_edge_d + ego_width_m - off) / res) + 2
    rows = np.arange(lo, hi + 1, dtype=float)
    return lo, road_risk_for_width(rows * res + off, road, ego_width_m, p)

