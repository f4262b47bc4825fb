"""Reachable set R of the ego's centre at the end of the horizon T_h, eq. (12).

The authors integrate the bicycle model at the steering extremes. Constant extreme inputs
alone do not bound what piecewise-constant inputs reach (a turn followed by straight driving
ends outside the constant-steering arc), so R here is the convex hull of the end points of a
family of extreme input sequences: every constant steering on a grid with full throttle or
full braking, and every single switch between steering {-max, 0, +max} and acceleration
{min, max} at each step. The authors also subtract the region reached while braking; with
steering that may change every step the ego can zig-zag into that region, so it is kept.

The hull is grown by ``_MARGIN_M``: at the speed bound, where the throttle family saturates,
random piecewise-constant inputs were seen to end up to 0.05 m outside the bare hull.

R depends on the ego's pose only through a rigid motion, so it is computed in the ego frame
and then placed at the ego's pose. In the ego frame it depends on the speed alone: speeds are
binned (``_SPEED_BIN_MPS``) and R for a speed in [v_lo, v_hi] is the hull of the end points
from both bin edges, cached per bin. End points move continuously with v0, so the hull of
both edges (plus the margin) contains those of every speed between; a test checks it at
random speeds.

A run meets about twenty speed bins at ~1.9 ms each, a twelfth of a paper run's wall time,
and every run of a sweep is a fresh process: the rings of all bins from v_min to v_max are
therefore computed once per machine and kept in the cache directory (``overtake.cache``),
keyed by the vehicle's motion limits, the horizon and the source of this module and of the
dynamics.
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import zipfile
from dataclasses import fields
from functools import lru_cache
from pathlib import Path

import numpy as np
import shapely

from overtake import dynamics
from overtake.cache import cache_dir, write_atomically
from overtake.config import VehicleParams
from overtake.dynamics import StateIndex
from overtake.geometry import set_pool_coordinates

_MARGIN_M = 0.1  # [m] outward growth of the hull (see the module docstring)
_SPEED_BIN_MPS = 0.5  # [m/s] width of the cached speed bins

log = logging.getLogger(__name__)


@lru_cache(maxsize=8)
def _input_family(p: VehicleParams, steps: int, n_const_steer: int = 9) -> tuple:
    dm, a_lo, a_hi = p.delta_max_rad, p.a_min_mps2, p.a_max_mps2
    acc: list[list[float]] = []
    steer: list[list[float]] = []
    for d in np.linspace(-dm, dm, n_const_steer):
        for a in (a_lo, a_hi):
            acc.append([a] * steps)
            steer.append([float(d)] * steps)
    for k in range(1, steps):
        for d1 in (-dm, 0.0, dm):
            for d2 in (-dm, 0.0, dm):
                for a1 in (a_lo, a_hi):
                    for a2 in (a_lo, a_hi):
                        acc.append([a1] * k + [a2] * (steps - k))
                        steer.append([d1] * k + [d2] * (steps - k))
    return np.array(acc).T.copy(), np.array(steer).T.copy()  # (steps, M) each


def end_points(v0_mps: float, p: VehicleParams, steps: int, dt_s: float) -> np.ndarray:
    """(2, M) ego-frame end points of the extreme input family from speed v0."""
    acc, steer = _input_family(p, steps)
    x = np.zeros((4, acc.shape[1]))
    x[StateIndex.V] = v0_mps
    for k in range(steps):
        x = dynamics.step(x, np.stack([acc[k], steer[k]]), p, dt_s)
    return x[:2]


@lru_cache(maxsize=512)
def _end_points_cached(v0_mps: float, p: VehicleParams, steps: int, dt_s: float) -> np.ndarray:
    """end_points, kept: neighbouring speed bins share an edge speed (~1.2 ms each)."""
    pts = end_points(v0_mps, p, steps, dt_s)
    pts.setflags(write=False)
    return pts


@lru_cache(maxsize=512)
def _ego_frame_ring(bin_index: int, p: VehicleParams, steps: int, dt_s: float) -> np.ndarray:
    """(K, 2) exterior ring of R in the ego frame for every speed of one bin."""
    v_lo = min(max(bin_index * _SPEED_BIN_MPS, p.v_min_mps), p.v_max_mps)
    v_hi = min(max((bin_index + 1) * _SPEED_BIN_MPS, p.v_min_mps), p.v_max_mps)
    pts = np.hstack([_end_points_cached(v_lo, p, steps, dt_s),
                     _end_points_cached(v_hi, p, steps, dt_s)])
    # shapely.multipoints: the same MultiPoint as the constructor, a third cheaper
    hull = shapely.multipoints(pts.T).convex_hull.buffer(_MARGIN_M, quad_segs=4)
    return np.asarray(hull.exterior.coords)


def ring_table_path(p: VehicleParams, steps: int, dt_s: float) -> Path:
    """Cache file of the rings for this vehicle and horizon."""
    # the footprint does not enter R (the campaign draws it per sample)
    motion = tuple((f.name, getattr(p, f.name)) for f in fields(p)
                   if f.name not in ("length_m", "width_m"))
    digest = hashlib.sha256(
        repr((motion, steps, dt_s, _MARGIN_M, _SPEED_BIN_MPS, np.__version__,
              shapely.__version__)).encode()
        + Path(__file__).read_bytes() + Path(dynamics.__file__).read_bytes())
    return cache_dir() / f"reachable-{digest.hexdigest()[:16]}.npz"


@lru_cache(maxsize=8)
def _ring_table(p: VehicleParams, steps: int, dt_s: float) -> tuple[np.ndarray, ...]:
    """``_ego_frame_ring`` of every bin up to v_max, from the cache file or made (and kept)."""
    path = ring_table_path(p, steps, dt_s)
    try:
        with np.load(path) as f:
            coords, offsets = f["coords"], f["offsets"]
        return tuple(np.split(coords, offsets[1:-1]))
    except FileNotFoundError:
        pass
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        log.warning("rebuilding unreadable reachable-set cache %s (%s)", path, exc)
    n_bins = int(math.floor(p.v_max_mps / _SPEED_BIN_MPS)) + 1
    rings = tuple(_ego_frame_ring(b, p, steps, dt_s) for b in range(n_bins))
    offsets = np.cumsum([0] + [len(r) for r in rings])
    try:
        buf = io.BytesIO()
        np.savez(buf, coords=np.concatenate(rings), offsets=offsets)
        write_atomically(path, buf.getvalue())
    except OSError as exc:  # an unwritable cache costs time, never the run
        log.warning("cannot keep the reachable-set cache at %s (%s)", path, exc)
    return rings


def prepare(p: VehicleParams, steps: int, dt_s: float) -> None:
    """Load (or, once per machine, build) the table now, so the first step does not pay it."""
    _ring_table(p, steps, dt_s)


def reachable_set(
    x_m: float, y_m: float, psi_rad: float, v_mps: float, p: VehicleParams, steps: int,
    dt_s: float, curvature_1pm: float = 0.0,
) -> shapely.Polygon:
    """R as a polygon, in the same frame as (x, y, psi). ``curvature_1pm``: that frame is a
    curved road's curvilinear one, whose path has this curvature at the ego: R is computed as
    on a straight road and sheared into it (a point ds ahead in the tangent frame lies
    kappa ds^2 / 2 further right of the path; second order in kappa ds, 0.05 m at 0.01 1/m
    and 10 m)."""
    bin_index = int(math.floor(v_mps / _SPEED_BIN_MPS))
    table = _ring_table(p, steps, dt_s)
    ring = table[bin_index] if 0 <= bin_index < len(table) else _ego_frame_ring(
        bin_index, p, steps, dt_s)
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    world = ring @ np.array([[c, s], [-s, c]]) + np.array([x_m, y_m])
    if curvature_1pm != 0.0:
        ds = world[:, 0] - x_m
        world[:, 1] -= 0.5 * curvature_1pm * ds * ds
    pool = _POOLS.get(len(world))
    if pool is None:
        polygon = shapely.polygons(world)  # the Polygon constructor builds the same, slower
        if shapely.get_num_coordinates(polygon) == len(world):  # a closed ring, as stored
            _POOLS[len(world)] = np.array([polygon])
        return polygon
    # The same polygon as shapely.polygons(world) at half the cost: set_coordinates puts a
    # new polygon with these coordinates in the pool (the ones it held before stay as they
    # are, so earlier plans keep their sets).
    set_pool_coordinates(pool, world)
    return pool[0]


# ring length -> an array of one polygon with a ring of that many points (reachable_set)
_POOLS: dict[int, np.ndarray] = {}
