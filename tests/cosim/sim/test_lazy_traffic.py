"""Random flows in a running world: arrivals are drawn as the run reaches them (memory set by
the road, not by duration_s), and a flow its lane cannot take is reported."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario
from cosim.sim.traffic import flow_rngs, poisson_arrivals

pytestmark = pytest.mark.sumo

# A day of 3600 veh/h in both directions, ended after ~10 s by the road end: drawing every
# arrival up front took ~600 MB more (and ~30 s); drawn as needed it takes next to nothing.
_HOSTILE = ["scenario.duration_s=86400", "oncoming.flow_veh_per_hour=3600",
            "same_direction.flow_veh_per_hour=3600", "oncoming.prefill=true",
            "ego.start_s_m=2800", "lead.enabled=false"]
_HEADROOM_B = 256 * 2**20  # address space allowed on top of a run without traffic

_SCRIPT = """
import resource, sys
from cosim.cli import main

def vm_peak_bytes():
    for line in open("/proc/self/status"):
        if line.startswith("VmPeak:"):
            return int(line.split()[1]) * 1024

base, hostile = sys.argv[1], sys.argv[2:]
# a quiet run first loads SUMO, the solvers and numpy: what any run needs
assert main(["run", base, "--set", "scenario.duration_s=1", "--set",
             "oncoming.flow_veh_per_hour=0"]) == 0
limit = vm_peak_bytes() + {headroom}
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
args = ["run", base]
for item in hostile:
    args += ["--set", item]
sys.exit(main(args))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_day_of_dense_traffic_ended_by_the_road_fits_in_little_memory(
        shipped_dir: Path, repo_root: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT.format(headroom=_HEADROOM_B),
         str(shipped_dir / "density_base.toml"), *_HOSTILE],
        cwd=repo_root, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "ended by road_end" in proc.stdout


def test_a_flow_above_lane_capacity_is_reported_with_its_numbers(
        shipped_dir: Path, caplog: pytest.LogCaptureFixture) -> None:
    base = load_scenario(shipped_dir / "density_base.toml")
    sc = apply_overrides(base, ["scenario.duration_s=30", "oncoming.flow_veh_per_hour=3600"])
    with caplog.at_level(logging.WARNING, logger="cosim.sim.sumo_world"):
        summary = run_scenario(sc, seed=1)
    warnings = [r.getMessage() for r in caplog.records if "more than its lane" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].startswith("oncoming flow of 3600 veh/h")
    words = warnings[0].split()
    requested = int(words[words.index("of", 5) + 1])
    inserted = int(words[words.index("inserted") + 1])
    waiting = int(words[words.index("were") - 1])
    # "requested" are the arrivals drawn for the run up to its end, as the world draws them
    t_end = summary.sim_time_s
    drawn = poisson_arrivals(3600, 15.0, 2.0, t_end + 1e-6, flow_rngs(1)[1])
    assert requested == len(drawn) and requested == inserted + waiting
    assert 10 <= waiting and inserted < 0.8 * requested

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cosim.sim.sumo_world"):
        run_scenario(apply_overrides(base, ["scenario.duration_s=30"]), seed=1)  # 400 veh/h
    assert not [r for r in caplog.records if "more than its lane" in r.getMessage()]
