"""The ego's plant: the NMPC's kinematic bicycle, or a dynamic single-track model with tyres.

The planner always plans with the kinematic bicycle (``overtake.dynamics``). The plant that
moves the ego is chosen per run (``ego.plant`` in a scenario): ``KinematicPlant`` integrates
the same kinematic equations (``dynamics.step_floats``, bit-identical to what it always was);
``DynamicPlant`` integrates a dynamic single-track model, so that a plan has to survive the
mismatch between the two.

Dynamic single-track model (reference point: the centre of gravity, CoG)::

    state  (x, y, psi, v, beta, r): position [m], heading [rad], speed of the CoG [m/s],
           side slip at the CoG [rad] (velocity direction - heading), yaw rate [rad/s]
    input  (a, delta) as the NMPC's: tangential acceleration [m/s^2], front steering [rad]

    alpha_f = delta - atan2(v sin(beta) + l_f r, v cos(beta))        slip angles
    alpha_r =       - atan2(v sin(beta) - l_r r, v cos(beta))
    F_zf = m g l_r / L,  F_zr = m g l_f / L                          static axle loads
    F_yi = clip(c_i F_zi alpha_i, -mu F_zi, +mu F_zi)                 tyre lateral forces

    x' = v cos(psi + beta),  y' = v sin(psi + beta),  psi' = r,  v' = a
    beta' = (F_yf cos(delta - beta) + F_yr cos(beta)) / (m v) - r
    r'    = (l_f F_yf cos(delta) - l_r F_yr) / I_z

Why (v, beta, r) and not (v_x, v_y, r): the first four entries are then the kinematic
model's own state with the same meaning (v is the CoG speed there too, and the kinematic
model's beta is the CoG side slip), so the planner's snapshot reads them unchanged, the
low-speed blend below mixes the same variables, and beta is the side slip reported in
summary.json. This is the state of CommonRoad's single-track models.

Tyres: linear in the slip angle up to the friction limit, then flat (a hard clip; the
forces stay continuous in the state, so RK4 loses order only at the instant of saturation).
The tyre's longitudinal force is not modelled: ``a`` is delivered along the path (as in the
NMPC's model and CommonRoad's single-track model), so braking or driving does not use up
lateral grip (no friction circle, no load transfer) — the plant is optimistic there.

Lateral acceleration (normal to the path) is v (beta' + r) = (F_yf cos(delta - beta) +
F_yr cos(beta)) / m <= mu (F_zf + F_zr) / m = mu g: the friction limit the kinematic model
lacks.

Low speed: beta' has 1 / v and the slip angles are undefined at v = 0, and the slip modes
are stiff at walking pace (eigenvalue ~ (C_f + C_r) / (m v), ~200 / v 1/s here). Below
``blend_low_mps`` beta and r follow the kinematic bicycle's values (beta_k = atan(l_r / L
tan(delta)), r_k = v cos(beta_k) tan(delta) / L) with the first-order lag
``kinematic_relax_s``; between ``blend_low_mps`` and ``blend_high_mps`` the rates of beta and
r are blended with a C1 smoothstep weight (CommonRoad's drift model mixes its dynamic and
kinematic rates the same way, with a tanh weight around 0.2 m/s).

The equations run on Python floats (``math``): one vehicle, 20 substeps per planner step,
where numpy's per-call overhead would cost ten times more (as ``dynamics.step_floats``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from overtake import dynamics
from overtake.config import ParamError, VehicleParams

PLANTS = ("kinematic", "dynamic")
KINEMATIC_SUBSTEPS = 4  # RK4 substeps per planner step of the kinematic plant (unchanged)


@dataclass(frozen=True)
class DynamicPlantParams:
    """Mass, inertia and tyres of the dynamic plant. The wheelbase and the CoG position are
    the ego's ``VehicleParams`` (the authors'); the rest is CommonRoad's vehicle 2 (BMW 320i,
    vehicle models documentation, ``parameters_vehicle2``), converted from its US units."""

    mass_kg: float = 1093.3  # [kg] CommonRoad vehicle 2: 74.91452 lb s^2/ft
    yaw_inertia_kgm2: float = 1791.6  # [kg m^2] CommonRoad vehicle 2: 1321.416 lb ft s^2
    # [1/rad] cornering stiffness per unit normal load (C = c F_z), CommonRoad vehicle 2's
    # C_Sf = C_Sr = -p_ky1 / p_dy1 = 21.92 / 1.0489. Equal front and rear with static loads
    # make the linear car neutral-steer: its steady yaw rate is the kinematic one.
    cornering_stiffness_front_per_rad: float = 20.89
    cornering_stiffness_rear_per_rad: float = 20.89
    friction_coefficient: float = 1.0  # [-] dry asphalt (assumed; CommonRoad's tyre: 1.0489)
    gravity_mps2: float = 9.81  # [m/s^2]
    # [m/s] below blend_low the plant is the kinematic bicycle, above blend_high the dynamic
    # model (assumed: walking pace, where the tyre model is singular, to city crawl; the
    # planner's manoeuvres all run above 4 m/s)
    blend_low_mps: float = 2.0
    blend_high_mps: float = 4.0
    # [s] lag of beta and r behind the kinematic values at low speed (assumed: CommonRoad's
    # drift model relaxes its wheel speeds with 0.02 s; fast against the 0.1 s planner step)
    kinematic_relax_s: float = 0.02
    # [s] longest RK4 substep (assumed: 5 ms = 200 Hz keeps |eigenvalue * h| <= ~1 for the
    # stiffest slip mode above blend_low_mps, well inside RK4's stability limit of 2.8)
    max_substep_s: float = 0.005
    # [s] a new steering command is reached along a linear ramp of this length from the
    # previous one, then held (0: a step, the NMPC's zero-order hold). A road wheel cannot
    # jump: a step of the steering angle is a step of the front slip angle, i.e. a force
    # spike of C_f * d_delta (0.03 rad -> 63 % of the grip) that no manoeuvre asked for
    # (assumed: one planner step, so the steering rate is the reported max_steer_rate).
    steering_ramp_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("mass_kg", "yaw_inertia_kgm2", "cornering_stiffness_front_per_rad",
                     "cornering_stiffness_rear_per_rad", "friction_coefficient",
                     "gravity_mps2", "blend_low_mps", "kinematic_relax_s", "max_substep_s"):
            if not getattr(self, name) > 0.0:
                raise ParamError(name, f"{name} must be > 0, got {getattr(self, name)!r}")
        if not self.steering_ramp_s >= 0.0:
            raise ParamError("steering_ramp_s", "steering_ramp_s must be >= 0")
        if not self.blend_high_mps > self.blend_low_mps:
            raise ParamError("blend_high_mps", "blend_high_mps must be > blend_low_mps")


@dataclass(frozen=True)
class TyreState:
    """The tyres at one instant."""

    slip_front_rad: float
    slip_rear_rad: float
    force_front_n: float  # lateral force, tyre frame [N]
    force_rear_n: float
    utilisation_front: float  # |F_y| / (mu F_z): 1.0 = at the friction limit
    utilisation_rear: float


def axle_loads_n(vp: VehicleParams, pp: DynamicPlantParams) -> tuple[float, float]:
    """Static normal loads (front, rear) [N] from the CoG position."""
    weight = pp.mass_kg * pp.gravity_mps2
    return weight * vp.l_r_m / vp.wheelbase_m, weight * vp.l_f_m / vp.wheelbase_m


def blend_weight(v_mps: float, pp: DynamicPlantParams) -> float:
    """Weight of the dynamic model: 0 below blend_low, 1 above blend_high, C1 smoothstep."""
    s = (v_mps - pp.blend_low_mps) / (pp.blend_high_mps - pp.blend_low_mps)
    if s <= 0.0:
        return 0.0
    if s >= 1.0:
        return 1.0
    return s * s * (3.0 - 2.0 * s)


def kinematic_slip(v_mps: float, delta_rad: float, vp: VehicleParams) -> tuple[float, float]:
    """(beta, r) of the kinematic bicycle, eqs. (9) and (11)."""
    tan_d = math.tan(delta_rad)
    beta = math.atan(vp.l_r_m / vp.wheelbase_m * tan_d)
    return beta, v_mps / vp.wheelbase_m * math.cos(beta) * tan_d


def tyres(v_mps: float, beta_rad: float, r_radps: float, delta_rad: float,
          vp: VehicleParams, pp: DynamicPlantParams) -> TyreState:
    """Slip angles and saturated lateral forces (needs v > 0)."""
    alpha_f, alpha_r, fy_f, fy_r, lim_f, lim_r = _tyre_forces(v_mps, beta_rad, r_radps,
                                                              delta_rad, vp, pp)
    return TyreState(alpha_f, alpha_r, fy_f, fy_r, abs(fy_f) / lim_f, abs(fy_r) / lim_r)


def _tyre_forces(v_mps: float, beta_rad: float, r_radps: float, delta_rad: float,
                 vp: VehicleParams, pp: DynamicPlantParams
                 ) -> tuple[float, float, float, float, float, float]:
    """(alpha_f, alpha_r, F_yf, F_yr, mu F_zf, mu F_zr): ``tyres`` without the dataclass,
    for the integrator's inner loop."""
    vx = v_mps * math.cos(beta_rad)
    vy = v_mps * math.sin(beta_rad)
    alpha_f = delta_rad - math.atan2(vy + vp.l_f_m * r_radps, vx)
    alpha_r = -math.atan2(vy - vp.l_r_m * r_radps, vx)
    fz_f, fz_r = axle_loads_n(vp, pp)
    mu = pp.friction_coefficient
    lim_f, lim_r = mu * fz_f, mu * fz_r
    fy_f = min(max(pp.cornering_stiffness_front_per_rad * fz_f * alpha_f, -lim_f), lim_f)
    fy_r = min(max(pp.cornering_stiffness_rear_per_rad * fz_r * alpha_r, -lim_r), lim_r)
    return alpha_f, alpha_r, fy_f, fy_r, lim_f, lim_r


def rates(state: tuple[float, ...], a_mps2: float, delta_rad: float, vp: VehicleParams,
          pp: DynamicPlantParams) -> tuple[float, float, float, float, float, float]:
    """d/dt of (x, y, psi, v, beta, r), blended to the kinematic model at low speed."""
    _, _, psi, v, beta, r = state
    w = blend_weight(v, pp)
    beta_dot = r_dot = 0.0
    if w > 0.0:
        _, _, fy_f, fy_r, _, _ = _tyre_forces(v, beta, r, delta_rad, vp, pp)
        beta_dot = (fy_f * math.cos(delta_rad - beta) + fy_r * math.cos(beta)) \
            / (pp.mass_kg * v) - r
        r_dot = (vp.l_f_m * fy_f * math.cos(delta_rad) - vp.l_r_m * fy_r) / pp.yaw_inertia_kgm2
    if w < 1.0:
        beta_k, r_k = kinematic_slip(v, delta_rad, vp)
        k = (1.0 - w) / pp.kinematic_relax_s
        beta_dot = w * beta_dot + k * (beta_k - beta)
        r_dot = w * r_dot + k * (r_k - r)
    return (v * math.cos(psi + beta), v * math.sin(psi + beta), r, a_mps2, beta_dot, r_dot)


def lateral_accel_mps2(state: tuple[float, ...], a_mps2: float, delta_rad: float,
                       vp: VehicleParams, pp: DynamicPlantParams) -> float:
    """Acceleration normal to the path, v (beta' + r)."""
    f = rates(state, a_mps2, delta_rad, vp, pp)
    return state[3] * (f[4] + f[2])


@dataclass(frozen=True)
class StepStats:
    """Extremes over the substeps of one plant step."""

    max_abs_side_slip_rad: float
    max_tyre_utilisation: float  # over both axles, where the tyre model is active (w > 0)


def _substeps(control: tuple[float, float], pp: DynamicPlantParams, dt_s: float,
              delta_prev_rad: float | None) -> tuple[int, float, float, Callable[[float], float]]:
    """What both integrators of a plant step share: the substep count and length, the held
    acceleration and the steering angle at time t_s into the step (ramped from
    ``delta_prev_rad`` to the command over ``steering_ramp_s``)."""
    n = max(1, math.ceil(dt_s / pp.max_substep_s - 1e-9))
    a_in, delta_cmd = float(control[0]), float(control[1])
    delta_0 = delta_cmd if delta_prev_rad is None else float(delta_prev_rad)
    ramp_s = min(pp.steering_ramp_s, dt_s)

    def steer(t_s: float) -> float:
        if ramp_s <= 0.0 or t_s >= ramp_s:
            return delta_cmd
        return delta_0 + (delta_cmd - delta_0) * (t_s / ramp_s)

    return n, dt_s / n, a_in, steer


def step(state: tuple[float, ...], control: tuple[float, float], vp: VehicleParams,
         pp: DynamicPlantParams, dt_s: float, delta_prev_rad: float | None = None
         ) -> tuple[tuple[float, ...], StepStats]:
    """RK4 over dt_s, substeps of at most ``max_substep_s``; the acceleration is held, the
    steering ramps from ``delta_prev_rad`` (None: no ramp) to the command over
    ``steering_ramp_s``. The speed is kept in [v_min, v_max] as in ``dynamics.step`` (a
    braking car stops, it never reverses).

    This is RK4 over ``rates`` (``reference_step``), written out on local floats: the same
    operations in the same order, so bit-identical (tests/overtake/test_plant.py pins the
    two on random states), at about half the cost. The parameters' products, the axle loads
    and the cosine of each stage's steering angle are computed once instead of per call."""
    n, h, a_in, steer = _substeps(control, pp, dt_s, delta_prev_rad)

    rate = _Rates(vp, pp)
    x, y, psi, v, beta, r = (float(c) for c in state)
    max_slip = abs(beta)
    max_util = 0.0
    v_min, v_max = vp.v_min_mps, vp.v_max_mps
    half, sixth = 0.5 * h, h / 6.0
    for i in range(n):
        a = min(max(a_in, (v_min - v) / h), (v_max - v) / h)
        t0 = i * h
        d0, d_half, d1 = steer(t0), steer(t0 + 0.5 * h), steer(t0 + h)
        c0, c_half, c1 = math.cos(d0), math.cos(d_half), math.cos(d1)
        x1, y1, p1, b1, r1 = rate(psi, v, beta, r, d0, c0)
        v2, p2, b2, r2 = v + half * a, psi + half * p1, beta + half * b1, r + half * r1
        x2, y2, p2d, b2d, r2d = rate(p2, v2, b2, r2, d_half, c_half)
        v3, p3, b3, r3 = v + half * a, psi + half * p2d, beta + half * b2d, r + half * r2d
        x3, y3, p3d, b3d, r3d = rate(p3, v3, b3, r3, d_half, c_half)
        v4, p4, b4, r4 = v + h * a, psi + h * p3d, beta + h * b3d, r + h * r3d
        x4, y4, p4d, b4d, r4d = rate(p4, v4, b4, r4, d1, c1)
        x = x + sixth * (x1 + 2.0 * x2 + 2.0 * x3 + x4)
        y = y + sixth * (y1 + 2.0 * y2 + 2.0 * y3 + y4)
        psi = psi + sixth * (p1 + 2.0 * p2d + 2.0 * p3d + p4d)
        v = v + sixth * (a + 2.0 * a + 2.0 * a + a)
        beta = beta + sixth * (b1 + 2.0 * b2d + 2.0 * b3d + b4d)
        r = r + sixth * (r1 + 2.0 * r2d + 2.0 * r3d + r4d)
        v = min(max(v, v_min), v_max)
        max_slip = max(max_slip, abs(beta))
        if blend_weight(v, pp) > 0.0:
            _, _, fy_f, fy_r, lim_f, lim_r = _tyre_forces(v, beta, r, d1, vp, pp)
            max_util = max(max_util, abs(fy_f) / lim_f, abs(fy_r) / lim_r)
    return (x, y, psi, v, beta, r), StepStats(max_slip, max_util)


class _Rates:
    """``rates`` as a callable with the parameters' products made once: (x', y', psi',
    beta', r') at (psi, v, beta, r) for steering delta (and its cosine); v' is a."""

    def __init__(self, vp: VehicleParams, pp: DynamicPlantParams) -> None:
        fz_f, fz_r = axle_loads_n(vp, pp)
        mu = pp.friction_coefficient
        self.lim_f, self.lim_r = mu * fz_f, mu * fz_r
        self.cf_fz = pp.cornering_stiffness_front_per_rad * fz_f
        self.cr_fz = pp.cornering_stiffness_rear_per_rad * fz_r
        self.l_f, self.l_r, self.wheelbase = vp.l_f_m, vp.l_r_m, vp.wheelbase_m
        self.lr_wb = vp.l_r_m / vp.wheelbase_m
        self.mass, self.inertia = pp.mass_kg, pp.yaw_inertia_kgm2
        self.blend_low, self.blend_span = pp.blend_low_mps, pp.blend_high_mps - pp.blend_low_mps
        self.relax = pp.kinematic_relax_s

    def __call__(self, psi: float, v: float, beta: float, r: float, delta: float,
                 cos_delta: float) -> tuple[float, float, float, float, float]:
        s = (v - self.blend_low) / self.blend_span  # blend_weight
        w = 0.0 if s <= 0.0 else 1.0 if s >= 1.0 else s * s * (3.0 - 2.0 * s)
        beta_dot = r_dot = 0.0
        if w > 0.0:
            cos_b = math.cos(beta)
            vx = v * cos_b
            vy = v * math.sin(beta)
            alpha_f = delta - math.atan2(vy + self.l_f * r, vx)
            alpha_r = -math.atan2(vy - self.l_r * r, vx)
            fy_f = min(max(self.cf_fz * alpha_f, -self.lim_f), self.lim_f)
            fy_r = min(max(self.cr_fz * alpha_r, -self.lim_r), self.lim_r)
            beta_dot = (fy_f * math.cos(delta - beta) + fy_r * cos_b) / (self.mass * v) - r
            r_dot = (self.l_f * fy_f * cos_delta - self.l_r * fy_r) / self.inertia
        if w < 1.0:
            tan_d = math.tan(delta)  # kinematic_slip
            beta_k = math.atan(self.lr_wb * tan_d)
            r_k = v / self.wheelbase * math.cos(beta_k) * tan_d
            k = (1.0 - w) / self.relax
            beta_dot = w * beta_dot + k * (beta_k - beta)
            r_dot = w * r_dot + k * (r_k - r)
        return v * math.cos(psi + beta), v * math.sin(psi + beta), r, beta_dot, r_dot


def reference_step(state: tuple[float, ...], control: tuple[float, float], vp: VehicleParams,
                   pp: DynamicPlantParams, dt_s: float, delta_prev_rad: float | None = None
                   ) -> tuple[tuple[float, ...], StepStats]:
    """``step`` as plain RK4 over ``rates``: the definition the fast ``step`` must match."""
    n, h, a_in, steer = _substeps(control, pp, dt_s, delta_prev_rad)

    x = tuple(float(c) for c in state)
    max_slip = abs(x[4])
    max_util = 0.0
    for i in range(n):
        v = x[3]
        a = min(max(a_in, (vp.v_min_mps - v) / h), (vp.v_max_mps - v) / h)
        t0 = i * h
        d0, d_half, d1 = steer(t0), steer(t0 + 0.5 * h), steer(t0 + h)
        k1 = rates(x, a, d0, vp, pp)
        k2 = rates(tuple(s + 0.5 * h * d for s, d in zip(x, k1)), a, d_half, vp, pp)
        k3 = rates(tuple(s + 0.5 * h * d for s, d in zip(x, k2)), a, d_half, vp, pp)
        k4 = rates(tuple(s + h * d for s, d in zip(x, k3)), a, d1, vp, pp)
        x = tuple(s + h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
                  for s, d1, d2, d3, d4 in zip(x, k1, k2, k3, k4))
        v_new = min(max(x[3], vp.v_min_mps), vp.v_max_mps)
        x = (*x[:3], v_new, *x[4:])
        max_slip = max(max_slip, abs(x[4]))
        if blend_weight(v_new, pp) > 0.0:
            _, _, fy_f, fy_r, lim_f, lim_r = _tyre_forces(v_new, x[4], x[5], d1, vp, pp)
            max_util = max(max_util, abs(fy_f) / lim_f, abs(fy_r) / lim_r)
    return x, StepStats(max_slip, max_util)


class Plant(Protocol):
    """Moves the ego by one planner step; the state it takes and returns is (x, y, psi, v)."""

    kind: str

    def step(self, state: np.ndarray, control: tuple[float, float], dt_s: float
             ) -> np.ndarray: ...

    @property
    def max_side_slip_rad(self) -> float | None: ...

    @property
    def peak_tyre_utilisation(self) -> float | None: ...


class KinematicPlant:
    """The NMPC's own model (``dynamics.step_floats``, 4 RK4 substeps): no tyres, so no
    side slip or tyre figures (None)."""

    kind = "kinematic"

    def __init__(self, vp: VehicleParams, substeps: int = KINEMATIC_SUBSTEPS) -> None:
        self.vp = vp
        self.substeps = substeps

    def step(self, state: np.ndarray, control: tuple[float, float], dt_s: float
             ) -> np.ndarray:
        return dynamics.step_floats(state, control, self.vp, dt_s, self.substeps)

    @property
    def max_side_slip_rad(self) -> float | None:
        return None

    @property
    def peak_tyre_utilisation(self) -> float | None:
        return None


class DynamicPlant:
    """The dynamic single-track model. It keeps beta and r between steps (the caller sees
    (x, y, psi, v) only) and the extremes of |beta| and the tyre utilisation."""

    kind = "dynamic"

    def __init__(self, vp: VehicleParams, pp: DynamicPlantParams | None = None) -> None:
        self.vp = vp
        self.pp = pp or DynamicPlantParams()
        self._slip: tuple[float, float] | None = None  # (beta, r); None: not started
        self._last: tuple[float, ...] | None = None
        self._delta_rad: float | None = None  # the steering angle at the end of the last step
        self._max_slip = 0.0
        self._max_util = 0.0

    @property
    def slip_state(self) -> tuple[float, float] | None:
        """(beta [rad], r [rad/s]) after the last step."""
        return self._slip

    def step(self, state: np.ndarray, control: tuple[float, float], dt_s: float
             ) -> np.ndarray:
        pose = tuple(float(c) for c in state)
        if self._slip is None or self._last is None or pose != self._last[:4]:
            # First step (or the state was moved from outside): start in the kinematic
            # bicycle's steady state for the incoming steering, with no ramp.
            self._slip = kinematic_slip(pose[3], float(control[1]), self.vp)
            self._delta_rad = None
        x, stats = step((*pose, *self._slip), control, self.vp, self.pp, dt_s,
                        self._delta_rad)
        self._last = x
        self._slip = (x[4], x[5])
        self._delta_rad = float(control[1])
        self._max_slip = max(self._max_slip, stats.max_abs_side_slip_rad)
        self._max_util = max(self._max_util, stats.max_tyre_utilisation)
        return np.array(x[:4])

    @property
    def max_side_slip_rad(self) -> float | None:
        return self._max_slip

    @property
    def peak_tyre_utilisation(self) -> float | None:
        return self._max_util


def make_plant(kind: str, vp: VehicleParams, pp: DynamicPlantParams | None = None) -> Plant:
    if kind == "kinematic":
        return KinematicPlant(vp)
    if kind == "dynamic":
        return DynamicPlant(vp, pp)
    raise ValueError(f"plant must be one of {list(PLANTS)}, got {kind!r}")
