"""Passes as rural traffic has them, closed loop in SUMO: the standard's pass at 50 mph
within its passing sight distance, and a column of slow cars passed in one manoeuvre."""

from typing import Any

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import from_dict

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

MPH = 0.44704  # [m/s]
PSD_50_MPH_M = 800 * 0.3048  # AASHTO Green Book 2011


def _run(raw: dict[str, Any]) -> dict[str, Any]:
    base: dict[str, Any] = {
        "scenario": {"name": "passing", "duration_s": 60.0},
        "oncoming": {"flow_veh_per_hour": 0.0},
        "same_direction": {"flow_veh_per_hour": 0.0},
    }
    base.update(raw)
    return run_scenario(from_dict(base)).to_dict()


def test_the_50_mph_pass_completes_within_the_standards_sight_distance():
    v, lead = 50 * MPH, 38 * MPH
    run = _run({
        "ego": {"desired_speed_mps": v, "start_speed_mps": lead},
        "lead": {"speed_mps": lead, "start_gap_m": 44.0},
        "perception": {"range_m": 1.1 * PSD_50_MPH_M},
        "planner": {"unseen_oncoming_speed_mps": v},
    })
    assert [m["state"] for m in run["maneuvers"]] == list("LFOL")
    assert run["aborts"] == 0 and run["aborts_without_visible_conflict"] == 0
    assert run["collisions"] == 0
    assert run["time_in_opposite_lane_s"] <= 12.0
    assert run["max_lat_accel_mps2"] <= 3.0 + 1e-3
    (record,) = run["passes"]
    assert record["outcome"] == "completed" and record["vehicles_overtaken"] == 1
    # the pass sigma_2 predicted is the pass the NMPC drove
    assert record["actual_duration_s"] == pytest.approx(record["predicted_duration_s"], rel=0.1)


def test_a_column_of_three_is_passed_in_one_manoeuvre():
    # three cars at 10 m/s, 15 and 20 m apart: neither gap holds the ego
    lead_s = 50.0 + 2.4 + 40.0 + 2.4
    run = _run({
        "scenario": {"name": "column", "duration_s": 60.0},
        "ego": {"desired_speed_mps": 15.0, "start_speed_mps": 10.0},
        "lead": {"speed_mps": 10.0, "start_gap_m": 40.0},
        "vehicles": [
            {"id": "c2", "direction": "same", "start_s_m": lead_s + 2.4 + 15.0 + 2.25,
             "speed_mps": 10.0, "ignores_traffic": True},
            {"id": "c3", "direction": "same", "start_s_m": lead_s + 2.4 + 15.0 + 4.5 + 20.0
             + 2.25, "speed_mps": 10.0, "ignores_traffic": True},
        ],
        "perception": {"range_m": 500.0},
    })
    assert [m["state"] for m in run["maneuvers"]] == list("LFOL")
    assert run["collisions"] == 0 and run["aborts"] == 0
    (record,) = run["passes"]
    assert record["outcome"] == "completed" and record["vehicles_overtaken"] == 3
