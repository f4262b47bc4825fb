"""Trajectory planner: the NMPC of eqs. (6)-(15) with CasADi.

min  sum_k (x_ref - x_k)' Q_k (x_ref - x_k) + u_k' R_k u_k  +  terminal term with Q_N
s.t. x_{k+1} = F(x_k, u_k)          (RK4 of the shared bicycle model)
     g_i(x_k) >= 0                   (super-ellipse around each obstacle, k = 1..N)
     state and input bounds, x_0 = measured state

Obstacles move at constant velocity over the horizon. The super-ellipse is used in its
root form ((dx/a)^n + (dy/b)^n)^(1/n) - 1 >= 0: the same boundary as the paper's
polynomial, but it grows linearly with distance instead of like distance^n, which keeps
the solver's steps well scaled far from an obstacle.
Decision variables are ordered stage by stage, x_0 u_0 x_1 u_1 ... x_N.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from overtake import dynamics
from overtake.codegen import CompileError, NativeFunction, load_or_compile
from overtake.config import NmpcParams, VehicleParams
from overtake.dynamics import N_INPUTS, N_STATES, InputIndex, StateIndex, casadi_discrete
from overtake.geometry import RoadVehicle
from overtake.plan import NmpcResult, SolveStatus

log = logging.getLogger(__name__)

_OBSTACLE_FIELDS = 6  # s, d, psi, v, a, b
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
# per sample; keying on it compiled four solvers for every run. Everything else is in the key.
_RUNTIME_VEHICLE = frozenset({"length_m", "width_m", "a_min_mps2", "a_max_mps2",
                              "delta_max_rad", "v_min_mps", "v_max_mps"})
_RUNTIME_NMPC = frozenset({"ellipse_inflation", "max_obstacles", "obstacle_range_m", "backend",
                           "feasibility_tol", "parked_obstacle_m", "brake_steer_gain_per_m",
                           "brake_steer_gain"})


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


def ellipse_for(veh: RoadVehicle, ego: VehicleParams, p: NmpcParams) -> Obstacle:
    """Authors: a = (2^(1/n) L_obs/2 + L_ego/2) * alpha, b likewise with the widths.

    2^(1/n) scales the rectangle's half sides so its corners lie on the super-ellipse.
    """
    k = 2.0 ** (1.0 / p.ellipse_order)
    a = (k * 0.5 * veh.length_m + 0.5 * ego.length_m) * p.ellipse_inflation
    b = (k * 0.5 * veh.width_m + 0.5 * ego.width_m) * p.ellipse_inflation
    return Obstacle(veh.s_m, veh.d_m, veh.psi_rad, veh.v_mps, a, b)


def ellipse_value(obs: Obstacle, k: int, dt_s: float, s_m: float, d_m: float, n: int) -> float:
    """Root-form constraint value at stage k (>= 0 is outside), numpy, for checks."""
    cs, sn = math.cos(obs.psi_rad), math.sin(obs.psi_rad)
    es = obs.s_m + obs.v_mps * cs * k * dt_s
    ed = obs.d_m + obs.v_mps * sn * k * dt_s
    dx = (s_m - es) * cs + (d_m - ed) * sn
    dy = -(s_m - es) * sn + (d_m - ed) * cs
    return float(((dx / obs.a_m) ** n + (dy / obs.b_m) ** n) ** (1.0 / n) - 1.0)


@dataclass
class _Slots:
    """One solver, for up to ``m`` obstacles, and the constant parts of its calls."""

    m: int
    solver: ca.Function | NativeFunction
    backend: str
    lbg: np.ndarray
    ubg: np.ndarray
    eq_idx: np.ndarray
    ineq_idx: np.ndarray
    par_template: np.ndarray
    g_in_full: np.ndarray  # where its constraints sit in the max_obstacles layout


def constraint_slots(n: int, m: int) -> np.ndarray:
    """For each entry of g, its obstacle slot, -1 for the dynamics gaps; stage by stage: gap
    k, then stage k's m obstacles (x_0 is fixed, so stage 0 has none), the layout FATROP's
    structure detection needs; IPOPT does not mind."""
    stage = [-1] * N_STATES + list(range(m))
    return np.array([-1] * N_STATES + stage * (n - 1) + list(range(m)))


def constraint_layout(n: int, m: int) -> np.ndarray:
    """Equality flags of g."""
    return constraint_slots(n, m) < 0


class Nmpc:
    def __init__(self, vehicle: VehicleParams, params: NmpcParams) -> None:
        self.vehicle = vehicle
        self.params = params
        self.n = params.horizon_steps
        self.m = params.max_obstacles
        self._build()
        self._warm: dict[str, np.ndarray] | None = None

    # -- problem -------------------------------------------------------------------------
    def _build(self) -> None:
        veh, n, m = self.vehicle, self.n, self.m
        tiers = sorted({t for t in _SLOT_TIERS if t < m} | {m})
        self._slots = [self._make_slots(t) for t in tiers]
        backends = {sl.backend for sl in self._slots}
        # the backend in use; "fatrop" if any solver had to fall back to it
        self.backend = backends.pop() if len(backends) == 1 else "fatrop"
        self._stride = N_STATES + N_INPUTS
        self._g_full_size = constraint_layout(n, m).size
        # Per-call inputs are copies of these templates with a few slots overwritten: the
        # Python around a 0.4 ms solve was ~0.1 ms of array building.
        lo_x = np.array([-np.inf, -np.inf, -np.inf, veh.v_min_mps])
        hi_x = np.array([np.inf, np.inf, np.inf, veh.v_max_mps])
        lo_u = np.array([veh.a_min_mps2, -veh.delta_max_rad])
        hi_u = np.array([veh.a_max_mps2, veh.delta_max_rad])
        self._lbx_template = np.concatenate([np.concatenate([lo_x, lo_u])] * n + [lo_x])
        self._ubx_template = np.concatenate([np.concatenate([hi_x, hi_u])] * n + [hi_x])
        self._y_idx = np.arange(n + 1) * self._stride + StateIndex.Y

    def _nlp(self, m: int) -> dict:
        """The NLP for m obstacles in CasADi symbols; decision variables x_0 u_0 ... x_N."""
        p, veh, n = self.params, self.vehicle, self.n
        f = casadi_discrete(veh, p.step_s)
        xs = [ca.SX.sym(f"x{k}", N_STATES) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", N_INPUTS) for k in range(n)]
        x_ref = ca.SX.sym("x_ref", N_STATES)
        obs = ca.SX.sym("obs", _OBSTACLE_FIELDS, m)
        q = [np.diag(p.q_diag[min(k, len(p.q_diag) - 1)]) for k in range(n + 1)]
        r = np.diag(p.r_diag)

        cost: Any = 0  # a CasADi expression once the first term is added
        for k in range(n):
            e = x_ref - xs[k]
            cost += ca.mtimes([e.T, q[k], e]) + ca.mtimes([us[k].T, r, us[k]])
        e = x_ref - xs[n]
        cost += ca.mtimes([e.T, q[n], e])

        g: list[ca.SX] = []  # in the order of constraint_layout
        for k in range(n):
            g.append(xs[k + 1] - f(xs[k], us[k]))
            if k > 0:
                g += [self._ellipse(xs[k], obs[:, j], k * p.step_s) for j in range(m)]
        g += [self._ellipse(xs[n], obs[:, j], n * p.step_s) for j in range(m)]

        w = []
        for k in range(n):
            w += [xs[k], us[k]]
        w.append(xs[n])
        nlp: dict[str, Any] = {"x": ca.vertcat(*w), "p": ca.vertcat(x_ref, ca.vec(obs)),
               "f": cost, "g": ca.vertcat(*g)}
        if nlp["g"].numel() != constraint_layout(n, m).size:
            raise RuntimeError("NMPC constraint layout does not match its equality flags")
        return nlp

    def _ellipse(self, x: ca.SX, ob: ca.SX, t_s: float) -> ca.SX:
        """Root-form super-ellipse value of an obstacle moving at constant velocity."""
        s0, d0, psi, v, a, b = (ob[i] for i in range(_OBSTACLE_FIELDS))
        cs, sn = ca.cos(psi), ca.sin(psi)
        es, ed = s0 + v * cs * t_s, d0 + v * sn * t_s
        dx = (x[StateIndex.X] - es) * cs + (x[StateIndex.Y] - ed) * sn
        dy = -(x[StateIndex.X] - es) * sn + (x[StateIndex.Y] - ed) * cs
        n = self.params.ellipse_order
        # + eps keeps the root differentiable at the obstacle centre (a guess there would
        # otherwise give 0 * inf = NaN); it moves the boundary by ~1e-13
        return ((dx / a) ** n + (dy / b) ** n + self.params.ellipse_root_eps) ** (1.0 / n) - 1.0

    def _make_slots(self, m: int) -> _Slots:
        is_eq = constraint_layout(self.n, m)
        solver, backend = self._make_solver(m)
        # the full layout's entries that this solver has: the gaps and its first m slots
        g_in_full = np.flatnonzero(constraint_slots(self.n, self.m) < m)
        far = self.params.parked_obstacle_m
        par_template = np.concatenate(
            [np.zeros(N_STATES), np.tile([far, far, 0.0, 0.0, 1.0, 1.0], m)])
        return _Slots(m, solver, backend, np.zeros(is_eq.size), np.where(is_eq, 0.0, np.inf),
                      np.flatnonzero(is_eq), np.flatnonzero(~is_eq), par_template, g_in_full)

    def _make_solver(self, m: int) -> tuple[ca.Function | NativeFunction, str]:
        """The solver function for m obstacles and the backend actually in use."""
        p = self.params

        def interpreted(backend: str) -> ca.Function:
            return ca.nlpsol("nmpc", backend, self._nlp(m), self._solver_options(backend, m))

        if p.backend != "fatrop_c":
            return interpreted(p.backend), p.backend
        # What defines the compiled problem: the parameters that enter it, the slot count,
        # the solver options and the source that turns them into the NLP (this module, the
        # dynamics).
        defining = (_defining(self.vehicle, _RUNTIME_VEHICLE), _defining(p, _RUNTIME_NMPC), m,
                    self._solver_options("fatrop", m))
        key = (repr(defining).encode()
               + Path(__file__).read_bytes() + Path(dynamics.__file__).read_bytes())
        try:
            return load_or_compile(f"overtake_nmpc_fatrop_m{m}", "nmpc", key,
                                   lambda: interpreted("fatrop"),
                                   ("fatrop", "blasfeo")), "fatrop_c"
        except (CompileError, OSError, RuntimeError) as exc:
            global _WARNED_COMPILE
            if not _WARNED_COMPILE:
                log.warning("compiled NMPC unavailable (%s); using interpreted FATROP", exc)
                _WARNED_COMPILE = True
            return interpreted("fatrop"), "fatrop"

    def _solver_options(self, solver: str, m: int) -> dict:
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
            "equality": [bool(e) for e in constraint_layout(self.n, m)],
            "fatrop.print_level": 0,
            "fatrop.max_iter": p.max_iter,
            "fatrop.tol": p.solver_tol,
            "fatrop.mu_init": p.fatrop_mu_init,
        }

    def _bounds(self, x0: np.ndarray, d_bounds: tuple[float, float]) -> tuple:
        lbx = self._lbx_template.copy()
        ubx = self._ubx_template.copy()
        lbx[self._y_idx] = d_bounds[0]
        ubx[self._y_idx] = d_bounds[1]
        lbx[:N_STATES] = x0
        ubx[:N_STATES] = x0
        return lbx, ubx

    def _params(self, slots: _Slots, x_ref: np.ndarray, obstacles: list[Obstacle]
                ) -> np.ndarray:
        par = slots.par_template.copy()
        par[:N_STATES] = x_ref
        for j, o in enumerate(obstacles[: slots.m]):
            start = N_STATES + j * _OBSTACLE_FIELDS
            par[start:start + _OBSTACLE_FIELDS] = (o.s_m, o.d_m, o.psi_rad, o.v_mps, o.a_m, o.b_m)
        return par

    def _initial_guess(self, x0: np.ndarray) -> np.ndarray:
        w = []
        x = x0.copy()
        for _ in range(self.n):
            w += [x, np.zeros(N_INPUTS)]
            x = dynamics.step(x, np.zeros(N_INPUTS), self.vehicle, self.params.step_s)
        w.append(x)
        return np.concatenate(w)

    def reset(self) -> None:
        self._warm = None

    # -- solve -------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, x_ref: np.ndarray, obstacles: list[Obstacle],
              d_bounds: tuple[float, float]) -> NmpcResult:
        """Plan from the measured state x0 (road frame) towards x_ref."""
        x0 = np.asarray(x0, dtype=float)
        count = min(len(obstacles), self.m)
        slots = next(sl for sl in self._slots if sl.m >= count)
        lbx, ubx = self._bounds(x0, d_bounds)
        par = self._params(slots, np.asarray(x_ref, dtype=float), obstacles)
        args: dict = {"p": par, "lbx": lbx, "ubx": ubx, "lbg": slots.lbg, "ubg": slots.ubg}
        if self._warm is not None:
            args["x0"] = self._warm["x0"]
            args["x0"][:N_STATES] = x0
            args["lam_x0"] = self._warm["lam_x0"]
            args["lam_g0"] = self._warm["lam_g_full"][slots.g_in_full]
        else:
            args["x0"] = self._initial_guess(x0)
        solver = slots.solver
        t0 = time.perf_counter()
        failure = None
        if isinstance(solver, NativeFunction):
            flag, sol = solver(**args)
            elapsed_ms = (time.perf_counter() - t0) * 1e3
            # A compiled solver reports no statistics beyond its flag: success is judged by
            # the flag and our own feasibility check below (dynamics, obstacles, bounds).
            stats: dict[str, Any] = {"success": flag == 0, "iter_count": -1,
                                     "return_status": f"compiled, flag {flag}"}
        else:
            try:
                sol = solver(**args)
            except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN etc.)
                sol, failure = None, str(exc).splitlines()[0]
            elapsed_ms = (time.perf_counter() - t0) * 1e3
            stats = solver.stats()
        message = failure or str(stats.get("return_status", "unknown"))
        iters = int(stats.get("iter_count", -1))
        if sol is None:
            self._warm = None
            return self._failed(message, elapsed_ms, iters)
        w = np.asarray(sol["x"]).ravel()
        g = np.asarray(sol["g"]).ravel()
        # w is finite before the bound tests, so "not any(w < lb)" equals "all(w >= lb)"
        tol = self.params.feasibility_tol
        feasible = bool(
            np.isfinite(w).all()
            and np.abs(g[slots.eq_idx]).max() < tol
            and g[slots.ineq_idx].min() > -tol
            and not (w < lbx - tol).any()
            and not (w > ubx + tol).any())
        if not stats.get("success", False) or not feasible:
            log.debug("NMPC solve rejected: %s (feasible=%s)", message, feasible)
            self._warm = None
            return self._failed(message, elapsed_ms, iters)
        states, inputs = self._unpack(w)
        # multipliers kept in the max_obstacles layout; slots a smaller solver lacks stay 0
        lam_g_full = np.zeros(self._g_full_size)
        lam_g_full[slots.g_in_full] = np.asarray(sol["lam_g"]).ravel()
        self._warm = {"x0": self._shift(w), "lam_x0": np.asarray(sol["lam_x"]).ravel(),
                      "lam_g_full": lam_g_full}
        cost = float(np.asarray(sol["f"]).ravel()[0])
        return NmpcResult(SolveStatus.OK, message, states, inputs, cost, elapsed_ms, iters)

    def _failed(self, message: str, elapsed_ms: float, iters: int) -> NmpcResult:
        return NmpcResult(SolveStatus.FAILED, message, np.empty((0, N_STATES)),
                          np.empty((0, N_INPUTS)), math.nan, elapsed_ms, iters)

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        body = w[: self.n * self._stride].reshape(self.n, self._stride)
        states = np.empty((self.n + 1, N_STATES))
        states[: self.n] = body[:, :N_STATES]
        states[self.n] = w[-N_STATES:]
        inputs = body[:, N_STATES:].copy()
        return states, inputs

    def _shift(self, w: np.ndarray) -> np.ndarray:
        """Previous solution moved one stage earlier, last stage repeated."""
        shifted = np.concatenate([w[self._stride:], w[-self._stride:]])
        return shifted[: w.size]


def brake_in_lane(state: np.ndarray, lane_d_m: float, vehicle: VehicleParams,
                  params: NmpcParams) -> tuple[float, float]:
    """Last-resort control: full braking, steering back to the lane centre."""
    err_d = state[StateIndex.Y] - lane_d_m
    err_psi = state[StateIndex.PSI]
    steer = float(np.clip(
        -params.brake_steer_gain_per_m * err_d - params.brake_steer_gain * err_psi,
        -vehicle.delta_max_rad, vehicle.delta_max_rad))
    return vehicle.a_min_mps2, steer


__all__ = ["Nmpc", "Obstacle", "ellipse_for", "ellipse_value", "brake_in_lane", "InputIndex"]
