"""What the planner returns each step (frozen), and the NMPC result it carries."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
import shapely

from overtake.fsm import Maneuver


class SolveStatus(str, Enum):
    OK = "ok"
    FAILED = "failed"  # the solver reported failure; the result was not used


class ControlSource(str, Enum):
    """Where the applied u_0 came from."""

    NMPC = "nmpc"  # this step's successful solve
    SHIFTED = "shifted"  # previous plan shifted by one step (this solve failed)
    BRAKE = "brake"  # maximal braking in lane (no usable plan)


@dataclass(frozen=True)
class NmpcResult:
    status: SolveStatus
    solver_message: str  # the solver's own return status
    states: np.ndarray  # (N+1, 4) predicted x, y, psi, v (planner's road frame)
    inputs: np.ndarray  # (N, 2) a, delta
    cost: float
    solve_time_ms: float  # wall time around the solver call
    iterations: int

    @property
    def ok(self) -> bool:
        return self.status is SolveStatus.OK


@dataclass(frozen=True)
class Plan:
    time_s: float  # [s]
    maneuver: Maneuver  # FSM state after this step's transition
    events: frozenset[str]  # sigma names that were true this step, e.g. {"sigma_1"}
    accel_mps2: float  # [m/s^2] u_0 acceleration to apply
    steer_rad: float  # [rad] u_0 steering angle to apply
    control_source: ControlSource
    predicted_xy: np.ndarray  # (N+1, 2) world-frame predicted CoM positions
    predicted_psi_rad: np.ndarray  # (N+1,) world-frame predicted headings
    predicted_v_mps: np.ndarray  # (N+1,)
    p_ref_xy: tuple[float, float]  # [m] world-frame manoeuvre target
    p_interim_xy: tuple[float, float]  # [m] world-frame intermediate reference
    v_ref_mps: float  # [m/s]
    psi_ref_rad: float  # [rad] world frame
    lead_vehicle_id: str | None
    safe_reachable: shapely.MultiPoint  # S_SR grid points, world frame (for plotting)
    reachable_set: shapely.Polygon  # R, world frame
    interim_fallback: bool  # S_SR was empty; the in-lane braking reference was used
    nmpc: NmpcResult | None
    timings_ms: dict[str, float]  # per stage: fsm, reachable, safe_set, interim, nmpc, total
