"""Footprints and obstacle polygons in the planner's road frame (s along the road, d left).

Obstacle polygons are built in configuration space for the ego's centre: each vehicle's
inflated rectangle is grown by the ego's half length and half width, and the velocity
triangles are appended to its front and rear edges. The result is a convex hexagon, so the
distance from many grid points to it is a few vectorised numpy operations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import shapely

from overtake.config import RiskMapParams, VehicleParams
from overtake.snapshot import Direction, PerceivedVehicle, Road


@dataclass(frozen=True)
class RoadVehicle:
    """A perceived vehicle expressed in the road frame."""

    vehicle_id: str
    s_m: float  # [m] centre, along the road
    d_m: float  # [m] centre, lateral (left positive)
    psi_rad: float  # [rad] heading relative to the road direction
    v_mps: float  # [m/s]
    length_m: float  # [m]
    width_m: float  # [m]
    direction: Direction

    @property
    def vs_mps(self) -> float:
        """Velocity component along the road (negative for oncoming traffic)."""
        return self.v_mps * math.cos(self.psi_rad)

    @property
    def vd_mps(self) -> float:
        return self.v_mps * math.sin(self.psi_rad)

    def moved_on(self, dt_s: float) -> RoadVehicle:
        """Where it is ``dt_s`` later at its velocity now (the constant-velocity prediction)."""
        return replace(self, s_m=self.s_m + self.vs_mps * dt_s,
                       d_m=self.d_m + self.vd_mps * dt_s)

    @property
    def front_s_m(self) -> float:
        """Station of the end that points along the road (+s)."""
        return self.s_m + 0.5 * self.length_m

    @property
    def rear_s_m(self) -> float:
        return self.s_m - 0.5 * self.length_m


def to_road_vehicle(v: PerceivedVehicle, road: Road) -> RoadVehicle:
    """``v`` in the road frame. Its heading there, which sets both its footprint and its
    predicted motion (risk map, FSM, the NMPC's constant-velocity obstacles), is its world
    heading against the frame's, except on a curved road for a vehicle known to drive on
    one of the road's lanes (``lateral_speed_mps`` given): along the road in its direction
    of travel, turned by its motion across its lane. Its world heading there is that of
    its lane's polyline, whose corners the frame's centre line rounds: near a node it is
    off the frame's by a good part of the node's angle (on Bergstrasse up to 19 degrees, a
    car predicted up to 4.8 m across the road over the NMPC's 1 s horizon; in its hairpin
    2.7 m for the 21 m/s cars that pass the ego there)."""
    s, d = road.to_road_point(v.x_m, v.y_m)
    lateral = v.lateral_speed_mps
    if road.path is None or lateral is None:
        return RoadVehicle(
            v.vehicle_id, s, d, wrap_angle(v.psi_rad - road.heading_at_point(s)), v.v_mps,
            v.length_m, v.width_m, v.direction,
        )
    along = 0.0 if v.direction is Direction.SAME else math.pi
    return RoadVehicle(
        v.vehicle_id, s, d, wrap_angle(along + math.atan2(lateral, v.v_mps)),
        math.hypot(v.v_mps, lateral), v.length_m, v.width_m, v.direction,
    )


try:  # the C function behind shapely.set_coordinates (shapely >= 2.0)
    from shapely.lib import set_coordinates as _lib_set_coordinates
except ImportError:  # pragma: no cover - a shapely that moved it: the public function
    _lib_set_coordinates = None


def set_pool_coordinates(pool: np.ndarray, coords: np.ndarray) -> None:
    """``shapely.set_coordinates(pool, coords)`` for an object array of geometries and a
    C-contiguous float64 (n, 2) array of exactly their n coordinates, as the callers' pools
    hold: the same new geometries, without the public function's checks, its conversion
    copy and its coordinate count (those cost more than the C call itself)."""
    if _lib_set_coordinates is None:  # pragma: no cover
        shapely.set_coordinates(pool, coords)
    else:
        _lib_set_coordinates(pool, coords)


def wrap_angle(a_rad: float) -> float:
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def rectangle(
    s_m: float, d_m: float, psi_rad: float, length_m: float, width_m: float
) -> np.ndarray:
    """Corners (4, 2) of a rotated rectangle, counter-clockwise."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    hl, hw = 0.5 * length_m, 0.5 * width_m
    local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([s_m, d_m])


def footprint(s_m: float, d_m: float, psi_rad: float, length_m: float, width_m: float
              ) -> shapely.Polygon:
    return shapely.Polygon(rectangle(s_m, d_m, psi_rad, length_m, width_m))


def triangle_length_m(v_ego_mps: float, v_obstacle_mps: float, p: RiskMapParams) -> float:
    """Velocity-triangle nose length, authors: min(Tf * v_ev / d0 * exp(gamma |v_lv|), 50)."""
    raw = p.triangle_tf_s * v_ego_mps / p.triangle_d0_m * math.exp(
        p.triangle_gamma_s_per_m * abs(v_obstacle_mps)
    )
    return float(min(max(raw, p.triangle_min_m), p.triangle_max_m))


def triangle_lengths_m(veh: RoadVehicle, ego_v_mps: float, p: RiskMapParams
                       ) -> tuple[float, float]:
    """(front, rear) nose lengths [m] of ``veh``'s velocity triangles, front = along its
    heading, each within [triangle_min_m, triangle_max_m].

    "paper": both ``triangle_length_m``. "speed": a same-direction vehicle's rear nose is
    the ground the ego closes on it in ``triangle_closing_time_s`` (a lane change around it
    fits), its front nose its own headway ``triangle_merge_headway_s`` behind an ego that
    merges in front of it; an oncoming vehicle's front nose (towards the ego) is the closing
    speed times ``triangle_oncoming_headway_s``, its rear nose the floor."""
    if p.triangle_model == "paper":
        tri = triangle_length_m(ego_v_mps, veh.v_mps, p)
        return tri, tri
    v_along = veh.vs_mps  # negative for oncoming traffic
    if veh.direction is Direction.ONCOMING:
        front = p.triangle_oncoming_headway_s * max(ego_v_mps - v_along, 0.0)
        rear = 0.0
    else:
        front = p.triangle_merge_headway_s * max(v_along, 0.0)
        rear = p.triangle_closing_time_s * max(ego_v_mps - v_along, 0.0)
    return (float(min(max(front, p.triangle_min_m), p.triangle_max_m)),
            float(min(max(rear, p.triangle_min_m), p.triangle_max_m)))


@dataclass(frozen=True)
class ObstacleShape:
    """A vehicle's configuration-space hexagon for the ego's centre (road frame)."""

    vehicle: RoadVehicle
    vertices: np.ndarray  # (6, 2) convex, counter-clockwise
    front_vertex: tuple[float, float]  # [m] nose of the front triangle
    rear_vertex: tuple[float, float]  # [m] nose of the rear triangle
    triangle_front_m: float  # [m]
    triangle_rear_m: float  # [m]
    # finite vertices in convex CCW position (up to rounding): the risk map may then bound
    # the distance to the hexagon by the distance to its edges' lines
    convex: bool = False


def hexagon_half_sizes(veh: RoadVehicle, ego_v_mps: float, ego: VehicleParams,
                       p: RiskMapParams) -> tuple[float, float, float]:
    """(half length, half width, longer triangle nose) of the vehicle's hexagon: the
    inflated rectangle grown by the ego's half size, and the velocity triangles' length."""
    hl = 0.5 * p.polygon_inflation * veh.length_m + 0.5 * ego.length_m
    hw = 0.5 * p.polygon_inflation * veh.width_m + 0.5 * ego.width_m
    return hl, hw, max(triangle_lengths_m(veh, ego_v_mps, p))


def obstacle_shape(
    veh: RoadVehicle, ego_v_mps: float, ego: VehicleParams, p: RiskMapParams
) -> ObstacleShape:
    hl = 0.5 * p.polygon_inflation * veh.length_m + 0.5 * ego.length_m
    hw = 0.5 * p.polygon_inflation * veh.width_m + 0.5 * ego.width_m
    front, rear = triangle_lengths_m(veh, ego_v_mps, p)
    tri = max(front, rear)
    local = np.array(
        [[hl + front, 0.0], [hl, hw], [-hl, hw], [-hl - rear, 0.0], [-hl, -hw], [hl, -hw]]
    )
    c, s = math.cos(veh.psi_rad), math.sin(veh.psi_rad)
    rot = np.array([[c, -s], [s, c]])
    verts = local @ rot.T + np.array([veh.s_m, veh.d_m])
    # CCW and convex for hl, hw > 0 and tri >= 0; the bounds keep every angle and edge far
    # from degenerate, so rounding cannot blur inside from outside
    convex = 1e-2 <= hl <= 1e3 and 1e-2 <= hw <= 1e3 and 0.0 <= tri <= 1e3 and math.isfinite(
        veh.s_m + veh.d_m + veh.psi_rad)
    # the noses as Python floats (numpy scalars made every sum with them slower)
    nose_f, nose_r = verts[0].tolist(), verts[3].tolist()
    return ObstacleShape(veh, verts, (nose_f[0], nose_f[1]), (nose_r[0], nose_r[1]), front, rear,
                         convex)


def distance_to_convex(vertices: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Euclidean distance from points to a convex CCW polygon; 0 inside."""
    ex = (np.concatenate([vertices[1:, 0], vertices[:1, 0]]) - vertices[:, 0])[:, None]
    ey = (np.concatenate([vertices[1:, 1], vertices[:1, 1]]) - vertices[:, 1])[:, None]
    rx, ry, dist2 = edge_distances_sq(vertices[:, 0:1], vertices[:, 1:2], ex, ey,
                                      ex * ex + ey * ey, px[None, :], py[None, :])
    dist = np.sqrt(dist2.min(axis=0))
    inside = ((ex * ry - ey * rx) >= 0.0).all(axis=0)
    return np.where(inside, 0.0, dist)


def edge_distances_sq(vx: np.ndarray, vy: np.ndarray, ex: np.ndarray, ey: np.ndarray,
                      ee: np.ndarray, px: np.ndarray, py: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The point-to-polygon kernel: (rx, ry, squared distance) from points (px, py) to
    edges from vertex (vx, vy) along (ex, ey) to the next vertex, ee = ex^2 + ey^2 [m^2],
    all broadcast together. (rx, ry) is the point relative to the vertex: a point is inside
    a CCW polygon if ex * ry - ey * rx >= 0 on all its edges; outside, its distance is the
    root of the least squared distance over the edges. Every distance to an obstacle in the
    risk map is computed here, so the fast paths round exactly as ``distance_to_convex``."""
    rx = px - vx
    ry = py - vy
    # minimum(maximum()) rather than clip: faster; they differ only in the sign of a zero t,
    # which leaves dx * dx and dy * dy unchanged
    t = np.minimum(np.maximum((rx * ex + ry * ey) / ee, 0.0), 1.0)
    dx = rx - t * ex
    dy = ry - t * ey
    return rx, ry, dx * dx + dy * dy
