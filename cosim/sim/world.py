"""What the co-simulation reads from the traffic simulator each step (pure, no SUMO import)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from overtake.snapshot import PerceivedVehicle, Road

EGO_ID = "ego"  # the ego's vehicle id in SUMO (and in SUMO's collision list)


@dataclass(frozen=True)
class SumoCollision:
    """One entry of SUMO's collision list for the last step (a second opinion only)."""

    collider: str
    victim: str
    kind: str  # SUMO's type: "collision", "frontal", "side", ...
    lane_id: str
    pos_m: float  # [m] position on that lane

    def involves(self, vehicle_id: str) -> bool:
        return vehicle_id in (self.collider, self.victim)


@dataclass(frozen=True)
class WorldState:
    time_s: float  # [s] scenario time (0 when the ego appears)
    road: Road
    vehicles: tuple[PerceivedVehicle, ...]  # every SUMO vehicle except the ego, sorted by id
    ego_sumo: PerceivedVehicle | None  # the ego as SUMO has it (checks only, never planned on)
    ego_edge_id: str  # SUMO edge the ego is mapped to ("" before it is inserted)
    collisions: tuple[SumoCollision, ...]  # SUMO's collision list of the last step


def perceive(
    world: WorldState, ego_xy: tuple[float, float], range_m: float
) -> tuple[PerceivedVehicle, ...]:
    """The vehicles the ego can see: centre distance to the ego's centre <= range_m."""
    ex, ey = ego_xy
    return tuple(v for v in world.vehicles if math.hypot(v.x_m - ex, v.y_m - ey) <= range_m)
