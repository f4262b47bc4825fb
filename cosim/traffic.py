"""Seeded Poisson traffic for the co-simulation (pure numpy, no SUMO import)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_FLOW_SPEED_MPS = 1.0  # [m/s] drawn speeds are clipped here: no standing/reversing cars


@dataclass(frozen=True)
class FlowVehicle:
    depart_s: float  # [s] scenario time it enters at the start of its edge
    speed_mps: float  # [m/s]


def poisson_arrivals(
    flow_veh_per_hour: float,
    speed_mean_mps: float,
    speed_std_mps: float,
    duration_s: float,
    rng: np.random.Generator,
) -> tuple[FlowVehicle, ...]:
    """Arrivals in [0, duration_s): exponential inter-arrival times, normal speeds."""
    if flow_veh_per_hour <= 0.0:
        return ()
    mean_gap_s = 3600.0 / flow_veh_per_hour
    out = []
    t = float(rng.exponential(mean_gap_s))
    while t < duration_s:
        speed = max(MIN_FLOW_SPEED_MPS, float(rng.normal(speed_mean_mps, speed_std_mps)))
        out.append(FlowVehicle(depart_s=t, speed_mps=speed))
        t += float(rng.exponential(mean_gap_s))
    return tuple(out)


def flow_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent streams for (same-direction, oncoming) flows from one seed.

    Spawning keeps the two flows independent: changing one flow's rate does not reshuffle the
    other's vehicles.
    """
    same, oncoming = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(same), np.random.default_rng(oncoming)
