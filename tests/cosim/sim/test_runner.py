"""End-to-end runs with a tiny test-double planner (the real one is not needed here)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cosim.sim.runner import TRAJECTORY_COLUMNS, run_scenario
from cosim.sim.scenario import Scenario, from_dict
from overtake.config import PlannerConfig
from tests.helpers.lane_speed import LaneSpeedPlanner
from tests.helpers.loop_probe import frozen_counts_per_step

SUMMARY_KEYS = {
    "scenario", "seed", "sim_time_s", "wall_time_s", "realtime_factor", "end_reason",
    "collisions", "sumo_collisions", "overtakes_started", "overtakes_completed", "aborts",
    "maneuvers", "min_distance_m", "min_ttc_oncoming_s", "time_in_opposite_lane_s",
    "max_intrusion_m", "max_off_road_m", "intrusion_integral_m_s", "max_abs_accel_mps2",
    "max_abs_steer_rad",
    "nmpc", "step_ms", "driver", "lane_passes", "max_abs_jerk_mps3", "max_lat_accel_mps2",
    "faults", "collisions_at_fault", "max_steer_rate_radps", "plant", "max_side_slip_rad",
    "peak_tyre_utilisation", "emergency_brake_steps", "emergency_plan_steps", "passes",
    "aborts_without_visible_conflict",
}


def _scenario(**sections: Any) -> Scenario:
    raw: dict[str, Any] = {
        "scenario": {"name": "tiny", "duration_s": 6.0},
        "ego": {"start_speed_mps": 8.0},
        "lead": {"enabled": False},
    }
    raw.update(sections)
    return from_dict(raw)


@pytest.mark.sumo
def test_end_to_end_writes_contract_files(tmp_path: Path) -> None:
    sc = _scenario(
        lead={"enabled": True, "speed_mps": 5.0, "start_gap_m": 60.0},
        vehicles=[{"id": "far", "direction": "oncoming", "start_s_m": 2000.0, "speed_mps": 10.0}],
    )
    planners: list[LaneSpeedPlanner] = []

    def factory(config: PlannerConfig) -> LaneSpeedPlanner:
        planners.append(LaneSpeedPlanner(config))
        return planners[-1]

    summary = run_scenario(sc, out_dir=tmp_path / "out", planner_factory=factory)
    out = tmp_path / "out"
    data = json.loads((out / "summary.json").read_text())
    assert set(data) == SUMMARY_KEYS
    assert data == json.loads(json.dumps(summary.to_dict()))
    assert data["scenario"] == "tiny" and data["seed"] == 0
    assert data["end_reason"] == "duration" and data["sim_time_s"] == pytest.approx(6.0)
    assert data["collisions"] == 0 and data["sumo_collisions"] == {"ego": 0, "total": 0}
    assert data["min_ttc_oncoming_s"] is None  # never an oncoming car in the ego's path
    assert data["time_in_opposite_lane_s"] == 0.0
    assert data["maneuvers"] == [{"state": "L", "t_start": 0.0, "t_end": pytest.approx(6.0)}]
    assert data["overtakes_started"] == data["overtakes_completed"] == data["aborts"] == 0
    assert 10.0 < data["min_distance_m"] < 60.0  # closing in on the 5 m/s lead
    assert set(data["nmpc"]) == {"backend", "solves", "failures", "median_ms", "p95_ms",
                                 "max_ms"}
    assert data["nmpc"]["backend"] == PlannerConfig().nmpc.backend  # the fake has no solver
    assert data["nmpc"]["solves"] == 60 and data["nmpc"]["failures"] == 50
    assert data["nmpc"]["max_ms"] == pytest.approx(1.0 + 5.9)
    stages = data["step_ms"]["stages"]
    assert {"fsm", "nmpc", "snapshot", "sumo_step", "safety"} <= set(stages)
    assert all(set(v) == {"median", "p95"} for v in stages.values())
    assert data["step_ms"]["median"] > 0 and data["realtime_factor"] > 1

    with (out / "trajectory.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS
    assert len(rows) == 60
    assert float(rows[0]["time_s"]) == 0.0 and float(rows[-1]["time_s"]) == pytest.approx(5.9)
    assert float(rows[0]["x_m"]) == 50.0 and float(rows[0]["y_m"]) == -1.75
    assert float(rows[0]["gap_lead_m"]) == pytest.approx(60.0)
    assert rows[0]["gap_oncoming_m"] != "" and rows[0]["maneuver"] == "L"

    plans = np.load(out / "plans.npz")
    assert plans["time_s"].shape == (60,) and plans["ego_state"].shape == (60, 4)
    assert plans["p_ref_xy"].shape == (60, 2)
    assert sorted(p.name for p in out.iterdir()) == [
        "plans.npz", "run.json", "scenario.json", "summary.json", "trajectory.csv",
        "vehicles.csv"]

    # The planner sees its own integrated state, the net's road and only visible vehicles.
    snaps = planners[0].snapshots
    assert snaps[0].road.lane_width_m == 3.5
    assert [v.vehicle_id for v in snaps[0].vehicles] == ["lead"]  # "far" is out of range
    assert float(rows[10]["x_m"]) == snaps[10].ego.x_m

    # Ride figures of the applied commands; the kinematic plant has no tyre figures.
    steer = np.array([float(r["steer_rad"]) for r in rows])
    assert data["max_steer_rate_radps"] == pytest.approx(np.max(np.abs(np.diff(steer))) / 0.1)
    assert data["plant"] == "kinematic"
    assert data["max_side_slip_rad"] is None and data["peak_tyre_utilisation"] is None


@pytest.mark.sumo
def test_a_lane_change_on_the_dynamic_plant_records_slip_and_tyre_figures(
        tmp_path: Path) -> None:
    """``ego.plant = "dynamic"``: the same planner double changes lanes on both plants. Its
    proportional steering (up to 0.47 rad at 10 m/s) asks for ~13 m/s^2 on the kinematic
    bicycle; on the single-track plant the front tyre reaches the friction limit and the
    car turns less. The planner's snapshots carry the dynamic plant's (x, y, psi, v)."""
    schedule = ((0.0, "L", "ego"), (1.0, "O", "opposite"), (4.0, "L", "ego"))
    planners: list[LaneSpeedPlanner] = []

    def factory(config: PlannerConfig) -> LaneSpeedPlanner:
        planners.append(LaneSpeedPlanner(config, schedule=schedule))
        return planners[-1]

    runs = {}
    for plant in ("kinematic", "dynamic"):
        sc = _scenario(scenario={"name": "dyn", "duration_s": 7.0},
                       ego={"start_speed_mps": 10.0, "plant": plant})
        runs[plant] = run_scenario(sc, out_dir=tmp_path / plant, planner_factory=factory)
    d = json.loads((tmp_path / "dynamic" / "summary.json").read_text())
    assert set(d) == SUMMARY_KEYS and d["plant"] == "dynamic"
    assert d["end_reason"] == "duration" and d["collisions"] == 0
    assert d["time_in_opposite_lane_s"] > 1.0  # it did change lanes
    assert 0.0 < d["max_side_slip_rad"] < 0.2
    assert d["peak_tyre_utilisation"] == 1.0  # clipped at the limit, never above
    assert d["max_steer_rate_radps"] > 0.0
    kin_summary = runs["kinematic"].to_dict()
    g = 9.81
    assert kin_summary["max_lat_accel_mps2"] > g  # the kinematic bicycle has no limit
    assert d["max_lat_accel_mps2"] < g
    with (tmp_path / "dynamic" / "trajectory.csv").open() as f:
        rows = list(csv.DictReader(f))
    snaps = planners[-1].snapshots
    assert [float(r["y_m"]) for r in rows] == [s.ego.y_m for s in snaps]
    with (tmp_path / "kinematic" / "trajectory.csv").open() as f:
        kin = list(csv.DictReader(f))
    for a, b in zip(rows[:10], kin[:10]):  # straight at 10 m/s: the same up to rounding
        assert float(a["x_m"]) == pytest.approx(float(b["x_m"]), abs=1e-9)
        assert float(a["y_m"]) == float(b["y_m"])
    assert rows != kin


@pytest.mark.sumo
def test_maneuver_bookkeeping_and_opposite_lane_metrics() -> None:
    schedule = (
        (0.0, "L", "ego"), (1.0, "F", "ego"), (2.0, "O", "opposite"), (3.5, "A", "ego"),
        (5.0, "F", "ego"), (6.0, "O", "opposite"), (8.0, "L", "ego"),
    )
    sc = _scenario(scenario={"name": "moves", "duration_s": 11.0})
    summary = run_scenario(sc, planner_factory=lambda c: LaneSpeedPlanner(c, schedule=schedule))
    d = summary.to_dict()
    assert [(m["state"], m["t_start"]) for m in d["maneuvers"]] == [
        ("L", 0.0), ("F", 1.0), ("O", 2.0), ("A", 3.5), ("F", 5.0), ("O", 6.0), ("L", 8.0)]
    assert [m["t_end"] for m in d["maneuvers"]] == pytest.approx(
        [1.0, 2.0, 3.5, 5.0, 6.0, 8.0, 11.0])
    assert (d["overtakes_started"], d["overtakes_completed"], d["aborts"]) == (2, 1, 1)
    assert d["time_in_opposite_lane_s"] > 2.0
    assert 0.9 < d["max_intrusion_m"] <= 3.5 + 0.95
    assert d["intrusion_integral_m_s"] > 0
    assert d["max_abs_steer_rad"] > 0.05
    assert d["min_distance_m"] is None  # no other vehicle at all


@pytest.mark.sumo
def test_ends_near_the_road_end() -> None:
    sc = _scenario(ego={"start_s_m": 2880.0, "start_speed_mps": 10.0},
                   scenario={"duration_s": 30.0})
    summary = run_scenario(sc, planner_factory=LaneSpeedPlanner)
    assert summary.end_reason == "road_end"
    assert summary.sim_time_s == pytest.approx(2.0, abs=0.15)


@pytest.mark.sumo
def test_runs_are_deterministic_for_a_seed(tmp_path: Path) -> None:
    sc = _scenario(
        scenario={"name": "flows", "duration_s": 8.0},
        ego={"start_s_m": 300.0, "start_speed_mps": 10.0},
        oncoming={"flow_veh_per_hour": 1800.0, "speed_mean_mps": 20.0},
        same_direction={"flow_veh_per_hour": 900.0, "speed_mean_mps": 25.0},
    )
    schedule = ((0.0, "L", "ego"), (2.0, "O", "opposite"), (5.0, "L", "ego"))

    def factory(config: PlannerConfig) -> LaneSpeedPlanner:
        return LaneSpeedPlanner(config, schedule=schedule)

    def run(seed: int, name: str) -> tuple[str, dict[str, Any]]:
        summary = run_scenario(sc, seed=seed, out_dir=tmp_path / name, planner_factory=factory)
        d = summary.to_dict()
        for key in ("wall_time_s", "realtime_factor", "step_ms"):
            d.pop(key)
        return (tmp_path / name / "trajectory.csv").read_text(), d

    first, second, other = run(5, "a"), run(5, "b"), run(6, "c")
    assert first == second
    assert first[1]["seed"] == 5 and other[1]["seed"] == 6


@pytest.mark.sumo
def test_a_run_with_no_files_to_write_gives_the_summary_of_one_that_writes_them(
        tmp_path: Path) -> None:
    """A sweep's runs keep no rows they never write; their jerk, steering-rate and lateral
    acceleration figures still come from every step."""
    sc = _scenario(
        scenario={"name": "flows", "duration_s": 8.0},
        ego={"start_s_m": 300.0, "start_speed_mps": 10.0},
        oncoming={"flow_veh_per_hour": 1800.0, "speed_mean_mps": 20.0},
    )
    schedule = ((0.0, "L", "ego"), (2.0, "O", "opposite"), (5.0, "L", "ego"))

    def factory(config: PlannerConfig) -> LaneSpeedPlanner:
        return LaneSpeedPlanner(config, schedule=schedule)

    def summary(out_dir: Path | None) -> dict[str, Any]:
        d = run_scenario(sc, out_dir=out_dir, planner_factory=factory).to_dict()
        for key in ("wall_time_s", "realtime_factor", "step_ms", "nmpc"):
            d.pop(key)
        return d

    written, unwritten = summary(tmp_path / "out"), summary(None)
    assert unwritten == written
    assert written["max_lat_accel_mps2"] > 0.5 and written["max_steer_rate_radps"] > 0.0


@pytest.mark.sumo
def test_the_loop_runs_with_the_set_up_frozen_and_hands_it_back(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The objects alive when the loop starts are out of its garbage collections (a full
    collection over them cost 15-21 ms inside some runs' loops), and after the run the heap
    is as it was: nothing stays frozen, and a caller's own freeze is left to the caller."""
    import gc


    frozen_in_loop = frozen_counts_per_step(monkeypatch)
    scenario = _scenario(scenario={"name": "tiny", "duration_s": 1.0},
                         ego={"start_speed_mps": 8.0, "driver": "sumo"})
    assert gc.get_freeze_count() == 0
    run_scenario(scenario, out_dir=None)
    assert len(frozen_in_loop) == 10 and min(frozen_in_loop) > 1000
    assert gc.get_freeze_count() == 0

    gc.freeze()
    try:
        mine = gc.get_freeze_count()
        run_scenario(scenario, out_dir=None)
        # (a frozen object freed by its reference count leaves the frozen set)
        assert mine - 100 < gc.get_freeze_count() <= mine
    finally:
        gc.unfreeze()


@pytest.mark.sumo
def test_a_ctrl_c_that_the_solver_swallows_still_ends_the_run() -> None:
    """CasADi's IPOPT interface catches a KeyboardInterrupt raised in its callbacks and
    returns a failed solve; the run went on to exit 0 with its trajectory changed. A planner
    standing in for it takes the SIGINT (the handler runs: the KeyboardInterrupt is raised)
    and swallows it, as IPOPT does: the run stops at that step all the same."""
    import signal

    steps = []

    class Swallowing(LaneSpeedPlanner):
        def step(self, snap: Any) -> Any:
            steps.append(snap.time_s)
            if len(steps) == 5:
                try:
                    signal.raise_signal(signal.SIGINT)
                except KeyboardInterrupt:
                    pass  # swallowed
            return super().step(snap)

    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        run_scenario(_scenario(), planner_factory=lambda c: Swallowing(c))
    assert len(steps) == 5
    assert signal.getsignal(signal.SIGINT) is before  # handed back


@pytest.mark.sumo
def test_a_standstill_without_a_plan_is_reported_and_a_planned_stop_is_not(
        caplog: pytest.LogCaptureFixture) -> None:
    """A run that ended "by duration" with the ego standing for most of it (nothing safe and
    reachable, or the NMPC failing: the braking control) looked like a clean run; it is
    warned of. A stop the planner means (its own plan) is not."""
    from dataclasses import replace

    class Stops(LaneSpeedPlanner):
        source = "nmpc"

        def step(self, snap: Any) -> Any:
            return replace(super().step(snap), control_source=self.source)

    class BrakesForGood(Stops):
        source = "brake"

    for planner, warned in ((Stops, False), (BrakesForGood, True)):
        caplog.clear()
        with caplog.at_level("WARNING", logger="cosim.sim.runner"):
            run_scenario(_scenario(scenario={"name": "stops", "duration_s": 10.0}),
                         planner_factory=lambda c, p=planner: p(c, speed_mps=0.0))
        assert any("stood still" in r.getMessage() for r in caplog.records) is warned
