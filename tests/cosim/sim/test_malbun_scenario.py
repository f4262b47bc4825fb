"""The shipped real road (sumo_scenarios/malbun_road.net.xml, imported with netconvert's OSM
defaults from an OpenStreetMap extract of Malbunstrasse, Liechtenstein) end to end: the
opposite lane is found without <neigh>, and the planner passes a slower lead in its bends."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import numpy as np
import pytest
import sumolib

from cosim.sim.netinfo import load_net_info
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario
from overtake.config import VehicleParams

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def malbun_run(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path
               ) -> tuple[dict, Path]:
    scenario = apply_overrides(load_scenario(shipped_dir / "malbun_overtake.toml"),
                               ["scenario.duration_s=25"])
    out = tmp_path_factory.mktemp("malbun")
    return run_scenario(scenario, out_dir=out).to_dict(), out


def test_the_osm_file_is_attributed_openstreetmap_data(shipped_dir: Path) -> None:
    head = (shipped_dir / "malbun_road.osm").read_text(encoding="utf-8")[:600]
    assert "© OpenStreetMap contributors, ODbL 1.0" in head


def test_the_shipped_net_is_one_curved_edge_each_way(shipped_dir: Path) -> None:
    info = load_net_info(shipped_dir / "malbun_road.net.xml", "3204")
    assert info.ego_edges == ("3204",) and info.opposite_edges == ("-3204",)
    assert not info.road.straight and info.road.length_m > 2000.0


def test_an_import_with_netconverts_defaults_drives(tmp_path: Path, shipped_dir: Path) -> None:
    """Plain ``netconvert --osm-files``: no <neigh>, the edge running back beside the route's
    is its opposite all the same, and the pass runs on it."""
    net = tmp_path / "osm.net.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "--osm-files",
                    str(shipped_dir / "malbun_road.osm"), "-o", str(net)],
                   check=True, capture_output=True)
    assert "<neigh" not in net.read_text(encoding="utf-8")
    info = load_net_info(net, "3204")
    assert info.ego_edges == ("3204",) and info.opposite_edges == ("-3204",)
    scenario = apply_overrides(load_scenario(shipped_dir / "malbun_overtake.toml"),
                               [f'scenario.net_file="{net}"', "scenario.duration_s=20"])
    summary = run_scenario(scenario).to_dict()
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0


def test_the_ego_passes_the_lead_in_the_bends_and_returns(malbun_run: tuple[dict, Path]
                                                          ) -> None:
    summary, out = malbun_run
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]
    assert summary["lane_passes"] == {"started": 1, "completed": 1, "aborted": 0}
    assert summary["collisions"] == 0 and summary["sumo_collisions"]["ego"] == 0
    # the whole footprint on the road at every step
    assert summary["max_off_road_m"] == 0.0
    assert summary["max_lat_accel_mps2"] <= VehicleParams().lat_accel_max_mps2 + 1e-3
    # in a bend indeed: the ego's heading turned by more than 0.3 rad during the pass
    with open(out / "trajectory.csv") as f:
        psi = np.array([float(r["psi_rad"]) for r in csv.DictReader(f) if r["maneuver"] == "O"])
    assert np.ptp(psi) > 0.3


def test_the_oncoming_sweep_on_the_real_road_validates_and_its_densest_point_drives(
        shipped_dir: Path) -> None:
    from cosim.studies.sweep import load_sweep_spec

    spec = load_sweep_spec(shipped_dir / "malbun_sweep.toml")
    assert spec.bases == ((shipped_dir / "malbun_oncoming.toml").resolve(),)
    flows = dict(spec.grid)["oncoming.flow_veh_per_hour"]
    densest = next(p.scenario for p in spec.points
                   if p.scenario.oncoming.flow_veh_per_hour == max(flows)
                   and p.scenario.planner.abort)
    assert densest.scenario.net_file.name == "malbun_road.net.xml"
    summary = run_scenario(densest).to_dict()
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0
    assert summary["max_lat_accel_mps2"] <= VehicleParams().lat_accel_max_mps2 + 0.01


def test_a_pass_in_the_bends_runs_as_predicted_no_abort_with_nothing_in_view(
        shipped_dir: Path) -> None:
    """No oncoming traffic, the unseen car at the road's 22 m/s limit: the pass is driven at
    the speed sigma_2 predicted it at (the bends' along it). Driven faster where the bend came
    later, the ego got ahead of the prediction and aborted at the point of no return."""
    scenario = apply_overrides(load_scenario(shipped_dir / "malbun_oncoming.toml"),
                               ["oncoming.flow_veh_per_hour=0", "scenario.duration_s=25"])
    summary = run_scenario(scenario).to_dict()
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]
    assert summary["aborts_without_visible_conflict"] == 0
