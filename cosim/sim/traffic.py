"""Seeded Poisson traffic for the co-simulation (pure numpy, no SUMO import)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

MIN_FLOW_SPEED_MPS = 1.0  # [m/s] drawn speeds are clipped here: no standing/reversing cars


@dataclass(frozen=True)
class FlowVehicle:
    depart_s: float  # [s] scenario time it enters at the start of its edge
    speed_mps: float  # [m/s]


def iter_poisson_arrivals(
    flow_veh_per_hour: float,
    speed_mean_mps: float,
    speed_std_mps: float,
    duration_s: float,
    rng: np.random.Generator,
) -> Iterator[FlowVehicle]:
    """Arrivals in [0, duration_s) in time order, each drawn when it is asked for:
    exponential inter-arrival times, normal speeds. Taking them all draws exactly what
    ``poisson_arrivals`` draws, in the same order."""
    if flow_veh_per_hour <= 0.0:
        return
    mean_gap_s = 3600.0 / flow_veh_per_hour
    t = float(rng.exponential(mean_gap_s))
    while t < duration_s:
        speed = max(MIN_FLOW_SPEED_MPS, float(rng.normal(speed_mean_mps, speed_std_mps)))
        yield FlowVehicle(depart_s=t, speed_mps=speed)
        t += float(rng.exponential(mean_gap_s))


def poisson_arrivals(
    flow_veh_per_hour: float,
    speed_mean_mps: float,
    speed_std_mps: float,
    duration_s: float,
    rng: np.random.Generator,
) -> tuple[FlowVehicle, ...]:
    """All arrivals in [0, duration_s) at once (memory grows with duration_s: only for
    bounded spans; a simulation takes them from an ``ArrivalFeed``)."""
    return tuple(iter_poisson_arrivals(flow_veh_per_hour, speed_mean_mps, speed_std_mps,
                                       duration_s, rng))


class ArrivalFeed:
    """Hands out a flow's arrivals in time order as the simulation reaches them.

    It holds one drawn arrival ahead, so its memory does not depend on the duration, and the
    draws come out of the stream in the same order as ``poisson_arrivals`` makes them.
    """

    def __init__(self, arrivals: Iterator[FlowVehicle]) -> None:
        self._arrivals = arrivals
        self._next: FlowVehicle | None = next(arrivals, None)
        self.handed_out = 0  # arrivals returned so far (the next one's index)

    def until(self, t_s: float) -> list[FlowVehicle]:
        """The arrivals not handed out yet with ``depart_s <= t_s`` [s]."""
        out = []
        while self._next is not None and self._next.depart_s <= t_s:
            out.append(self._next)
            self._next = next(self._arrivals, None)
        self.handed_out += len(out)
        return out

    @property
    def exhausted(self) -> bool:
        return self._next is None


def flow_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent streams for (same-direction, oncoming) flows from one seed.

    Spawning keeps the two flows independent: changing one flow's rate does not reshuffle the
    other's vehicles.
    """
    same, oncoming = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(same), np.random.default_rng(oncoming)


def prefill_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Streams for the (same-direction, oncoming) prefill, independent of ``flow_rngs``:
    switching prefill on leaves the arrivals after t = 0 unchanged."""
    same, oncoming = np.random.SeedSequence(seed).spawn(4)[2:]
    return np.random.default_rng(same), np.random.default_rng(oncoming)


@dataclass(frozen=True)
class PrefillVehicle:
    front_pos_m: float  # [m] lane position of its front bumper at t = 0
    speed_mps: float  # [m/s]


@dataclass(frozen=True)
class Occupant:
    """A vehicle already on the lane at t = 0 that prefilled traffic must keep clear of."""

    front_pos_m: float  # [m] lane position of its front bumper
    length_m: float
    speed_mps: float


def safe_gap_m(
    v_follower_mps: float,
    v_leader_mps: float,
    min_gap_m: float = 2.5,
    headway_s: float = 1.0,
    decel_mps2: float = 4.5,
) -> float:
    """Bumper gap at which a follower can still brake for its leader (Krauss-like, generous):
    SUMO refuses to insert a vehicle closer than roughly this."""
    closing = max(0.0, v_follower_mps**2 - v_leader_mps**2) / (2.0 * decel_mps2)
    return min_gap_m + headway_s * v_follower_mps + closing


def prefill(
    flow_veh_per_hour: float,
    speed_mean_mps: float,
    speed_std_mps: float,
    lane_length_m: float,
    vehicle_length_m: float,
    rng: np.random.Generator,
    occupants: tuple[Occupant, ...] = (),
) -> tuple[PrefillVehicle, ...]:
    """The flow's vehicles already on the lane at t = 0, as if it had been running for ever.

    The arrivals of the past are drawn like future ones and advanced at their own speed from
    the lane start; those still on the lane are kept. That is the stationary (spatial Poisson)
    state of non-interacting traffic. Nobody queued in that virtual past, so a vehicle too
    close to the one ahead of it is moved back to a safe gap behind it (where it would have
    ended up following), and one that would then crowd an occupant behind it (the ego, say)
    is dropped.
    """
    if flow_veh_per_hour <= 0.0:
        return ()
    past_s = lane_length_m / MIN_FLOW_SPEED_MPS  # the slowest car needs this long to cross
    candidates = sorted(
        (
            (vehicle_length_m + a.speed_mps * a.depart_s, a.speed_mps)  # depart_s = age here
            for a in poisson_arrivals(
                flow_veh_per_hour, speed_mean_mps, speed_std_mps, past_s, rng
            )
            if vehicle_length_m + a.speed_mps * a.depart_s <= lane_length_m
        ),
        reverse=True,
    )
    kept: list[tuple[float, float, float]] = [  # (front, length, speed), occupants fixed
        (o.front_pos_m, o.length_m, o.speed_mps) for o in occupants
    ]
    out = []
    def clear(front: float, speed: float) -> bool:
        ahead = [k for k in kept if k[0] >= front]
        if ahead:
            leader = min(ahead, key=lambda k: k[0])
            if leader[0] - leader[1] - front < safe_gap_m(speed, leader[2]) - 1e-6:
                return False
        behind = [k for k in kept if k[0] < front]
        if behind:
            follower = max(behind, key=lambda k: k[0])
            if front - vehicle_length_m - follower[0] < safe_gap_m(follower[2], speed):
                return False
        return front >= vehicle_length_m  # not pushed off the start of the lane

    for front, speed in candidates:
        ahead = [k for k in kept if k[0] >= front]
        if ahead:
            leader = min(ahead, key=lambda k: k[0])
            front = min(front, leader[0] - leader[1] - safe_gap_m(speed, leader[2]))
        if not clear(front, speed):  # e.g. pushed back into an occupant
            continue
        kept.append((front, vehicle_length_m, speed))
        out.append(PrefillVehicle(front_pos_m=front, speed_mps=speed))
    return tuple(out)
