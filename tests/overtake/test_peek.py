"""Peeking past the lead (``BehaviourParams.peek_offset_m``, ``peek_headway_s``): in F, when
the sight down the opposite lane is too short for an abortable pass, F's reference moves
towards the centre line within the ego's lane and falls back to a longer gap; with ample
sight it stays on the lane centre. Snapshots built in code, the real planner."""

from __future__ import annotations

from dataclasses import replace

import pytest

from overtake.behaviour import (
    EgoRoadState,
    build_scene,
    ego_in_own_lane,
    peek_offset_m,
    peek_wanted,
)
from overtake.config import BehaviourParams, PlannerConfig, RiskMapParams, VehicleParams
from overtake.fsm import Maneuver
from overtake.geometry import RoadVehicle
from overtake.plan import Plan
from overtake.planner import Planner
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road, Snapshot

ROAD = Road(0.0, 0.0, 0.0, 3.5)
LANE_D = ROAD.ego_lane_center_d
VEH = VehicleParams()
B = replace(BehaviourParams(), desired_speed_mps=25.0)
RANGE_M = 600.0  # [m] the sensor's reach
TRUCK_SPEED = 15.0  # [m/s]
# a 16.5 m, 2.55 m wide truck 200 m down the road; the ego at F's 1.5 s headway behind it
TRUCK = PerceivedVehicle("truck", 200.0, LANE_D, 0.0, TRUCK_SPEED, 16.5, 2.55, Direction.SAME)
EGO_X = 200.0 - 8.25 - (B.follow_gap_m + B.follow_headway_s * TRUCK_SPEED) - 0.5 * VEH.length_m


# an oncoming car in view 150 m ahead: no pass now, whatever the sight
ONCOMING = PerceivedVehicle("car", EGO_X + 150.0, -LANE_D, 3.14159, 20.0, 4.5, 1.8,
                            Direction.ONCOMING)


def _snap(sight_m: float, ego_y_m: float = LANE_D, time_s: float = 0.0,
          oncoming: bool = False) -> Snapshot:
    return Snapshot(time_s, EgoState(EGO_X, ego_y_m, 0.0, TRUCK_SPEED), ROAD,
                    (TRUCK, ONCOMING) if oncoming else (TRUCK,), visibility_m=RANGE_M,
                    sight_distance_m=sight_m)


def _first_plan(b: BehaviourParams, sight_m: float) -> Plan:
    planner = Planner(PlannerConfig(behaviour=b))
    plan = planner.step(_snap(sight_m))
    assert plan.maneuver is Maneuver.FOLLOW  # sigma_1: the truck is within the follow gap
    return plan


def _ref_d(plan: Plan) -> float:
    return ROAD.to_road_point(*plan.p_ref_xy)[1]


def test_short_sight_moves_the_follow_reference_towards_the_centre_line() -> None:
    # ~90 m: the truck's shadow on the opposite lane from the lane centre at this gap
    plan = _first_plan(B, 90.0)
    offset = peek_offset_m(ROAD, VEH, B)
    assert offset == pytest.approx(B.peek_offset_m)  # 0.7 m fits a 3.5 m lane
    assert _ref_d(plan) == pytest.approx(LANE_D + offset)
    # the intermediate reference follows it (F's lane band reaches up to the peek)
    assert ROAD.to_road_point(*plan.p_interim_xy)[1] > LANE_D + 0.5 * offset
    # ... and hangs back: the target gap is the peek headway's, longer than F's own
    s_ref = ROAD.to_road_point(*plan.p_ref_xy)[0]
    gap = TRUCK.x_m - 0.5 * TRUCK.length_m - (s_ref + 0.5 * VEH.length_m)
    assert gap == pytest.approx(B.follow_gap_m + B.peek_headway_s * TRUCK_SPEED)
    assert plan.v_ref_mps < TRUCK_SPEED  # dropping back to it


def test_ample_sight_keeps_the_follow_reference_on_the_lane_centre() -> None:
    plan = _first_plan(B, RANGE_M)  # nothing hides the opposite lane: "range" perception
    assert _ref_d(plan) == LANE_D
    s_ref = ROAD.to_road_point(*plan.p_ref_xy)[0]
    gap = TRUCK.x_m - 0.5 * TRUCK.length_m - (s_ref + 0.5 * VEH.length_m)
    assert gap == pytest.approx(B.follow_gap_m + B.follow_headway_s * TRUCK_SPEED)


def test_peeking_off_keeps_the_lane_centre_with_short_sight() -> None:
    plan = _first_plan(replace(B, peek_offset_m=0.0, peek_headway_s=0.0), 90.0)
    assert _ref_d(plan) == LANE_D


def test_the_peek_stays_in_the_lane_and_latches() -> None:
    """Driven for a few seconds with the sight short, the ego settles at the peek offset
    with its footprint inside its lane; the long sight it gains there (an oncoming car in
    view, so no pass yet) does not end the peek: it would swing back into the truck's
    shadow."""
    planner = Planner(PlannerConfig(behaviour=B))
    y = LANE_D
    for k in range(30):
        plan = planner.step(_snap(90.0 if k < 20 else RANGE_M, y, 0.1 * k, oncoming=k >= 20))
        y = float(plan.predicted_xy[1, 1])  # where the plan puts the ego one step on
        ego = EgoRoadState(EGO_X, y, 0.0, TRUCK_SPEED)
        assert ego_in_own_lane(ego, VEH, ROAD, 0.0)  # not even touching the centre line
        assert plan.maneuver is Maneuver.FOLLOW
    assert _ref_d(plan) == pytest.approx(LANE_D + peek_offset_m(ROAD, VEH, B))
    assert y > LANE_D + 0.3


def test_peek_wanted_only_when_the_sight_and_not_the_sensor_limits_the_pass() -> None:
    ego = EgoRoadState(EGO_X, LANE_D, 0.0, TRUCK_SPEED)
    truck = RoadVehicle("truck", TRUCK.x_m, LANE_D, 0.0, TRUCK_SPEED, 16.5, 2.55,
                        Direction.SAME)

    def scene(unseen_m: float, b: BehaviourParams = B):
        return build_scene(Maneuver.FOLLOW, None, ego, ROAD, (truck,), VEH, RiskMapParams(),
                           visibility_m=unseen_m, b=b)

    assert peek_wanted(scene(92.25), RANGE_M, VEH, B)
    assert not peek_wanted(scene(RANGE_M), RANGE_M, VEH, B)  # the sensor limits it
    # a lead as fast as the ego wants to go: no pass to see for
    fast = replace(B, max_pass_speed_mps=TRUCK_SPEED)
    assert not peek_wanted(scene(92.25, fast), RANGE_M, VEH, fast)


def test_the_peek_offset_is_bounded_by_the_lane() -> None:
    wide = replace(B, peek_offset_m=2.0)
    for width in (3.0, 3.5, 3.75):
        road = Road(0.0, 0.0, 0.0, width)
        offset = peek_offset_m(road, VEH, wide)
        # the footprint's left edge lane_tolerance_m inside the centre line
        edge = road.ego_lane_center_d + offset + 0.5 * VEH.width_m
        assert edge == pytest.approx(road.centre_line_d - B.lane_tolerance_m)
