"""The bounded SafetyMonitor (exact shapely checks only where a figure can change) gives the
same figures, bit for bit, as checking every footprint exactly (the reference below)."""

from __future__ import annotations

import math

import numpy as np
import shapely

from cosim.safety import SafetyMonitor
from overtake.geometry import rectangle
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road

L, W = 4.8, 1.9


def _reference(road: Road, ego: EgoState, vehicles: list[PerceivedVehicle],
               margin: float = 0.5) -> tuple:
    """Every footprint checked exactly: (gap_nearest, gap_lead, gap_onc, ttc, touching)."""
    corners = rectangle(ego.x_m, ego.y_m, ego.psi_rad, L, W)
    ego_fp = shapely.Polygon(corners)
    ego_s, ego_d = road.to_road(corners[:, 0], corners[:, 1])
    ego_s_c = float(road.to_road(ego.x_m, ego.y_m)[0])
    intrusion = max(0.0, float(np.max(ego_d)))
    gap_nearest = gap_lead = gap_onc = ttc = None
    touching = {}
    for v in vehicles:
        v_corners = rectangle(v.x_m, v.y_m, v.psi_rad, v.length_m, v.width_m)
        dist = float(ego_fp.distance(shapely.Polygon(v_corners)))
        gap_nearest = dist if gap_nearest is None else min(gap_nearest, dist)
        ahead = float(road.to_road(v.x_m, v.y_m)[0]) > ego_s_c
        if dist <= 0.0:
            touching[v.vehicle_id] = intrusion > 0.0 or (v.direction is Direction.SAME and ahead)
        if not ahead:
            continue
        if v.direction is Direction.SAME:
            gap_lead = dist if gap_lead is None else min(gap_lead, dist)
            continue
        gap_onc = dist if gap_onc is None else min(gap_onc, dist)
        v_s, v_d = road.to_road(v_corners[:, 0], v_corners[:, 1])
        lateral_gap = max(float(np.min(v_d)) - float(np.max(ego_d)),
                          float(np.min(ego_d)) - float(np.max(v_d)))
        closing = ego.v_mps + v.v_mps
        if lateral_gap <= margin and closing > 0.0:
            t = max(0.0, float(np.min(v_s)) - float(np.max(ego_s))) / closing
            ttc = t if ttc is None else min(ttc, t)
    return gap_nearest, gap_lead, gap_onc, ttc, touching, intrusion


def _scene(rng: np.random.Generator, road: Road, k: int) -> tuple:
    s0 = rng.uniform(0.0, 2900.0)
    d0 = rng.uniform(-3.0, 3.0)
    ex, ey = road.to_world(s0, d0)
    ego = EgoState(float(ex), float(ey), road.heading_rad + rng.normal(0.0, 0.3),
                   float(rng.uniform(0.0, 20.0)))
    vehicles = []
    for i in range(k):
        scale = rng.choice([3.0, 8.0, 40.0, 400.0])
        s, d = s0 + rng.normal(0.0, scale), rng.choice([-1.75, 1.75]) + rng.normal(0.0, 0.8)
        x, y = road.to_world(s, d)
        oncoming = bool(rng.random() < 0.5)
        psi = road.heading_rad + (math.pi if oncoming else 0.0) + rng.normal(0.0, 0.2)
        vehicles.append(PerceivedVehicle(
            f"v{i}", float(x), float(y), psi, float(rng.uniform(-1.0, 25.0)),
            float(rng.uniform(3.0, 12.0)), float(rng.uniform(1.5, 2.6)),
            Direction.ONCOMING if oncoming else Direction.SAME))
    return ego, vehicles


def test_bounded_checks_match_exact_checks_bit_for_bit() -> None:
    rng = np.random.default_rng(2026)
    for heading in (0.0, 0.7, -2.9):
        road = Road(origin_x_m=120.5, origin_y_m=-33.25, heading_rad=heading)
        monitor = SafetyMonitor(road, L, W, 0.1)
        for step in range(1500):
            ego, vehicles = _scene(rng, road, int(rng.integers(0, 12)))
            got = monitor.update(step * 0.1, ego, vehicles)
            gap_nearest, gap_lead, gap_onc, ttc, touching, intrusion = _reference(
                road, ego, vehicles)
            assert (got.gap_nearest_m, got.gap_lead_m, got.gap_oncoming_m, got.ttc_oncoming_s,
                    got.intrusion_m) == (gap_nearest, gap_lead, gap_onc, ttc, intrusion)
            assert got.in_contact == tuple(sorted(touching))
