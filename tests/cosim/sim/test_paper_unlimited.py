"""The paper's own behaviour stays available: without the drivable-motion limits the paper
scenario runs as the first version did."""

from pathlib import Path

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import load_scenario

pytestmark = pytest.mark.sumo


def test_the_unlimited_paper_scenario_follows_overtakes_aborts_and_overtakes_again(
        shipped_dir: Path, tmp_path: Path) -> None:
    summary = run_scenario(load_scenario(shipped_dir / "paper_unlimited.toml"),
                           out_dir=tmp_path).to_dict()
    assert [m["state"] for m in summary["maneuvers"]] == list("LFOAFOL")
    assert summary["collisions"] == 0
    # the limits do not bind: the paper's NMPC turns harder than any comfort limit allows
    assert summary["max_lat_accel_mps2"] > 5.0
