"""libsumo and TraCI drive the same loop; --gui needs a display; --fcd output replays in SUMO."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import sumolib

from cosim.cli import main
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import Scenario, from_dict
from cosim.sim.sumo_world import REPLAY_FILES, SumoWorld, load_sim_module
from overtake.config import VehicleParams
from tests.helpers.lane_speed import LaneSpeedPlanner


def _scenario() -> Scenario:
    return from_dict({
        "scenario": {"name": "modules", "duration_s": 4.0},
        "ego": {"start_speed_mps": 8.0},
        "lead": {"speed_mps": 5.0, "start_gap_m": 30.0},
        "vehicles": [{"id": "onc", "direction": "oncoming", "start_s_m": 150.0,
                      "speed_mps": 12.0}],
    })


@pytest.mark.sumo
def test_traci_and_libsumo_give_the_same_run(tmp_path: Path) -> None:
    schedule = ((0.0, "L", "ego"), (1.0, "O", "opposite"))
    outs = {}
    for sim in ("libsumo", "traci"):
        out = tmp_path / sim
        run_scenario(_scenario(), out_dir=out, sim=sim,
                     planner_factory=lambda c: LaneSpeedPlanner(c, schedule=schedule))
        outs[sim] = out
    for name in ("trajectory.csv", "vehicles.csv"):
        assert (outs["libsumo"] / name).read_text() == (outs["traci"] / name).read_text()


def test_sim_module_names() -> None:
    assert load_sim_module("traci").__name__ == "traci"
    with pytest.raises(ValueError, match="sim must be one of"):
        load_sim_module("sumo")


def test_gui_without_a_display_is_a_clean_error(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "out"
    assert main(["run", "--gui", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --gui") and err.count("\n") == 1
    assert not out.exists()
    with pytest.raises(RuntimeError, match="display"):  # the library says so too
        SumoWorld(_scenario(), VehicleParams(), gui=True).start()


@pytest.mark.sumo
def test_fcd_output_and_its_replay_in_sumo(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["run", "--out", str(out), "--fcd", "--set", "scenario.duration_s=12"]) == 0
    fcd = (out / "fcd.xml").read_text()
    assert fcd.count('<vehicle id="ego"') == 121  # t = 0 .. 12 s
    assert all((out / name).is_file() for name in REPLAY_FILES)
    replay = tmp_path / "replayed.xml"
    done = subprocess.run(
        [sumolib.checkBinary("sumo"), "-c", str(out / "replay.sumocfg"), "--fcd-output",
         str(replay), "--no-step-log", "true"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    # the replayed ego is where the run had it, also on the opposite lane (the pass at ~10 s)
    original = [line for line in fcd.splitlines() if 'id="ego"' in line]
    again = [line for line in replay.read_text().splitlines() if 'id="ego"' in line]

    def xy(line: str) -> tuple[str, str]:
        return line.split('x="')[1].split('"')[0], line.split('y="')[1].split('"')[0]

    assert [xy(a) for a in again[5:118]] == [xy(a) for a in original[5:118]]
    assert any(float(xy(a)[1]) > 0.0 for a in again)


def test_gui_command_uses_sumo_gui_through_traci() -> None:
    world = SumoWorld(_scenario(), VehicleParams(), gui=True)
    cmd = world.sumo_command()
    assert Path(cmd[0]).name.startswith("sumo-gui")
    assert {"--start", "--quit-on-end", "--delay"} <= set(cmd)
    assert world._sim.__name__ == "traci"  # sumo-gui is another process: TraCI drives it
