"""Behaviour finite state machine M = (H, Sigma, delta, s0), Section III-B-2.

The transition function is pure: state and the set of events that hold now in, next
state out. Events are computed from perception elsewhere (``overtake.behaviour``).
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import Enum


class Maneuver(str, Enum):
    """H = {L, F, O, A}."""

    LANE_KEEP = "L"
    FOLLOW = "F"
    OVERTAKE = "O"
    ABORT = "A"


class Event(str, Enum):
    """Sigma = {sigma_1, ..., sigma_5}."""

    VEHICLE_AHEAD = "sigma_1"  # same-direction vehicle ahead within the follow trigger
    OVERTAKE_FAVOURABLE = "sigma_2"  # or requested manually
    PASSED_LEAD = "sigma_3"  # past the LV's front triangle vertex, can merge
    COLLISION_PREDICTED = "sigma_4"  # with oncoming traffic before completion, or manual abort
    MERGED_BEHIND = "sigma_5"  # back in the ego lane behind the LV


INITIAL_STATE = Maneuver.LANE_KEEP  # s0

# delta: the only transitions that exist. Within a state the listed order is the priority
# when several events hold at once: in O, having passed (sigma_3) makes an abort moot.
TRANSITIONS: dict[Maneuver, tuple[tuple[Event, Maneuver], ...]] = {
    Maneuver.LANE_KEEP: ((Event.VEHICLE_AHEAD, Maneuver.FOLLOW),),
    Maneuver.FOLLOW: ((Event.OVERTAKE_FAVOURABLE, Maneuver.OVERTAKE),),
    Maneuver.OVERTAKE: (
        (Event.PASSED_LEAD, Maneuver.LANE_KEEP),
        (Event.COLLISION_PREDICTED, Maneuver.ABORT),
    ),
    Maneuver.ABORT: ((Event.MERGED_BEHIND, Maneuver.FOLLOW),),
}


def transition(state: Maneuver, events: Iterable[Event]) -> Maneuver:
    """delta: H x Sigma -> H. Events with no transition from ``state`` leave it unchanged."""
    holding = set(events)
    for event, target in TRANSITIONS[state]:
        if event in holding:
            return target
    return state
