"""The dynamic single-track plant: its linear range is the kinematic bicycle, its tyres
saturate at the friction limit, it is symmetric and at rest without steering, and its
low-speed blend to the kinematic model is continuous."""

import math

import numpy as np
import pytest

from overtake import dynamics
from overtake.config import ParamError, VehicleParams
from overtake.plant import (
    DynamicPlant,
    DynamicPlantParams,
    KinematicPlant,
    axle_loads_n,
    blend_weight,
    kinematic_slip,
    lateral_accel_mps2,
    make_plant,
    rates,
    reference_step,
    step,
    tyres,
)

VP = VehicleParams()
PP = DynamicPlantParams()
DT = 0.1  # [s] the planner step


def test_static_axle_loads_carry_the_weight_with_the_cog_balance():
    fz_f, fz_r = axle_loads_n(VP, PP)
    assert fz_f + fz_r == pytest.approx(PP.mass_kg * PP.gravity_mps2)
    assert fz_f * VP.l_f_m == pytest.approx(fz_r * VP.l_r_m)  # no pitch moment


@pytest.mark.parametrize("v_mps", [10.0, 20.0])
def test_the_linear_car_is_neutral_steer_like_the_kinematic_bicycle(v_mps):
    """Equal cornering stiffness per unit load makes the linear single-track model neutral
    steer: in a steady turn at 0.5 m/s^2 its yaw rate is the kinematic one (up to small-angle
    terms), and its side slip is the kinematic one minus a_y / (c g), the linear model's
    slip of the rear axle (textbook steady-state single-track solution)."""
    a_lat = 0.5
    delta = math.atan(a_lat * VP.wheelbase_m / v_mps**2)
    beta_k, r_k = kinematic_slip(v_mps, delta, VP)
    s = (0.0, 0.0, 0.0, v_mps, beta_k, r_k)
    for _ in range(30):  # 3 s: the slip and yaw modes settle in ~0.1 s
        s, _ = step(s, (0.0, delta), VP, PP, DT)
    assert s[5] == pytest.approx(r_k, rel=1e-3)
    c = PP.cornering_stiffness_rear_per_rad
    assert s[4] - beta_k == pytest.approx(-a_lat / (c * PP.gravity_mps2), rel=0.01)


@pytest.mark.parametrize("ramp_s", [0.0, 0.1])
def test_at_low_lateral_acceleration_the_trajectory_is_the_kinematic_one(ramp_s):
    """A lane-change-like sinusoid of the steering at 10 m/s (peak 0.54 m/s^2), same inputs
    to both plants for 4 s. The tolerance is what the physics gives, not a fitted number:
    the dynamic car's path direction differs from the kinematic one by its extra side slip
    a_y / (c g) (previous test), and the steering ramp delays the yaw rate by half a step,
    so the distance after T grows at most by v T (a_y,max / (c g) + r_max dt / 2)."""
    pp = DynamicPlantParams(steering_ramp_s=ramp_s)
    v0, amp, t_end = 10.0, 0.02, 4.0
    controls = [(0.0, amp * math.sin(2.0 * math.pi * k * DT / t_end))
                for k in range(round(t_end / DT))]
    dyn = DynamicPlant(VP, pp)
    xd = xk = np.array([0.0, 0.0, 0.0, v0])
    worst = 0.0
    y_kin = []
    for u in controls:
        xd = dyn.step(xd, u, DT)
        xk = dynamics.step_floats(xk, u, VP, DT, 4)
        worst = max(worst, float(np.hypot(*(xd[:2] - xk[:2]))))
        y_kin.append(xk[1])
    a_max = v0**2 * math.tan(amp) / VP.wheelbase_m
    r_max = v0 * math.tan(amp) / VP.wheelbase_m
    c_g = PP.cornering_stiffness_rear_per_rad * PP.gravity_mps2
    bound = v0 * t_end * (a_max / c_g + r_max * min(ramp_s, DT) / 2.0)
    assert worst <= bound
    assert worst < 0.1 * (max(y_kin) - min(y_kin))  # small against the motion itself
    assert xd[3] == xk[3] == v0
    assert dyn.peak_tyre_utilisation == pytest.approx(a_max / PP.gravity_mps2, rel=0.5)


def test_beyond_the_friction_limit_the_front_saturates_and_its_slip_angle_grows():
    """At 20 m/s, steering ramped in to 0.1-0.3 rad, i.e. 11-33 m/s^2 of kinematic demand
    (v^2 tan(delta) / L), all beyond mu g: the lateral acceleration (normal to the path)
    stays <= mu g, the front tyre sits at the limit (it needs cos(delta) more utilisation
    than the rear for the yaw balance: limit understeer), and more steering only grows its
    slip angle, not the lateral acceleration."""
    v = 20.0
    limit = PP.friction_coefficient * PP.gravity_mps2
    alpha_f, lat = [], []
    for delta in (0.1, 0.2, 0.3):
        assert v**2 * math.tan(delta) / VP.wheelbase_m > limit
        s = (0.0, 0.0, 0.0, v, 0.0, 0.0)
        for k in range(20):
            s, stats = step(s, (0.0, delta), VP, PP, DT, 0.0 if k == 0 else delta)
            assert abs(lateral_accel_mps2(s, 0.0, delta, VP, PP)) <= limit * (1.0 + 1e-12)
        t = tyres(s[3], s[4], s[5], delta, VP, PP)
        assert t.utilisation_front == 1.0 and stats.max_tyre_utilisation == 1.0
        alpha_f.append(t.slip_front_rad)
        lat.append(lateral_accel_mps2(s, 0.0, delta, VP, PP))
    saturation_slip = PP.friction_coefficient / PP.cornering_stiffness_front_per_rad
    assert alpha_f[0] > saturation_slip and alpha_f[2] - alpha_f[0] > 0.15  # grows ~ delta
    assert max(lat) - min(lat) < 0.05 * limit  # a plateau just under mu g
    assert min(lat) > 0.95 * limit


def test_a_car_yawing_faster_than_the_grip_allows_slides():
    """At 20 m/s with 0.2 rad and the kinematic bicycle's yaw rate for it (1.1 rad/s, what
    the kinematic plant would have: v r = 22 m/s^2, over twice mu g): the path can turn at
    most at mu g / v, slower than the heading, so beta' = a_y / v - r < 0: the side slip
    falls step after step through zero to a growing negative slip (the tail swings out,
    the car spins) while the lateral acceleration stays <= mu g."""
    v, delta = 20.0, 0.2
    beta, r = kinematic_slip(v, delta, VP)
    assert v * r > 2.0 * PP.friction_coefficient * PP.gravity_mps2
    s = (0.0, 0.0, 0.0, v, beta, r)
    limit = PP.friction_coefficient * PP.gravity_mps2
    slips = []
    for _ in range(15):
        s, stats = step(s, (0.0, delta), VP, PP, DT)
        assert abs(lateral_accel_mps2(s, 0.0, delta, VP, PP)) <= limit * (1.0 + 1e-12)
        slips.append(s[4])
    t = tyres(s[3], s[4], s[5], delta, VP, PP)
    assert t.utilisation_front == 1.0 and t.utilisation_rear == 1.0
    assert all(b < a for a, b in zip(slips, slips[1:]))
    assert slips[-1] < -3.0 * beta


def test_steady_turns_never_exceed_mu_g_however_fast():
    """A fixed steering angle at rising speeds: the kinematic demand grows with v^2, the
    dynamic car's lateral acceleration rises with it, then stops at mu g."""
    delta = 0.05
    lat = []
    for v in (5.0, 10.0, 15.0, 20.0, 25.0, 30.0):
        beta, r = kinematic_slip(v, delta, VP)
        s = (0.0, 0.0, 0.0, v, beta, r)
        for _ in range(5):
            s, _ = step(s, (0.0, delta), VP, PP, DT)
        lat.append(lateral_accel_mps2(s, 0.0, delta, VP, PP))
    assert lat[0] == pytest.approx(5.0**2 * math.tan(delta) / VP.wheelbase_m, rel=0.02)
    assert max(lat) <= PP.friction_coefficient * PP.gravity_mps2 * (1.0 + 1e-12)
    assert lat[-1] > 0.9 * PP.gravity_mps2  # 30 m/s asks for 12 m/s^2: at the limit


def test_zero_steering_keeps_the_car_straight_without_slip_or_yaw():
    s = (3.0, -1.75, 0.0, 5.0, 0.0, 0.0)
    for a in (2.0, 0.0, -3.0):
        for _ in range(10):
            v_before = s[3]
            s, stats = step(s, (a, 0.0), VP, PP, DT, delta_prev_rad=0.0)
            assert s[3] == pytest.approx(max(0.0, v_before + a * DT))  # only a changes v
    assert s[1] == -1.75 and s[2] == 0.0  # exactly: the tyres carry no force
    assert s[4] == 0.0 and s[5] == 0.0
    assert stats.max_abs_side_slip_rad == 0.0 and stats.max_tyre_utilisation == 0.0


def test_mirrored_steering_mirrors_the_motion():
    controls = [(1.0, 0.1 * math.sin(0.3 * k)) for k in range(40)]
    left = right = (0.0, 0.0, 0.0, 8.0, 0.0, 0.0)
    prev = None
    for a, d in controls:
        left, _ = step(left, (a, d), VP, PP, DT, prev)
        right, _ = step(right, (a, -d), VP, PP, DT, None if prev is None else -prev)
        prev = d
    np.testing.assert_allclose([right[0], right[3]], [left[0], left[3]], rtol=0, atol=1e-12)
    np.testing.assert_allclose([right[1], right[2], right[4], right[5]],
                               [-left[1], -left[2], -left[4], -left[5]], rtol=0, atol=1e-12)


def test_a_braking_car_stops_and_never_reverses():
    s = (0.0, 0.0, 0.0, 6.0, 0.0, 0.0)
    for _ in range(12):
        s, _ = step(s, (VP.a_min_mps2, 0.1), VP, PP, DT)
        assert s[3] >= 0.0
    assert s[3] == 0.0


def test_the_blend_weight_is_continuous_and_smooth():
    lo, hi = PP.blend_low_mps, PP.blend_high_mps
    assert blend_weight(0.0, PP) == 0.0 and blend_weight(lo, PP) == 0.0
    assert blend_weight(hi, PP) == 1.0 and blend_weight(30.0, PP) == 1.0
    eps = 1e-7
    for v in (lo, hi):  # C1: value and slope match at both ends
        assert abs(blend_weight(v + eps, PP) - blend_weight(v - eps, PP)) < 1e-12
    vs = np.linspace(lo - 0.5, hi + 0.5, 2001)
    w = np.array([blend_weight(float(v), PP) for v in vs])
    assert np.all(np.diff(w) >= 0.0)
    assert np.max(np.abs(np.diff(w))) < 2.0 * 1.5 / (hi - lo) * (vs[1] - vs[0])


@pytest.mark.parametrize("v_switch", [PP.blend_low_mps, PP.blend_high_mps,
                                      0.5 * (PP.blend_low_mps + PP.blend_high_mps)])
def test_the_rates_are_continuous_across_the_blend(v_switch):
    """From a state off the kinematic steady state (so both models' rates differ), the
    rates just below and just above a switch speed differ by O(eps)."""
    delta = 0.2
    beta_k, r_k = kinematic_slip(v_switch, delta, VP)
    for eps in (1e-4, 1e-6):
        below = rates((0.0, 0.0, 0.1, v_switch - eps, beta_k + 0.02, r_k - 0.05), 1.0, delta,
                      VP, PP)
        above = rates((0.0, 0.0, 0.1, v_switch + eps, beta_k + 0.02, r_k - 0.05), 1.0, delta,
                      VP, PP)
        # Lipschitz in v: the largest rate is the relaxation, (1 - w) / tau ~ 50 1/s
        assert max(abs(a - b) for a, b in zip(above, below)) < 1e4 * eps


def test_below_the_blend_the_dynamic_plant_is_the_kinematic_bicycle():
    """At 1.5 m/s with 0.3 rad the tyre model is off; beta and r sit on the kinematic
    values, so the plants agree to rounding."""
    dyn, kin = DynamicPlant(VP), KinematicPlant(VP)
    xd = xk = np.array([0.0, 0.0, 0.0, 1.5])
    for _ in range(10):
        xd = dyn.step(xd, (0.0, 0.3), DT)
        xk = kin.step(xk, (0.0, 0.3), DT)
    np.testing.assert_allclose(xd, xk, rtol=0, atol=1e-9)
    assert dyn.peak_tyre_utilisation == 0.0
    assert dyn.max_side_slip_rad == pytest.approx(kinematic_slip(1.5, 0.3, VP)[0])


def test_the_kinematic_plant_is_dynamics_step_floats():
    kin = make_plant("kinematic", VP)
    x = np.array([1.0, 2.0, 0.1, 7.0])
    got = kin.step(x, (0.5, -0.1), DT)
    assert np.array_equal(got, dynamics.step_floats(x, (0.5, -0.1), VP, DT, 4))
    assert kin.max_side_slip_rad is None and kin.peak_tyre_utilisation is None


def test_the_fast_dynamic_step_is_rk4_over_rates_bit_for_bit():
    """step is reference_step (plain RK4 over rates) written out on floats: every state,
    and the side slip and tyre figures, equal to the last bit, through the blend region,
    at and beyond the friction limit, with and without a steering ramp."""
    rng = np.random.default_rng(7)
    pp_ramp0 = DynamicPlantParams(steering_ramp_s=0.0)
    for i in range(1500):
        v = float(rng.choice([0.0, 1.0, PP.blend_low_mps, PP.blend_high_mps, VP.v_max_mps,
                              rng.uniform(0.0, 6.0), rng.uniform(0.0, VP.v_max_mps)]))
        state = (rng.uniform(-100.0, 3000.0), rng.uniform(-4.0, 4.0), rng.uniform(-3.5, 3.5),
                 v, rng.uniform(-0.3, 0.3), rng.uniform(-1.0, 1.0))
        control = (float(rng.choice([VP.a_min_mps2, VP.a_max_mps2, 0.0,
                                     rng.uniform(VP.a_min_mps2, VP.a_max_mps2)])),
                   float(rng.choice([0.0, -0.0, VP.delta_max_rad,
                                     rng.uniform(-VP.delta_max_rad, VP.delta_max_rad)])))
        delta_prev = None if i % 3 == 0 else float(rng.uniform(-0.5, 0.5))
        pp = pp_ramp0 if i % 5 == 0 else PP
        dt = DT if i % 7 else 0.013
        want = reference_step(state, control, VP, pp, dt, delta_prev)
        got = step(state, control, VP, pp, dt, delta_prev)
        assert np.array(got[0]).tobytes() == np.array(want[0]).tobytes(), (state, control)
        assert got[1] == want[1], (state, control)


def test_the_dynamic_plant_integrates_at_200_hz():
    assert PP.max_substep_s <= 0.01  # at least 100 Hz, 10 substeps per 0.1 s planner step


def test_bad_parameters_are_refused_by_name():
    with pytest.raises(ParamError) as exc:
        DynamicPlantParams(mass_kg=0.0)
    assert exc.value.field == "mass_kg"
    with pytest.raises(ParamError) as exc:
        DynamicPlantParams(blend_low_mps=3.0, blend_high_mps=2.0)
    assert exc.value.field == "blend_high_mps"
    with pytest.raises(ValueError):
        make_plant("pacejka", VP)
