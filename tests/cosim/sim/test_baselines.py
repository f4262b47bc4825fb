"""Baselines and ablations: SUMO's own driver on the ego, and the planner switches."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

import pytest

from cosim.sim.runner import NO_MANEUVER, run_scenario
from cosim.sim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    from_dict,
    planner_config,
)

Overridden = Callable[..., Scenario]


@pytest.fixture
def paper(paper_scenario: Scenario) -> Overridden:
    """``paper("section.key=value", ...)``: the paper scenario with those overrides."""
    return lambda *overrides: apply_overrides(paper_scenario, list(overrides))


def test_ablations_map_onto_the_planner_config(paper: Overridden) -> None:
    assert planner_config(paper()).behaviour.abort is True
    assert planner_config(paper("planner.abort=false")).behaviour.abort is False
    assert planner_config(paper()).intermediate_reference is True
    assert planner_config(
        paper("planner.intermediate_reference=false")).intermediate_reference is False
    assert planner_config(paper()).behaviour.full_lane_change is False
    assert planner_config(paper("planner.full_lane_change=true")).behaviour.full_lane_change


def test_sumo_driver_validation(paper: Overridden) -> None:
    with pytest.raises(ScenarioError, match=r"ego\.driver: expected one of"):
        paper("ego.driver=human")
    with pytest.raises(ScenarioError, match=r"ego\.sumo_type: unknown vType 'nope'"):
        paper("ego.driver=sumo", "ego.sumo_type=nope")
    assert paper("ego.driver=sumo").ego.sumo_type == "ego_sumo"


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.sumo
def test_sumo_driver_overtakes_a_slow_lead_and_is_measured_like_the_planner(
        tmp_path: Path) -> None:
    sc = from_dict({
        "scenario": {"name": "sumo_pass", "duration_s": 30.0},
        "ego": {"driver": "sumo", "desired_speed_mps": 10.0, "start_speed_mps": 5.0},
        "lead": {"speed_mps": 5.0, "start_gap_m": 40.0},
    })
    d = run_scenario(sc, out_dir=tmp_path).to_dict()
    assert d["driver"] == "sumo" and d["maneuvers"] == []
    assert d["lane_passes"]["completed"] >= 1 and d["lane_passes"]["aborted"] == 0
    assert (d["overtakes_started"], d["overtakes_completed"], d["aborts"]) == (
        d["lane_passes"]["started"], d["lane_passes"]["completed"], d["lane_passes"]["aborted"])
    assert d["collisions"] == 0 and d["time_in_opposite_lane_s"] > 2.0
    assert 2.0 < d["max_intrusion_m"] < 3.5  # a full lane change: the centre on the other lane
    assert d["nmpc"]["backend"] is None and d["nmpc"]["solves"] == 0
    assert d["max_abs_accel_mps2"] <= 4.5 + 1e-6  # SUMO's own limits (accel 2.6, decel 4.5)
    assert d["max_lat_accel_mps2"] is not None and d["max_lat_accel_mps2"] > 0.1
    rows = _rows(tmp_path / "trajectory.csv")
    assert {r["maneuver"] for r in rows} == {NO_MANEUVER}
    assert {r["control_source"] for r in rows} == {"sumo"}
    assert all(r["v_ref_mps"] == "" for r in rows)
    ys = [float(r["y_m"]) for r in rows]
    assert max(ys) > 1.0  # it drove on the opposite lane, continuously (lanechange.duration)
    assert max(abs(b - a) for a, b in zip(ys, ys[1:])) < 0.5
    assert (tmp_path / "plans.npz").is_file() and (tmp_path / "vehicles.csv").is_file()


@pytest.mark.sumo
def test_without_the_intermediate_reference_the_nmpc_gets_p_ref(tmp_path: Path,
                                                                paper: Overridden) -> None:
    sc = paper("planner.intermediate_reference=false", "scenario.duration_s=12")
    d = run_scenario(sc, out_dir=tmp_path).to_dict()
    assert d["nmpc"]["failures"] == 0
    rows = _rows(tmp_path / "trajectory.csv")
    assert all(r["p_interim_x_m"] == r["p_ref_x_m"] and r["p_interim_y_m"] == r["p_ref_y_m"]
               for r in rows)
    assert "O" in [m["state"] for m in d["maneuvers"]]
