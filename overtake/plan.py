"""What the planner returns each step (frozen), and the NMPC result it carries."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from functools import cached_property

import numpy as np
import shapely
import shapely.affinity

from overtake.dynamics import StateIndex
from overtake.fsm import Maneuver
from overtake.geometry import ObstacleShape
from overtake.risk.search import SafeSetQuery


class SolveStatus(str, Enum):
    OK = "ok"
    FAILED = "failed"  # the solver reported failure; the result was not used


class ControlSource(str, Enum):
    """Where the applied u_0 came from."""

    NMPC = "nmpc"  # this step's successful solve
    SHIFTED = "shifted"  # previous plan shifted by one step (this solve failed)
    BRAKE = "brake"  # maximal braking in lane (no usable plan)
    # this step's solve within the vehicle's bounds only: none within the manoeuvre's
    # motion limits was feasible (an emergency, like BRAKE)
    EMERGENCY = "nmpc_emergency"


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
    # the sigma the FSM took its transition on this step, e.g. {"sigma_1"} (empty: none of
    # those it reads in its state held; ``behaviour.events_for``)
    events: frozenset[str]
    accel_mps2: float  # [m/s^2] u_0 acceleration to apply
    steer_rad: float  # [rad] u_0 steering angle to apply
    control_source: ControlSource
    # (N+1, 4) the plan's predicted states in the road frame (s, d, heading relative to the
    # road, v; the applied plan's: this solve's, the shifted last one or braking); its world
    # frame is ``predicted_xy`` and ``predicted_psi_rad``
    predicted_road_states: np.ndarray
    p_ref_xy: tuple[float, float]  # [m] world-frame manoeuvre target
    p_interim_xy: tuple[float, float]  # [m] world-frame intermediate reference
    v_ref_mps: float  # [m/s]
    psi_ref_rad: float  # [rad] world frame
    lead_vehicle_id: str | None
    safe_set_query: SafeSetQuery  # S_SR, evaluated in full only when plotted
    reachable_road: shapely.Polygon  # R in the road frame
    interim_fallback: bool  # S_SR was empty; the in-lane braking reference was used
    nmpc: NmpcResult | None
    timings_ms: dict[str, float]  # perception, fsm, reachable, safe_set_interim, nmpc, total
    # the lead's configuration-space hexagon with its velocity triangles (road frame), as
    # the behaviour layer used it this step; None without a lead
    lead_shape: ObstacleShape | None = None

    # The world frame of the prediction only when asked for (the run's files, the live
    # view): a run that writes neither, such as a sweep's, never transforms it.
    @cached_property
    def predicted_xy(self) -> np.ndarray:
        """(N+1, 2) world-frame predicted CoM positions [m]."""
        states = self.predicted_road_states
        return self.safe_set_query.road.to_world_xy(states[:, StateIndex.X],
                                                    states[:, StateIndex.Y])

    @cached_property
    def predicted_psi_rad(self) -> np.ndarray:
        """(N+1,) world-frame predicted headings [rad]."""
        states = self.predicted_road_states
        return states[:, StateIndex.PSI] + self.safe_set_query.road.heading_at(
            states[:, StateIndex.X])

    @cached_property
    def predicted_v_mps(self) -> np.ndarray:
        """(N+1,) predicted speeds [m/s]."""
        return self.predicted_road_states[:, StateIndex.V].copy()

    @property
    def safe_reachable(self) -> shapely.MultiPoint:
        """S_SR grid points in the world frame (computed on first use, for plotting)."""
        full = self.safe_set_query.full
        if full.empty:
            return shapely.MultiPoint()
        x, y = self.safe_set_query.road.to_world(full.s_m, full.d_m)
        return shapely.MultiPoint(np.column_stack([x, y]))

    @property
    def reachable_set(self) -> shapely.Polygon:
        """R in the world frame."""
        road = self.safe_set_query.road
        if not road.straight:
            return shapely.transform(self.reachable_road,
                                     lambda sd: np.column_stack(road.to_world(sd[:, 0],
                                                                              sd[:, 1])))
        c, s = np.cos(road.heading_rad), np.sin(road.heading_rad)
        return shapely.affinity.affine_transform(
            self.reachable_road, [c, -s, s, c, road.origin_x_m, road.origin_y_m])
