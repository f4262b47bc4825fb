"""Fault injection ([faults]): each fault is applied, counted, seeded on its own stream, and the
real planner keeps running under all of them."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cosim.cli import main
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    from_dict,
)
from overtake.config import PlannerConfig
from overtake.fsm import Maneuver
from overtake.snapshot import Snapshot


class RecordingPlanner:
    """Lane keeping at a ramp of accelerations; records what it was given."""

    def __init__(self, config: PlannerConfig) -> None:
        self.snapshots: list[Snapshot] = []
        self.discards: list[bool] = []

    def step(self, snap: Snapshot, discard_solve: bool = False) -> Any:
        self.snapshots.append(snap)
        self.discards.append(discard_solve)
        k = len(self.snapshots)
        return SimpleNamespace(
            accel_mps2=0.01 * k, steer_rad=0.0, maneuver=Maneuver.LANE_KEEP,
            p_ref_xy=(0.0, 0.0), p_interim_xy=(0.0, 0.0), v_ref_mps=10.0,
            nmpc=SimpleNamespace(ok=not discard_solve, solve_time_ms=0.1))


def _scenario(**faults: Any) -> Scenario:
    return from_dict({
        "scenario": {"name": "faults", "duration_s": 5.0},
        "ego": {"start_speed_mps": 8.0},
        "lead": {"speed_mps": 5.0, "start_gap_m": 30.0},
        "vehicles": [{"id": "onc", "direction": "oncoming", "start_s_m": 180.0,
                      "speed_mps": 10.0, "ignores_traffic": True}],
        "oncoming": {"flow_veh_per_hour": 600.0, "speed_mean_mps": 15.0, "prefill": True},
        "faults": faults,
    })


def _run(tmp: Path, name: str, **faults: Any) -> tuple[dict, RecordingPlanner, Path]:
    planners: list[RecordingPlanner] = []

    def factory(config: PlannerConfig) -> RecordingPlanner:
        planners.append(RecordingPlanner(config))
        return planners[-1]

    out = tmp / name
    summary = run_scenario(_scenario(**faults), out_dir=out, planner_factory=factory)
    return summary.to_dict(), planners[0], out


def _truth(out: Path) -> dict[tuple[str, str], dict[str, str]]:
    with (out / "vehicles.csv").open() as f:
        return {(r["time_s"], r["id"]): r for r in csv.DictReader(f)}


@pytest.mark.sumo
def test_each_fault_is_applied_and_counted(tmp_path: Path) -> None:
    clean, clean_planner, clean_out = _run(tmp_path, "clean")
    assert clean["faults"] == {"nmpc_discarded": 0, "noisy_observations": 0, "dropouts": 0,
                               "actuation_delay_steps": 0}
    n_seen = sum(len(s.vehicles) for s in clean_planner.snapshots)

    d, p, _ = _run(tmp_path, "nmpc", nmpc_failure_rate=0.3)
    assert d["faults"]["nmpc_discarded"] == sum(p.discards) > 5
    assert d["nmpc"]["failures"] == d["faults"]["nmpc_discarded"]

    d, p, out = _run(tmp_path, "noise", position_noise_m=0.5, speed_noise_mps=0.5)
    assert d["faults"]["noisy_observations"] == n_seen
    truth = _truth(out)
    errors = []
    for snap in p.snapshots:
        for v in snap.vehicles:
            real = truth[(f"{snap.time_s:.4f}", v.vehicle_id)]
            errors.append((v.x_m - float(real["x_m"]), v.v_mps - float(real["v_mps"])))
    err = np.array(errors)
    assert 0.3 < np.std(err[:, 0]) < 0.7 and 0.3 < np.std(err[:, 1]) < 0.7

    d, p, _ = _run(tmp_path, "dropout", dropout_rate=0.5)
    kept = sum(len(s.vehicles) for s in p.snapshots)
    assert d["faults"]["dropouts"] == n_seen - kept
    assert 0.3 * n_seen < d["faults"]["dropouts"] < 0.7 * n_seen

    d, p, out = _run(tmp_path, "delay", actuation_delay_steps=3)
    assert d["faults"]["actuation_delay_steps"] == 3
    plans = np.load(out / "plans.npz")
    planned, applied = plans["planned_u"][:, 0], _column(out, "accel_mps2")
    assert np.array_equal(applied[:3], np.zeros(3))  # nothing planned yet: coast
    assert np.array_equal(applied[3:], planned[:-3])


def _column(out: Path, key: str) -> np.ndarray:
    with (out / "trajectory.csv").open() as f:
        return np.array([float(r[key]) for r in csv.DictReader(f)])


@pytest.mark.sumo
def test_faults_do_not_change_the_traffic_and_are_reproducible(tmp_path: Path) -> None:
    _, _, clean = _run(tmp_path, "clean")
    a, _, faulty = _run(tmp_path, "a", position_noise_m=1.0, dropout_rate=0.2,
                        nmpc_failure_rate=0.2)
    b, _, _ = _run(tmp_path, "b", position_noise_m=1.0, dropout_rate=0.2,
                   nmpc_failure_rate=0.2)
    assert a["faults"] == b["faults"]

    def oncoming(out: Path) -> dict:  # the ego keeps its lane: the oncoming traffic is free
        return {k: v for k, v in _truth(out).items() if v["direction"] == "oncoming"}

    assert oncoming(clean) == oncoming(faulty)
    assert len({k[1] for k in oncoming(clean)}) >= 10  # flow cars really came


@pytest.mark.sumo
def test_the_real_planner_keeps_running_under_every_fault(paper_scenario: Scenario) -> None:
    sc = apply_overrides(paper_scenario, [
        "scenario.duration_s=20", "faults.nmpc_failure_rate=0.1", "faults.position_noise_m=0.2",
        "faults.speed_noise_mps=0.2", "faults.dropout_rate=0.05",
        "faults.actuation_delay_steps=1",
    ])
    d = run_scenario(sc).to_dict()
    assert d["sim_time_s"] == pytest.approx(20.0)
    f = d["faults"]
    assert f["nmpc_discarded"] > 0 and f["noisy_observations"] > 0 and f["dropouts"] > 0
    assert d["nmpc"]["failures"] >= f["nmpc_discarded"]
    assert math.isfinite(d["min_distance_m"])
    assert "F" in [m["state"] for m in d["maneuvers"]]


@pytest.mark.sumo
def test_a_vehicle_missed_for_a_step_or_two_is_not_taken_for_gone(
        paper_scenario: Scenario) -> None:
    """A fifth of the perceived vehicle-steps dropped at random: the planner holds a vehicle
    it has lost for up to half a second (Planner._held), so the paper scenario keeps its
    timeline. Before, a missed step of the lead in O ended the pass as "nothing left to pass"
    and a missed oncoming car opened the road: 12 passes started, 11 "completed"."""
    clean = run_scenario(paper_scenario).to_dict()
    lossy = run_scenario(apply_overrides(paper_scenario, ["faults.dropout_rate=0.2"])).to_dict()
    assert lossy["faults"]["dropouts"] > 100
    assert [m["state"] for m in lossy["maneuvers"]] == [m["state"] for m in clean["maneuvers"]]
    assert (lossy["overtakes_started"], lossy["overtakes_completed"], lossy["aborts"]) == (
        clean["overtakes_started"], clean["overtakes_completed"], clean["aborts"])
    assert lossy["collisions"] == 0


@pytest.mark.parametrize(("override", "key"), [
    ("faults.nmpc_failure_rate=1.5", "faults.nmpc_failure_rate"),
    ("faults.dropout_rate=-0.1", "faults.dropout_rate"),
    ("faults.position_noise_m=-1", "faults.position_noise_m"),
    ("faults.actuation_delay_steps=1.5", "faults.actuation_delay_steps"),
    ("faults.jitter=1", "faults.jitter"),
])
def test_bad_fault_values_name_the_key(override: str, key: str,
                                       paper_scenario: Scenario) -> None:
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        apply_overrides(paper_scenario, [override])


def test_faults_need_the_planner_driver(paper_scenario: Scenario) -> None:
    with pytest.raises(ScenarioError, match=r"faults\.dropout_rate: .*ego\.driver"):
        apply_overrides(paper_scenario, ["ego.driver=sumo", "faults.dropout_rate=0.1"])


def test_cli_bad_fault_is_exit_2_and_writes_nothing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["run", "--out", str(out), "--set", "faults.dropout_rate=2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "faults.dropout_rate" in err and err.count("\n") == 1
    assert not out.exists()
