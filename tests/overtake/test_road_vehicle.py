"""Other vehicles in the road frame (overtake.geometry.to_road_vehicle): on a curved road a
vehicle that follows its lane is predicted along the road, not along its heading, whose
polyline corners the frame rounds; one that moves across its lane still moves across."""

from __future__ import annotations

import math

import numpy as np
import pytest

from overtake.config import NmpcParams, VehicleParams
from overtake.geometry import to_road_vehicle, wrap_angle
from overtake.nmpc import ellipse_for
from overtake.refpath import RefPath
from overtake.snapshot import Direction, PerceivedVehicle, Road

WIDTH_M = 3.5  # [m] lane width
TURN_RAD = math.radians(45.0)  # the node's angle
NODE_S_M = 100.0  # [m] where the centre line turns
HORIZON_S = NmpcParams().horizon_steps * NmpcParams().step_s  # [s] the NMPC's 1 s


def _kinked_road() -> Road:
    """A centre line straight along x for 100 m, then 45 degrees to the left for 100 m:
    one OSM-like node, which the frame rounds."""
    x = np.array([0.0, NODE_S_M, NODE_S_M + 100.0 * math.cos(TURN_RAD)])
    y = np.array([0.0, 0.0, 100.0 * math.sin(TURN_RAD)])
    path = RefPath.from_polyline(x, y, np.full(3, WIDTH_M), np.full(3, 25.0))
    return Road(0.0, 0.0, 0.0, WIDTH_M, path.length_m, 25.0, path=path)


def _on_lane(road: Road, along_m: float, direction: Direction, v_mps: float,
             lateral_mps: float | None) -> PerceivedVehicle:
    """A vehicle on the kinked polyline of its lane (the centre line's, shifted half a lane
    to its right), ``along_m`` from the node along the polyline (negative: before it), with
    that polyline segment's heading, as a simulator drives it."""
    heading = 0.0 if along_m < 0.0 else TURN_RAD  # the segment it is on, ego's direction
    nx, ny = -math.sin(heading), math.cos(heading)  # left of the centre line
    side = -0.5 if direction is Direction.SAME else 0.5
    if along_m < 0.0:
        px, py = NODE_S_M + along_m, 0.0
    else:
        px, py = NODE_S_M + along_m * math.cos(TURN_RAD), along_m * math.sin(TURN_RAD)
    # a segment's offset line, clear of the inner miter (0.72 m from the node)
    x, y = px + side * WIDTH_M * nx, py + side * WIDTH_M * ny
    psi = heading if direction is Direction.SAME else wrap_angle(heading + math.pi)
    return PerceivedVehicle("car", x, y, psi, v_mps, 4.5, 1.8, direction, lateral_mps)


def _drift_m(veh: PerceivedVehicle, road: Road) -> float:
    """[m] how far across the road the NMPC's obstacle moves over its horizon."""
    obs = ellipse_for(to_road_vehicle(veh, road), VehicleParams(), NmpcParams())
    return obs.v_mps * math.sin(obs.psi_rad) * HORIZON_S


@pytest.mark.parametrize("direction", list(Direction))
@pytest.mark.parametrize("along_m", [-1.5, 1.5])
def test_a_car_following_a_kinked_lane_is_predicted_along_the_road(direction: Direction,
                                                                   along_m: float) -> None:
    road = _kinked_road()
    by_heading = _on_lane(road, along_m, direction, 21.0, None)
    on_lane = _on_lane(road, along_m, direction, 21.0, 0.0)
    # its heading is the segment's, 9-15 degrees off the rounded frame: a 21 m/s car
    # was predicted metres across the road within the horizon
    assert abs(_drift_m(by_heading, road)) > 2.0
    assert abs(_drift_m(on_lane, road)) < 1e-9
    rv = to_road_vehicle(on_lane, road)
    # footprint and motion along the road, in its direction of travel, at its speed
    travel = 0.0 if direction is Direction.SAME else math.pi
    assert wrap_angle(rv.psi_rad - travel) == pytest.approx(0.0, abs=1e-12)
    assert rv.vs_mps == pytest.approx(21.0 if direction is Direction.SAME else -21.0)
    # where it is does not change
    old = to_road_vehicle(by_heading, road)
    assert (rv.s_m, rv.d_m) == (old.s_m, old.d_m)


@pytest.mark.parametrize("direction, across", [(Direction.SAME, 1.0),
                                               (Direction.ONCOMING, -1.0)])
def test_a_car_changing_lanes_on_the_curve_is_still_predicted_across(
        direction: Direction, across: float) -> None:
    road = _kinked_road()
    # 1.5 m/s to its own left: a same-direction car pulling out (+d), an oncoming car
    # pulling out into the ego's lane (-d)
    veh = _on_lane(road, 1.5, direction, 20.0, 1.5)
    assert _drift_m(veh, road) == pytest.approx(across * 1.5 * HORIZON_S)
    rv = to_road_vehicle(veh, road)
    assert rv.vs_mps == pytest.approx(20.0 if direction is Direction.SAME else -20.0)
    assert rv.vd_mps == pytest.approx(across * 1.5)
    # turned by its motion across the lane, not by the polyline's corner
    assert abs(wrap_angle(rv.psi_rad - (0.0 if across > 0 else math.pi))) == pytest.approx(
        math.atan2(1.5, 20.0))


def test_a_straight_road_keeps_the_heading() -> None:
    road = Road(5.0, -3.0, 0.3, WIDTH_M, 1000.0, 25.0)
    for lateral in (None, 0.0, 1.5):
        veh = PerceivedVehicle("car", 60.0, 20.0, 0.3 + 0.05, 20.0, 4.5, 1.8, Direction.SAME,
                               lateral)
        rv = to_road_vehicle(veh, road)
        assert rv.psi_rad == pytest.approx(0.05, abs=1e-12) and rv.v_mps == 20.0


def test_without_a_lateral_speed_the_heading_is_kept_on_a_curve() -> None:
    # a vehicle not known to be on the road's lanes (a side road's): its own heading
    road = _kinked_road()
    veh = PerceivedVehicle("car", 50.0, -10.0, math.radians(60.0), 10.0, 4.5, 1.8,
                           Direction.SAME)
    rv = to_road_vehicle(veh, road)
    assert rv.psi_rad == pytest.approx(math.radians(60.0) - road.heading_at_point(rv.s_m))
