"""The paper scenario end to end in SUMO, with the real planner (about 3 s)."""

import csv

import numpy as np
import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides
from overtake.config import VehicleParams

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def paper_out(tmp_path_factory, paper_scenario):
    out = tmp_path_factory.mktemp("paper")
    return out, run_scenario(paper_scenario, out_dir=out).to_dict()


@pytest.fixture(scope="module")
def paper_run(paper_out):
    return paper_out[1]


def test_the_ego_follows_overtakes_aborts_follows_overtakes_again_and_keeps_its_lane(paper_run):
    assert [m["state"] for m in paper_run["maneuvers"]] == ["L", "F", "O", "A", "F", "O", "L"]
    # the scripted timeline (sumo_scenarios/paper_overtake_abort.toml): the abort comes while
    # the ego is still mostly in its lane, the second pass after onc_hold has gone by
    starts = {(m["state"], i): m["t_start"] for i, m in enumerate(paper_run["maneuvers"])}
    assert starts[("O", 2)] == pytest.approx(10.4, abs=0.5)
    assert 0.3 <= starts[("A", 3)] - starts[("O", 2)] <= 1.5
    assert starts[("O", 5)] == pytest.approx(23.5, abs=1.0)
    assert paper_run["overtakes_started"] == 2
    assert paper_run["overtakes_completed"] == 1
    assert paper_run["aborts"] == 1
    # the abort came from perception (onc_abort in view), the completed pass as predicted
    first, second = paper_run["passes"]
    assert (first["outcome"], first["conflict_visible"]) == ("aborted", True)
    assert paper_run["aborts_without_visible_conflict"] == 0
    assert second["outcome"] == "completed" and second["vehicles_overtaken"] == 1
    assert second["actual_duration_s"] == pytest.approx(second["predicted_duration_s"], rel=0.1)


def test_the_paper_scenario_has_no_collision_and_keeps_a_gap(paper_run):
    assert paper_run["collisions"] == 0
    assert paper_run["sumo_collisions"]["ego"] == 0
    assert paper_run["min_distance_m"] > 0.2
    assert paper_run["min_ttc_oncoming_s"] is None or paper_run["min_ttc_oncoming_s"] > 1.0


def test_the_paper_scenario_commands_stay_inside_the_vehicle_limits(paper_run):
    v = VehicleParams()
    assert paper_run["max_abs_accel_mps2"] <= max(-v.a_min_mps2, v.a_max_mps2) + 1e-6
    assert paper_run["max_abs_steer_rad"] <= v.delta_max_rad + 1e-6
    assert paper_run["nmpc"]["failures"] == 0


def test_the_pass_only_partly_intrudes_into_the_opposite_lane(paper_run):
    assert 0.0 < paper_run["max_intrusion_m"] < 3.5
    assert paper_run["time_in_opposite_lane_s"] > 0.0


def test_without_abort_the_ego_never_aborts_in_the_paper_scenario(paper_scenario):
    scenario = apply_overrides(paper_scenario, ["planner.abort=false", "scenario.duration_s=16"])
    summary = run_scenario(scenario).to_dict()
    assert summary["aborts"] == 0
    assert "A" not in [m["state"] for m in summary["maneuvers"]]
    assert summary["overtakes_started"] >= 1  # it did attempt the pass the abort would stop


def test_the_planned_motion_stays_within_the_drivable_limits(paper_out):
    """Per FSM state, from trajectory.csv: lateral acceleration v^2 tan(delta) / L and
    v * psi_dot at most 3 m/s^2 in L, F and O and 5 in A; jerk of the applied acceleration
    at most 5 m/s^3 in L, F and O and the abort's braking jerk in A; no emergency step."""
    out, summary = paper_out
    v = VehicleParams()
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    speed = np.array([float(r["v_mps"]) for r in rows])
    steer = np.array([float(r["steer_rad"]) for r in rows])
    accel = np.array([float(r["accel_mps2"]) for r in rows])
    psi = np.array([float(r["psi_rad"]) for r in rows])
    state = [r["maneuver"] for r in rows]
    dt = float(rows[1]["time_s"]) - float(rows[0]["time_s"])
    lat = np.abs(speed**2 * np.tan(steer) / v.wheelbase_m)
    dpsi = (np.diff(psi) + np.pi) % (2.0 * np.pi) - np.pi
    lat_yaw = np.abs(0.5 * (speed[1:] + speed[:-1]) * dpsi / dt)
    jerk = np.abs(np.diff(accel)) / dt
    tol = 1e-3
    for i in range(1, len(rows) - 1):
        limit = v.lat_accel_max_abort_mps2 if state[i] == "A" else v.lat_accel_max_mps2
        assert lat[i] <= limit + tol and lat_yaw[i] <= limit + tol, (i, state[i])
        jerk_limit = v.jerk_brake_abort_mps3 if "A" in (state[i], state[i - 1]) \
            else v.jerk_max_mps3
        assert jerk[i - 1] <= jerk_limit + tol, (i, state[i])
    assert {r["control_source"] for r in rows} == {"nmpc"}
    assert summary["emergency_brake_steps"] == 0 and summary["emergency_plan_steps"] == 0


def test_on_the_dynamic_plant_the_abort_returns_without_oscillation_or_failure(paper_scenario,
                                                                             tmp_path):
    # A 1 s horizon cannot see the steering the 0.3 rad/s limit still has to unwind after
    # it; before the NMPC's terminal cost accounted for that, the abort returned at -0.48
    # rad heading, overshot the lane centre to the road edge and oscillated across both lanes
    # on the dynamic plant (NMPC failures, steering jumps of emergency plans, 0 m gap)
    scenario = apply_overrides(paper_scenario, ["ego.plant=dynamic"])
    run = run_scenario(scenario, out_dir=tmp_path).to_dict()
    assert [m["state"] for m in run["maneuvers"]] == ["L", "F", "O", "A", "F", "O", "L"]
    assert run["collisions"] == 0 and run["sumo_collisions"]["ego"] == 0
    assert run["min_distance_m"] > 0.2
    assert run["nmpc"]["failures"] == 0
    assert run["emergency_plan_steps"] == 0 and run["emergency_brake_steps"] == 0
    assert run["max_steer_rate_radps"] <= VehicleParams().steer_rate_max_radps + 1e-6
    with open(tmp_path / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    # after the abort (A) ends, until the second pass: the ego stays in its lane, no swing
    # across it (lane centre -1.75 m, half a lane 1.75 m), and its heading stays moderate
    a_end = max(float(r["time_s"]) for r in rows if r["maneuver"] == "A")
    o2 = min(float(r["time_s"]) for r in rows
             if r["maneuver"] == "O" and float(r["time_s"]) > a_end)
    after = [r for r in rows if a_end < float(r["time_s"]) < o2]
    y = np.array([float(r["y_m"]) for r in after])
    psi = np.array([float(r["psi_rad"]) for r in after])
    assert np.abs(y + 1.75).max() < 0.6
    assert np.abs(psi).max() < 0.35
