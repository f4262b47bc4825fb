"""A run recorded with --fcd replays anywhere: moved away from the scenario's files (which are
deleted), in the real `sumo` binary and in `overtake replay`, which draws its recorded
layers step by step."""

from __future__ import annotations

import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
import sumolib

from cosim.cli import main
from cosim.sim.gui import MANEUVER_RGBA
from cosim.sim.replay import CONFIG_FILE, LAYERS_FILE, REPLAY_FILES, read_layers, replay
from cosim.sim.rundir import read_run
from cosim.sim.sumo_world import EGO_ID, FCD_FILE

pytestmark = pytest.mark.sumo

DURATION_S = 12.0  # the first pass starts at ~10.9 s: the ego's records reach the other lane


@pytest.fixture(scope="module")
def moved_run(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path) -> Path:
    """A paper-scenario run with --fcd whose net and vTypes files are gone, in a directory
    moved after the run."""
    base = tmp_path_factory.mktemp("replay")
    sources = base / "checkout"
    sources.mkdir()
    for name in ("road.net.xml", "vtypes.xml"):
        shutil.copy(shipped_dir / name, sources / name)
    first = base / "first"
    assert main(["run", "--out", str(first), "--fcd",
                 "--set", f"scenario.duration_s={DURATION_S}",
                 "--set", f"scenario.net_file={sources / 'road.net.xml'}",
                 "--set", f"scenario.vtypes_file={sources / 'vtypes.xml'}"]) == 0
    shutil.rmtree(sources)
    moved = base / "elsewhere" / "copied run"
    moved.parent.mkdir()
    shutil.move(first, moved)
    return moved


def _ego_xy(fcd: Path) -> list[tuple[str, str]]:
    return [(el.get("x", ""), el.get("y", "")) for el in ET.parse(fcd).getroot().iter("vehicle")
            if el.get("id") == EGO_ID]


def test_the_config_names_only_files_in_the_run_directory(moved_run: Path) -> None:
    config = ET.parse(moved_run / CONFIG_FILE).getroot()
    values = [el.get("value", "") for el in config.iter()]
    named = [n for v in values if v.endswith(".xml") for n in v.split(",")]
    assert sorted(named) == sorted(n for n in REPLAY_FILES
                                   if n not in (CONFIG_FILE, LAYERS_FILE))
    assert all(Path(n).name == n and (moved_run / n).is_file() for n in named)


def test_sumo_replays_the_moved_directory(moved_run: Path, tmp_path: Path) -> None:
    replayed = tmp_path / "replayed.xml"
    done = subprocess.run(
        [sumolib.checkBinary("sumo"), "-c", str(moved_run / CONFIG_FILE), "--fcd-output",
         str(replayed), "--no-step-log", "true"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    original, again = _ego_xy(moved_run / FCD_FILE), _ego_xy(replayed)
    assert len(original) == round(DURATION_S / 0.1) + 1
    # every recorded ego row again, in order (also on the opposite lane, d > 0)
    assert again[: len(original)] == original
    assert any(float(y) > 0.0 for _, y in again)


def test_overtake_replay_draws_each_recorded_step(moved_run: Path) -> None:
    layers = read_layers(moved_run / LAYERS_FILE)
    run = read_run(moved_run)
    maneuver = {round(float(t), 6): str(m) for t, m in zip(run.trajectory.time_s,
                                                             run.trajectory.maneuver)}
    checked: list[float] = []

    def check(shown_s: float, sim: Any) -> None:
        plan_s = round(shown_s - 0.1, 6)  # the plan the live window showed with these cars
        if plan_s not in layers:
            return
        want = {f"overtake.{s.name}": s for s in layers[plan_s]}
        polys = {i for i in sim.polygon.getIDList() if i.startswith("overtake.")}
        pois = {i for i in sim.poi.getIDList() if i.startswith("overtake.")}
        assert polys | pois == set(want)
        for sid in polys:
            got = sim.polygon.getShape(sid)
            assert [(round(x, 6), round(y, 6)) for x, y in got] == list(want[sid].points)
        assert sim.vehicle.getColor(EGO_ID) == MANEUVER_RGBA[maneuver[plan_s]]
        checked.append(shown_s)

    result = replay(moved_run, on_step=check)
    steps = round(DURATION_S / 0.1) + 1
    assert result.ego_steps == steps and result.max_ego_error_m <= 0.011
    assert result.layer_steps == steps - 1 == len(checked)
    assert {maneuver[round(t - 0.1, 6)] for t in checked} >= {"L", "F", "O"}


def test_the_replay_command(moved_run: Path, tmp_path: Path, capsys) -> None:
    assert main(["replay", str(moved_run)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("replay      ") and "the ego within 0.0" in out
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing"):
        assert main(["replay", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and str(bad) in err and err.count("\n") == 1


def test_a_run_without_fcd_cannot_be_replayed(tmp_path: Path, capsys) -> None:
    out = tmp_path / "plain"
    assert main(["run", "--out", str(out), "--set", "scenario.duration_s=0.5"]) == 0
    capsys.readouterr()
    assert main(["replay", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--fcd" in err and err.count("\n") == 1


def test_sumo_loads_the_layers_as_an_additional_file(moved_run: Path) -> None:
    done = subprocess.run(
        [sumolib.checkBinary("sumo"), "-c", str(moved_run / CONFIG_FILE), "--additional-files",
         f"replay_vtypes.xml,{LAYERS_FILE}", "--end", "1", "--no-step-log", "true"],
        cwd=moved_run, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "Error" not in done.stderr, done.stderr
