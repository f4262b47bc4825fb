"""Kinematic bicycle model, eqs. (7)-(11), written once for CasADi and numpy.

``continuous`` takes a math backend (``NUMPY`` or ``CASADI``) so that the NMPC and the
plant / reachable set integrate exactly the same equations. The numpy form is
vectorised: state arrays may carry extra trailing dimensions (many trajectories at once).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import casadi as ca
import numpy as np

from overtake.config import VehicleParams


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


def continuous(state: Any, control: Any, p: VehicleParams, m: MathBackend = NUMPY) -> Any:
    """dx/dt of the kinematic bicycle (Kong et al. 2015), state (x, y, psi, v), input (a, delta)."""
    psi, v = state[StateIndex.PSI], state[StateIndex.V]
    a, delta = control[InputIndex.A], control[InputIndex.DELTA]
    beta = m.atan(p.l_r_m / p.wheelbase_m * m.tan(delta))  # eq. (11)
    return m.stack(
        [
            v * m.cos(psi + beta),  # eq. (7)
            v * m.sin(psi + beta),  # eq. (8)
            v / p.wheelbase_m * m.cos(beta) * m.tan(delta),  # eq. (9)
            a + 0.0 * v,  # eq. (10); "+ 0*v" broadcasts a scalar a over many trajectories
        ]
    )


def rk4(state: Any, control: Any, p: VehicleParams, dt_s: float, m: MathBackend = NUMPY) -> Any:
    """One explicit RK4 step of length dt_s with the input held (zero-order hold)."""
    k1 = continuous(state, control, p, m)
    k2 = continuous(state + 0.5 * dt_s * k1, control, p, m)
    k3 = continuous(state + 0.5 * dt_s * k2, control, p, m)
    k4 = continuous(state + dt_s * k3, control, p, m)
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


def casadi_discrete(p: VehicleParams, dt_s: float) -> ca.Function:
    """F(x, u) -> x_next as a CasADi function (RK4, same equations as the plant)."""
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    return ca.Function("F", [x, u], [rk4(x, u, p, dt_s, CASADI)], ["x", "u"], ["x_next"])
