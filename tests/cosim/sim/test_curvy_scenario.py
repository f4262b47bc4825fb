"""The shipped winding road (sumo_scenarios/curvy_road.net.xml, imported from the synthetic
OSM file with netconvert) end to end: a pass of a slower lead in a bend."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario
from overtake.config import VehicleParams

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def curvy_run(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path
              ) -> tuple[dict, Path]:
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_overtake.toml"),
                               ["scenario.duration_s=20"])
    out = tmp_path_factory.mktemp("curvy")
    return run_scenario(scenario, out_dir=out).to_dict(), out


def test_the_net_is_curved_and_has_several_edges(shipped_dir: Path) -> None:
    info = load_scenario(shipped_dir / "curvy_overtake.toml").net_info()
    assert len(info.route) == 3 and not info.road.straight


def test_the_ego_passes_the_lead_in_the_bend_and_returns(curvy_run: tuple[dict, Path]
                                                         ) -> None:
    summary, out = curvy_run
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]
    assert summary["lane_passes"] == {"started": 1, "completed": 1, "aborted": 0}
    assert summary["collisions"] == 0 and summary["sumo_collisions"]["ego"] == 0
    # the whole footprint on the road at every step
    assert summary["max_off_road_m"] == 0.0
    # within the comfort limit of lateral acceleration (3 m/s^2, VehicleParams)
    assert summary["max_lat_accel_mps2"] <= VehicleParams().lat_accel_max_mps2 + 1e-3
    # a bend indeed: the ego's heading turned by more than 0.3 rad during the run
    with open(out / "trajectory.csv") as f:
        psi = np.array([float(r["psi_rad"]) for r in csv.DictReader(f)])
    assert np.ptp(psi) > 0.3


def test_with_oncoming_traffic_along_all_edges_no_collision(tmp_path: Path,
                                                          shipped_dir: Path) -> None:
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_oncoming.toml"),
                               ["scenario.duration_s=30"])
    summary = run_scenario(scenario, out_dir=tmp_path).to_dict()
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0
    assert summary["min_ttc_oncoming_s"] is not None  # it did meet oncoming cars
    # the prefilled oncoming cars stand on all three edges of the route at the start
    road = scenario.net_info().road
    with open(tmp_path / "vehicles.csv") as f:
        first = [r for r in csv.DictReader(f)
                 if r["direction"] == "oncoming" and float(r["time_s"]) < 0.15]
    stations = [road.to_road_point(float(r["x_m"]), float(r["y_m"]))[0] for r in first]
    assert len(stations) >= 4 and max(stations) - min(stations) > 600.0


def test_a_fast_oncoming_car_makes_the_ego_abort_in_the_bend(tmp_path: Path,
                                                            shipped_dir: Path) -> None:
    """curvy_abort.toml: the car comes into sight mid-pass; the abort is perception's."""
    summary = run_scenario(load_scenario(shipped_dir / "curvy_abort.toml"),
                           out_dir=tmp_path).to_dict()
    states = [m["state"] for m in summary["maneuvers"]]
    assert states[:4] == ["L", "F", "O", "A"] and summary["aborts"] == 1
    assert states[-1] == "L" and summary["overtakes_completed"] == 1
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0
    assert summary["min_ttc_oncoming_s"] is not None and summary["min_ttc_oncoming_s"] > 1.0
    assert summary["max_lat_accel_mps2"] <= VehicleParams().lat_accel_max_abort_mps2 + 1e-3
