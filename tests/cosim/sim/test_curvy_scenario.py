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
