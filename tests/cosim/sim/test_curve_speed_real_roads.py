"""Real OpenStreetMap roads driven end to end: the bends' speed cap (planner.behaviour.
keep_curve_speed) is what keeps their polyline corners within the comfort limits. Without
it, on the same runs, the ego takes the corners too fast for the NMPC's lateral limit."""

from __future__ import annotations

from pathlib import Path

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario
from overtake.config import VehicleParams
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


def test_bergstrasse_at_80_kmh_with_oncoming_traffic(tmp_path: Path, repo_root: Path,
                                                      shipped_dir: Path) -> None:
    # a 100 km/h secondary road with 16 junctions and a hairpin-like 6.6 m radius node;
    # the ego wants 22 m/s behind a 15 m/s truck, 200 oncoming veh/h. One edge: on the
    # default route (to 313#1) two oncoming cars pass the ego inside the hairpin and push it
    # 0.22 m off the road (docs/design.md, "Bergstrasse's hairpin on the longer route")
    net = osm_net(repo_root / "tests" / "data" / "bergstrasse_junctions.osm",
                  tmp_path / "berg.net.xml")
    overrides = [f'scenario.net_file="{net}"', 'scenario.ego_edge="2960#14"',
                 'scenario.ego_route=["2960#14"]',
                 "scenario.duration_s=90", "ego.start_s_m=30", "ego.desired_speed_mps=22",
                 "ego.start_speed_mps=15", "lead.speed_mps=15", "lead.length_m=12",
                 "lead.width_m=2.5", "oncoming.speed_mean_mps=20",
                 "oncoming.flow_veh_per_hour=200", "perception.range_m=400",
                 "planner.unseen_oncoming_speed_mps=25"]
    capped, free = _drive(shipped_dir / "curvy_oncoming.toml", overrides)
    assert _comfortable(capped)
    assert not _comfortable(free)
