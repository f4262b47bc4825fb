"""The paper scenario end to end in SUMO, with the real planner (about 3 s)."""

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides
from overtake.config import VehicleParams

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory, paper_scenario):
    out = tmp_path_factory.mktemp("paper")
    return run_scenario(paper_scenario, out_dir=out).to_dict()


def test_the_ego_follows_overtakes_aborts_follows_overtakes_again_and_keeps_its_lane(paper_run):
    assert [m["state"] for m in paper_run["maneuvers"]] == ["L", "F", "O", "A", "F", "O", "L"]
    assert paper_run["overtakes_started"] == 2
    assert paper_run["overtakes_completed"] == 1
    assert paper_run["aborts"] == 1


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
