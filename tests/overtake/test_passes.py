"""Pass records and the no-repeat rule (overtake.passes), and columns of slow vehicles
(behaviour.pass_target): tiny scenes in the road frame, no SUMO."""

import math
from dataclasses import replace

import pytest

from overtake import behaviour
from overtake.behaviour import EgoRoadState, build_scene, events
from overtake.config import BehaviourParams, RiskMapParams, VehicleParams
from overtake.fsm import Event, Maneuver
from overtake.geometry import RoadVehicle
from overtake.passes import ABORTED, COMPLETED, UNFINISHED, PassTracker
from overtake.snapshot import Direction, Road

ROAD = Road(0.0, 0.0, 0.0, 3.5)
VEH = VehicleParams()
RISK = RiskMapParams()
B = BehaviourParams(desired_speed_mps=15.0)
L, F, O, A = Maneuver.LANE_KEEP, Maneuver.FOLLOW, Maneuver.OVERTAKE, Maneuver.ABORT


def _car(vid: str, s: float, v: float = 10.0, length: float = 4.5) -> RoadVehicle:
    return RoadVehicle(vid, s, -1.75, 0.0, v, length, 1.8, Direction.SAME)


def _oncoming(s: float) -> RoadVehicle:
    return RoadVehicle("onc", s, 1.75, math.pi, 20.0, 4.5, 1.8, Direction.ONCOMING)


def _scene(state, ego, vehicles, visibility=500.0, b=B, target_id=None):
    return build_scene(state, "lead", ego, ROAD, tuple(vehicles), VEH, RISK,
                       visibility_m=visibility, b=b, target_id=target_id)


def _column(gaps_m: list[float], v: float = 10.0) -> list[RoadVehicle]:
    """The lead at s = 0 and cars ahead of it, ``gaps_m`` bumper to bumper."""
    cars = [_car("lead", 0.0, v)]
    for i, gap in enumerate(gaps_m):
        prev = cars[-1]
        cars.append(_car(f"c{i + 2}", prev.front_s_m + gap + 2.25, v))
    return cars


FOLLOWING = EgoRoadState(-25.0, -1.75, 0.0, 10.0)


def test_a_short_gap_ahead_of_the_lead_makes_a_column_passed_to_its_first_long_gap():
    # 16 m ahead of a 10 m/s lead cannot hold the ego with a 1 s headway at 15 m/s
    for gaps, end in (([16.0], "c2"), ([15.0, 20.0], "c3"), ([16.0, 80.0], "c2"),
                      ([80.0], "lead")):
        scene = _scene(F, FOLLOWING, _column(gaps))
        assert scene.pass_vehicle.vehicle_id == end, gaps
        assert Event.OVERTAKE_FAVOURABLE in events(scene, VEH, B), gaps
        # the target is beyond the column's front, and sigma_3 waits for it
        ref = behaviour.reference(O, scene, B)
        zone = B.d_safe_overtake_zone_m
        assert ref.s_m == pytest.approx(scene.pass_shape.front_vertex[0] + zone)
    # beside the lead, past its front vertex, still short of the column's end: no sigma_3
    cars = _column([16.0, 18.0])
    beside = EgoRoadState(17.0, 0.8, 0.0, 15.0)
    scene = _scene(O, beside, cars, target_id="c3")
    assert beside.s_m > scene.lead_shape.front_vertex[0]
    assert Event.PASSED_LEAD not in events(scene, VEH, B)
    assert behaviour.reference(O, scene, B).d_m > ROAD.centre_line_d  # stays out
    past = replace(beside, s_m=scene.pass_shape.front_vertex[0] + 0.1)
    assert Event.PASSED_LEAD in events(_scene(O, past, cars, target_id="c3"), VEH, B)


def test_a_column_with_no_long_enough_gap_is_not_passed():
    b = replace(B, max_column_vehicles=2)
    scene = _scene(F, FOLLOWING, _column([16.0, 16.0]), b=b)
    assert Event.OVERTAKE_FAVOURABLE not in events(scene, VEH, b)
    # the same column is passed once three may be
    scene = _scene(F, FOLLOWING, _column([16.0, 16.0]))
    assert scene.pass_vehicle.vehicle_id == "c3"
    assert Event.OVERTAKE_FAVOURABLE in events(scene, VEH, B)


def test_a_column_pass_needs_the_sight_its_whole_length_takes():
    """The abortability check runs over the whole pass: a column's pass is longer than the
    lead's alone, so it needs more sight."""
    def shortest_sight(cars):
        for sight in range(100, 1200, 10):
            if Event.OVERTAKE_FAVOURABLE in events(_scene(F, FOLLOWING, cars, float(sight)),
                                                   VEH, B):
                return sight
        return math.inf
    one, two, three = (shortest_sight(_column(g)) for g in ([], [16.0], [16.0, 16.0]))
    assert one < two < three < math.inf


def _tracker_pass(tracker, t0, lead, visible, abort=True):
    ego = EgoRoadState(-25.0, -1.75, 0.0, 10.0)
    cars = [lead] + ([_oncoming(150.0)] if visible else [])
    scene = _scene(F, ego, cars)
    tracker.update(t0, F, O, scene, 9.0, None)
    beside = _scene(O, replace(ego, s_m=-2.0, d_m=0.8, v_mps=14.0), cars)
    tracker.update(t0 + 3.0, O, A if abort else O, beside, None, 0.8 if abort else None)
    return beside


def test_an_abort_with_nothing_in_view_raises_the_next_passes_margin_until_something_changes():
    tracker = PassTracker(VEH, B)
    lead = _car("lead", 0.0)
    beside = _tracker_pass(tracker, 10.0, lead, visible=False)
    rec = tracker.records[-1]
    assert (rec.outcome, rec.conflict_visible, rec.actual_duration_s) == (ABORTED, False, 3.0)
    following = _scene(F, FOLLOWING, [lead])
    # what the prediction missed (0.8 s), at least retry_margin_min_s
    assert tracker.extra_margin_s(following) == pytest.approx(max(0.8, B.retry_margin_min_s))
    # sigma_2 with that margin refuses a pass it accepts without it, at the same sight
    sight = next(s for s in range(100, 1200, 5) if Event.OVERTAKE_FAVOURABLE in events(
        _scene(F, FOLLOWING, [lead], float(s)), VEH, B))
    at = _scene(F, FOLLOWING, [lead], float(sight))
    assert Event.OVERTAKE_FAVOURABLE not in events(
        replace(at, extra_unseen_margin_s=tracker.extra_margin_s(at)), VEH, B)
    # a second failure under the same conditions adds up
    _tracker_pass(tracker, 20.0, lead, visible=False)
    assert tracker.extra_margin_s(following) == pytest.approx(1.6)
    # conditions that changed lift it: the lead's speed, more sight, another lead
    assert tracker.extra_margin_s(_scene(F, FOLLOWING, [replace(lead, v_mps=11.5)])) == 0.0
    assert tracker.extra_margin_s(replace(following, visibility_m=600.0)) == 0.0
    assert tracker.extra_margin_s(_scene(F, FOLLOWING, [replace(lead, vehicle_id="x")])) == 0.0
    assert beside.lead is not None


def test_an_abort_for_a_visible_car_is_no_prediction_failure_and_a_pass_is_recorded():
    tracker = PassTracker(VEH, B)
    lead = _car("lead", 0.0)
    _tracker_pass(tracker, 10.0, lead, visible=True)
    assert tracker.records[-1].conflict_visible is True
    assert tracker.extra_margin_s(_scene(F, FOLLOWING, [lead])) == 0.0
    # a completed pass: F -> O, sigma_3 (O -> L) in the opposite lane, then back in the lane
    column = _column([16.0])
    start = _scene(F, FOLLOWING, column)
    tracker.update(30.0, F, O, start, 13.5, None)
    passed = [replace(c, s_m=c.s_m + 140.0) for c in column]
    out = EgoRoadState(passed[-1].s_m + 20.0, 0.8, 0.0, 15.0)
    tracker.update(43.0, O, L, _scene(L, out, passed), None, None)
    assert tracker.records[-1].outcome == ABORTED  # not closed while still out
    back = replace(out, s_m=out.s_m + 15.0, d_m=-1.75)
    tracker.update(44.0, L, L, _scene(L, back, passed), None, None)
    rec = tracker.records[-1]
    assert (rec.outcome, rec.predicted_duration_s, rec.actual_duration_s,
            rec.vehicles_overtaken) == (COMPLETED, 13.5, 14.0, 2)
    # a pass open when the run ends is unfinished
    tracker.update(50.0, F, O, start, 9.0, None)
    assert tracker.finish(52.0, start)[-1].outcome == UNFINISHED
