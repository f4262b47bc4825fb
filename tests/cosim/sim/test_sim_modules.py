"""libsumo and TraCI drive the same loop; --gui needs a display; --fcd output replays in SUMO."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sumolib

from cosim.cli import main
from cosim.sim.replay import REPLAY_FILES
from cosim.sim.rundir import read_manifest
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import Scenario, from_dict
from cosim.sim.sumo_world import FCD_FILE, SumoWorld, load_sim_module
from overtake.config import VehicleParams
from overtake.files import FILE_MODE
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


# --- FCD output only in place once the run is complete -------------------------------------


def _hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


@pytest.mark.sumo
def test_fcd_xml_appears_only_with_the_complete_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    seen: list[bool] = []

    class Watching(LaneSpeedPlanner):
        def step(self, snap):  # type: ignore[no-untyped-def]
            seen.append((out / FCD_FILE).exists())
            return super().step(snap)

    run_scenario(_scenario(), out_dir=out, fcd=True, planner_factory=Watching)
    assert seen and not any(seen)  # never there while SUMO was still writing it
    assert (out / FCD_FILE).read_text().rstrip().endswith("</fcd-export>")
    assert _hidden(out) == []  # the scratch file was moved, not copied
    assert {FCD_FILE, *REPLAY_FILES} <= set(read_manifest(out)["files"])
    assert (out / FCD_FILE).stat().st_mode & 0o777 == FILE_MODE


@pytest.mark.sumo
def test_a_failing_start_leaves_no_fcd_and_no_directory(tmp_path: Path, monkeypatch) -> None:
    old = tmp_path / "old"
    run_scenario(_scenario(), out_dir=old, planner_factory=LaneSpeedPlanner)
    before = {p.name: p.read_bytes() for p in old.iterdir()}

    def no_start(self: SumoWorld) -> None:
        raise RuntimeError("SUMO did not start")

    monkeypatch.setattr(SumoWorld, "start", no_start)
    fresh = tmp_path / "a" / "b"
    for out in (fresh, old):
        with pytest.raises(RuntimeError, match="did not start"):
            run_scenario(_scenario(), out_dir=out, fcd=True, planner_factory=LaneSpeedPlanner)
    assert not (tmp_path / "a").exists()  # the directories made for the scratch file are gone
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before  # the old run, intact


@pytest.mark.sumo
def test_an_interrupted_run_leaves_no_fcd(tmp_path: Path) -> None:
    out = tmp_path / "out"

    class Interrupted(LaneSpeedPlanner):
        def step(self, snap):  # type: ignore[no-untyped-def]
            if snap.time_s >= 1.0:
                raise KeyboardInterrupt
            return super().step(snap)

    with pytest.raises(KeyboardInterrupt):
        run_scenario(_scenario(), out_dir=out, fcd=True, planner_factory=Interrupted)
    assert not out.exists()


_STALLING_RUN = """
import sys, time
from pathlib import Path
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import from_dict
from tests.helpers.lane_speed import LaneSpeedPlanner

out, marker = Path(sys.argv[1]), Path(sys.argv[2])

class Stalling(LaneSpeedPlanner):
    def step(self, snap):
        if snap.time_s >= 1.0:  # SUMO has been writing FCD output for 1 s
            marker.touch()
            time.sleep(60)
        return super().step(snap)

run_scenario(from_dict({"scenario": {"name": "stall", "duration_s": 4.0}}), out_dir=out,
             fcd=True, planner_factory=Stalling)
"""


@pytest.mark.sumo
def test_sigterm_mid_run_leaves_no_fcd_xml(tmp_path: Path, repo_root: Path) -> None:
    out, marker = tmp_path / "out", tmp_path / "stalled"
    proc = subprocess.Popen([sys.executable, "-c", _STALLING_RUN, str(out), str(marker)],
                            cwd=repo_root, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the run never reached t = 1 s"
            time.sleep(0.02)
        assert len(_hidden(out)) == 1  # SUMO writes the scratch file meanwhile
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    assert not (out / FCD_FILE).exists() and not (out / "run.json").exists()
