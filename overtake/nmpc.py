"""Trajectory planner: the NMPC of eqs. (6)-(15) with CasADi.

min  sum_k (x_ref - x_k)' Q_k (x_ref - x_k) + u_k' R_k u_k  +  terminal term with Q_N
s.t. x_{k+1} = F(x_k, u_k)          (RK4 of the shared bicycle model)
     g_i(x_k) >= 0                   (super-ellipse around each obstacle, k = 1..N)
     state and input bounds, x_0 = measured state
     drivable motion (not in the paper): |a_k - a_{k-1}| / Ts, |delta_k - delta_{k-1}| / Ts
     and the lateral acceleration v^2 tan(delta_k) / L at both ends of stage k are bounded
     (``MotionLimits``, a per-solve choice: the abort gets more)
     on a curved road, the footprint's corners within the road edges (``EdgeRow``): a body
     turned against the frame reaches past the half width the centre's bounds allow for

The rate limits couple consecutive inputs. To keep every constraint on one stage's
(x_k, u_k), the structure FATROP needs, the state is augmented with the previous input:
x = (x, y, psi, v, a_prev, delta_prev) (``AugIndex``), x_{k+1}'s last two entries are u_k,
and x_0's are the input applied last step.

Obstacles move at constant velocity over the horizon. The super-ellipse is used in its
root form ((dx/a)^n + (dy/b)^n)^(1/n) - 1 >= 0: the same boundary as the paper's
polynomial, but it grows linearly with distance instead of like distance^n, which keeps
the solver's steps well scaled far from an obstacle.
The plan w is ordered stage by stage, x_0 u_0 x_1 u_1 ... x_N (guesses, checks, results). The
solver gets x_0 as a parameter, not as variables fixed by their bounds: its decision variables
are w without x_0 (``_W0``). Fixed by bounds, x_0 was six equality rows and a 6-state stage
FATROP factorised in every iteration: 6 % of the compiled solve's instructions.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, fields
from enum import IntEnum
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from overtake import dynamics
from overtake.codegen import CompileError, NativeFunction, load_or_compile
from overtake.config import NmpcParams, VehicleParams
from overtake.dynamics import (
    CASADI,
    N_INPUTS,
    N_STATES,
    NUMPY,
    InputIndex,
    MathBackend,
    StateIndex,
    casadi_discrete,
    casadi_discrete_curvilinear,
)
from overtake.geometry import RoadVehicle
from overtake.plan import NmpcResult, SolveStatus

log = logging.getLogger(__name__)

_OBSTACLE_FIELDS = 8  # s, d, psi, v, a, b, a_turn, b_turn
_WARNED_COMPILE = False  # warn once per process when the compiled backend falls back
# Solvers are built for these obstacle counts (and for max_obstacles); each step uses the
# smallest that holds its obstacles. Unused slots are parked far away, but their
# constraints still cost every iteration: with 2 slots instead of 6 a paper-scenario solve
# (at most 2 obstacles) took 0.20 ms instead of 0.27 ms (a one-off replay of its recorded
# problems; `overtake bench`, fatrop_c median: 0.36 ms at c4fcc06, before the barrier start
# and the slots, 0.15 ms at a03f4de).
_SLOT_TIERS = (1, 2, 4)
# Parameters that reach the solver only as call inputs (bounds, obstacle semi-axes) or not at
# all: a change needs no new compiled solver. The safety campaign draws the ego's footprint
# per sample; keying on it compiled four solvers for every run. Everything else is in the key
# (the steering-rate limit too: the terminal cost uses it, Nmpc._settled).
_RUNTIME_VEHICLE = frozenset({"length_m", "width_m", "a_min_mps2", "a_max_mps2",
                              "delta_max_rad", "v_min_mps", "v_max_mps", "lat_accel_max_mps2",
                              "lat_accel_max_abort_mps2",
                              "jerk_max_mps3", "jerk_brake_abort_mps3",
                              "lat_accel_max_emergency_mps2",
                              "steer_rate_max_emergency_radps"})
# g entries of the path constraints in constraint_slots (gaps are -1, obstacles 0..m-1)
_PATH_SLOT = -2
# g entries of a curved road's footprint rows (EdgeRow) in constraint_slots
_EDGE_SLOT = -3
# Backends whose warm start takes the last solve's multipliers. FATROP initialises its own
# (tests/overtake/test_nmpc.py, test_fatrop_starts_from_its_own_multipliers...), so for it
# they are neither kept nor passed: the same plans, a few microseconds less per solve.
_DUAL_WARM_START = frozenset({"ipopt"})


# y's (lower, upper) bounds [m]: one pair for all stages, or arrays over stages 0..N
DBounds = tuple[float, float] | tuple[np.ndarray, np.ndarray]


class AugIndex(IntEnum):
    """The NMPC's state: the bicycle's, then the input applied in the stage before."""

    X = StateIndex.X  # [m]
    Y = StateIndex.Y  # [m]
    PSI = StateIndex.PSI  # [rad]
    V = StateIndex.V  # [m/s]
    A_PREV = N_STATES + InputIndex.A  # [m/s^2]
    DELTA_PREV = N_STATES + InputIndex.DELTA  # [rad]


N_AUG = len(AugIndex)
# where the solver's decision variables start in w: after x_0, a parameter (module docstring)
_W0 = N_AUG


class PathRow(IntEnum):
    """Stage k's path constraints on (x_k, u_k), in this order after gap k."""

    JERK = 0  # [m/s^3] (a_k - a_prev) / Ts
    STEER_RATE = 1  # [rad/s] (delta_k - delta_prev) / Ts
    LAT_START = 2  # [m/s^2] v_k^2 tan(delta_k) / L
    LAT_END = 3  # [m/s^2] (v_k + a_k Ts)^2 tan(delta_k) / L = at v_{k+1}


N_PATH = len(PathRow)


class EdgeRow(IntEnum):
    """A curved road's stage k >= 1 footprint rows on x_k, after its obstacles (``Nmpc._edges``):
    the farthest corner to the left against the upper bound on d, the farthest to the right
    against the lower one (bounds: the centre's, ``DBounds``)."""

    LEFT = 0  # [m] d + (L/2) |sin psi| + (W/2) (cos psi - 1) <= upper bound
    RIGHT = 1  # [m] d - (L/2) |sin psi| - (W/2) (cos psi - 1) >= lower bound


N_EDGE = len(EdgeRow)


@dataclass(frozen=True)
class MotionLimits:
    """Bounds on the planned motion of one solve (``motion_limits``)."""

    lat_accel_mps2: float  # [m/s^2] |v^2 tan(delta) / L|
    jerk_up_mps3: float  # [m/s^3] largest increase of a per second
    jerk_down_mps3: float  # [m/s^3] largest decrease of a per second (towards braking)
    steer_rate_radps: float  # [rad/s] |d delta / dt|


def motion_limits(vehicle: VehicleParams, abort: bool = False,
                  emergency: bool = False) -> MotionLimits:
    """The limits of a manoeuvre: L, F and O the comfort ones; A (``abort``) more lateral
    acceleration and a faster build-up of braking; ``emergency`` (the retry when nothing
    within those is feasible) the tyre's lateral bound only (VehicleParams, docs/design.md)."""
    if emergency:
        # no jerk limit: a change across the whole range within 0.1 s. Finite: an infinite
        # bound, once passed to the compiled FATROP, changes its later solves (by ~1e-8,
        # measured). The steering rate keeps a (larger) limit: a car cannot follow steps.
        jump_s = 0.1  # [s]
        return MotionLimits(vehicle.lat_accel_max_emergency_mps2,
                            (vehicle.a_max_mps2 - vehicle.a_min_mps2) / jump_s,
                            (vehicle.a_max_mps2 - vehicle.a_min_mps2) / jump_s,
                            vehicle.steer_rate_max_emergency_radps)
    return MotionLimits(
        vehicle.lat_accel_max_abort_mps2 if abort else vehicle.lat_accel_max_mps2,
        vehicle.jerk_max_mps3,
        vehicle.jerk_brake_abort_mps3 if abort else vehicle.jerk_max_mps3,
        vehicle.steer_rate_max_radps)


def lat_accel_mps2(v_mps: Any, delta_rad: Any, vehicle: VehicleParams) -> Any:
    """Lateral acceleration v^2 tan(delta) / L of the kinematic bicycle (numpy); it bounds
    v * psi_dot = v^2 cos(beta) tan(delta) / L."""
    return np.asarray(v_mps) ** 2 * np.tan(delta_rad) / vehicle.wheelbase_m


def path_bounds(x0: np.ndarray, u_prev: np.ndarray, limits: MotionLimits,
                vehicle: VehicleParams, n: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper), each (n, N_PATH): the bounds of every stage's path constraints.

    The limits as they are, unless the measured state and the last applied input make them
    infeasible; then relaxed just enough that a feasible plan exists (no slack variables):
    - lateral acceleration: at v = v_0 + k Ts a_max (no faster speed is reachable) and the
      smallest |delta_k| the steering rate allows from delta_prev; a state that is already
      over the limit (after the braking fallback, or the abort's 5 m/s^2 in F) steers out of
      it at the rate limit;
    - jerk: when releasing the brakes at the jerk limit would still take v below v_min
      (braking near a stop), or releasing the throttle v above v_max, the release rate is
      raised to what keeps v in bounds (a car that stops sheds its deceleration at once).
    """
    veh = vehicle
    r = limits.steer_rate_radps * dt_s  # [rad] per step
    v0 = float(x0[StateIndex.V])
    a_prev = float(u_prev[InputIndex.A])
    up = _release_rate(v0, a_prev, limits.jerk_up_mps3, veh, n, dt_s, +1.0)
    down = _release_rate(v0, a_prev, limits.jerk_down_mps3, veh, n, dt_s, -1.0)
    row = [0.0] * N_PATH
    row[PathRow.JERK], row[PathRow.STEER_RATE] = up, limits.steer_rate_radps
    row[PathRow.LAT_START] = row[PathRow.LAT_END] = limits.lat_accel_mps2
    hi = np.empty((n, N_PATH))
    hi[:] = row  # every bound is symmetric but the jerk's
    unwound = abs(float(u_prev[InputIndex.DELTA])) - r  # [rad] |delta_0| at the rate limit
    if unwound > 0.0 or not math.isfinite(v0):
        # The steering can still be turned when the stages start: the lateral bounds may
        # need relaxing. (Otherwise tan_min is tan(0) = 0 at every stage and the bounds are
        # the limit itself, which the short cut above writes without the arithmetic.)
        k = np.arange(n)
        v_ub = np.minimum(veh.v_max_mps, v0 + np.arange(n + 1) * dt_s * veh.a_max_mps2)
        tan_min = np.tan(np.maximum(abs(float(u_prev[InputIndex.DELTA])) - (k + 1) * r, 0.0))
        # 1e-9 relative: the feasible point itself must not sit outside by a rounding error
        hi[:, PathRow.LAT_START] = np.maximum(
            limits.lat_accel_mps2, v_ub[:-1] ** 2 * tan_min / veh.wheelbase_m * (1.0 + 1e-9))
        hi[:, PathRow.LAT_END] = np.maximum(
            limits.lat_accel_mps2, v_ub[1:] ** 2 * tan_min / veh.wheelbase_m * (1.0 + 1e-9))
    lo = -hi
    lo[:, PathRow.JERK] = -down
    return lo, hi


def obstacle_bounds(x0: np.ndarray, u_prev: np.ndarray, obstacles: list[Obstacle],
                    vehicle: VehicleParams, params: NmpcParams,
                    limits: MotionLimits | None = None) -> np.ndarray:
    """(len(obstacles), N): the lower bounds of the super-ellipse constraints, stages 1..N.

    0 (outside) as a rule. An obstacle the measured state is already inside (a plant that
    is not the NMPC's model drifted over a boundary the last plan rode along, as when
    cutting in alongside or ahead of a car just passed) made every later solve infeasible,
    IPOPT's as well, until the fallbacks braked in lane in front of that car. For such an
    obstacle each stage is bounded by the value of an escape path instead: last step's
    acceleration held, the steering turned away from the obstacle at the rate limit of
    ``limits`` (default: the comfort ones) as far as its lateral-acceleration bound allows,
    whichever direction ends farther out. The plan must get out at least as fast as that
    path, which is within its limits, so the bound is feasible. (Bounding by the path that
    merely holds last step's input let a car that was heading in go on in: each solve
    started deeper and allowed deeper, and on the dynamic plant the ego slid into the car
    it was passing.) The planner's own model never starts inside (its plans keep stages
    1..N out), so with the kinematic plant every bound stays 0."""
    n, dt = params.horizon_steps, params.step_s
    limits = limits or motion_limits(vehicle)
    lb = np.zeros((len(obstacles), n))
    x_start = np.asarray(x0, dtype=float)[:N_STATES]
    s0, d0, psi0 = (float(v) for v in x_start[:StateIndex.V])
    # A point beyond the corners of the obstacle's box (its semi-axes grown by the whole
    # turned padding) is outside: the exact value, 10 times the cost, only for the rest.
    inside = [j for j, o in enumerate(obstacles)
              if math.hypot(s0 - o.s_m, d0 - o.d_m) < math.hypot(o.a_m + o.a_turn_m,
                                                               o.b_m + o.b_turn_m)
              and ellipse_value(o, 0, dt, s0, d0, params.ellipse_order, psi0)
              < -params.feasibility_tol]
    if not inside:
        return lb
    paths = [_escape_path(x_start, u_prev, sign, limits, vehicle, n, dt)
             for sign in (-1.0, 1.0)]
    for j in inside:
        o = obstacles[j]
        gs = [np.array([ellipse_value(o, k, dt, path[k][StateIndex.X], path[k][StateIndex.Y],
                                      params.ellipse_order, path[k][StateIndex.PSI])
                        for k in range(1, n + 1)])
              for path in paths]
        g = max(gs, key=lambda v: float(v[-1]))
        # 1e-3 below the escape path's value: room for the solver's tolerance
        lb[j] = np.minimum(0.0, g - 1e-3)
    return lb


def _escape_path(x0: np.ndarray, u_prev: np.ndarray, sign: float, limits: MotionLimits,
                 vehicle: VehicleParams, n: int, dt_s: float) -> list[np.ndarray]:
    """States 0..n when steering towards ``sign`` (+1 left) at the rate limit, with last
    step's acceleration held, |delta| clipped to delta_max and to the lateral-acceleration
    bound at both ends of the stage; an angle already over that bound is only unwound, at
    the rate limit (as ``path_bounds`` relaxes it)."""
    x = x0.copy()
    a = float(u_prev[InputIndex.A])
    r = limits.steer_rate_radps * dt_s  # [rad] per step
    delta = float(u_prev[InputIndex.DELTA])
    out = [x]
    for k in range(n):
        v = max(float(x[StateIndex.V]), float(x[StateIndex.V]) + a * dt_s, 1e-3)
        lat_delta = math.atan(limits.lat_accel_mps2 * vehicle.wheelbase_m / (v * v))
        unwound = abs(float(u_prev[InputIndex.DELTA])) - (k + 1) * r
        cap = min(vehicle.delta_max_rad, max(lat_delta, unwound))
        delta = float(np.clip(delta + sign * r, -cap, cap))
        x = dynamics.step_floats(x, (a, delta), vehicle, dt_s, 1)
        out.append(x)
    return out


def _release_rate(v0: float, a_prev: float, jerk: float, veh: VehicleParams, n: int,
                  dt_s: float, sign: float) -> float:
    """The jerk limit [m/s^3], raised if needed: ``sign`` +1 releases braking (a rises
    towards a_max) and must keep v >= v_min, -1 releases acceleration and must keep
    v <= v_max."""

    def keeps_bounds(j: float) -> bool:
        v, a = v0, a_prev
        for _ in range(n):
            a = min(a + j * dt_s, veh.a_max_mps2) if sign > 0 else max(a - j * dt_s,
                                                                     veh.a_min_mps2)
            v += a * dt_s
            if (sign > 0 and v < veh.v_min_mps) or (sign < 0 and v > veh.v_max_mps):
                return False
        return True

    if sign * a_prev >= 0.0 or keeps_bounds(jerk):
        return jerk
    lo, hi = jerk, (veh.a_max_mps2 - veh.a_min_mps2) / dt_s  # hi: one step to the far bound
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if keeps_bounds(mid) else (mid, hi)
    return hi
_RUNTIME_NMPC = frozenset({"ellipse_inflation", "tracking_margin_m", "max_obstacles",
                           "delay_compensation_steps",
                           "obstacle_range_m", "backend",
                           "feasibility_tol", "parked_obstacle_m", "brake_steer_gain_per_m",
                           "brake_steer_gain", "guess_jump_d_m", "guess_jump_v_mps",
                           "guess_gain_d_per_m", "guess_gain_psi_per_s",
                           "guess_gain_v_per_s", "steady_cornering_max_curvature_1pm"})


def _defining(params: VehicleParams | NmpcParams, runtime: frozenset[str]
              ) -> tuple[str, tuple[tuple[str, object], ...]]:
    """The fields of ``params`` that shape the compiled problem (a params object with the
    runtime fields blanked would not pass its own validation)."""
    return type(params).__name__, tuple(
        (f.name, getattr(params, f.name)) for f in fields(params) if f.name not in runtime)


@dataclass(frozen=True)
class Obstacle:
    """One super-ellipse obstacle for the NMPC (road frame)."""

    s_m: float
    d_m: float
    psi_rad: float
    v_mps: float
    a_m: float  # [m] semi-axis along the obstacle's heading, padded and inflated
    b_m: float  # [m] semi-axis across it
    # [m] added to a_m / b_m per unit of |sin| of the ego's heading relative to the
    # obstacle's (ellipse_for): a turned ego reaches farther than an aligned one
    a_turn_m: float = 0.0
    b_turn_m: float = 0.0


def ellipse_for(veh: RoadVehicle, ego: VehicleParams, p: NmpcParams) -> Obstacle:
    """Authors: a = (2^(1/n) L_obs/2 + L_ego/2) * alpha, b likewise with the widths; plus
    the tracking margin (NmpcParams.tracking_margin_m) on both.

    2^(1/n) scales the rectangle's half sides so its corners lie on the super-ellipse.

    The authors pad by the ego's half sides as if it were aligned with the obstacle. Turned
    by phi against it, the ego's rectangle reaches (L/2)|sin phi| + (W/2)|cos phi| across
    the obstacle's axis, at most (L/2)|sin phi| more than W/2 (and (W/2)|sin phi| more
    along it). With ``NmpcParams.turned_footprint`` the semi-axes grow by that, inflated
    alike: cutting in at -0.13 rad ahead of a car, a 5 m ego's corner reached 0.3 m past
    the aligned padding.
    """
    k = 2.0 ** (1.0 / p.ellipse_order)
    pad = p.tracking_margin_m  # [m]
    a = (k * 0.5 * veh.length_m + 0.5 * ego.length_m) * p.ellipse_inflation + pad
    b = (k * 0.5 * veh.width_m + 0.5 * ego.width_m) * p.ellipse_inflation + pad
    if not p.turned_footprint:
        return Obstacle(veh.s_m, veh.d_m, veh.psi_rad, veh.v_mps, a, b)
    return Obstacle(veh.s_m, veh.d_m, veh.psi_rad, veh.v_mps, a, b,
                    0.5 * ego.width_m * p.ellipse_inflation,
                    0.5 * ego.length_m * p.ellipse_inflation)


# [-] smoothing of |sin phi| in the turned padding: sqrt(sin^2 + eps^2) - eps is 0 when
# aligned, differentiable everywhere, and below |sin phi| by at most eps
_TURN_EPS = 1e-3


def turned_semi_axes(a: Any, b: Any, a_turn: Any, b_turn: Any, phi_rad: Any,
                     sin: Any = math.sin, sqrt: Any = math.sqrt) -> tuple[Any, Any]:
    """The semi-axes grown for an ego turned by ``phi_rad`` against the obstacle, by a
    smoothed |sin phi|; floats with the default ``sin``/``sqrt``, CasADi symbols with
    ``ca.sin``/``ca.sqrt`` (Nmpc._ellipse), so the check and the NLP share one formula."""
    sn = sin(phi_rad)
    t = sqrt(sn * sn + _TURN_EPS * _TURN_EPS) - _TURN_EPS
    return a + a_turn * t, b + b_turn * t


def ellipse_value(obs: Obstacle, k: int, dt_s: float, s_m: float, d_m: float, n: int,
                  psi_rad: float = 0.0) -> float:
    """Root-form constraint value at stage k (>= 0 is outside), numpy, for checks.
    ``psi_rad``: the ego's heading (road frame), for the turned padding."""
    cs, sn = math.cos(obs.psi_rad), math.sin(obs.psi_rad)
    es = obs.s_m + obs.v_mps * cs * k * dt_s
    ed = obs.d_m + obs.v_mps * sn * k * dt_s
    dx = (s_m - es) * cs + (d_m - ed) * sn
    dy = -(s_m - es) * sn + (d_m - ed) * cs
    a, b = obs.a_m, obs.b_m
    if obs.a_turn_m or obs.b_turn_m:
        a, b = turned_semi_axes(a, b, obs.a_turn_m, obs.b_turn_m, psi_rad - obs.psi_rad)
    return float(((dx / a) ** n + (dy / b) ** n) ** (1.0 / n) - 1.0)


@dataclass
class _Slots:
    """One solver, for up to ``m`` obstacles, and the constant parts of its calls."""

    m: int
    solver: ca.Function | NativeFunction
    backend: str
    lbg: np.ndarray  # templates; the path rows are filled per solve
    ubg: np.ndarray
    eq_idx: np.ndarray
    ineq_idx: np.ndarray
    path_idx: np.ndarray  # (n, N_PATH) where stage k's path constraints sit in g
    obs_idx: np.ndarray  # (m, n) where obstacle j's constraint of stage k + 1 sits in g
    edge_idx: np.ndarray  # (n, N_EDGE) stage k + 1's footprint rows in g; (0, N_EDGE) straight
    curved: bool  # with the footprint rows (a curved road's frame, NmpcParams.footprint_rows)
    par_template: np.ndarray
    g_in_full: np.ndarray  # where its constraints sit in the max_obstacles layout
    # lbg and ubg with feasibility_tol folded in (Nmpc._feasible): the equalities' |g| < tol
    # as strict bounds, the next floats inside -tol and tol; the inequalities' lbg - tol and
    # ubg + tol (the path rows are filled per solve)
    g_low_tol: np.ndarray
    g_high_tol: np.ndarray
    is_eq: np.ndarray  # equality flags of g (constraint_layout)
    # with the steady-cornering weight among its parameters (just before the curvature)
    steady: bool = False


@dataclass(frozen=True)
class _Posed:
    """What a solve was posed, for the next one's warm start (Nmpc._jumped)."""

    x_ref: np.ndarray  # (x, y, psi, v) reference
    limits: MotionLimits
    n_obstacles: int  # obstacles constrained


def constraint_slots(n: int, m: int, curved: bool = False) -> np.ndarray:
    """For each entry of g, its obstacle slot, -1 for the dynamics gaps, -2 for the path
    constraints (``PathRow``), -3 for a curved road's footprint rows (``EdgeRow``); stage by
    stage: gap k, stage k's path constraints, then its m obstacles and (``curved``) its
    footprint rows (x_0 is fixed, so stage 0 has neither), the layout FATROP's structure
    detection needs; IPOPT does not mind."""
    path = [_PATH_SLOT] * N_PATH
    edges = [_EDGE_SLOT] * (N_EDGE if curved else 0)
    stage = [-1] * N_AUG + path + list(range(m)) + edges
    return np.array([-1] * N_AUG + path + stage * (n - 1) + list(range(m)) + edges)


def constraint_layout(n: int, m: int, curved: bool = False) -> np.ndarray:
    """Equality flags of g."""
    return constraint_slots(n, m, curved) == -1


class Nmpc:
    def __init__(self, vehicle: VehicleParams, params: NmpcParams) -> None:
        self.vehicle = vehicle
        self.params = params
        self.n = params.horizon_steps
        self.m = params.max_obstacles
        self._build()
        self._warm: dict[str, np.ndarray] | None = None
        self._u_last = np.zeros(N_INPUTS)  # u_0 of the last successful solve
        self._dual_backends = _DUAL_WARM_START
        # what the last successful solve was posed (_jumped), None when there is no warm start
        self._last_posed: _Posed | None = None

    # -- problem -------------------------------------------------------------------------
    def _build(self) -> None:
        veh, n, m = self.vehicle, self.n, self.m
        tiers = sorted({t for t in _SLOT_TIERS if t < m} | {m})
        self._tiers = tiers
        self._slots = [self._make_slots(t) for t in tiers]
        # the solvers of a curved road's frame (curvature per stage), made on first use: a
        # straight road keeps the plain model's solvers and their results to the last bit
        self._curved_slots: list[_Slots] | None = None
        backends = {sl.backend for sl in self._slots}
        # the backend in use; "fatrop" if any solver had to fall back to it
        self.backend = backends.pop() if len(backends) == 1 else "fatrop"
        self._stride = N_AUG + N_INPUTS
        # per frame (curved: with the footprint rows), the size of g with max_obstacles
        self._g_full_size = {c: constraint_layout(n, m, self._rows(c)).size
                             for c in (False, True)}
        # Per-call inputs are copies of these templates with a few slots overwritten: the
        # Python around a 0.4 ms solve was ~0.1 ms of array building.
        # a_prev, delta_prev of stages >= 1 equal the bounded u_(k-1): no bound of their own
        lo_x = np.array([-np.inf, -np.inf, -np.inf, veh.v_min_mps, -np.inf, -np.inf])
        hi_x = np.array([np.inf, np.inf, np.inf, veh.v_max_mps, np.inf, np.inf])
        lo_u = np.array([veh.a_min_mps2, -veh.delta_max_rad])
        hi_u = np.array([veh.a_max_mps2, veh.delta_max_rad])
        self._lbx_template = np.concatenate([np.concatenate([lo_x, lo_u])] * n + [lo_x])
        self._ubx_template = np.concatenate([np.concatenate([hi_x, hi_u])] * n + [hi_x])
        self._y_idx = np.arange(n + 1) * self._stride + StateIndex.Y
        # the smallest solver that holds k obstacles, for k = 0..m
        self._slot_for = [next(sl for sl in self._slots if sl.m >= k) for k in range(m + 1)]
        self._default_limits = motion_limits(veh)

    def _rows(self, curved: bool) -> bool:
        """Whether the solvers of this frame have the footprint rows (``EdgeRow``)."""
        return curved and self.params.footprint_rows

    def _nlp(self, m: int, curved: bool = False) -> dict:
        """The NLP for m obstacles in CasADi symbols; decision variables u_0 x_1 u_1 ... x_N,
        parameters x_0 (the measured state and the input applied last, ``_params``) first.
        ``curved``: in a curved road's frame, the path's curvature per stage a parameter
        (``dynamics.continuous``; with kappa = 0 it is the plain model)."""
        p, veh, n = self.params, self.vehicle, self.n
        kappa = ca.SX.sym("kappa", n if curved else 0)
        # [-] 1 weighs the steering and the relative heading against steady cornering
        # (``_steady``), 0 against 0; a parameter, so one solver serves both
        steady = ca.SX.sym("steady", 1 if self._steady(curved) else 0)
        # the footprint's half length and half width [m] (call inputs: no new solver per size)
        foot = ca.SX.sym("foot", 2)
        f_curved = casadi_discrete_curvilinear(veh, p.step_s)
        f_plain = casadi_discrete(veh, p.step_s)

        def f(x: ca.SX, u: ca.SX, k: int) -> ca.SX:
            return f_curved(x, u, kappa[k]) if curved else f_plain(x, u)

        xs = [ca.SX.sym(f"x{k}", N_AUG) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", N_INPUTS) for k in range(n)]
        x_ref = ca.SX.sym("x_ref", N_STATES)
        obs = ca.SX.sym("obs", _OBSTACLE_FIELDS, m)
        q = [np.diag(p.q_diag[min(k, len(p.q_diag) - 1)]) for k in range(n + 1)]
        r = np.diag(p.r_diag)

        def weighed(k: int) -> tuple[Any, Any, Any, Any]:
            """Stage k's state and input as the cost weighs them, and the steady angles
            (None without the steady-cornering cost: both against 0)."""
            x, u = xs[k][:N_STATES], us[k] if k < n else None
            if not self._steady(curved):
                return x, u, None, None
            delta_ss, beta_ss = self._steady_angles(steady[0], kappa[min(k, n - 1)],
                                                    xs[k][AugIndex.Y])
            x = ca.vertcat(xs[k][:AugIndex.PSI], xs[k][AugIndex.PSI] + beta_ss,
                           xs[k][AugIndex.V])
            if u is not None:
                u = ca.vertcat(us[k][InputIndex.A], us[k][InputIndex.DELTA] - delta_ss)
            return x, u, delta_ss, beta_ss

        cost: Any = 0  # a CasADi expression once the first term is added
        for k in range(n):
            x_k, u_k, _, _ = weighed(k)
            e = x_ref - x_k
            cost += ca.mtimes([e.T, q[k], e]) + ca.mtimes([u_k.T, r, u_k])
        x_n, _, delta_ss, beta_ss = weighed(n)
        e = x_ref - (self._settled(xs[n], delta_ss=delta_ss, beta_ss=beta_ss)
                     if p.settled_terminal_cost else x_n)
        cost += ca.mtimes([e.T, q[n], e])

        g: list[ca.SX] = []  # in the order of constraint_layout
        for k in range(n):
            g.append(xs[k + 1] - ca.vertcat(f(xs[k][:N_STATES], us[k], k), us[k]))
            g.append(self._path(xs[k], us[k]))
            if k > 0:
                g += [self._ellipse(xs[k], obs[:, j], k * p.step_s) for j in range(m)]
                if self._rows(curved):
                    g.append(self._edges(xs[k], foot))
        g += [self._ellipse(xs[n], obs[:, j], n * p.step_s) for j in range(m)]
        if self._rows(curved):
            g.append(self._edges(xs[n], foot))

        w = [us[0]]
        for k in range(1, n):
            w += [xs[k], us[k]]
        w.append(xs[n])
        par = ([xs[0], x_ref, ca.vec(obs), foot, steady, kappa] if self._rows(curved)
               else [xs[0], x_ref, ca.vec(obs), steady, kappa])
        nlp: dict[str, Any] = {"x": ca.vertcat(*w), "p": ca.vertcat(*par),
               "f": cost, "g": ca.vertcat(*g)}
        if nlp["g"].numel() != constraint_layout(n, m, self._rows(curved)).size:
            raise RuntimeError("NMPC constraint layout does not match its equality flags")
        return nlp

    def _steady(self, curved: bool) -> bool:
        """Whether the solvers of this frame have the steady-cornering cost
        (``NmpcParams.steady_cornering_cost``)."""
        return curved and self.params.steady_cornering_cost

    def _steady_angles(self, weight: Any, kappa: Any, d: Any) -> tuple[Any, Any]:
        """The steering angle [rad] and the relative heading's opposite [rad] (the slip angle
        beta) of the kinematic bicycle in steady cornering at offset ``d`` [m] of a path of
        curvature ``kappa`` [1/m], times ``weight`` [-] (0: both 0, the straight road's cost).

        The car's own curvature there is kappa / (1 - kappa d); on a circle the rear axle's
        radius is R cos(beta) and sin(beta) = l_r / R, so tan(delta) = L tan(beta) / l_r
        (``dynamics.continuous``'s beta). At that delta with psi = -beta the curvilinear
        model's d and relative heading stand still, so a bend's steady state costs nothing.
        (tan(beta) is taken as l_r / R, for sin: within (l_r / R)^2 / 2 = 8e-5 relative on a
        200 m bend, and defined for any iterate.)"""
        veh = self.vehicle
        kappa_car = kappa / (1.0 - kappa * d)  # [1/m]
        return (weight * ca.atan(veh.wheelbase_m * kappa_car),
                weight * ca.atan(veh.l_r_m * kappa_car))

    def _settled(self, x: Any, sqrt: Any = ca.sqrt, sin: Any = ca.sin,
                 stack: Any = CASADI.stack, delta_ss: Any = None, beta_ss: Any = None) -> Any:
        """The terminal state once the last steering angle is unwound to straight at the
        steering-rate limit (speed held): what the terminal cost weighs. CasADi symbols by
        default; floats with math.sqrt, math.sin and a numpy stack (the guess's cost,
        ``_guess_cost``), so the two share one formula. With ``delta_ss`` and ``beta_ss``
        (``_steady_angles``: a bend's steady cornering) unwound to delta_ss instead, the
        heading counted from steady cornering's -beta_ss.

        Unwinding delta takes |delta| / rate, longer than the 1 s horizon from the angles a
        low-speed return uses (0.38 rad: 1.3 s), and the car keeps turning meanwhile. A
        terminal cost on the state at N alone cannot see that heading and offset, so the
        NMPC steered into returns it could not stop in time (overshoot past the lane centre,
        then an oscillation that grew on the dynamic plant). With delta ramping linearly to 0
        over T = |delta| / rate (small angles, tan(delta) ~ delta):
        d_psi = v delta T / (2 L),  d_y = v T sin(psi) + v^2 delta T^2 / (3 L)."""
        veh = self.vehicle
        delta, v, psi = x[AugIndex.DELTA_PREV], x[AugIndex.V], x[AugIndex.PSI]
        if delta_ss is not None:
            delta, psi = delta - delta_ss, psi + beta_ss
        # smooth |delta|: 1e-3 rad moves T by 3 ms at the 0.3 rad/s limit
        t_unwind = sqrt(delta * delta + 1e-6) / veh.steer_rate_max_radps
        d_psi = v * delta * t_unwind / (2.0 * veh.wheelbase_m)
        d_y = v * t_unwind * sin(psi) + v * v * delta * t_unwind ** 2 / (3.0 * veh.wheelbase_m)
        # then the heading left is turned out with a triangular steering pulse at the rate
        # limit (peak sqrt(|psi_s| L rate / v), heading falling from psi_s to 0 on average
        # linearly): the lateral distance the car still needs to straighten out
        psi_s = psi + d_psi
        # |v| smoothed (>= 1e-3 m/s), not v + 1e-3: FATROP's iterates may leave the bound
        # v >= v_min (its bounds are inequality constraints), and the root of a negative
        # speed was NaN, on which its restoration phase never returned
        v_pos = sqrt(v * v + 1e-6)
        d_y2 = psi_s * (psi_s * psi_s + 1e-8) ** 0.25 * sqrt(
            veh.wheelbase_m * v_pos / veh.steer_rate_max_radps)
        return stack([x[AugIndex.X], x[AugIndex.Y] + d_y + d_y2, psi_s, v])

    def _path(self, x: Any, u: Any, m: MathBackend = CASADI) -> Any:
        """Stage k's path constraint values in ``PathRow`` order (bounds: ``path_bounds``).
        CasADi symbols by default; with ``NUMPY``, x and u indexed by component give rows
        over the stages (the guess's check, ``_guess_merit``), so the two share one formula."""
        a, delta = u[InputIndex.A], u[InputIndex.DELTA]
        v = x[AugIndex.V]
        curv = m.tan(delta) / self.vehicle.wheelbase_m
        v_end = v + a * self.params.step_s  # = v_{k+1}: dv/dt = a is integrated exactly
        rows: list[Any] = [None] * N_PATH
        # per second, not per step: FATROP pushes its start into the interior by an amount
        # that is not small against a 0.03 rad range
        rows[PathRow.JERK] = (a - x[AugIndex.A_PREV]) / self.params.step_s
        rows[PathRow.STEER_RATE] = (delta - x[AugIndex.DELTA_PREV]) / self.params.step_s
        rows[PathRow.LAT_START] = v * v * curv
        rows[PathRow.LAT_END] = v_end * v_end * curv
        return m.stack(rows)

    def _edges(self, x: ca.SX, foot: ca.SX) -> ca.SX:
        """A curved road's footprint rows of one stage in ``EdgeRow`` order, with ``foot`` the
        half length and half width (bounds: the centre's, the road edges less half the width).

        The rectangle turned by psi against the frame reaches (L/2)|sin psi| + (W/2) cos psi
        to either side of its centre, across the frame's direction where the centre is: that
        less the W/2 the centre's bounds already take. |sin psi| is smoothed from above,
        sqrt(sin^2 + eps^2), so the row errs by at most (L/2) eps = 2.5 mm to the safe side.
        The frame's own bend over the body's length (a corner ahead of the centre on a left
        bend lies right of the centre's line across the frame) is not here but in the bounds
        (``roadahead.stage_d_bounds``): it depends on the road, not on the state."""
        half_l, half_w = foot[0], foot[1]
        psi = x[StateIndex.PSI]
        sn = ca.sin(psi)
        reach = half_l * ca.sqrt(sn * sn + _TURN_EPS * _TURN_EPS) + half_w * (ca.cos(psi) - 1.0)
        return ca.vertcat(x[StateIndex.Y] + reach, x[StateIndex.Y] - reach)

    def _ellipse(self, x: ca.SX, ob: ca.SX, t_s: float) -> ca.SX:
        """Root-form super-ellipse value of an obstacle moving at constant velocity."""
        s0, d0, psi, v, a, b, a_turn, b_turn = (ob[i] for i in range(_OBSTACLE_FIELDS))
        if self.params.turned_footprint:
            a, b = turned_semi_axes(a, b, a_turn, b_turn, x[StateIndex.PSI] - psi,
                                    ca.sin, ca.sqrt)
        cs, sn = ca.cos(psi), ca.sin(psi)
        es, ed = s0 + v * cs * t_s, d0 + v * sn * t_s
        dx = (x[StateIndex.X] - es) * cs + (x[StateIndex.Y] - ed) * sn
        dy = -(x[StateIndex.X] - es) * sn + (x[StateIndex.Y] - ed) * cs
        n = self.params.ellipse_order
        # + eps keeps the root differentiable at the obstacle centre (a guess there would
        # otherwise give 0 * inf = NaN); it moves the boundary by ~1e-13
        return ((dx / a) ** n + (dy / b) ** n + self.params.ellipse_root_eps) ** (1.0 / n) - 1.0

    def _make_slots(self, m: int, curved: bool = False) -> _Slots:
        rows = self._rows(curved)
        is_eq = constraint_layout(self.n, m, rows)
        solver, backend = self._make_solver(m, curved)
        # the full layout's entries that this solver has: the gaps (and footprint rows) and
        # its first m slots
        g_in_full = np.flatnonzero(constraint_slots(self.n, self.m, rows) < m)
        far = self.params.parked_obstacle_m
        veh = self.vehicle
        par_template = np.concatenate(
            [np.zeros(N_AUG + N_STATES), np.tile([far, far, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0], m),
             [0.5 * veh.length_m, 0.5 * veh.width_m] if rows else [],
             [0.0] if self._steady(curved) else [], np.zeros(self.n if curved else 0)])
        slot_of = constraint_slots(self.n, m, rows)
        path_idx = np.flatnonzero(slot_of == _PATH_SLOT).reshape(self.n, N_PATH)
        obs_idx = np.array([np.flatnonzero(slot_of == j) for j in range(m)], dtype=int)
        # stages 1..N's footprint rows (none on a straight road)
        edge_idx = np.flatnonzero(slot_of == _EDGE_SLOT).reshape(-1, N_EDGE)
        lbg, ubg = np.zeros(is_eq.size), np.where(is_eq, 0.0, np.inf)
        lbg[edge_idx[:, EdgeRow.LEFT]] = -np.inf  # the upper bound is filled per solve
        tol = self.params.feasibility_tol
        return _Slots(m, solver, backend, lbg, ubg,
                      np.flatnonzero(is_eq), np.flatnonzero(~is_eq), path_idx, obs_idx,
                      edge_idx, rows, par_template,
                      g_in_full,
                      np.where(is_eq, np.nextafter(-tol, np.inf), lbg - tol),
                      np.where(is_eq, np.nextafter(tol, -np.inf), ubg + tol), is_eq,
                      self._steady(curved))

    def _make_solver(self, m: int, curved: bool = False
                     ) -> tuple[ca.Function | NativeFunction, str]:
        """The solver function for m obstacles and the backend actually in use."""
        p = self.params

        def interpreted(backend: str) -> ca.Function:
            return ca.nlpsol("nmpc", backend, self._nlp(m, curved),
                             self._solver_options(backend, m, curved))

        if p.backend != "fatrop_c":
            return interpreted(p.backend), p.backend
        # What defines the compiled problem: the parameters that enter it, the slot count,
        # the solver options, the frame and the source that turns them into the NLP (this
        # module, the dynamics).
        defining = (_defining(self.vehicle, _RUNTIME_VEHICLE), _defining(p, _RUNTIME_NMPC), m,
                    self._solver_options("fatrop", m, curved), *(("curved",) if curved else ()))
        key = (repr(defining).encode()
               + Path(__file__).read_bytes() + Path(dynamics.__file__).read_bytes())
        try:
            return load_or_compile(f"overtake_nmpc_fatrop_m{m}{'_curved' if curved else ''}",
                                   "nmpc", key,
                                   lambda: interpreted("fatrop"),
                                   ("fatrop", "blasfeo")), "fatrop_c"
        except (CompileError, OSError, RuntimeError) as exc:
            global _WARNED_COMPILE
            if not _WARNED_COMPILE:
                log.warning("compiled NMPC unavailable (%s); using interpreted FATROP", exc)
                _WARNED_COMPILE = True
            return interpreted("fatrop"), "fatrop"

    def _solver_options(self, solver: str, m: int, curved: bool = False) -> dict:
        p = self.params
        common = {"expand": True, "print_time": False, "record_time": True}
        if solver == "ipopt":
            return common | {
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": p.max_iter,
                "ipopt.tol": p.solver_tol,
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_strategy": "adaptive",
            }
        # fatrop
        return common | {
            "structure_detection": "auto",
            "equality": [bool(e) for e in constraint_layout(self.n, m, self._rows(curved))],
            "fatrop.print_level": 0,
            "fatrop.max_iter": p.max_iter,
            "fatrop.tol": p.solver_tol,
            "fatrop.mu_init": p.fatrop_mu_init,
            "fatrop.bound_push": p.fatrop_bound_push,
            "fatrop.bound_frac": p.fatrop_bound_push,
        }

    def _bounds(self, x0: np.ndarray, d_bounds: DBounds) -> tuple[np.ndarray, np.ndarray]:
        """The bounds of w (x_0 fixed, for the checks; the solver gets them from ``_W0`` on).
        x0: the augmented initial state (measured state, last applied input); d_bounds:
        y's (lower, upper), floats for every stage or arrays over stages 0..N."""
        lbx, ubx = self._lbx_template.copy(), self._ubx_template.copy()
        lbx[self._y_idx] = d_bounds[0]
        ubx[self._y_idx] = d_bounds[1]
        lbx[:N_AUG] = x0
        ubx[:N_AUG] = x0
        return lbx, ubx

    def _params(self, slots: _Slots, x0: np.ndarray, x_ref: np.ndarray,
                obstacles: list[Obstacle], curvature: np.ndarray | None = None,
                out: np.ndarray | None = None) -> np.ndarray:
        """The solver's parameters: the augmented x0, x_ref, the obstacles (the slots beyond
        them parked), on a curved road the footprint's half sides (``footprint_rows``), the
        steady-cornering weight (0 here; ``solve`` sets it) and the curvature."""
        if out is None:
            par = slots.par_template.copy()
        else:
            par = out
            par[:] = slots.par_template
        par[:N_AUG] = x0
        par[N_AUG:N_AUG + N_STATES] = x_ref
        if curvature is not None:
            par[-self.n:] = curvature
        for j, o in enumerate(obstacles[: slots.m]):
            start = N_AUG + N_STATES + j * _OBSTACLE_FIELDS
            par[start:start + _OBSTACLE_FIELDS] = (o.s_m, o.d_m, o.psi_rad, o.v_mps, o.a_m, o.b_m,
                                                   o.a_turn_m, o.b_turn_m)
        return par

    def _initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """Coasting straight from the augmented x0 (zero inputs)."""
        w = []
        x, prev = x0[:N_STATES].copy(), x0[N_STATES:]
        for _ in range(self.n):
            w += [x, prev, np.zeros(N_INPUTS)]
            x = dynamics.step_floats(x, (0.0, 0.0), self.vehicle, self.params.step_s, 1)
            prev = np.zeros(N_INPUTS)
        w += [x, prev]
        return np.concatenate(w)

    def _jumped(self, x_ref: np.ndarray, limits: MotionLimits, n_obstacles: int) -> bool:
        """Whether the problem changed since the last solve by more than the shifted plan
        can follow in a few iterations: the reference moved across or in speed
        (``NmpcParams.guess_jump_d_m``, ``guess_jump_v_mps``), the limits changed (A from
        L/F/O or back) or an obstacle appeared or went."""
        last, p = self._last_posed, self.params
        if last is None:
            return False
        return bool(abs(x_ref[StateIndex.Y] - last.x_ref[StateIndex.Y]) > p.guess_jump_d_m
                    or abs(x_ref[StateIndex.V] - last.x_ref[StateIndex.V]) > p.guess_jump_v_mps
                    or limits != last.limits or n_obstacles != last.n_obstacles)

    def _better_guess(self, guess: np.ndarray, x0_aug: np.ndarray, x_ref: np.ndarray,
                      obstacles: list[Obstacle], lo: np.ndarray, hi: np.ndarray,
                      lbx: np.ndarray, ubx: np.ndarray, lb_obs: np.ndarray | None
                      ) -> np.ndarray:
        """``guess`` or a feedback towards the reference (``_towards``) rolled out from x0
        through the model within this solve's limits (``_rollout``), whichever has the lower
        ``_guess_merit`` (a tie keeps ``guess``). Asked after a jump (``_jumped``, with the
        shifted plan's inputs rolled out from x0 as ``guess``) and at a cold start (with the
        coasting ``_initial_guess``).

        FATROP takes no multipliers (docs/performance.md), so its start is the primal guess
        alone, and after the pull-out, the abort or the return the shifted plan is far from
        the new optimum: 35-40 iterations instead of 3-5. The feedback rollout cut those to
        6-16; where the reference moves smoothly the shifted plan is the better start, hence
        the choice. (Asked on every solve instead of after a jump, it chose the rollout 93
        times in 400 for the same tail, at two rollouts and two merits per loop step.)"""
        rollout = self._rollout(x0_aug, lambda k, x: self._towards(x, x_ref), lo, hi)
        keep = self._guess_merit(guess, x_ref, obstacles, lo, hi, lbx, ubx, lb_obs)
        other = self._guess_merit(rollout, x_ref, obstacles, lo, hi, lbx, ubx, lb_obs)
        return rollout if other < keep else guess

    def _towards(self, x: list[float], x_ref: np.ndarray) -> tuple[float, float]:
        """The guess's feedback (``NmpcParams.guess_gain_*``) at the bicycle state ``x``:
        accelerate towards v_ref and steer for a heading towards d_ref (the steering that
        turns the heading error out at ``guess_gain_psi_per_s`` per second); the limits are
        applied by ``_rollout``."""
        p, veh = self.params, self.vehicle
        _, y, psi, v = x
        y_ref, psi_ref, v_ref = (float(x_ref[i]) for i in (StateIndex.Y, StateIndex.PSI,
                                                            StateIndex.V))
        a = p.guess_gain_v_per_s * (v_ref - v)
        psi_des = psi_ref + math.atan(-p.guess_gain_d_per_m * (y - y_ref))
        # (the steering for 0.5 m/s at a standstill)
        return a, p.guess_gain_psi_per_s * (psi_des - psi) * veh.wheelbase_m / max(v, 0.5)

    def _rollout(self, x0_aug: np.ndarray, policy: Any, lo: np.ndarray, hi: np.ndarray
                 ) -> np.ndarray:
        """Decision variables x_0 u_0 ... x_N from the augmented x0 driven through the NMPC's
        (straight-road) model by ``policy(k, x_k) -> (a, delta)`` (x_k a list of the
        bicycle's state), each input clipped to stage k's path bounds ``lo``, ``hi``
        (``path_bounds``: jerk, steering rate, lateral acceleration at both ends), to the
        input bounds and to the speed bounds at k + 1."""
        veh, dt = self.vehicle, self.params.step_s
        wheelbase, delta_max = veh.wheelbase_m, veh.delta_max_rad
        jerk_row, rate_row = int(PathRow.JERK), int(PathRow.STEER_RATE)
        lat0_row, lat1_row = int(PathRow.LAT_START), int(PathRow.LAT_END)
        lo_rows, hi_rows = lo.tolist(), hi.tolist()
        x = x0_aug[:N_STATES].tolist()
        a_prev, d_prev = x0_aug[N_STATES:].tolist()
        w: list[float] = []
        for k in range(self.n):
            a, delta = policy(k, x)
            lo_k, hi_k = lo_rows[k], hi_rows[k]
            v = x[StateIndex.V]
            a = min(max(a, a_prev + lo_k[jerk_row] * dt), a_prev + hi_k[jerk_row] * dt)
            # the speed bounds last: they are the state's (path_bounds relaxes the jerk rows
            # to allow them)
            a = min(max(a, veh.a_min_mps2, (veh.v_min_mps - v) / dt), veh.a_max_mps2,
                    (veh.v_max_mps - v) / dt)
            rate = hi_k[rate_row] * dt  # [rad] per step
            delta = min(max(delta, d_prev - rate), d_prev + rate)
            v_end = v + a * dt
            tan_cap = min(hi_k[lat0_row] * wheelbase / max(v * v, 1e-9),
                          hi_k[lat1_row] * wheelbase / max(v_end * v_end, 1e-9))
            cap = min(math.atan(tan_cap), delta_max)
            delta = min(max(delta, -cap), cap)
            w += [*x, a_prev, d_prev, a, delta]
            x = dynamics.step_floats(x, (a, delta), veh, dt, 1).tolist()
            a_prev, d_prev = a, delta
        w += [*x, a_prev, d_prev]
        return np.array(w)

    def _guess_merit(self, w: np.ndarray, x_ref: np.ndarray, obstacles: list[Obstacle],
                     lo: np.ndarray, hi: np.ndarray, lbx: np.ndarray, ubx: np.ndarray,
                     lb_obs: np.ndarray | None) -> float:
        """The NLP's cost at ``w`` (``_guess_cost``) plus 1e4 per unit of violated bound
        (road edges, speed, inputs), path constraint (``lo``, ``hi``: ``path_bounds``) and
        obstacle constraint: a guess through a car is not a better start however well it
        tracks."""
        p = self.params
        violation = float(np.maximum(lbx - w, 0.0).sum() + np.maximum(w - ubx, 0.0).sum())
        body = w[: self.n * self._stride].reshape(self.n, self._stride).T
        rows = self._path(body, body[N_AUG:], NUMPY).T  # (n, N_PATH)
        violation += float(np.maximum(lo - rows, 0.0).sum() + np.maximum(rows - hi, 0.0).sum())
        if obstacles:
            # x_1 .. x_N's s, d and heading, as floats
            xs, ys, psis = (w[self._stride + i::self._stride].tolist()
                            for i in (StateIndex.X, StateIndex.Y, StateIndex.PSI))
            bounds = np.zeros((len(obstacles), self.n)) if lb_obs is None else lb_obs
            for o, lb_o in zip(obstacles, bounds.tolist()):
                for k in range(self.n):
                    g = ellipse_value(o, k + 1, p.step_s, xs[k], ys[k], p.ellipse_order,
                                      psis[k])
                    violation += max(lb_o[k] - g, 0.0)
        return self._guess_cost(w, x_ref) + 1e4 * violation

    def _guess_cost(self, w: np.ndarray, x_ref: np.ndarray) -> float:
        """The NLP's cost (``_nlp``) at the decision variables ``w``, in numpy: the plain
        NLP's (a curved road keeps the shifted plan, so its steady-cornering cost is not here)."""
        p = self.params
        states, inputs = self._unpack(w)
        q = np.array([p.q_diag[min(k, len(p.q_diag) - 1)] for k in range(self.n + 1)])
        e = x_ref - states[: self.n]
        cost = float((q[: self.n] * e * e).sum() + (np.asarray(p.r_diag) * inputs * inputs).sum())
        if p.settled_terminal_cost:
            terminal = self._settled(w[-N_AUG:].tolist(), math.sqrt, math.sin, np.array)
        else:
            terminal = states[self.n]
        e_n = x_ref - terminal
        return cost + float((q[self.n] * e_n * e_n).sum())

    def reset(self) -> None:
        self._warm = None
        self._last_posed = None
        self._u_last = np.zeros(N_INPUTS)

    # -- solve -------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, x_ref: np.ndarray, obstacles: list[Obstacle],
              d_bounds: DBounds, u_prev: np.ndarray | None = None,
              limits: MotionLimits | None = None,
              curvature: np.ndarray | None = None) -> NmpcResult:
        """Plan from the measured state x0 (road frame) towards x_ref, y within ``d_bounds``
        (one pair, or a value per stage 0..N: the road edges where each stage is, less half
        the width; stage 0 is x0 itself; with ``curvature``, the footprint's corners too,
        ``EdgeRow``). ``curvature`` [1/m]:
        the reference path's at stages 0..N-1 (default 0: a straight road). ``u_prev``: the input
        applied over the last step (default: u_0 of the last successful solve, zero after a
        reset); ``limits`` the manoeuvre's (default: ``motion_limits(vehicle)``, L/F/O). An
        obstacle the ego is already inside is bounded by ``obstacle_bounds`` instead of 0."""
        x0 = np.asarray(x0, dtype=float)
        u_prev = self._u_last if u_prev is None else np.asarray(u_prev, dtype=float)
        limits = limits or self._default_limits
        count = min(len(obstacles), self.m)
        if curvature is None:
            slots = self._slot_for[count]
        else:
            if self._curved_slots is None:
                self._curved_slots = [self._make_slots(t, curved=True) for t in self._tiers]
            slots = next(sl for sl in self._curved_slots if sl.m >= count)
        x0_aug = np.concatenate([x0, u_prev])
        solver = slots.solver
        native = solver if isinstance(solver, NativeFunction) else None
        # A compiled solver's inputs are written straight into the buffers it reads where
        # they can be (the same values as the arrays built for an interpreted one; copying
        # those in and the outputs out cost a tenth of a small solve).
        lbx, ubx = self._bounds(x0_aug, d_bounds)
        if native is not None:
            native.input("lbx")[:] = lbx[_W0:]
            native.input("ubx")[:] = ubx[_W0:]
            lbg, ubg = native.input("lbg"), native.input("ubg")
            lbg[:] = slots.lbg
            ubg[:] = slots.ubg
        else:
            lbg, ubg = slots.lbg.copy(), slots.ubg.copy()
        lo, hi = path_bounds(x0, u_prev, limits, self.vehicle, self.n, self.params.step_s)
        lbg[slots.path_idx], ubg[slots.path_idx] = lo, hi
        if slots.curved:  # the footprint rows of stages 1..N against the centre's bounds
            d_lo, d_hi = (np.broadcast_to(np.asarray(b, dtype=float), (self.n + 1,))[1:]
                          for b in d_bounds)
            ubg[slots.edge_idx[:, EdgeRow.LEFT]] = d_hi
            lbg[slots.edge_idx[:, EdgeRow.RIGHT]] = d_lo
        used = obstacles[: slots.m]
        lb_obs = obstacle_bounds(x0, u_prev, used, self.vehicle, self.params, limits) \
            if used else None
        if lb_obs is not None:
            lbg[slots.obs_idx[: len(used)]] = lb_obs
        x_ref = np.asarray(x_ref, dtype=float)
        par = self._params(slots, x0_aug, x_ref, obstacles, curvature,
                           native.input("p") if native is not None else None)
        if (slots.steady and not used and curvature is not None
                and float(np.abs(curvature).max())
                <= self.params.steady_cornering_max_curvature_1pm):
            # free driving: steady cornering costs nothing. Not with an obstacle in range:
            # applied to every solve, the closed loop reached a state alongside the lead in
            # a pass from which no plan within the comfort limits existed; nor in a hairpin,
            # where the body turned by the slip angle put a corner past the edge
            # (docs/design.md, "The steady-cornering cost")
            par[-self.n - 1] = 1.0
        warm = self._warm
        duals = slots.backend in self._dual_backends
        if warm is not None:
            w0 = warm["x0"]
            w0[:N_AUG] = x0_aug
            # (a curved road's rollout would need its model: it keeps the shifted plan)
            if curvature is None and self._jumped(x_ref, limits, len(used)):
                # the shifted plan's inputs, rolled out from x0 within this solve's limits
                planned = w0[: self.n * self._stride].reshape(
                    self.n, self._stride)[:, N_AUG:].tolist()
                w0 = self._better_guess(self._rollout(x0_aug, lambda k, x: planned[k], lo, hi),
                                        x0_aug, x_ref, used, lo, hi, lbx, ubx, lb_obs)
            lam_x0 = lam_g0 = None
            if duals and "lam_x0" in warm:
                lam_g_full = warm["lam_g_full"]
                # (from the other frame's layout, as when one Nmpc plans on both: none)
                lam_x0, lam_g0 = warm["lam_x0"], (
                    lam_g_full[slots.g_in_full]
                    if lam_g_full.size == self._g_full_size[slots.curved]
                    else np.zeros(slots.g_in_full.size))
        else:
            w0, lam_x0, lam_g0 = self._initial_guess(x0_aug), None, None
            if curvature is None:
                w0 = self._better_guess(w0, x0_aug, x_ref, used, lo, hi, lbx, ubx, lb_obs)
        t0 = time.perf_counter()
        failure = None
        sol: dict[str, Any] | None
        if native is not None:
            native.input("x0")[:] = w0[_W0:]
            if lam_x0 is not None:
                native.input("lam_x0")[:] = lam_x0
                native.input("lam_g0")[:] = lam_g0
            flag = native.run()
            sol = {n: native.output(n) for n in (("x", "g", "f", "lam_x", "lam_g") if duals
                                                 else ("x", "g", "f"))}
            elapsed_ms = (time.perf_counter() - t0) * 1e3
            # A compiled solver reports no statistics beyond its flag: success is judged by
            # the flag and our own feasibility check below (dynamics, obstacles, bounds).
            stats: dict[str, Any] = {"success": flag == 0, "iter_count": -1,
                                     "return_status": f"compiled, flag {flag}"}
        else:
            assert not isinstance(solver, NativeFunction)
            args: dict = {"p": par, "lbx": lbx[_W0:], "ubx": ubx[_W0:], "lbg": lbg,
                          "ubg": ubg, "x0": w0[_W0:]}
            if lam_x0 is not None:
                args["lam_x0"], args["lam_g0"] = lam_x0, lam_g0
            try:
                sol = solver(**args)
            except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN etc.)
                sol, failure = None, str(exc).splitlines()[0]
            elapsed_ms = (time.perf_counter() - t0) * 1e3
            stats = solver.stats()
        message = failure or str(stats.get("return_status", "unknown"))
        iters = int(stats.get("iter_count", -1))
        if sol is None:
            self._warm = self._last_posed = None
            return self._failed(message, elapsed_ms, iters)
        w = np.concatenate([x0_aug, np.asarray(sol["x"]).ravel()])
        g = np.asarray(sol["g"]).ravel()
        feasible = self._feasible(slots, w, g, lbx, ubx, lbg, ubg)
        if not stats.get("success", False) or not feasible:
            log.debug("NMPC solve rejected: %s (feasible=%s)", message, feasible)
            self._warm = self._last_posed = None
            return self._failed(message, elapsed_ms, iters)
        states, inputs = self._unpack(w)
        self._u_last = inputs[0].copy()
        self._warm = {"x0": self._shift(w, curvature)}
        if duals:
            # multipliers kept in the max_obstacles layout; slots a smaller solver lacks stay 0
            lam_g_full = np.zeros(self._g_full_size[slots.curved])
            lam_g_full[slots.g_in_full] = np.asarray(sol["lam_g"]).ravel()
            # (a copy: a compiled solver's outputs are its buffers, overwritten by the next call)
            self._warm["lam_x0"] = np.array(sol["lam_x"]).ravel()
            self._warm["lam_g_full"] = lam_g_full
        self._last_posed = _Posed(x_ref.copy(), limits, len(used))
        cost = float(np.asarray(sol["f"]).ravel()[0])
        return NmpcResult(SolveStatus.OK, message, states, inputs, cost, elapsed_ms, iters)

    def _feasible(self, slots: _Slots, w: np.ndarray, g: np.ndarray, lbx: np.ndarray,
                  ubx: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> bool:
        """Our own check of a returned solution, within ``feasibility_tol``: every entry of
        w finite and within its bounds, |g| < tol on the equalities (dynamics), g within
        its bounds on the inequalities (path, obstacles)."""
        tol = self.params.feasibility_tol
        # w is finite before the bound tests, so "not any(w < lb)" equals "all(w >= lb)"
        # (count_nonzero: a third of the cost of all() / any() on these short arrays)
        if (np.count_nonzero(np.isfinite(w)) != w.size
                or np.count_nonzero((w < lbx - tol) | (w > ubx + tol))):
            return False
        # the rare case, in the long form (NaN compares false)
        if np.count_nonzero(np.isfinite(g)) != g.size:
            ineq = slots.ineq_idx
            return bool(np.abs(g[slots.eq_idx]).max() < tol
                        and not (g[ineq] < lbg[ineq] - tol).any()
                        and not (g[ineq] > ubg[ineq] + tol).any())
        # One pass over g against bounds with the tolerance folded in: on the equalities
        # |g| < tol, i.e. violated at g <= -tol or g >= tol, is a strict comparison with the
        # next float beyond -tol and tol (the templates' entries there); the path and
        # obstacle rows are this solve's bounds (lbg and ubg hold lo, hi and lb_obs there)
        # minus (plus) tol, exactly as the long form computes them.
        eq = slots.is_eq
        low = np.where(eq, slots.g_low_tol, lbg - tol)
        high = np.where(eq, slots.g_high_tol, ubg + tol)
        return not np.count_nonzero((g < low) | (g > high))

    def _failed(self, message: str, elapsed_ms: float, iters: int) -> NmpcResult:
        return NmpcResult(SolveStatus.FAILED, message, np.empty((0, N_STATES)),
                          np.empty((0, N_INPUTS)), math.nan, elapsed_ms, iters)

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N+1, 4) bicycle states (the previous-input entries dropped), (N, 2) inputs."""
        body = w[: self.n * self._stride].reshape(self.n, self._stride)
        states = np.empty((self.n + 1, N_STATES))
        states[: self.n] = body[:, :N_STATES]
        states[self.n] = w[-N_AUG:][:N_STATES]
        inputs = body[:, N_AUG:].copy()
        return states, inputs

    def _shift(self, w: np.ndarray, curvature: np.ndarray | None = None) -> np.ndarray:
        """Previous solution moved one stage earlier, last input repeated."""
        shifted = np.concatenate([w[self._stride:], w[-self._stride:]])[: w.size]
        # the new last state: the old one driven one more step with the last input, so the
        # guess closes every dynamics gap (repeating it cut FATROP's mean iterations on the
        # paper scenario's problems only to 5.6, this to 5.4)
        # (step_floats: dynamics.step's arithmetic on floats, bit-identical, a tenth the cost)
        u_last = w[-self._stride:-N_AUG]
        if curvature is not None:
            # a curved road's frame: its model, at the last stage's curvature (the plain one
            # left the guess's last heading off by kappa v dt; curvy_overtake's free solves
            # 4.65 -> 4.38 iterations, docs/performance.md, "Round three")
            shifted[-N_AUG:-N_INPUTS] = dynamics.curvilinear_step_floats(
                w[-N_AUG:][:N_STATES], (u_last[0], u_last[1]), float(curvature[-1]),
                self.vehicle, self.params.step_s)
            return shifted
        shifted[-N_AUG:-N_INPUTS] = dynamics.step_floats(
            w[-N_AUG:][:N_STATES], (u_last[0], u_last[1]), self.vehicle, self.params.step_s, 1)
        return shifted


def brake_in_lane(state: np.ndarray, lane_d_m: float, vehicle: VehicleParams,
                  params: NmpcParams) -> tuple[float, float]:
    """Last-resort control: full braking, steering back to the lane centre."""
    err_d = state[StateIndex.Y] - lane_d_m
    err_psi = state[StateIndex.PSI]
    steer = float(np.clip(
        -params.brake_steer_gain_per_m * err_d - params.brake_steer_gain * err_psi,
        -vehicle.delta_max_rad, vehicle.delta_max_rad))
    return vehicle.a_min_mps2, steer


__all__ = ["Nmpc", "Obstacle", "ellipse_for", "ellipse_value", "brake_in_lane", "InputIndex",
           "AugIndex", "PathRow", "EdgeRow", "MotionLimits", "motion_limits", "path_bounds",
           "obstacle_bounds", "lat_accel_mps2"]
