"""What a run records for the figures: v_ref, every vehicle per step, the sets, ride figures."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cosim.sim.runner import SET_LATTICE_M, VEHICLE_COLUMNS, _LanePassCounter, run_scenario
from cosim.sim.scenario import (
    apply_overrides,
    default_scenario_path,
    from_dict,
    load_scenario,
    planner_config,
)
from overtake.config import PlannerConfig
from overtake.snapshot import Direction, PerceivedVehicle, Road

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The paper scenario's first 13 s (L, F, O, A) with the real planner and the sets."""
    out = tmp_path_factory.mktemp("recorded")
    sc = apply_overrides(load_scenario(default_scenario_path()), ["scenario.duration_s=13"])
    summary = run_scenario(sc, out_dir=out, record_sets=True)
    return out, summary.to_dict()


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_trajectory_has_v_ref_and_matches_the_plans(recorded: tuple[Path, dict]) -> None:
    out, summary = recorded
    rows = _rows(out / "trajectory.csv")
    plans = np.load(out / "plans.npz")
    v_ref = np.array([float(r["v_ref_mps"]) for r in rows])
    assert np.allclose(v_ref, plans["v_ref_mps"])
    assert v_ref[0] == pytest.approx(10.0)  # L: the desired speed
    abort = [float(r["v_ref_mps"]) for r in rows if r["maneuver"] == "A"]
    assert abort and max(abort) < 5.0  # A: below the 5 m/s lead (paper: v_ref < v_LV)
    assert plans["road_origin_xy_m"].shape == (2,) and plans["road_lane_width_m"] == 3.5
    vp = planner_config(load_scenario(default_scenario_path())).vehicle
    assert list(plans["accel_limits_mps2"]) == [vp.a_min_mps2, vp.a_max_mps2]
    assert plans["steer_limit_rad"] == vp.delta_max_rad and plans["ego_width_m"] == vp.width_m
    # With no faults the applied control is the planned one.
    applied = np.array([[float(r["accel_mps2"]), float(r["steer_rad"])] for r in rows])
    assert np.array_equal(applied, plans["planned_u"])


def test_vehicles_csv_holds_every_vehicle_every_step(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    rows = _rows(out / "vehicles.csv")
    assert tuple(rows[0]) == VEHICLE_COLUMNS
    traj = _rows(out / "trajectory.csv")
    times = sorted({r["time_s"] for r in rows}, key=float)
    assert len(times) == len(traj)
    at_0 = {r["id"]: r for r in rows if float(r["time_s"]) == 0.0}
    assert {"ego", "lead", "onc_wait"} <= set(at_0)
    assert at_0["onc_wait"]["direction"] == "oncoming" and at_0["lead"]["direction"] == "same"
    ego = [r for r in rows if r["id"] == "ego"]
    assert all(abs(float(e["x_m"]) - float(t["x_m"])) < 1e-3 for e, t in zip(ego, traj))
    # onc_abort departs at 5 s
    assert min(float(r["time_s"]) for r in rows if r["id"] == "onc_abort") == pytest.approx(5.0)


def test_sets_are_ragged_arrays_on_the_lattice(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    sets = np.load(out / "sets.npz")
    n = len(sets["time_s"])
    assert n == len(_rows(out / "trajectory.csv"))
    for key in ("reach", "safe"):
        offsets = sets[f"{key}_offsets"]
        assert offsets.shape == (n + 1,) and offsets[0] == 0
        assert np.all(np.diff(offsets) >= 0) and offsets[-1] == len(sets[f"{key}_xy"])
    ring = sets["reach_xy"][sets["reach_offsets"][50]:sets["reach_offsets"][51]]
    assert len(ring) >= 4 and np.allclose(ring[0], ring[-1])  # a closed polygon ring
    pts = sets["safe_xy"].astype(float)
    assert len(pts) > 100
    assert np.allclose(pts / SET_LATTICE_M, np.round(pts / SET_LATTICE_M), atol=1e-3)
    # the points of a step lie inside (or on) that step's reachable set, up to the snapping
    import shapely

    for k in range(0, n, 20):
        a, b = sets["safe_offsets"][k], sets["safe_offsets"][k + 1]
        r0, r1 = sets["reach_offsets"][k], sets["reach_offsets"][k + 1]
        if b > a:
            poly = shapely.Polygon(sets["reach_xy"][r0:r1]).buffer(SET_LATTICE_M)
            assert all(poly.covers(shapely.Point(p)) for p in sets["safe_xy"][a:b])


def test_ride_figures_follow_from_the_trajectory(recorded: tuple[Path, dict]) -> None:
    out, summary = recorded
    rows = _rows(out / "trajectory.csv")
    a = np.array([float(r["accel_mps2"]) for r in rows])
    assert summary["max_abs_jerk_mps3"] == pytest.approx(np.max(np.abs(np.diff(a))) / 0.1)
    psi = np.array([float(r["psi_rad"]) for r in rows])
    v = np.array([float(r["v_mps"]) for r in rows])
    lat = np.max(np.abs(0.5 * (v[1:] + v[:-1]) * np.diff(psi) / 0.1))
    assert summary["max_lat_accel_mps2"] == pytest.approx(lat)
    assert summary["max_lat_accel_mps2"] > 1.0  # the pass steers


def test_summary_reports_the_backend_in_use_and_lane_passes(recorded: tuple[Path, dict]) -> None:
    _, summary = recorded
    from overtake.planner import Planner

    assert summary["nmpc"]["backend"] == Planner(PlannerConfig()).nmpc.backend
    assert summary["lane_passes"] == {"started": 1, "completed": 0, "aborted": 0}  # in A
    assert summary["faults"] == {"nmpc_discarded": 0, "noisy_observations": 0, "dropouts": 0,
                                 "actuation_delay_steps": 0}


class _FallbackPlanner:
    """Reports a backend other than the configured one (as a compiled backend that fell
    back would)."""

    def __init__(self, config: PlannerConfig) -> None:
        self.nmpc = SimpleNamespace(backend="fell-back")

    def step(self, snap: Any) -> Any:
        from overtake.fsm import Maneuver

        return SimpleNamespace(accel_mps2=0.0, steer_rad=0.0, maneuver=Maneuver.LANE_KEEP,
                               p_ref_xy=(0.0, 0.0), p_interim_xy=(0.0, 0.0), v_ref_mps=8.0,
                               nmpc=SimpleNamespace(ok=True, solve_time_ms=0.1))


def test_backend_comes_from_the_planner_not_the_config() -> None:
    sc = from_dict({"scenario": {"duration_s": 1.0}, "ego": {"start_speed_mps": 8.0},
                    "lead": {"enabled": False}})
    summary = run_scenario(sc, planner_factory=_FallbackPlanner).to_dict()
    assert summary["nmpc"]["backend"] == "fell-back"


def _veh(vid: str, s: float, d: float) -> PerceivedVehicle:
    return PerceivedVehicle(vid, s, d, 0.0, 5.0, 4.8, 1.9, Direction.SAME)


@pytest.mark.parametrize(("ego_s_at_return", "expected"), [(80.0, (1, 1, 0)), (40.0, (1, 0, 1))])
def test_lane_passes_count_from_the_lane(ego_s_at_return: float, expected: tuple) -> None:
    road = Road(0.0, 0.0, 0.0)
    counter = _LanePassCounter()
    lead = _veh("lead", 60.0, -1.75)
    counter.update(road, np.array([50.0, -1.75, 0.0, 10.0]), 0.0, [lead])
    counter.update(road, np.array([52.0, -0.5, 0.0, 10.0]), 0.3, [lead])  # wobble: no pass
    assert counter.counts().started == 0
    counter.update(road, np.array([54.0, 0.5, 0.0, 10.0]), 1.5, [lead])
    counter.update(road, np.array([60.0, 0.5, 0.0, 10.0]), 1.5, [lead])
    assert counter.counts().started == 1
    counter.update(road, np.array([ego_s_at_return, -1.75, 0.0, 10.0]), 0.0,
                   [_veh("lead", 60.0, -1.75)])
    c = counter.counts()
    assert (c.started, c.completed, c.aborted) == expected
