"""Real OpenStreetMap roads driven end to end: the bends' speed cap (planner.behaviour.
keep_curve_speed) is what keeps their polyline corners within the comfort limits. Without
it, on the same runs, the ego takes the corners too fast for the NMPC's lateral limit."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario
from overtake.config import PlannerConfig, VehicleParams
from overtake.plan import Plan
from overtake.planner import Planner
from overtake.snapshot import Snapshot
from tests.helpers.nets import osm_net

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

LAT_MAX = VehicleParams().lat_accel_max_mps2


def _drive(scenario_path: Path, overrides: list[str]) -> tuple[dict, dict]:
    base = load_scenario(scenario_path)
    capped = run_scenario(apply_overrides(base, overrides)).to_dict()
    free = run_scenario(apply_overrides(
        base, [*overrides, "planner.behaviour.keep_curve_speed=false"])).to_dict()
    return capped, free


def _comfortable(summary: dict) -> bool:
    return (summary["collisions"] == 0 and summary["max_lat_accel_mps2"] <= LAT_MAX + 0.01
            and summary["emergency_plan_steps"] == 0 and summary["max_off_road_m"] < 0.01)


def test_malbunstrasse_end_to_end_within_the_comfort_limits(shipped_dir: Path) -> None:
    # the whole 2.1 km: the lead passed, then 27 degree nodes 45 m apart
    capped, free = _drive(shipped_dir / "malbun_overtake.toml", ["scenario.duration_s=200"])
    assert capped["end_reason"] == "road_end"
    assert [m["state"] for m in capped["maneuvers"]] == ["L", "F", "O", "L"]
    assert _comfortable(capped)
    assert not _comfortable(free)


def _bergstrasse(tmp_path: Path, repo_root: Path) -> list[str]:
    # a 100 km/h secondary road with 16 junctions and a hairpin-like 6.6 m radius node;
    # the ego wants 22 m/s behind a 15 m/s truck, 200 oncoming veh/h
    net = osm_net(repo_root / "tests" / "data" / "bergstrasse_junctions.osm",
                  tmp_path / "berg.net.xml")
    return [f'scenario.net_file="{net}"', 'scenario.ego_edge="2960#14"',
            "scenario.duration_s=90", "ego.start_s_m=30", "ego.desired_speed_mps=22",
            "ego.start_speed_mps=15", "lead.speed_mps=15", "lead.length_m=12",
            "lead.width_m=2.5", "oncoming.speed_mean_mps=20",
            "oncoming.flow_veh_per_hour=200", "perception.range_m=400",
            "planner.unseen_oncoming_speed_mps=25"]


def test_bergstrasse_at_80_kmh_with_oncoming_traffic(tmp_path: Path, repo_root: Path,
                                                      shipped_dir: Path) -> None:
    # one edge (2960#14 alone); the default route is the next test's
    overrides = [*_bergstrasse(tmp_path, repo_root), 'scenario.ego_route=["2960#14"]']
    capped, free = _drive(shipped_dir / "curvy_oncoming.toml", overrides)
    assert _comfortable(capped)
    assert not _comfortable(free)


def test_bergstrasse_hairpin_with_oncoming_cars_predicted_along_their_lane(
        tmp_path: Path, repo_root: Path, shipped_dir: Path) -> None:
    # The default route (on to 313#1): two oncoming cars, which SUMO drives through the
    # hairpin at 21 m/s, pass the ego right there. Predicted along their polyline heading
    # (their lateral speed withheld: as before PerceivedVehicle.lateral_speed_mps) they
    # cross the road within the NMPC's horizon and push the ego 0.22 m off it; predicted
    # along their lane it keeps to its lane. Its corner still reaches 2.7 cm past the edge
    # there, at its lateral-acceleration limit with the inner lane taken (docs/design.md,
    # "Bergstrasse's hairpin on the longer route"): within 5 cm, not the 1 cm above.
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_oncoming.toml"),
                               _bergstrasse(tmp_path, repo_root))
    assert len(scenario.net_info().route) > 1
    along = run_scenario(scenario).to_dict()

    def by_heading(config: PlannerConfig) -> Planner:
        planner = Planner(config)
        inner = planner.step

        def step(snap: Snapshot, discard_solve: bool = False) -> Plan:
            vehicles = tuple(replace(v, lateral_speed_mps=None) for v in snap.vehicles)
            return inner(replace(snap, vehicles=vehicles), discard_solve)

        planner.step = step  # type: ignore[method-assign]
        return planner

    heading = run_scenario(scenario, planner_factory=by_heading).to_dict()
    for summary in (along, heading):
        assert summary["collisions"] == 0 and summary["end_reason"] == "duration"
    assert along["emergency_plan_steps"] == 0
    assert along["max_lat_accel_mps2"] <= LAT_MAX + 0.01
    assert along["max_off_road_m"] < 0.05
    assert heading["max_off_road_m"] > 0.1
    # the NMPC's footprint rows (NmpcParams.footprint_rows, off by default) keep the corners
    # on the road, to the one-edge run's 1 cm; they leave no room beside the oncoming car at
    # times (emergency plans there: why they are off)
    rows = run_scenario(apply_overrides(scenario, ["planner.nmpc.footprint_rows=true"])).to_dict()
    assert rows["collisions"] == 0 and rows["end_reason"] == "duration"
    assert rows["max_off_road_m"] < 0.01
