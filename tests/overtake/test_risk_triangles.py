"""The velocity triangles' two laws (RiskMapParams.triangle_model) and what the speed-scaled
one buys: the same pass, in time, at 5 m/s and at 30 m/s."""

import math
from dataclasses import replace

import pytest

from overtake import behaviour
from overtake.behaviour import EgoRoadState, build_scene
from overtake.config import BehaviourParams, ParamError, RiskMapParams, VehicleParams
from overtake.fsm import Maneuver
from overtake.geometry import RoadVehicle, obstacle_shape, triangle_length_m, triangle_lengths_m
from overtake.snapshot import Direction, Road

ROAD = Road(0.0, 0.0, 0.0, 3.5)
VEH = VehicleParams()
SPEED = RiskMapParams()
PAPER = RiskMapParams(triangle_model="paper")


def _car(v: float, direction: Direction = Direction.SAME) -> RoadVehicle:
    onc = direction is Direction.ONCOMING
    return RoadVehicle("x", 0.0, 1.75 if onc else -1.75, math.pi if onc else 0.0, v, 4.5, 1.8,
                       direction)


def test_the_default_law_scales_the_noses_with_speed_like_time_headways():
    assert SPEED.triangle_model == "speed"
    for v_lead in (5.0, 12.0, 20.0):
        for dv in (0.0, 3.0, 6.0):
            front, rear = triangle_lengths_m(_car(v_lead), v_lead + dv, SPEED)
            assert front == pytest.approx(SPEED.triangle_merge_headway_s * v_lead)
            assert rear == pytest.approx(max(SPEED.triangle_closing_time_s * dv,
                                             SPEED.triangle_min_m))
    # an oncoming car's nose towards the ego: the closing speed times the clearance headway
    front, rear = triangle_lengths_m(_car(20.0, Direction.ONCOMING), 15.0, SPEED)
    assert front == pytest.approx(35.0 * SPEED.triangle_oncoming_headway_s)
    assert rear == SPEED.triangle_min_m
    # the hexagon carries the two noses where they point
    shape = obstacle_shape(_car(12.0), 17.0, VEH, SPEED)
    assert shape.front_vertex[0] - shape.vertices[1, 0] == pytest.approx(12.0)
    assert shape.vertices[2, 0] - shape.rear_vertex[0] == pytest.approx(15.0)


def test_the_paper_law_is_kept_as_a_named_option_and_caps_at_highway_speeds():
    for v_ego, v_lead in ((8.0, 5.0), (22.0, 17.0), (31.0, 26.0)):
        front, rear = triangle_lengths_m(_car(v_lead), v_ego, PAPER)
        assert front == rear == triangle_length_m(v_ego, v_lead, PAPER)
    # at highway speeds the authors' law has reached its cap: a 50 m nose in front of a car
    assert triangle_length_m(26.8, 21.5, PAPER) == PAPER.triangle_max_m
    with pytest.raises(ParamError) as err:
        RiskMapParams(triangle_model="exponential")
    assert err.value.field == "triangle_model"


# AASHTO Green Book 2011 passing sight distance [ft] by design speed [mph]
PSD_FT = {30: 500, 40: 600, 50: 800, 60: 1000, 70: 1200}
MPH = 0.44704  # [m/s]


def _first_sight_m(v_mph: float, risk: RiskMapParams, upto_m: float) -> float:
    """Shortest sight [m] at which sigma_2 fires for the standard's pass: ego settled behind a
    lead 12 mph slower at F's gap, unseen car at the design speed, nothing else around."""
    v = v_mph * MPH
    b = BehaviourParams(desired_speed_mps=v, unseen_oncoming_speed_mps=v)
    lead = replace(_car(v - 12 * MPH), s_m=300.0)
    gap = behaviour.follow_gap_m(lead, b) if risk.triangle_model == "speed" else 0.0
    ego = EgoRoadState(lead.rear_s_m - gap - 0.5 * VEH.length_m, -1.75, 0.0, lead.v_mps)
    if risk.triangle_model == "paper":  # F's target is the rear vertex there
        probe = build_scene(Maneuver.FOLLOW, "x", ego, ROAD, (lead,), VEH, risk)
        ego = replace(ego, s_m=probe.lead_shape.rear_vertex[0] - 0.6)
    sight = 50.0
    while sight <= upto_m:
        scene = build_scene(Maneuver.FOLLOW, "x", ego, ROAD, (lead,), VEH, risk,
                            visibility_m=sight)
        if behaviour.Event.OVERTAKE_FAVOURABLE in behaviour.events(scene, VEH, b):
            return sight
        sight += 5.0
    return math.inf


def test_sigma_2_finds_the_standards_pass_abortable_within_its_sight_distance():
    """The planner's own prediction of the AASHTO pass (closed loop: the passing sight
    distance study): with the default law sigma_2 starts it within 1.1 x PSD at every design
    speed; the paper's law, its noses at their 50 m cap, needs about 1.5 x PSD at 60 mph."""
    for v_mph, psd_ft in PSD_FT.items():
        psd_m = psd_ft * 0.3048
        assert _first_sight_m(v_mph, SPEED, 1.1 * psd_m) <= 1.1 * psd_m, v_mph
    assert _first_sight_m(60, PAPER, 2.6 * PSD_FT[60] * 0.3048) > 1.4 * PSD_FT[60] * 0.3048
