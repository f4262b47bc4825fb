"""The paper's speed claim: the same default parameters complete an overtake without
collision with the lead at 5, 10, 15 and 20 m/s (sumo_scenarios/speed_range.toml)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cosim.sim.runner import run_scenario
from cosim.studies.sweep import load_sweep_spec
from overtake.config import VehicleParams

SPEC = Path(__file__).resolve().parents[3] / "sumo_scenarios" / "speed_range.toml"


def test_the_spec_has_one_scenario_per_lead_speed() -> None:
    spec = load_sweep_spec(SPEC)
    speeds = [p.scenario.lead.speed_mps for p in spec.points]
    assert speeds == [5.0, 10.0, 15.0, 20.0]
    assert all(p.scenario.ego.desired_speed_mps > p.scenario.lead.speed_mps
               for p in spec.points)
    assert all(p.scenario.oncoming.flow_veh_per_hour == 0 and not p.scenario.vehicles
               for p in spec.points)


@pytest.mark.sumo
@pytest.mark.parametrize("index", [0, 1, 2, 3], ids=["lead5", "lead10", "lead15", "lead20"])
def test_the_ego_completes_the_overtake_at_every_speed(index: int) -> None:
    scenario = load_sweep_spec(SPEC).points[index].scenario
    d = run_scenario(scenario).to_dict()
    states = [m["state"] for m in d["maneuvers"]]
    assert states == ["L", "F", "O", "L"]
    assert d["overtakes_completed"] == 1 and d["aborts"] == 0
    assert d["lane_passes"] == {"started": 1, "completed": 1, "aborted": 0}
    assert d["collisions"] == 0 and d["sumo_collisions"]["ego"] == 0
    assert d["min_distance_m"] > 0.2 and d["nmpc"]["failures"] == 0
    assert d["maneuvers"][-1]["t_start"] < d["sim_time_s"] - 3.0  # back in lane in time
    # drivable motion (no abort here): the comfort limits throughout, no emergency step
    v = VehicleParams()
    assert d["max_lat_accel_mps2"] <= v.lat_accel_max_mps2 + 1e-3
    assert d["max_abs_jerk_mps3"] <= v.jerk_max_mps3 + 1e-3
    assert d["max_steer_rate_radps"] <= v.steer_rate_max_radps + 1e-3
    assert d["emergency_brake_steps"] == 0 and d["emergency_plan_steps"] == 0
