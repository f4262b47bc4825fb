"""The behaviour FSM: the transition table, and the perception events that drive it."""

import itertools
import math
from dataclasses import replace

import pytest

from overtake import behaviour
from overtake.behaviour import EgoRoadState, build_scene, events
from overtake.config import BehaviourParams, RiskMapParams, VehicleParams
from overtake.fsm import INITIAL_STATE, Event, Maneuver, transition
from overtake.geometry import RoadVehicle
from overtake.snapshot import Direction, Road

L, F, O, A = Maneuver.LANE_KEEP, Maneuver.FOLLOW, Maneuver.OVERTAKE, Maneuver.ABORT
EXPECTED = {
    (L, Event.VEHICLE_AHEAD): F,
    (F, Event.OVERTAKE_FAVOURABLE): O,
    (O, Event.PASSED_LEAD): L,
    (O, Event.COLLISION_PREDICTED): A,
    (A, Event.MERGED_BEHIND): F,
}
ROAD = Road(0.0, 0.0, 0.0, 3.5)
VEH = VehicleParams()
RISK = RiskMapParams()
B = BehaviourParams()


def test_the_machine_starts_in_lane_keeping():
    assert INITIAL_STATE is L


@pytest.mark.parametrize("state,event", list(itertools.product(Maneuver, Event)))
def test_each_event_in_each_state_moves_only_along_the_paper_transitions(state, event):
    assert transition(state, {event}) is EXPECTED.get((state, event), state)


@pytest.mark.parametrize("state", list(Maneuver))
def test_no_event_keeps_the_state(state):
    assert transition(state, set()) is state


def test_having_passed_wins_over_a_late_collision_prediction():
    assert transition(O, {Event.PASSED_LEAD, Event.COLLISION_PREDICTED}) is L


def test_all_events_at_once_still_take_exactly_one_transition():
    everything = set(Event)
    assert [transition(s, everything) for s in Maneuver] == [F, O, L, F]


# -- events from perception -----------------------------------------------------------------

def _lead(s: float, v: float = 5.0, d: float = -1.75) -> RoadVehicle:
    return RoadVehicle("lead", s, d, 0.0, v, 4.5, 1.8, Direction.SAME)


def _oncoming(s: float, v: float = 15.0, vid: str = "onc") -> RoadVehicle:
    return RoadVehicle(vid, s, 1.75, math.pi, v, 4.5, 1.8, Direction.ONCOMING)


def _events(state, ego, vehicles, params=B, **kw):
    scene = build_scene(state, "lead", ego, ROAD, tuple(vehicles), VEH, RISK, **kw)
    return events(scene, VEH, params)


FOLLOWING = EgoRoadState(0.0, -1.75, 0.0, 5.0)


def test_sigma_1_fires_for_a_same_direction_vehicle_ahead_within_the_trigger_gap():
    assert Event.VEHICLE_AHEAD in _events(L, FOLLOWING, [_lead(20.0)])
    assert Event.VEHICLE_AHEAD not in _events(L, FOLLOWING, [_lead(80.0)])
    assert Event.VEHICLE_AHEAD not in _events(L, FOLLOWING, [_lead(-20.0)])
    assert Event.VEHICLE_AHEAD not in _events(L, FOLLOWING, [_oncoming(20.0)])


def test_sigma_1_triggers_earlier_when_closing_fast():
    fast = replace(FOLLOWING, v_mps=20.0)
    assert Event.VEHICLE_AHEAD in _events(L, fast, [_lead(45.0)])
    assert Event.VEHICLE_AHEAD not in _events(L, FOLLOWING, [_lead(45.0)])


def test_sigma_2_fires_when_following_settled_and_the_visible_opposite_lane_is_clear():
    assert Event.OVERTAKE_FAVOURABLE in _events(F, FOLLOWING, [_lead(12.0)])
    assert Event.OVERTAKE_FAVOURABLE in _events(F, FOLLOWING, [_lead(12.0), _oncoming(600.0)])


def test_sigma_2_waits_for_a_visible_oncoming_vehicle_that_could_meet_the_pass():
    assert Event.OVERTAKE_FAVOURABLE not in _events(F, FOLLOWING, [_lead(12.0), _oncoming(120.0)])
    # still alongside: its tail has not passed the ego's rear
    assert Event.OVERTAKE_FAVOURABLE not in _events(F, FOLLOWING, [_lead(12.0), _oncoming(-1.0)])
    # passed and gone behind
    assert Event.OVERTAKE_FAVOURABLE in _events(F, FOLLOWING, [_lead(12.0), _oncoming(-10.0)])


def test_sigma_2_waits_while_the_ego_is_not_yet_at_the_lead_speed():
    closing = replace(FOLLOWING, v_mps=9.0)
    assert Event.OVERTAKE_FAVOURABLE not in _events(F, closing, [_lead(12.0)])


def test_sigma_2_needs_room_to_merge_in_front_of_the_lead():
    blocker = RoadVehicle("b", 22.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    assert Event.OVERTAKE_FAVOURABLE not in _events(F, FOLLOWING, [_lead(12.0), blocker])


def test_sigma_2_can_be_requested_manually():
    events_ = _events(F, FOLLOWING, [_lead(12.0), _oncoming(120.0)], request_overtake=True)
    assert Event.OVERTAKE_FAVOURABLE in events_


def test_sigma_3_fires_once_the_ego_has_passed_the_leads_front_triangle_vertex():
    passing = EgoRoadState(10.0, 0.6, 0.0, 10.0)
    lead = _lead(0.0)
    scene = build_scene(O, "lead", passing, ROAD, (lead,), VEH, RISK)
    vertex = scene.lead_shape.front_vertex[0]
    just_before = replace(passing, s_m=vertex - 0.1)
    just_after = replace(passing, s_m=vertex + 0.1)
    assert Event.PASSED_LEAD not in _events(O, just_before, [lead])
    assert Event.PASSED_LEAD in _events(O, just_after, [lead])
    # its rear is then past the lead's inflated front triangle vertex
    tri = scene.lead_shape.triangle_front_m
    assert just_after.s_m - VEH.length_m / 2 > RISK.polygon_inflation * 4.5 / 2 + tri


def test_sigma_4_fires_when_an_oncoming_vehicle_would_meet_the_ego_before_the_pass_ends():
    # still behind the lead, where falling back is quicker than finishing (beside it, at
    # -4 m, the limited lane change makes finishing the quicker way out: no abort)
    passing = EgoRoadState(-8.0, 0.6, 0.0, 8.0)
    assert Event.COLLISION_PREDICTED in _events(O, passing, [_lead(0.0), _oncoming(80.0)])
    assert Event.COLLISION_PREDICTED not in _events(O, passing, [_lead(0.0), _oncoming(400.0)])
    assert Event.COLLISION_PREDICTED not in _events(O, passing, [_lead(0.0)])


def test_sigma_4_never_fires_with_abort_disabled():
    passing = EgoRoadState(-4.0, 0.6, 0.0, 8.0)
    no_abort = replace(B, abort=False)
    assert Event.COLLISION_PREDICTED not in _events(
        O, passing, [_lead(0.0), _oncoming(80.0)], params=no_abort, request_abort=True)


def test_sigma_4_can_be_requested_manually():
    passing = EgoRoadState(-4.0, 0.6, 0.0, 8.0)
    assert Event.COLLISION_PREDICTED in _events(O, passing, [_lead(0.0)], request_abort=True)


def test_sigma_5_fires_once_the_ego_is_back_in_its_lane_behind_the_lead():
    behind_in_lane = EgoRoadState(-12.0, -1.75, 0.0, 4.0)
    behind_straddling = EgoRoadState(-12.0, -0.5, 0.0, 4.0)
    beside = EgoRoadState(0.0, -1.75 + 0.0, 0.0, 4.0)
    lead = _lead(0.0)
    assert Event.MERGED_BEHIND in _events(A, behind_in_lane, [lead])
    assert Event.MERGED_BEHIND not in _events(A, behind_straddling, [lead])
    assert Event.MERGED_BEHIND not in _events(A, beside, [lead])


def test_the_overtaken_vehicle_stays_the_lead_while_the_ego_is_beside_it():
    beside = EgoRoadState(2.0, 0.6, 0.0, 10.0)
    other = RoadVehicle("far", 60.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    scene = build_scene(O, "lead", beside, ROAD, (_lead(0.0), other), VEH, RISK)
    assert scene.lead.vehicle_id == "lead"


def test_each_state_has_the_papers_reference():
    """With the paper's geometry (its triangle law, the rear vertex as F's target, the O
    target in the lane throughout)."""
    lead = _lead(20.0)
    risk = replace(RISK, triangle_model="paper")
    b = replace(B, follow_headway_s=0.0, follow_gap_m=0.0, merge_beyond_front_vertex=False)
    scene = build_scene(F, "lead", FOLLOWING, ROAD, (lead,), VEH, risk)
    ref = {s: behaviour.reference(s, scene, b) for s in Maneuver}
    shape = scene.lead_shape
    assert ref[L].s_m == pytest.approx(FOLLOWING.s_m + FOLLOWING.v_mps * B.lanekeep_lookahead_s)
    assert ref[L].v_mps == B.desired_speed_mps
    assert ref[F].s_m == pytest.approx(shape.rear_vertex[0])
    assert ref[O].s_m == pytest.approx(shape.front_vertex[0] + B.d_safe_overtake_zone_m)
    assert ref[O].v_mps > lead.v_mps
    assert ref[A].s_m == pytest.approx(shape.rear_vertex[0])
    assert ref[A].v_mps < lead.v_mps
    assert all(r.d_m == ROAD.ego_lane_center_d and r.psi_rad == 0.0 for r in ref.values())


def test_the_speed_scaled_geometry_follows_at_a_time_headway_and_merges_beyond_the_front():
    """F keeps follow_gap_m + follow_headway_s * v_LV bumper to bumper whatever the speed;
    O keeps the ego beside the lead's hexagon until its centre is past the front vertex."""
    for v in (5.0, 17.0, 26.0):
        lead = _lead(200.0, v=v)
        ego = EgoRoadState(100.0, -1.75, 0.0, v)
        scene = build_scene(F, "lead", ego, ROAD, (lead,), VEH, RISK)
        ref = behaviour.reference(F, scene, B, 0.5, VEH.length_m)
        gap = lead.rear_s_m - (ref.s_m + 0.5 * VEH.length_m)
        assert gap == pytest.approx(B.follow_gap_m + B.follow_headway_s * v)
        # beside the lead: p_ref beside its hexagon; past the front vertex: in the lane
        beside = EgoRoadState(200.0, 0.8, 0.0, v + 5.0)
        scene = build_scene(O, "lead", beside, ROAD, (lead,), VEH, RISK)
        ref_o = behaviour.reference(O, scene, B, scene.clearance_m)
        assert ref_o.d_m == pytest.approx(ROAD.ego_lane_center_d + behaviour.beside_offset_m(scene))
        assert ref_o.d_m > max(scene.lead_shape.vertices[:, 1])
        past = replace(beside, s_m=scene.lead_shape.front_vertex[0] + 0.1)
        scene = build_scene(O, "lead", past, ROAD, (lead,), VEH, RISK)
        assert behaviour.reference(O, scene, B).d_m == ROAD.ego_lane_center_d


def test_the_state_s_events_alone_take_the_same_transition_as_all_five():
    """``events_for`` evaluates only what ``transition`` reads in the state, up to the first
    that holds: over scenes where each event holds or not (ego before, beside and past the
    lead, in either lane, oncoming cars near and far, requests), the same next state, and
    what it reports is among the events that hold."""
    seen: set[tuple[Maneuver, Maneuver]] = set()
    for state, ego_s, ego_d, onc_s, request in itertools.product(
            Maneuver, (-30.0, 0.0, 14.0, 30.0), (-1.75, 1.75), (None, 60.0, 600.0),
            (False, True)):
        ego = EgoRoadState(ego_s, ego_d, 0.0, 5.0 if ego_d < 0.0 else 9.0)
        cars = [_lead(12.0)] + ([] if onc_s is None else [_oncoming(onc_s)])
        scene = build_scene(state, "lead", ego, ROAD, tuple(cars), VEH, RISK,
                            request_overtake=request, request_abort=request)
        every = events(scene, VEH, B)
        only = behaviour.events_for(state, scene, VEH, B)
        assert only <= every
        assert len(only) <= 1
        assert transition(state, only) is transition(state, every)
        seen.add((state, transition(state, every)))
    # every transition of the table was exercised, and staying in each state too
    assert {(s, t) for (s, _), t in EXPECTED.items()} <= seen
    assert {(s, s) for s in Maneuver} <= seen
