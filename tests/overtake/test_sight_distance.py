"""The planner's use of ``Snapshot.sight_distance_m``: sigma_2 places the unseen oncoming car
with its near end at the end of the sight when that is nearer than the perception range."""

import math
from dataclasses import replace

from overtake.behaviour import EgoRoadState, build_scene, events, phantom_arrival_s
from overtake.config import BehaviourParams, RiskMapParams, VehicleParams
from overtake.fsm import Event, Maneuver
from overtake.geometry import RoadVehicle
from overtake.planner import _unseen_centre_m
from overtake.snapshot import Direction, EgoState, Road, Snapshot

ROAD = Road(0.0, 0.0, 0.0, 3.5)
VEH = VehicleParams()
B = replace(BehaviourParams(), desired_speed_mps=12.0)


def _snap(visibility_m: float, sight_m: float) -> Snapshot:
    return Snapshot(0.0, EgoState(0.0, -1.75, 0.0, 5.0), ROAD, (), visibility_m=visibility_m,
                    sight_distance_m=sight_m)


def test_the_unseen_car_is_at_the_nearer_of_range_and_sight() -> None:
    half = 0.5 * B.unseen_oncoming_length_m
    assert _unseen_centre_m(_snap(200.0, 200.0), B) == 200.0  # "range": as before
    assert _unseen_centre_m(_snap(200.0, math.inf), B) == 200.0
    assert _unseen_centre_m(_snap(200.0, 80.0), B) == 80.0 + half  # near end at the sight
    assert math.isinf(_unseen_centre_m(_snap(math.inf, math.inf), B))


def test_a_pass_abortable_with_the_range_is_refused_with_a_short_sight() -> None:
    lead = RoadVehicle("lead", 0.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    ego = EgoRoadState(-14.5, -1.75, 0.0, 5.0)

    def favourable(snap: Snapshot) -> bool:
        scene = build_scene(Maneuver.FOLLOW, None, ego, ROAD, (lead,), VEH, RiskMapParams(),
                            visibility_m=_unseen_centre_m(snap, B), b=B)
        return Event.OVERTAKE_FAVOURABLE in events(scene, VEH, B)

    assert favourable(_snap(300.0, 300.0))
    assert not favourable(_snap(300.0, 60.0))  # e.g. 60 m past the lead to the next bend
    # the shorter sight brings the unseen car's arrival forward by the distance / closing speed
    short = build_scene(Maneuver.FOLLOW, None, ego, ROAD, (lead,), VEH, RiskMapParams(),
                        visibility_m=_unseen_centre_m(_snap(300.0, 60.0), B))
    closing = 5.0 + ROAD.speed_limit_mps
    assert phantom_arrival_s(short, 5.0, VEH, B) == (60.0 - 0.5 * VEH.length_m) / closing
