"""The same scenario and seed give the same run, byte for byte apart from wall-time fields."""

import json

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, default_scenario_path, load_scenario

pytestmark = pytest.mark.sumo

WALL_TIME_KEYS = {"wall_time_s", "realtime_factor", "step_ms"}
WALL_TIME_NMPC_KEYS = {"median_ms", "p95_ms", "max_ms"}


def _strip_wall_time(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in WALL_TIME_KEYS}
    out["nmpc"] = {k: v for k, v in summary["nmpc"].items() if k not in WALL_TIME_NMPC_KEYS}
    return out


def _run(tmp_path, name: str, seed: int):
    scenario = apply_overrides(load_scenario(default_scenario_path()), [
        "scenario.duration_s=20", "oncoming.flow_veh_per_hour=400", "oncoming.prefill=true",
        "same_direction.flow_veh_per_hour=200"])
    out = tmp_path / name
    run_scenario(scenario, seed=seed, out_dir=out)
    return out


def test_the_same_seed_gives_byte_identical_results_apart_from_wall_time(tmp_path):
    a, b = _run(tmp_path, "a", 7), _run(tmp_path, "b", 7)
    sa = json.loads((a / "summary.json").read_text())
    sb = json.loads((b / "summary.json").read_text())
    assert json.dumps(_strip_wall_time(sa), sort_keys=True) == json.dumps(
        _strip_wall_time(sb), sort_keys=True)
    assert (a / "trajectory.csv").read_bytes() == (b / "trajectory.csv").read_bytes()


def test_another_seed_gives_other_traffic(tmp_path):
    a, c = _run(tmp_path, "a", 7), _run(tmp_path, "c", 8)
    assert (a / "trajectory.csv").read_bytes() != (c / "trajectory.csv").read_bytes()
