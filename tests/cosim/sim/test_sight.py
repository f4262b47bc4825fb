"""Sight from the geometry (cosim.sim.sight): sight lines blocked by footprints and by a
roadside obstruction, checked against hand geometry (no SUMO)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.sim.scenario import ScenarioError, apply_overrides, load_scenario
from cosim.sim.sight import EYE_LEFT_M, SIGHT_TOL_M, SightModel, eye_point
from overtake.refpath import RefPath
from overtake.snapshot import Direction, PerceivedVehicle, Road

EGO_LENGTH_M = 4.8
STRAIGHT = Road(0.0, 0.0, 0.0, 3.5, 3000.0)
EGO_D = STRAIGHT.ego_lane_center_d  # the ego on its lane's centre, at s = 0


def _car(vid: str, s_m: float, d_m: float, direction: Direction = Direction.SAME,
         length_m: float = 4.5, width_m: float = 1.8) -> PerceivedVehicle:
    psi = 0.0 if direction is Direction.SAME else math.pi
    return PerceivedVehicle(vid, s_m, d_m, psi, 20.0, length_m, width_m, direction)


def _ids(model: SightModel, vehicles: tuple[PerceivedVehicle, ...]) -> set[str]:
    return {v.vehicle_id for v in model.perceive(vehicles, 0.0, EGO_D, 0.0, 0.0).visible}


def test_a_truck_between_the_eye_and_a_car_hides_it() -> None:
    model = SightModel(STRAIGHT, None, 500.0, EGO_LENGTH_M)
    truck = _car("truck", 40.0, EGO_D, length_m=16.5, width_m=2.55)
    hidden = _car("onc", 300.0, 1.75, Direction.ONCOMING)
    assert _ids(model, (truck, hidden)) == {"truck"}
    # the same car without the truck, or nearer (outside its shadow), is seen
    assert _ids(model, (hidden,)) == {"onc"}
    assert _ids(model, (truck, _car("onc", 80.0, 1.75, Direction.ONCOMING))) == {"truck", "onc"}
    # beyond range_m nothing is seen, whatever the sight lines
    assert _ids(SightModel(STRAIGHT, None, 250.0, EGO_LENGTH_M), (hidden,)) == set()


def test_any_visible_part_counts() -> None:
    """A car in the truck's shadow by its centre line is seen by its far (left) corners: the
    shadow's edge line runs from the eye past the truck's rear left corner, so points further
    left come out of it later. Between the two edges (the lane centre's and the car's left
    side's) the car is seen, the lane centre at its station is not."""
    model = SightModel(STRAIGHT, None, 800.0, EGO_LENGTH_M)
    truck = _car("truck", 40.0, EGO_D, length_m=16.5, width_m=2.55)
    ex, ey = eye_point(0.0, EGO_D, 0.0, EGO_LENGTH_M)
    rear_x, left_y = 40.0 - 8.25, EGO_D + 1.275  # the truck's rear left corner

    def shadow_x(y_m: float) -> float:  # where the edge of the shadow reaches y_m
        return ex + (rear_x - ex) * (y_m - ey) / (left_y - ey)

    sight = model.perceive((truck,), 0.0, EGO_D, 0.0, 0.0).sight_distance_m
    assert sight == pytest.approx(shadow_x(1.75), abs=SIGHT_TOL_M + 1e-6)
    onc_left = 1.75 + 0.9
    between = 0.5 * (shadow_x(1.75) + shadow_x(onc_left)) + 2.25  # near end in the band
    assert _ids(model, (truck, _car("onc", between, 1.75, Direction.ONCOMING))) == {
        "truck", "onc"}
    beyond = shadow_x(onc_left) + 2.25 + 1.0
    assert _ids(model, (truck, _car("onc", beyond, 1.75, Direction.ONCOMING))) == {"truck"}


def test_the_sight_distance_ends_at_the_leads_shadow_not_at_oncoming_cars() -> None:
    model = SightModel(STRAIGHT, None, 300.0, EGO_LENGTH_M)
    assert model.perceive((), 0.0, EGO_D, 0.0, 0.0).sight_distance_m == 300.0
    onc = _car("onc", 100.0, 1.75, Direction.ONCOMING)
    assert model.perceive((onc,), 0.0, EGO_D, 0.0, 0.0).sight_distance_m == 300.0
    lead = _car("lead", 16.0, EGO_D)  # a car 16 m ahead (centres)
    ex, ey = eye_point(0.0, EGO_D, 0.0, EGO_LENGTH_M)
    expected = ex + (16.0 - 2.25 - ex) * (1.75 - ey) / (EGO_D + 0.9 - ey)
    near = model.perceive((lead,), 0.0, EGO_D, 0.0, 0.0).sight_distance_m
    assert near == pytest.approx(expected, abs=SIGHT_TOL_M + 1e-6)
    assert near < expected + 1e-9  # never longer than the geometry allows
    # the eye sits left of the centre line: a lead offset to the right hides less
    right = model.perceive((_car("lead", 16.0, EGO_D - 0.3),), 0.0, EGO_D, 0.0, 0.0)
    assert right.sight_distance_m > near + 10.0


def test_a_roadside_along_a_straight_road_blocks_nothing() -> None:
    model = SightModel(STRAIGHT, 0.0, 1000.0, EGO_LENGTH_M)  # right at the road edges
    far = tuple(_car(f"c{i}", s, d, Direction.ONCOMING)
                for i, (s, d) in enumerate([(150.0, 1.75), (600.0, 1.75), (990.0, 2.5)]))
    seen = model.perceive(far, 0.0, EGO_D, 0.0, 0.0)
    assert seen.sight_distance_m == 1000.0
    assert {v.vehicle_id for v in seen.visible} == {"c0", "c1", "c2"}


def _left_arc(radius_m: float, lane_width_m: float) -> Road:
    th = np.linspace(0.0, 1.5, 600)  # [rad] 150 m of a left bend, centre (0, R)
    path = RefPath.from_polyline(radius_m * np.sin(th), radius_m * (1.0 - np.cos(th)),
                                 np.full(th.size, lane_width_m), np.full(th.size, 25.0))
    return Road(0.0, 0.0, 0.0, lane_width_m, path.length_m, 25.0, path)


@pytest.mark.parametrize("offset_m", [0.5, 2.0, 5.0])
def test_a_roadside_inside_a_bend_ends_the_sight_where_the_chord_touches_it(
        offset_m: float) -> None:
    """The sight line from the eye (radius r_e) to the opposite lane's centre (radius r_t)
    grazes the obstruction circle (r_o) when the angle between them is
    acos(r_o / r_e) + acos(r_o / r_t)."""
    radius, width = 100.0, 3.5
    road = _left_arc(radius, width)
    model = SightModel(road, offset_m, 300.0, EGO_LENGTH_M)
    s_ego = 10.0
    x, y = road.to_world_point(s_ego, -0.5 * width)
    psi = road.heading_at_point(s_ego)
    seen = model.perceive((), x, y, psi, s_ego)
    ex, ey = eye_point(x, y, psi, EGO_LENGTH_M)
    r_e = math.hypot(ex, ey - radius)
    assert r_e == pytest.approx(radius + 0.5 * width - EYE_LEFT_M, abs=0.02)
    angle_eye = math.atan2(ex, radius - ey)  # angle travelled along the bend
    r_o, r_t = radius - width - offset_m, radius - 0.5 * width
    angle_sight = angle_eye + math.acos(r_o / r_e) + math.acos(r_o / r_t)
    expected = radius * angle_sight - s_ego  # stations are measured along the centre line
    assert expected < 150.0 - s_ego  # within the arc
    assert seen.sight_distance_m == pytest.approx(expected, abs=SIGHT_TOL_M + 0.1)
    # a car in the shadow is hidden, the same car on the opposite lane before it seen
    def onc(s_m: float) -> PerceivedVehicle:
        ox, oy = road.to_world_point(s_m, 0.5 * width)
        return PerceivedVehicle("onc", ox, oy, road.heading_at_point(s_m) + math.pi, 20.0,
                                4.5, 1.8, Direction.ONCOMING)
    assert model.perceive((onc(s_ego + expected + 25.0),), x, y, psi, s_ego).visible == ()
    assert len(model.perceive((onc(s_ego + expected - 10.0),), x, y, psi, s_ego).visible) == 1


def test_perception_keys_are_checked(paper_scenario_path) -> None:
    sc = load_scenario(paper_scenario_path)
    assert sc.perception.model == "range" and sc.perception.roadside_offset_m is None
    geo = apply_overrides(sc, ["perception.model=geometric",
                               "perception.roadside_offset_m=2"])
    assert geo.perception.roadside_offset_m == 2.0
    with pytest.raises(ScenarioError, match="perception.model"):
        apply_overrides(sc, ["perception.model=radar"])
    with pytest.raises(ScenarioError, match="perception.roadside_offset_m"):
        apply_overrides(sc, ["perception.roadside_offset_m=2"])  # needs the geometric model
    with pytest.raises(ScenarioError, match="perception.roadside_offset_m"):
        apply_overrides(sc, ["perception.model=geometric", "perception.roadside_offset_m=-1"])
