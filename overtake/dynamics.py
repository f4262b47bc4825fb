"""Kinematic bicycle model, eqs. (7)-(11), written once for CasADi and numpy.

``continuous`` takes a math backend (``NUMPY`` or ``CASADI``) so that the NMPC and the
plant / reachable set integrate exactly the same equations. The numpy form is
vectorised: state arrays may carry extra trailing dimensions (many trajectories at once).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import casadi as ca
import numpy as np

from overtake.config import VehicleParams
from overtake.floats import same_float


class StateIndex(IntEnum):
    X = 0  # [m]
    Y = 1  # [m]
    PSI = 2  # [rad]
    V = 3  # [m/s]


class InputIndex(IntEnum):
    A = 0  # [m/s^2]
    DELTA = 1  # [rad]


N_STATES = len(StateIndex)
N_INPUTS = len(InputIndex)


@dataclass(frozen=True)
class MathBackend:
    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    tan: Callable[[Any], Any]
    atan: Callable[[Any], Any]
    stack: Callable[[list[Any]], Any]


NUMPY = MathBackend(np.sin, np.cos, np.tan, np.arctan, lambda rows: np.stack(rows))
CASADI = MathBackend(ca.sin, ca.cos, ca.tan, ca.atan, lambda rows: ca.vertcat(*rows))


def continuous(state: Any, control: Any, p: VehicleParams, m: MathBackend = NUMPY,
               curvature: Any = None) -> Any:
    """dx/dt of the kinematic bicycle (Kong et al. 2015), state (x, y, psi, v), input (a, delta).

    With ``curvature`` [1/m] (of a reference path) the state is curvilinear instead: station
    s, offset d to the left, heading relative to the path, v; then
    s_dot = v cos(psi + beta) / (1 - kappa d), d_dot = v sin(psi + beta) and the relative
    heading turns by kappa s_dot less. kappa = 0 gives the same values as the plain model."""
    psi, v = state[StateIndex.PSI], state[StateIndex.V]
    a, delta = control[InputIndex.A], control[InputIndex.DELTA]
    beta = m.atan(p.l_r_m / p.wheelbase_m * m.tan(delta))  # eq. (11)
    if curvature is not None:
        s_dot = v * m.cos(psi + beta) / (1.0 - curvature * state[StateIndex.Y])
        return m.stack([
            s_dot,
            v * m.sin(psi + beta),
            v / p.wheelbase_m * m.cos(beta) * m.tan(delta) - curvature * s_dot,
            a + 0.0 * v,
        ])
    return m.stack(
        [
            v * m.cos(psi + beta),  # eq. (7)
            v * m.sin(psi + beta),  # eq. (8)
            v / p.wheelbase_m * m.cos(beta) * m.tan(delta),  # eq. (9)
            a + 0.0 * v,  # eq. (10); "+ 0*v" broadcasts a scalar a over many trajectories
        ]
    )


def rk4(state: Any, control: Any, p: VehicleParams, dt_s: float, m: MathBackend = NUMPY,
        curvature: Any = None) -> Any:
    """One explicit RK4 step of length dt_s with the input (and the curvature) held."""
    k1 = continuous(state, control, p, m, curvature)
    k2 = continuous(state + 0.5 * dt_s * k1, control, p, m, curvature)
    k3 = continuous(state + 0.5 * dt_s * k2, control, p, m, curvature)
    k4 = continuous(state + dt_s * k3, control, p, m, curvature)
    return state + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def step(
    state: np.ndarray, control: np.ndarray, p: VehicleParams, dt_s: float, substeps: int = 1
) -> np.ndarray:
    """Plant step (numpy): RK4 over dt_s, speed kept inside [v_min, v_max].

    The acceleration of each substep is limited so that v stays in bounds over the whole
    substep (v is linear in time under a constant a): a braking car stops, it never creeps
    backwards inside an RK4 stage.
    """
    x = np.array(state, dtype=float)
    u = np.array(control, dtype=float)
    h = dt_s / substeps
    for _ in range(substeps):
        v = x[StateIndex.V]
        a = np.clip(u[InputIndex.A], (p.v_min_mps - v) / h, (p.v_max_mps - v) / h)
        x = rk4(x, np.stack([a + 0.0 * v, u[InputIndex.DELTA] + 0.0 * v]), p, h)
        x[StateIndex.V] = np.clip(x[StateIndex.V], p.v_min_mps, p.v_max_mps)
    return x


def step_floats(state: np.ndarray, control: tuple[float, float], p: VehicleParams, dt_s: float,
               substeps: int) -> np.ndarray:
    """``step`` for one vehicle on Python floats, for the co-simulation's plant: the same
    operations in the same order (numpy ufuncs for the transcendental functions), so the
    result is bit-identical (tests/overtake/test_speed_plant.py), at a tenth of the cost of numpy's
    4-element arrays. It repeats ``continuous``'s equations in scalar form; the test pins the
    two together, so a change to the model that misses this copy fails."""
    # tolist: the same Python floats as float() of each element, in one call
    x, y, psi, v = map(float, state.tolist() if isinstance(state, np.ndarray) else state)
    a_in, delta_in = float(control[0]), float(control[1])
    # numpy's float64 cos and sin are libm's (pinned against ``step`` by the test); math's
    # take ~22 ns a call against ~80 ns for numpy's on a Python float. tan and arctan differ
    # from libm's, so they stay numpy's
    cos, sin = math.cos, math.sin
    wheelbase, lr_wb = p.wheelbase_m, p.l_r_m / p.wheelbase_m
    v_min, v_max = p.v_min_mps, p.v_max_mps
    h = dt_s / substeps
    half, sixth = 0.5 * h, h / 6.0
    tan_d = beta = cos_b = math.nan
    last_delta = None
    for _ in range(substeps):
        a = min(max(a_in, (v_min - v) / h), (v_max - v) / h)  # np.clip
        a = a + 0.0 * v
        delta = delta_in + 0.0 * v
        if last_delta is None or not same_float(delta, last_delta):
            tan_d = float(np.tan(delta))
            beta = float(np.arctan(lr_wb * tan_d))
            cos_b = float(np.cos(beta))
            last_delta = delta

        # continuous's four rates at each RK4 stage, written out (the steering terms made
        # above): x' = v cos(psi + beta), y' = v sin(psi + beta), psi' = v / L cos(beta)
        # tan(delta), v' = a + 0 v
        x1, y1 = v * cos(psi + beta), v * sin(psi + beta)
        p1, q1 = v / wheelbase * cos_b * tan_d, a + 0.0 * v
        psi2, v2 = psi + half * p1, v + half * q1
        x2, y2 = v2 * cos(psi2 + beta), v2 * sin(psi2 + beta)
        p2, q2 = v2 / wheelbase * cos_b * tan_d, a + 0.0 * v2
        psi3, v3 = psi + half * p2, v + half * q2
        x3, y3 = v3 * cos(psi3 + beta), v3 * sin(psi3 + beta)
        p3, q3 = v3 / wheelbase * cos_b * tan_d, a + 0.0 * v3
        psi4, v4 = psi + h * p3, v + h * q3
        x4, y4 = v4 * cos(psi4 + beta), v4 * sin(psi4 + beta)
        p4, q4 = v4 / wheelbase * cos_b * tan_d, a + 0.0 * v4
        x = x + sixth * (((x1 + 2.0 * x2) + 2.0 * x3) + x4)
        y = y + sixth * (((y1 + 2.0 * y2) + 2.0 * y3) + y4)
        psi = psi + sixth * (((p1 + 2.0 * p2) + 2.0 * p3) + p4)
        v = v + sixth * (((q1 + 2.0 * q2) + 2.0 * q3) + q4)
        v = min(max(v, v_min), v_max)
    return np.array([x, y, psi, v])


def curvilinear_step_floats(state: np.ndarray, control: tuple[float, float], kappa_1pm: float,
                            p: VehicleParams, dt_s: float) -> list[float]:
    """One RK4 step of ``dynamics.continuous`` in a curved road's frame (curvature
    ``kappa_1pm`` held) on Python floats: ``dynamics.rk4(..., curvature=kappa_1pm)`` at a
    tenth of numpy's cost on 4-element arrays (tests/overtake/test_nmpc_curved_shift.py pins
    the two together; the NMPC's warm start in a curved frame uses it)."""
    s, d, psi, v = map(float, state)
    a, delta = float(control[0]), float(control[1])
    beta = math.atan(p.l_r_m / p.wheelbase_m * math.tan(delta))
    yaw = math.cos(beta) * math.tan(delta) / p.wheelbase_m  # [1/m] yaw rate per speed

    def f(d: float, psi: float, v: float) -> tuple[float, float, float, float]:
        s_dot = v * math.cos(psi + beta) / (1.0 - kappa_1pm * d)
        return s_dot, v * math.sin(psi + beta), v * yaw - kappa_1pm * s_dot, a

    k1 = f(d, psi, v)
    h = 0.5 * dt_s
    k2 = f(d + h * k1[1], psi + h * k1[2], v + h * k1[3])
    k3 = f(d + h * k2[1], psi + h * k2[2], v + h * k2[3])
    k4 = f(d + dt_s * k3[1], psi + dt_s * k3[2], v + dt_s * k3[3])
    w = dt_s / 6.0
    return [x + w * (q1 + 2.0 * q2 + 2.0 * q3 + q4)
            for x, q1, q2, q3, q4 in zip((s, d, psi, v), k1, k2, k3, k4)]


def casadi_discrete(p: VehicleParams, dt_s: float) -> ca.Function:
    """F(x, u) -> x_next as a CasADi function (RK4, same equations as the plant)."""
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    return ca.Function("F", [x, u], [rk4(x, u, p, dt_s, CASADI)], ["x", "u"], ["x_next"])


def casadi_discrete_curvilinear(p: VehicleParams, dt_s: float) -> ca.Function:
    """F(x, u, kappa) -> x_next in a path's curvilinear frame (``continuous``), kappa [1/m]
    held over the step."""
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    kappa = ca.SX.sym("kappa")
    return ca.Function("F", [x, u, kappa], [rk4(x, u, p, dt_s, CASADI, kappa)],
                       ["x", "u", "kappa"], ["x_next"])
