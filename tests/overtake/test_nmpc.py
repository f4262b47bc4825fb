"""The NMPC: bounds, obstacle constraints, lane return, and failures that are never used."""

import math
from dataclasses import replace

import numpy as np
import pytest

from overtake.config import NmpcParams, PlannerConfig, VehicleParams
from overtake.dynamics import InputIndex, StateIndex, step, step_floats
from overtake.geometry import RoadVehicle
from overtake.nmpc import (
    N_AUG,
    AugIndex,
    Nmpc,
    PathRow,
    ellipse_for,
    ellipse_value,
    lat_accel_mps2,
    motion_limits,
    obstacle_bounds,
    path_bounds,
)
from overtake.plan import ControlSource, SolveStatus
from overtake.planner import Planner
from overtake.snapshot import Direction, EgoState, PerceivedVehicle, Road, Snapshot

VEH = VehicleParams()
PAR = NmpcParams()
D_BOUNDS = (-3.5 + VEH.width_m / 2, 3.5 - VEH.width_m / 2)


@pytest.fixture(scope="module")
def nmpc() -> Nmpc:
    return Nmpc(VEH, PAR)


def test_the_plan_respects_input_state_and_road_bounds(nmpc):
    nmpc.reset()
    res = nmpc.solve(np.array([0.0, -1.75, 0.0, 2.0]), np.array([20.0, 3.0, 0.0, 30.0]), [],
                     D_BOUNDS)
    assert res.ok, res.solver_message
    tol = 1e-6
    assert (res.inputs[:, 0] >= VEH.a_min_mps2 - tol).all()
    assert (res.inputs[:, 0] <= VEH.a_max_mps2 + tol).all()
    assert (np.abs(res.inputs[:, 1]) <= VEH.delta_max_rad + tol).all()
    assert (res.states[:, StateIndex.V] >= VEH.v_min_mps - tol).all()
    assert (res.states[:, StateIndex.Y] <= D_BOUNDS[1] + tol).all()
    assert res.states.shape == (PAR.horizon_steps + 1, 4)
    np.testing.assert_allclose(res.states[0], [0.0, -1.75, 0.0, 2.0])


def test_the_plan_follows_the_shared_bicycle_model(nmpc):
    nmpc.reset()
    res = nmpc.solve(np.array([0.0, -1.75, 0.05, 8.0]), np.array([10.0, 0.0, 0.0, 10.0]), [],
                     D_BOUNDS)
    for k in range(PAR.horizon_steps):
        np.testing.assert_allclose(step(res.states[k], res.inputs[k], VEH, PAR.step_s),
                                   res.states[k + 1], atol=1e-6)


@pytest.mark.parametrize("lead_s,lead_v", [(12.0, 5.0), (20.0, 0.0), (15.0, 2.0)])
def test_the_predicted_trajectory_stays_outside_every_obstacle(nmpc, lead_s, lead_v):
    nmpc.reset()
    lead = RoadVehicle("lead", lead_s, -1.75, 0.0, lead_v, 4.5, 1.8, Direction.SAME)
    onc = RoadVehicle("onc", 45.0, 1.75, math.pi, 12.0, 4.5, 1.8, Direction.ONCOMING)
    obstacles = [ellipse_for(lead, VEH, PAR), ellipse_for(onc, VEH, PAR)]
    res = nmpc.solve(np.array([0.0, -1.75, 0.0, 10.0]), np.array([30.0, -1.75, 0.0, 10.0]),
                     obstacles, D_BOUNDS)
    assert res.ok, res.solver_message
    for k in range(1, PAR.horizon_steps + 1):
        s, d = res.states[k, StateIndex.X], res.states[k, StateIndex.Y]
        for o in obstacles:
            assert ellipse_value(o, k, PAR.step_s, s, d, PAR.ellipse_order) >= -1e-6


def test_it_brings_the_ego_back_to_the_lane_centre_from_a_lateral_offset(nmpc):
    nmpc.reset()
    x = np.array([0.0, -0.6, 0.0, 10.0])
    for _ in range(60):
        ref = np.array([x[0] + 10.0, -1.75, 0.0, 10.0])
        res = nmpc.solve(x, ref, [], D_BOUNDS)
        assert res.ok
        x = step(x, res.inputs[0], VEH, PAR.step_s, substeps=4)
    assert abs(x[StateIndex.Y] + 1.75) < 0.05
    assert abs(x[StateIndex.PSI]) < 0.01


def test_a_failed_solve_is_reported_and_never_applied():
    starved = PlannerConfig(nmpc=NmpcParams(max_iter=1))
    planner = Planner(starved)
    road = Road(0.0, 0.0, 0.0)
    lead = PerceivedVehicle("lead", 14.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    sources = []
    for k in range(12):
        snap = Snapshot(k * 0.1, EgoState(k * 1.0, -1.4, 0.1, 10.0), road, (lead,))
        plan = planner.step(snap)
        assert plan.nmpc is not None
        sources.append(plan.control_source)
        # a plan comes from an accepted solve (the emergency retry within the vehicle's
        # bounds may succeed where the starved limited one failed), else from a fallback
        if plan.nmpc.ok:
            assert plan.control_source is ControlSource.EMERGENCY
            assert plan.accel_mps2 == plan.nmpc.inputs[0, 0]
        else:
            assert plan.control_source in (ControlSource.SHIFTED, ControlSource.BRAKE)
    # the limited solve never succeeds: no step is planned within the motion limits
    assert ControlSource.NMPC not in sources
    # with the retry starved too, the fallback is braking in lane, not a stale or failed plan
    starved_all = Planner(starved)
    starved_all.nmpc.solve = lambda *a, **k: replace(  # type: ignore[method-assign]
        Nmpc.solve(starved_all.nmpc, *a, **k), status=SolveStatus.FAILED)
    plan = starved_all.step(Snapshot(0.0, EgoState(0.0, -1.4, 0.1, 10.0), road, (lead,)))
    assert plan.control_source is ControlSource.BRAKE
    assert plan.accel_mps2 == VEH.a_min_mps2


def test_after_a_failure_the_shifted_previous_plan_is_applied_then_braking():
    planner = Planner()
    road = Road(0.0, 0.0, 0.0)
    snap = Snapshot(0.0, EgoState(0.0, -1.75, 0.0, 10.0), road, ())
    good = planner.step(snap)
    assert good.control_source is ControlSource.NMPC
    # every solve fails (injected: an ego inside an obstacle is planned out of it now)
    bad = Snapshot(0.1, EgoState(1.0, -1.75, 0.0, 10.0), road, ())
    sources, accels = [], []
    for _ in range(PAR.horizon_steps + 1):
        plan = planner.step(bad, discard_solve=True)
        assert not plan.nmpc.ok
        sources.append(plan.control_source)
        accels.append(plan.accel_mps2)
    assert sources[0] is ControlSource.SHIFTED
    assert accels[0] == pytest.approx(good.nmpc.inputs[1, 0])
    assert sources[-1] is ControlSource.BRAKE


def _solve_once(backend: str):
    nmpc = Nmpc(VEH, NmpcParams(backend=backend))
    lead = RoadVehicle("lead", 12.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    return nmpc, nmpc.solve(np.array([0.0, -1.75, 0.0, 10.0]), np.array([30.0, 0.8, 0.0, 10.0]),
                            [ellipse_for(lead, VEH, PAR)], D_BOUNDS)


@pytest.mark.parametrize("backend", ["fatrop", "fatrop_c"])
def test_every_backend_finds_the_ipopt_solution(backend):
    _, ref = _solve_once("ipopt")
    nmpc, res = _solve_once(backend)
    assert res.ok, res.solver_message
    np.testing.assert_allclose(res.states, ref.states, atol=1e-4)
    np.testing.assert_allclose(res.inputs, ref.inputs, atol=1e-3)


def test_the_compiled_backend_falls_back_to_interpreted_fatrop_when_compiling_fails(
        monkeypatch, caplog):
    import overtake.codegen as codegen
    import overtake.nmpc as nmpc_module

    def no_compiler() -> str:
        raise codegen.CompileError("no C compiler found")

    monkeypatch.setattr(codegen, "_compiler", no_compiler)
    monkeypatch.setattr(nmpc_module, "_WARNED_COMPILE", False)
    monkeypatch.setenv("OVERTAKE_CACHE_DIR", str(__import__("tempfile").mkdtemp()))
    nmpc, res = _solve_once("fatrop_c")
    assert nmpc.backend == "fatrop"
    assert res.ok
    assert any("compiled NMPC unavailable" in r.message for r in caplog.records)


def test_a_cached_compiled_solver_loads_without_building_the_nlp(monkeypatch):
    import overtake.nmpc as nmpc_module

    _, first = _solve_once("fatrop_c")  # compiles into the cache if it is not there yet

    def no_nlp(self):  # type: ignore[no-untyped-def]
        raise AssertionError("the NLP was built although the library is cached")

    monkeypatch.setattr(nmpc_module.Nmpc, "_nlp", no_nlp)
    nmpc, again = _solve_once("fatrop_c")
    assert nmpc.backend == "fatrop_c"
    assert np.array_equal(again.states, first.states)


def test_the_compiled_solvers_key_changes_with_what_shapes_the_nlp_and_only_with_that(
        monkeypatch):
    import overtake.codegen as codegen
    import overtake.nmpc as nmpc_module

    keys: list[bytes] = []

    def record(name, entry, key_material, build, libs):  # type: ignore[no-untyped-def]
        keys.append(key_material)
        raise codegen.CompileError("recording only")

    monkeypatch.setattr(nmpc_module, "load_or_compile", record)
    monkeypatch.setattr(nmpc_module, "_WARNED_COMPILE", True)

    def keys_of(vehicle: VehicleParams, **nmpc: object) -> tuple[bytes, ...]:
        keys.clear()
        Nmpc(vehicle, NmpcParams(backend="fatrop_c", **nmpc))  # type: ignore[arg-type]
        return tuple(keys)

    base = keys_of(VEH)
    assert len(base) > 1 and len(set(base)) == len(base)  # one solver per slot count
    assert keys_of(VEH) == base
    # enter the generated code: the dynamics, the weights, the super-ellipse order
    for changed in (keys_of(VehicleParams(wheelbase_m=2.9)), keys_of(VEH, ellipse_order=4),
                    keys_of(VEH, r_diag=(1.0, 50.0))):
        assert not set(changed) & set(base)
    # reach the solver as call inputs: footprint (via the semi-axes), bounds, inflation
    assert keys_of(VehicleParams(length_m=5.1, width_m=2.0, v_max_mps=20.0)) == base
    assert keys_of(VEH, ellipse_inflation=1.3) == base


def _traffic(count: int) -> list:
    """A slower lead car close ahead in the ego lane, then oncoming cars further away."""
    cars = [RoadVehicle("lead", 16.0, -1.75, 0.0, 6.0, 4.5, 1.8, Direction.SAME)]
    cars += [RoadVehicle(f"on{i}", 50.0 + 12.0 * i, 1.75, math.pi, 12.0, 4.5, 1.8,
                         Direction.ONCOMING) for i in range(5)]
    return [ellipse_for(v, VEH, PAR) for v in cars[:count]]


def test_a_smaller_solver_for_fewer_obstacles_plans_what_the_full_one_plans(monkeypatch):
    import overtake.nmpc as nmpc_module

    tiered = Nmpc(VEH, PAR)
    monkeypatch.setattr(nmpc_module, "_SLOT_TIERS", ())
    full = Nmpc(VEH, PAR)  # only the max_obstacles solver
    assert [s.m for s in full._slots] == [PAR.max_obstacles]
    assert len(tiered._slots) > 1
    x = np.array([0.0, -1.75, 0.0, 10.0])
    # obstacle counts that switch solvers up and down between warm-started solves
    for count in (0, 1, 3, 2, 6, 5, 1, 4):
        # the reference lies on the centre line next to the lead: its constraint binds
        args = (x, np.array([x[0] + 15.0, 0.0, 0.0, 12.0]), _traffic(count), D_BOUNDS)
        a, b = tiered.solve(*args), full.solve(*args)
        assert a.ok and b.ok, (count, a.solver_message, b.solver_message)
        np.testing.assert_allclose(a.states, b.states, atol=1e-5)
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-5)
        x = a.states[1]


def test_a_discarded_solve_counts_as_failed_and_uses_the_shifted_plan():
    planner = Planner()
    road = Road(0.0, 0.0, 0.0)
    first = planner.step(Snapshot(0.0, EgoState(0.0, -1.75, 0.0, 10.0), road, ()))
    plan = planner.step(Snapshot(0.1, EgoState(1.0, -1.75, 0.0, 10.0), road, ()),
                        discard_solve=True)
    assert plan.nmpc.status is SolveStatus.FAILED
    assert plan.control_source is ControlSource.SHIFTED
    assert plan.accel_mps2 == pytest.approx(first.nmpc.inputs[1, 0])


def test_several_compiled_solvers_live_side_by_side_in_one_process(caplog):
    solvers = [Nmpc(VEH, NmpcParams(backend="fatrop_c")) for _ in range(3)]
    assert [s.backend for s in solvers] == ["fatrop_c"] * 3
    assert not any("compiled NMPC unavailable" in r.message for r in caplog.records)
    x0 = np.array([0.0, -1.75, 0.0, 10.0])
    u0 = np.zeros(2)  # explicit: by default a solve starts from its own last u_0
    first = solvers[0].solve(x0, np.array([10.0, -1.0, 0.0, 10.0]), [], D_BOUNDS, u0)
    other = solvers[1].solve(x0, np.array([10.0, 0.5, 0.0, 12.0]), [], D_BOUNDS, u0)
    again = solvers[0].solve(x0, np.array([10.0, -1.0, 0.0, 10.0]), [], D_BOUNDS, u0)
    assert first.ok and other.ok and again.ok
    np.testing.assert_allclose(first.states, again.states, atol=1e-6)  # no shared state
    assert not np.allclose(first.states, other.states)


def test_an_ego_inside_an_obstacle_is_planned_out_at_least_as_fast_as_its_escape_path():
    # a plant that is not the NMPC's model can drift over a boundary the last plan rode
    # along; the solve must stay feasible and steer out, not fail until the brake fallback,
    # nor follow the car's heading in deeper
    nmpc = Nmpc(VEH, PAR)
    lead = RoadVehicle("lead", 0.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    obs = ellipse_for(lead, VEH, PAR)
    x0 = np.array([1.5, 0.55, -0.05, 10.0])  # cutting in ahead of the lead, just inside
    u_prev = np.array([0.0, -0.02])
    assert ellipse_value(obs, 0, PAR.step_s, x0[0], x0[1], PAR.ellipse_order) < 0.0
    res = nmpc.solve(x0, np.array([40.0, -1.75, 0.0, 10.0]), [obs], D_BOUNDS, u_prev=u_prev)
    assert res.ok
    lb = obstacle_bounds(x0, u_prev, [obs], VEH, PAR)[0]
    g = [ellipse_value(obs, k, PAR.step_s, res.states[k, 0], res.states[k, 1],
                       PAR.ellipse_order) for k in range(1, PAR.horizon_steps + 1)]
    assert np.all(np.array(g) >= lb - 1e-5)
    assert g[-1] > g[0]  # on the way out
    # outside every obstacle the bounds stay 0
    far = np.array([-30.0, -1.75, 0.0, 10.0])
    assert not obstacle_bounds(far, u_prev, [obs], VEH, PAR).any()


def test_the_nlp_and_its_derivatives_stay_finite_outside_the_variable_bounds():
    # FATROP's iterates may leave the variable bounds (negative speed, steering past its
    # limit), and after one NaN in the cost or its derivatives its restoration phase never
    # returns: every term must be finite wherever an iterate can go
    import casadi as ca

    nmpc = Nmpc(VEH, PAR)
    m = 2
    nlp = nmpc._nlp(m)
    x, p = nlp["x"], nlp["p"]
    lam_sym = ca.SX.sym("lam_g", nlp["g"].numel())
    lag = nlp["f"] + ca.dot(lam_sym, nlp["g"])
    fun = ca.Function("nlp", [x, p, lam_sym],
                      [nlp["f"], nlp["g"], ca.gradient(nlp["f"], x), ca.jacobian(nlp["g"], x),
                       ca.hessian(lag, x)[0]])
    rng = np.random.default_rng(3)
    lead = RoadVehicle("lead", 12.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    car = RoadVehicle("car", 60.0, 1.75, math.pi, 20.0, 4.5, 1.8, Direction.ONCOMING)
    obs = [ellipse_for(v, VEH, PAR) for v in (lead, car)]
    slots = next(s for s in nmpc._slots if s.m == m)
    n_w = x.numel()
    for trial in range(200):
        # the plan w (x_0 the solver's parameter, the rest its variables), all of it random
        plan = rng.normal(0.0, 1.0, n_w + N_AUG) * rng.choice([0.1, 1.0, 10.0, 100.0])
        if trial % 2 == 0:  # speeds below zero, down to -50 m/s
            speeds = plan[StateIndex.V::nmpc._stride]
            plan[StateIndex.V::nmpc._stride] = -rng.uniform(0.0, 50.0, len(speeds))
        par = nmpc._params(slots, plan[:N_AUG], np.array([40.0, -1.75, 0.0, 10.0]), obs)
        out = fun(plan[N_AUG:], par, rng.normal(0.0, 1.0, nlp["g"].numel()))
        for value in out:
            assert np.all(np.isfinite(np.asarray(ca.DM(value)))), trial


def _footprint(x_m: float, y_m: float, psi_rad: float, length_m: float, width_m: float):
    import shapely

    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return shapely.Polygon([(x_m + c * dx - s * dy, y_m + s * dx + c * dy)
                            for dx, dy in ((length_m / 2, width_m / 2),
                                           (-length_m / 2, width_m / 2),
                                           (-length_m / 2, -width_m / 2),
                                           (length_m / 2, -width_m / 2))])


def _touching_boundary_points(params: NmpcParams, veh: RoadVehicle, ego: VehicleParams,
                              headings: tuple[float, ...]) -> int:
    """Ego centres on the ellipse's boundary, one per ray from the obstacle centre and
    heading: how many of those footprints touch the obstacle's?"""
    obs = ellipse_for(veh, ego, params)
    other = _footprint(veh.s_m, veh.d_m, veh.psi_rad, veh.length_m, veh.width_m)
    touching = 0
    for psi in headings:
        for theta in np.linspace(0.0, 2.0 * math.pi, 120, endpoint=False):
            lo, hi = 0.0, 40.0  # [m] along the ray: inside at lo, outside at hi
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                x, y = veh.s_m + mid * math.cos(theta), veh.d_m + mid * math.sin(theta)
                if ellipse_value(obs, 0, 0.1, x, y, params.ellipse_order, psi) < 0.0:
                    lo = mid
                else:
                    hi = mid
            x, y = veh.s_m + hi * math.cos(theta), veh.d_m + hi * math.sin(theta)
            touching += _footprint(x, y, psi, ego.length_m, ego.width_m).intersects(other)
    return touching


@pytest.mark.parametrize("length_m, width_m", [(4.5, 1.8), (10.9, 2.19)])
def test_an_ego_turned_against_an_obstacle_stays_off_it_anywhere_outside_its_ellipse(
        length_m, width_m):
    # cutting in ahead of a car or an abort back behind it turn the ego by 0.1-0.4 rad;
    # the authors' padding assumes it aligned, and its corner reached into a truck
    ego = replace(VEH, length_m=5.18, width_m=1.83)
    veh = RoadVehicle("lead", 0.0, -1.75, 0.0, 8.0, length_m, width_m, Direction.SAME)
    headings = (-0.4, -0.2, 0.2, 0.4)  # [rad]
    assert _touching_boundary_points(PAR, veh, ego, headings) == 0
    aligned = replace(PAR, turned_footprint=False)
    assert _touching_boundary_points(aligned, veh, ego, headings) > 0


def test_fatrop_starts_from_its_own_multipliers_so_only_the_primal_guess_carries_over():
    """What docs/performance.md relies on: FATROP (as CasADi ships it) initialises its
    multipliers itself, so the warm start's lam_x0 / lam_g0 change nothing: a closed loop
    solved with them passed as IPOPT gets them and one with them zeroed before every solve
    take the same iterations and plans. If this fails, FATROP has learnt a dual warm start
    (the solve's 2-iteration floor at the default solver_tol may go), and Nmpc must pass it
    the multipliers again (nmpc._DUAL_WARM_START)."""
    params = replace(PAR, backend="fatrop")

    def loop(zero_duals: bool) -> tuple[list[int], list[np.ndarray]]:
        nm = Nmpc(VEH, params)
        nm._dual_backends = frozenset({"fatrop"})  # keep and pass them, as for IPOPT
        x = np.array([0.0, -0.6, 0.0, 10.0])
        iterations, inputs = [], []
        for _ in range(25):
            if zero_duals and nm._warm is not None:
                nm._warm["lam_x0"] = np.zeros_like(nm._warm["lam_x0"])
                nm._warm["lam_g_full"] = np.zeros_like(nm._warm["lam_g_full"])
            res = nm.solve(x, np.array([x[0] + 10.0, -1.75, 0.0, 10.0]), [], D_BOUNDS)
            assert res.ok
            iterations.append(res.iterations)
            inputs.append(res.inputs[0])
            x = step(x, res.inputs[0], VEH, PAR.step_s, substeps=4)
        return iterations, inputs

    warm_iterations, warm_inputs = loop(False)
    cold_iterations, cold_inputs = loop(True)
    # and Nmpc's own FATROP, which keeps no multipliers, plans the same
    nm = Nmpc(VEH, params)
    x = np.array([0.0, -0.6, 0.0, 10.0])
    for k in range(25):
        res = nm.solve(x, np.array([x[0] + 10.0, -1.75, 0.0, 10.0]), [], D_BOUNDS)
        assert nm._warm is not None and "lam_x0" not in nm._warm
        assert res.iterations == warm_iterations[k]
        assert np.array_equal(res.inputs[0], warm_inputs[k])
        x = step(x, res.inputs[0], VEH, PAR.step_s, substeps=4)
    assert min(warm_iterations) >= 2 and warm_iterations == cold_iterations
    assert all(np.array_equal(a, b) for a, b in zip(warm_inputs, cold_inputs))


def _pull_out(params: NmpcParams, steps_in_lane: int = 5):
    """Follow a slower lead in lane for a few solves, then pull out (the reference jumps
    3.5 m across, as the FSM's O does): the pull-out solve's result and its Nmpc."""
    nm = Nmpc(VEH, params)
    x = np.array([0.0, -1.75, 0.0, 10.0])
    for k in range(steps_in_lane + 1):
        lead = RoadVehicle("lead", 30.0 + 0.8 * k, -1.75, 0.0, 8.0, 4.5, 1.8, Direction.SAME)
        y_ref = -1.75 if k < steps_in_lane else 1.75
        res = nm.solve(x, np.array([x[0] + 20.0, y_ref, 0.0, 10.0]),
                       [ellipse_for(lead, VEH, params)], D_BOUNDS)
        assert res.ok, res.solver_message
        if k < steps_in_lane:
            x = step(x, res.inputs[0], VEH, params.step_s, substeps=4)
    return res, nm


def test_the_guess_after_a_jump_is_a_rollout_of_the_model_within_every_limit(nmpc):
    """The feedback rollout that may start a solve after a jump: x_{k+1} = F(x_k, u_k)
    exactly (the NMPC's model, so the guess has no dynamics gap), the previous-input entries
    are the inputs before, and the inputs, jerk, steering rate, lateral acceleration and
    speed stay within their bounds, also where the feedback asks for more (a 5 m jump at a
    steering angle already turned the other way, and twice the speed)."""
    x0 = np.array([0.0, -1.75, 0.05, 12.0])
    u_prev = np.array([-2.0, -0.05])
    x0_aug = np.concatenate([x0, u_prev])
    x_ref = np.array([30.0, 3.25, 0.0, 24.0])
    limits = motion_limits(VEH)
    lo, hi = path_bounds(x0, u_prev, limits, VEH, PAR.horizon_steps, PAR.step_s)
    w = nmpc._rollout(x0_aug, lambda k, x: nmpc._towards(x, x_ref), lo, hi)
    stride = N_AUG + 2
    n, dt = PAR.horizon_steps, PAR.step_s
    np.testing.assert_array_equal(w[:N_AUG], x0_aug)
    tol = 1e-12
    rates = []
    for k in range(n):
        xk, uk = w[k * stride:k * stride + 4], w[k * stride + N_AUG:(k + 1) * stride]
        prev = w[k * stride + 4:k * stride + N_AUG]
        nxt = w[(k + 1) * stride:(k + 1) * stride + N_AUG]
        np.testing.assert_array_equal(nxt[:4], step_floats(xk, (uk[0], uk[1]), VEH, dt, 1))
        np.testing.assert_array_equal(nxt[AugIndex.A_PREV:], uk)
        assert VEH.a_min_mps2 - tol <= uk[InputIndex.A] <= VEH.a_max_mps2 + tol
        assert abs(uk[InputIndex.DELTA]) <= VEH.delta_max_rad + tol
        jerk = (uk[InputIndex.A] - prev[InputIndex.A]) / dt
        rate = (uk[InputIndex.DELTA] - prev[InputIndex.DELTA]) / dt
        assert lo[k, PathRow.JERK] - 1e-9 <= jerk <= hi[k, PathRow.JERK] + 1e-9
        assert abs(rate) <= hi[k, PathRow.STEER_RATE] + 1e-9
        v_end = xk[StateIndex.V] + uk[InputIndex.A] * dt
        for v, row in ((xk[StateIndex.V], PathRow.LAT_START), (v_end, PathRow.LAT_END)):
            assert abs(lat_accel_mps2(v, uk[InputIndex.DELTA], VEH)) <= hi[k, row] + 1e-9
        assert VEH.v_min_mps - tol <= nxt[StateIndex.V] <= VEH.v_max_mps + tol
        rates.append(rate)
    # the limits bound it: the steering turns at the rate limit towards the far reference
    assert max(rates) == pytest.approx(VEH.steer_rate_max_radps)
    assert w[-N_AUG + StateIndex.Y] > x0[StateIndex.Y]


def test_the_guess_cost_is_the_nlps_cost(nmpc):
    """The criterion that picks a guess weighs it with the NLP's own cost: at a solution it
    equals the cost the solver reports (a change to the cost that misses the copy fails)."""
    nmpc.reset()
    x0 = np.array([0.0, -1.2, 0.03, 9.0])
    x_ref = np.array([20.0, -1.75, 0.0, 12.0])
    res = nmpc.solve(x0, x_ref, [], D_BOUNDS)
    assert res.ok
    prev = np.zeros(2)
    w = []
    for k in range(PAR.horizon_steps):
        w += [res.states[k], prev, res.inputs[k]]
        prev = res.inputs[k]
    w = np.concatenate(w + [res.states[-1], prev])
    assert nmpc._guess_cost(w, x_ref) == pytest.approx(res.cost, rel=1e-9)


def test_a_pull_out_starts_from_the_rollout_in_fewer_iterations_at_the_same_optimum():
    """The reference jumps to the other lane: from the shifted lane-keeping plan FATROP takes
    several times the iterations it takes from the feedback rollout (the guess the jump
    selects), and the two starts reach the same plan within the solver's tolerance."""
    params = replace(PAR, backend="fatrop")
    shifted_only = replace(params, guess_jump_d_m=math.inf, guess_jump_v_mps=math.inf)
    res, nm = _pull_out(params)
    ref, _ = _pull_out(shifted_only)
    assert res.iterations * 2 <= ref.iterations, (res.iterations, ref.iterations)
    np.testing.assert_allclose(res.states, ref.states, atol=1e-4)
    np.testing.assert_allclose(res.inputs, ref.inputs, atol=1e-4)


def test_the_guess_is_reconsidered_only_after_a_jump(nmpc):
    """The choice between the shifted plan and the rollout (two rollouts and two merits) is
    made at a cold start and after a jump only: the reference moving across by more than
    guess_jump_d_m or in speed by more than guess_jump_v_mps, other motion limits, or another
    obstacle count; not while the reference moves a little each step."""
    calls: list[int] = []
    choose = nmpc._better_guess

    def counted(*args, **kwargs):
        calls.append(1)
        return choose(*args, **kwargs)

    nmpc.reset()
    nmpc._better_guess = counted
    lead = RoadVehicle("lead", 40.0, -1.75, 0.0, 8.0, 4.5, 1.8, Direction.SAME)
    abort = motion_limits(VEH, abort=True)
    steps = [  # (reference d, reference v, limits, obstacles, reconsidered)
        (-1.75, 10.0, None, [], True),  # cold start
        (-1.75, 10.0, None, [], False),
        (-1.55, 10.4, None, [], False),  # within 0.3 m and 0.6 m/s
        (-1.75, 10.0, None, [], False),
        (-0.75, 10.0, None, [], True),  # 1 m across
        (-0.75, 11.0, None, [], True),  # 1 m/s faster
        (-0.75, 11.0, abort, [], True),  # A's limits
        (-0.75, 11.0, abort, [lead], True),  # a car appears
        (-0.75, 11.0, abort, [lead], False),
    ]
    try:
        x = np.array([0.0, -1.75, 0.0, 10.0])
        for d_ref, v_ref, limits, cars, reconsidered in steps:
            before = len(calls)
            res = nmpc.solve(x, np.array([x[0] + 20.0, d_ref, 0.0, v_ref]),
                             [ellipse_for(c, VEH, PAR) for c in cars], D_BOUNDS,
                             limits=limits)
            assert res.ok, res.solver_message
            assert (len(calls) > before) == reconsidered, (d_ref, v_ref, limits, cars)
            x = step(x, res.inputs[0], VEH, PAR.step_s, substeps=4)
    finally:
        del nmpc._better_guess
        nmpc.reset()


def test_a_cold_start_from_the_rollout_reaches_the_coasting_starts_optimum_sooner():
    """The first solve (no warm start) with the reference 3.5 m across and 5 m/s faster: the
    feedback rollout the cold start picks takes fewer interpreted-FATROP iterations than
    coasting straight, and both reach the same plan within the solver's tolerance."""
    params = replace(PAR, backend="fatrop")
    x0 = np.array([0.0, -1.75, 0.0, 5.0])
    x_ref = np.array([20.0, 1.75, 0.0, 10.0])
    lead = RoadVehicle("lead", 25.0, -1.75, 0.0, 5.0, 4.5, 1.8, Direction.SAME)
    obstacles = [ellipse_for(lead, VEH, params)]
    picked = Nmpc(VEH, params).solve(x0, x_ref, obstacles, D_BOUNDS)
    coasting = Nmpc(VEH, params)
    coasting._better_guess = lambda guess, *args: guess  # type: ignore[method-assign]
    coasted = coasting.solve(x0, x_ref, obstacles, D_BOUNDS)
    assert picked.ok and coasted.ok
    assert picked.iterations < coasted.iterations, (picked.iterations, coasted.iterations)
    np.testing.assert_allclose(picked.states, coasted.states, atol=1e-4)
    np.testing.assert_allclose(picked.inputs, coasted.inputs, atol=1e-4)
