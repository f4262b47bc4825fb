"""Which footprint collisions count as the ego's fault (cosim.sim.safety)."""

import math

from cosim.sim.safety import SafetyMonitor
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road

ROAD = Road(0.0, 0.0, 0.0, 3.5)


def _collide(ego_y: float, other: PerceivedVehicle) -> bool:
    mon = SafetyMonitor(ROAD, 4.8, 1.9, 0.1)
    mon.update(0.0, EgoState(100.0, ego_y, 0.0, 10.0), [other])
    summary = mon.summary()
    assert summary.collisions == 1
    return summary.contacts[0].at_fault


def test_running_into_a_vehicle_ahead_in_the_own_lane_is_the_egos_fault():
    lead = PerceivedVehicle("lead", 104.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    assert _collide(-1.75, lead)


def test_being_hit_from_behind_in_the_own_lane_is_not_the_egos_fault():
    follower = PerceivedVehicle("f", 96.0, -1.75, 0.0, 15.0, 4.5, 1.8, Direction.SAME)
    assert not _collide(-1.75, follower)


def test_a_head_on_contact_with_the_ego_across_the_centre_line_is_the_egos_fault():
    oncoming = PerceivedVehicle("o", 104.0, 1.75, math.pi, 15.0, 4.5, 1.8, Direction.ONCOMING)
    assert _collide(0.6, oncoming)


def test_an_oncoming_car_that_crosses_into_the_egos_lane_is_not_the_egos_fault():
    intruder = PerceivedVehicle("o", 104.0, -1.2, math.pi, 15.0, 4.5, 1.8, Direction.ONCOMING)
    assert not _collide(-1.75, intruder)


def test_at_fault_collisions_are_counted_in_the_summary():
    mon = SafetyMonitor(ROAD, 4.8, 1.9, 0.1)
    lead = PerceivedVehicle("lead", 104.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    follower = PerceivedVehicle("f", 96.0, -1.75, 0.0, 15.0, 4.5, 1.8, Direction.SAME)
    mon.update(0.0, EgoState(100.0, -1.75, 0.0, 10.0), [lead, follower])
    s = mon.summary()
    assert (s.collisions, s.collisions_at_fault) == (2, 1)
