"""Figures and animation from run directories (Agg, no display)."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from cosim.cli import main
from cosim.figures.animation import AnimationError, animate_run
from cosim.figures.plots import FIGURE_FILES, plot_run
from cosim.sim.rundir import RunDirError, read_run
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, default_scenario_path, load_scenario

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def planner_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("planner_run")
    sc = apply_overrides(load_scenario(default_scenario_path()), ["scenario.duration_s=14"])
    run_scenario(sc, out_dir=out, record_sets=True)
    return out


def _png_ok(path: Path, min_size: tuple[int, int] = (600, 300)) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as im:
        assert im.size[0] >= min_size[0] and im.size[1] >= min_size[1]
        assert len(im.convert("RGB").getcolors(1 << 20) or []) > 10  # not blank


def test_figures_of_a_planner_run(planner_run: Path, tmp_path: Path) -> None:
    paths = plot_run(planner_run, out_dir=tmp_path)
    assert [p.name for p in paths] == list(FIGURE_FILES)
    for p in paths:
        _png_ok(p)


def test_animation_has_the_frames_and_sets(planner_run: Path, tmp_path: Path) -> None:
    run = read_run(planner_run)
    assert run.sets is not None
    path = animate_run(run, tmp_path, every=10, t_start_s=9.0)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 5  # t = 9, 10, 11, 12, 13 s
    with pytest.raises(AnimationError, match="format"):
        animate_run(run, tmp_path, fmt="avi")


def test_sumo_driver_run_has_no_prediction_figure(tmp_path: Path) -> None:
    sc = apply_overrides(load_scenario(default_scenario_path()),
                         ["ego.driver=sumo", "scenario.duration_s=10"])
    run_scenario(sc, out_dir=tmp_path)
    paths = plot_run(tmp_path, animation=True, every=20)
    assert sorted(p.name for p in paths) == ["animation.gif", "commands.png", "topview.png"]


def test_cli_plot_and_its_errors(planner_run: Path, tmp_path: Path, capsys) -> None:
    assert main(["plot", str(planner_run), "--no-animation"]) == 0
    assert all((planner_run / f).is_file() for f in FIGURE_FILES)
    capsys.readouterr()
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a run directory" in err and err.count("\n") == 1
    assert main(["plot", str(tmp_path / "missing")]) == 2
    with pytest.raises(RunDirError):
        read_run(tmp_path)


def test_run_with_plot_writes_everything(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["run", "--out", str(out), "--plot", "--set", "scenario.duration_s=6"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"sets.npz", "animation.gif", *FIGURE_FILES} <= names
