"""sumo-gui's view of a run: the planner's layers as SUMO shapes (checked in headless SUMO),
the --gui options, and a screenshot of the live window under Xvfb where it can run."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
import sumolib

from cosim.cli import main
from cosim.sim.gui import (
    LAYERS,
    MANEUVER_RGBA,
    VIEW_ID,
    GuiOptions,
    ShapeDrawer,
    StepLayers,
    parse_layers,
    run_options,
    safe_rings,
    step_layers,
)
from cosim.sim.replay import LAYERS_FILE, read_layers
from cosim.sim.runner import default_planner_factory, run_scenario
from cosim.sim.scenario import Scenario, apply_overrides, from_dict
from cosim.sim.sumo_world import EGO_ID, LEAD_ID, SumoWorld
from overtake.config import RiskMapParams, VehicleParams
from overtake.risk.potential import SafeSet
from overtake.snapshot import Road


def _scenario(duration_s: float = 4.0) -> Scenario:
    return from_dict({
        "scenario": {"name": "gui", "duration_s": duration_s},
        "ego": {"start_speed_mps": 8.0},
        "lead": {"speed_mps": 5.0, "start_gap_m": 30.0},
    })


class _Keeping:
    """The real planner, keeping every plan it returns."""

    def __init__(self, config: Any) -> None:
        self.planner = default_planner_factory(config)
        self.nmpc = getattr(self.planner, "nmpc", None)
        self.plans: list[Any] = []

    def step(self, snapshot: Any, **kw: Any) -> Any:
        plan = self.planner.step(snapshot, **kw)
        self.plans.append(plan)
        return plan


def test_the_ego_colours_are_the_plots() -> None:
    from matplotlib.colors import to_rgb

    from cosim.figures.style import MANEUVER_COLOURS

    for m, name in MANEUVER_COLOURS.items():
        assert MANEUVER_RGBA[m][:3] == tuple(round(255 * c) for c in to_rgb(name)), m


def test_layer_lists_and_options() -> None:
    assert parse_layers("all") == frozenset(LAYERS)
    assert parse_layers("none") == frozenset()
    assert parse_layers(" path, fsm ") == {"path", "fsm"}
    for bad in ("path,bogus", ",", ""):
        with pytest.raises(ValueError, match="known: path"):
            parse_layers(bad)
    for speed in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="speed"):
            GuiOptions(speed=speed)
    with pytest.raises(ValueError, match="unknown layer"):
        GuiOptions(layers=frozenset({"lanes"}))


def test_with_fcd_output_the_window_closes_at_the_end() -> None:
    # sumo-gui completes fcd.xml only when it exits, and the run's files follow it
    assert run_options(True, fcd=True) == GuiOptions(quit_at_end=True)
    assert run_options(GuiOptions(speed=3.0), fcd=False) == GuiOptions(speed=3.0)
    assert run_options(False, fcd=True) is None


@pytest.mark.parametrize("argv, key", [
    (["run", "--gui-speed", "2"], "--gui-speed: needs --gui"),
    (["run", "--gui-quit"], "--gui-quit: needs --gui"),
    (["replay", "x", "--gui-layers", "path"], "--gui-layers: needs --gui"),
    (["run", "--gui", "--gui-speed", "0"], "--gui-speed: must be > 0"),
    (["run", "--gui", "--gui-layers", "path,lanes"], "--gui-layers: unknown layer(s) lanes"),
])
def test_bad_gui_options_are_one_line_errors(tmp_path: Path, capsys, argv, key) -> None:
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)] if argv[0] == "run" else argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {key}") and err.count("\n") == 1, err
    assert not out.exists()


# --- the layers are the plan's own outputs -----------------------------------------------------


@pytest.mark.sumo
def test_each_layer_is_what_the_plan_holds() -> None:
    keeping: list[_Keeping] = []

    def factory(config: Any) -> _Keeping:
        keeping.append(_Keeping(config))
        return keeping[-1]

    run_scenario(_scenario(), planner_factory=factory)
    plans = keeping[0].plans
    assert len(plans) == 40
    with_lead = with_safe = 0
    for plan in plans[::3]:
        step = step_layers(plan, plan.time_s)
        by = {s.name: s for s in step.shapes}
        assert step.maneuver == plan.maneuver.value
        np.testing.assert_allclose(by["path"].points, plan.predicted_xy, atol=0.005)
        np.testing.assert_allclose(by["p_interim"].points[0], plan.p_interim_xy, atol=0.005)
        assert by["p_interim"].poi
        np.testing.assert_allclose(by["p_ref"].points[0], plan.p_ref_xy, atol=0.005)
        np.testing.assert_allclose(by["reach"].points, plan.reachable_set.exterior.coords[:-1],
                                   atol=0.005)
        if plan.lead_shape is not None:
            with_lead += 1
            road = plan.safe_set_query.road
            x, y = road.to_world(plan.lead_shape.vertices[:, 0], plan.lead_shape.vertices[:, 1])
            np.testing.assert_allclose(by["lead"].points[:-1], np.column_stack([x, y]),
                                       atol=0.005)
        # S_SR: its polygons cover exactly the cells of its lattice points
        full = plan.safe_set_query.full
        safe = [shapely.Polygon(s.points) for s in step.shapes if s.layer == "safe"]
        if full.empty:
            assert not safe
            continue
        with_safe += 1
        step_m = plan.safe_set_query.params.grid_resolution_m
        union = shapely.union_all(safe)
        assert union.area == pytest.approx(full.s_m.size * step_m ** 2, rel=0.02)
        assert sum(p.area for p in safe) == pytest.approx(union.area, rel=1e-6)  # no overlap
        x, y = plan.safe_set_query.road.to_world(full.s_m, full.d_m)
        assert shapely.contains_xy(union.buffer(0.011), x, y).all()
    assert with_lead and with_safe


def test_safe_set_with_a_hole_becomes_polygons_without_holes() -> None:
    step_m = 0.1
    s, d = np.meshgrid(np.arange(20) * step_m, -1.75 + np.arange(-6, 7) * step_m)
    ring = (np.abs(np.arange(20)[None, :] - 10) > 3) | (np.abs(np.arange(-6, 7)[:, None]) > 2)
    keep = ring.ravel()
    road = Road(100.0, 5.0, 0.3)

    class Query:  # what safe_rings reads of a SafeSetQuery
        full = SafeSet(s.ravel()[keep], d.ravel()[keep], keep.size)
        params = RiskMapParams()

    Query.road = road  # type: ignore[attr-defined]
    rings = safe_rings(Query)
    polys = [shapely.Polygon(r) for r in rings]
    assert len(polys) >= 2 and all(p.is_valid and not p.interiors for p in polys)
    union = shapely.union_all(polys)
    assert union.area == pytest.approx(keep.sum() * step_m ** 2, rel=5e-3)  # 1 cm vertices
    assert len(union.interiors) == 1  # together they still leave the hole open
    hole_s, hole_d = 10 * step_m, -1.75
    assert not union.contains(shapely.Point(*road.to_world_point(hole_s, hole_d)))


@pytest.mark.sumo
def test_the_drawer_keeps_sumo_shapes_equal_to_the_step() -> None:
    keeping: list[_Keeping] = []

    def factory(config: Any) -> _Keeping:
        keeping.append(_Keeping(config))
        return keeping[-1]

    run_scenario(_scenario(1.0), planner_factory=factory)
    first = step_layers(keeping[0].plans[0], 0.0)
    with SumoWorld(_scenario(), VehicleParams()) as world:
        sim = world.sim_module
        drawer = ShapeDrawer(sim)
        drawer.draw(first)
        ids = sorted(f"overtake.{s.name}" for s in first.shapes if not s.poi)
        assert sorted(i for i in sim.polygon.getIDList() if i.startswith("overtake.")) == ids
        for s in first.shapes:
            if s.poi:
                assert sim.poi.getPosition(f"overtake.{s.name}") == pytest.approx(s.points[0])
            else:
                np.testing.assert_allclose(sim.polygon.getShape(f"overtake.{s.name}"),
                                           s.points, atol=1e-9)
        world.step()
        assert sim.vehicle.getColor(EGO_ID) == MANEUVER_RGBA[first.maneuver]
        assert sim.vehicle.getColor(LEAD_ID)[:3] == (140, 140, 140)
        # the next step: one shape left, the ego in another state, a layer switched off
        moved = StepLayers(0.1, "A", tuple(s for s in first.shapes if s.name == "path"))
        drawer.draw(moved)
        world.step()
        assert [i for i in sim.polygon.getIDList() if i.startswith("overtake.")] == \
            ["overtake.path"]
        assert not [i for i in sim.poi.getIDList() if i.startswith("overtake.")]
        assert sim.vehicle.getColor(EGO_ID) == MANEUVER_RGBA["A"]
        only_fsm = ShapeDrawer(sim, {"fsm"})
        only_fsm.draw(first)
        assert [i for i in sim.polygon.getIDList() if i.startswith("overtake.")] == \
            ["overtake.path"]  # the other drawer's; this one draws none


@pytest.mark.sumo
def test_a_recorded_run_holds_every_step_as_drawn(tmp_path: Path) -> None:
    keeping: list[_Keeping] = []

    def factory(config: Any) -> _Keeping:
        keeping.append(_Keeping(config))
        return keeping[-1]

    out = tmp_path / "fcd"
    summary = run_scenario(_scenario(), out_dir=out, fcd=True, planner_factory=factory)
    recorded = read_layers(out / LAYERS_FILE)
    plans = keeping[0].plans
    assert sorted(recorded) == [round(p.time_s, 6) for p in plans]
    for plan in plans:
        assert recorded[round(plan.time_s, 6)] == step_layers(plan, plan.time_s).shapes
    assert "view" in dict(summary.step_ms.stages)  # its cost is a stage of its own
    # the view does not change the run
    plain = tmp_path / "plain"
    run_scenario(_scenario(), out_dir=plain)
    for name in ("trajectory.csv", "vehicles.csv"):
        assert (plain / name).read_bytes() == (out / name).read_bytes()


# --- the live window, under a virtual display ----------------------------------------------------


@pytest.fixture
def virtual_display() -> Any:
    """A private Xvfb display in DISPLAY, or a skip saying why there is none."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("Xvfb is not installed (Debian: apt-get install xvfb)")
    read_fd, write_fd = os.pipe()
    # -displayfd: Xvfb picks a free display number and writes it to the pipe
    server = subprocess.Popen([xvfb, "-displayfd", str(write_fd), "-screen", "0",
                               "1600x1000x24", "-nolisten", "tcp"], pass_fds=(write_fd,),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_fd)
    try:
        with os.fdopen(read_fd) as pipe:
            number = pipe.readline().strip()
        if not number:
            pytest.skip("Xvfb did not start")
        display = f":{number}"
        probe = subprocess.run(
            [sumolib.checkBinary("sumo-gui"), "-n", str(_scenario().scenario.net_file),
             "--start", "true", "--quit-on-end", "true", "--end", "1"],
            env={**os.environ, "DISPLAY": display}, capture_output=True, text=True, timeout=60)
        if probe.returncode != 0:
            pytest.skip(f"sumo-gui cannot run here: {probe.stderr.strip()[-200:]}")
        yield display
    finally:
        server.terminate()
        server.wait()


@pytest.mark.sumo
@pytest.mark.slow
def test_the_window_follows_the_ego_at_a_readable_zoom(tmp_path: Path, virtual_display: str,
                                                       monkeypatch, paper_scenario) -> None:
    import traci
    from PIL import Image

    monkeypatch.setenv("DISPLAY", virtual_display)
    shot = tmp_path / "view.png"
    at_s = 11.0  # overtaking: the ego in O's colour beside the lead
    seen: dict[str, Any] = {}

    class Shooting(_Keeping):
        def step(self, snapshot: Any, **kw: Any) -> Any:
            plan = super().step(snapshot, **kw)
            if abs(snapshot.time_s - at_s) < 1e-6:
                traci.gui.screenshot(VIEW_ID, str(shot))  # taken after the next step
                seen["maneuver"] = plan.maneuver.value
                seen["boundary"] = traci.gui.getBoundary(VIEW_ID)
            return plan

    # 4x real time: sumo-gui draws every step (as fast as it goes, it draws the screenshot
    # some steps later, when tracking may lag behind the ego)
    options = GuiOptions(speed=4.0, quit_at_end=True)
    scenario = apply_overrides(paper_scenario, [f"scenario.duration_s={at_s + 1.0}"])
    run_scenario(scenario, planner_factory=Shooting, gui=options)
    assert seen["maneuver"] == "O"
    (x0, _), (x1, _) = seen["boundary"]
    assert x1 - x0 == pytest.approx(options.view_width_m, abs=0.5)  # not the whole road
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    h, w, _ = pixels.shape
    assert w >= 1000 and h >= 500  # a window of a usable size
    flat = pixels.reshape(-1, 3)
    _, counts = np.unique(flat, axis=0, return_counts=True)
    assert len(counts) > 10 and counts.max() < 0.9 * len(flat)  # not blank
    ego = int(np.all(flat == MANEUVER_RGBA["O"][:3], axis=1).sum())
    px_per_m = w / options.view_width_m
    footprint_px = VehicleParams().length_m * VehicleParams().width_m * px_per_m ** 2
    # sumo-gui's car shape: body in the vehicle's colour, windows and lights not
    assert 0.25 * footprint_px < ego < 1.2 * footprint_px, (ego, footprint_px)
    purple = int(np.all(flat == (128, 0, 128), axis=1).sum())  # path, p_ref, p_interim
    assert purple > 200
