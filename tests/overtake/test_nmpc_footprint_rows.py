"""A curved road's footprint rows (NmpcParams.footprint_rows): from random admissible states
towards references at the road's edges, every stage of a plan keeps the footprint's four
corners on the road, measured in the road's own frame; without the rows it does not."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from overtake.config import NmpcParams, VehicleParams
from overtake.dynamics import StateIndex
from overtake.nmpc import Nmpc
from overtake.planner import stage_curvature
from overtake.refpath import RefPath
from overtake.roadahead import stage_d_bounds
from overtake.snapshot import Road

VEH = VehicleParams()
PAR = NmpcParams()
N, DT = PAR.horizon_steps, PAR.step_s
LANE_M = 3.2  # [m]


def _bends() -> Road:
    """200 m straight, a left bend of 12 m radius over 120 degrees, a right one of 20 m over
    90 degrees, then straight: vertices every metre."""
    pieces = [(100.0, 0.0), (12.0 * math.radians(120.0), 1.0 / 12.0),
              (20.0 * math.radians(90.0), -1.0 / 20.0), (100.0, 0.0)]
    kappa = np.concatenate([np.full(int(round(length)), k) for length, k in pieces])
    heading = np.concatenate([[0.0], np.cumsum(kappa)])  # 1 m steps
    mid = 0.5 * (heading[:-1] + heading[1:])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid))])
    path = RefPath(x, y, heading, np.full(x.size, LANE_M), np.full(x.size, 20.0))
    return Road(0.0, 0.0, 0.0, LANE_M, path.length_m, 20.0, path)


ROAD = _bends()


def _off_road_m(s_m: float, d_m: float, psi_rad: float) -> float:
    """[m] how far the farthest corner is beyond the road's edges (d = +-lane width) in the
    path's frame (> 0: off), the corners placed in the world by the frame at the centre."""
    path = ROAD.path
    assert path is not None
    x, y = path.to_world_point(s_m, d_m)
    heading = path.heading_at_point(s_m) + psi_rad
    c, sn = math.cos(heading), math.sin(heading)
    worst = -math.inf
    for along in (0.5 * VEH.length_m, -0.5 * VEH.length_m):
        for across in (0.5 * VEH.width_m, -0.5 * VEH.width_m):
            _, d = path.to_road_point(x + along * c - across * sn, y + along * sn + across * c)
            worst = max(worst, abs(d) - LANE_M)
    return worst


def _worst_plans(rows: bool, bend: bool = True, samples: int = 24) -> tuple[float, int]:
    """The worst corner overhang over every stage 1..N of the plans that solved, and how
    many solved, from random states before and in the bends; ``bend``: the bounds narrowed
    by the frame's bend over the body (roadahead.stage_d_bounds)."""
    nmpc = Nmpc(VEH, replace(PAR, footprint_rows=rows))
    rng = np.random.default_rng(7)
    worst, solved = -math.inf, 0
    for _ in range(samples):
        s0 = float(rng.uniform(95.0, 150.0))
        v0 = float(rng.uniform(4.0, 9.0))
        d0 = float(rng.uniform(-2.0, 1.6))
        x0 = np.array([s0, d0, float(rng.uniform(-0.08, 0.08)), v0])
        if _off_road_m(s0, d0, float(x0[StateIndex.PSI])) > -0.05:
            continue  # not an admissible start
        # a reference at one of the edges: the plan rides its bound
        d_ref = float(rng.choice([-1.0, 1.0])) * (LANE_M - 0.2)
        x_ref = np.array([s0 + 12.0, d_ref, 0.0, float(rng.uniform(5.0, 10.0))])
        bounds = stage_d_bounds(ROAD.at(s0), s0, v0, VEH, N, DT, corners=bend)
        kappa = stage_curvature(ROAD, s0 + v0 * DT * np.arange(N + 1))
        nmpc.reset()
        res = nmpc.solve(x0, x_ref, [], bounds, curvature=kappa)
        if not res.ok:
            continue
        solved += 1
        worst = max(worst, max(_off_road_m(*map(float, st[:3])) for st in res.states[1:]))
    return worst, solved


def test_every_stage_keeps_the_footprints_corners_on_a_curved_road() -> None:
    worst, solved = _worst_plans(rows=True)
    assert solved >= 12
    # the rows and the bend are conservative; 5 mm: the bend sampled at the path's vertices
    assert worst <= 0.005
    # the same bounds without the rows: the centre keeps half the width, the corners do not
    worst_off, solved_off = _worst_plans(rows=False)
    assert solved_off >= 12
    assert worst_off > 0.05
    # the rows without the frame's bend: a corner ahead on a left bend lies right of the
    # centre's line across the frame
    worst_flat, _ = _worst_plans(rows=True, bend=False)
    assert worst_flat > 0.05
