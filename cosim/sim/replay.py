"""Replaying a run in SUMO: the files ``overtake run --fcd`` writes beside fcd.xml, and
``overtake replay``, which plays them with the planner's view drawn step by step.

A run directory replays anywhere: ``replay.sumocfg`` names only files inside the directory,
by relative paths (SUMO resolves them against the config's own location), so the directory
can be moved or copied to another machine and ``sumo-gui -c DIR/replay.sumocfg`` still runs.

    replay.sumocfg      the config: net, vTypes, the fcd-replay device's input, begin/end
    replay.net.xml      a copy of the scenario's net
    replay_vtypes.xml   the scenario's vTypes and the run-time ones (the lead's sized copy)
    fcd_replay.xml      fcd.xml, the ego's opposite-lane records mapped onto its own lane
    layers.xml          the planner's view of every step as SUMO polygons and POIs

SUMO's shapes have no time: a polygon or POI in an additional file is there from the
start to the end of the simulation (checked against SUMO 1.28's shape attributes; only
TraCI's polygon dynamics animate a shape, and only its alpha or position relative to a
vehicle). So layers.xml, although in SUMO's additional-file format (each shape's id ends in
its step's time, ``reach@12.3``; ``sumo-gui -c replay.sumocfg -a layers.xml`` loads it and
then shows every step at once), is meant for ``overtake replay DIR --gui``:
a TraCI client that runs the replay config and puts each step's shapes in place before the
step that shows them, as the live ``overtake run --gui`` did (``cosim.sim.gui``).
"""

from __future__ import annotations

import logging
import math
import subprocess
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import sumolib

from cosim.sim.gui import (
    LAYERS,
    GuiOptions,
    Pacer,
    Shape,
    ShapeDrawer,
    StepLayers,
    keep_open,
    setup_view,
    start_sumo,
    sumo_gui_args,
)
from cosim.sim.rundir import RunDirError, read_manifest, read_run, write_file
from cosim.sim.scenario import Scenario
from cosim.sim.sumo_world import FCD_FILE, LEAD_RUN_TYPE
from cosim.sim.world import EGO_ID

__all__ = ["REPLAY_FILES", "LAYERS_FILE", "write_fcd_replay", "read_layers", "replay",
           "ReplayResult"]

logger = logging.getLogger(__name__)

CONFIG_FILE = "replay.sumocfg"
NET_FILE = "replay.net.xml"
VTYPES_FILE = "replay_vtypes.xml"
FCD_REPLAY_FILE = "fcd_replay.xml"
LAYERS_FILE = "layers.xml"
REPLAY_FILES = (FCD_REPLAY_FILE, VTYPES_FILE, NET_FILE, LAYERS_FILE, CONFIG_FILE)
_MATCH_TOL_M = 0.011  # [m] fcd.xml rounds positions to 0.01 m


# --- writing -----------------------------------------------------------------------------------


def write_fcd_replay(run_dir: Path, scenario: Scenario, end_s: float,
                     layers: Sequence[StepLayers] = ()) -> Path:
    """The replay files of ``run_dir/fcd.xml`` (see the module docstring); returns the config.

    SUMO's fcd-replay device (``--device.fcd-replay.file``) routes each vehicle over the
    lanes its FCD records name. The ego's records name the opposite lane while it overtakes,
    and the two edges are not connected, so the device rejects that route: fcd_replay.xml
    is fcd.xml with the ego's opposite-lane records mapped onto its own lane at the same
    station (x, y and angle unchanged, which is what the device displays).
    """
    sc = scenario.scenario
    net = scenario.net_info()
    tree = ET.parse(run_dir / FCD_FILE)
    opposite = {e.opposite_lane_id for e in net.route}
    for veh in tree.getroot().iter("vehicle"):
        if veh.get("id") == EGO_ID and veh.get("lane") in opposite:
            if net.single_edge:
                s_m = net.opposite_start_s_m - float(veh.get("pos", "0"))
                lane, pos = net.ego_lane_id, net.ego_lane_pos_m(s_m)
            else:
                s_m = net.lane_station_m(str(veh.get("lane")), float(veh.get("pos", "0")))
                k, pos = net.ego_place(s_m)
                lane = net.route[k].lane_id
            veh.set("lane", lane)
            veh.set("pos", f"{pos:.2f}")
    _write_xml(run_dir / FCD_REPLAY_FILE, tree)

    data = Path(sc.net_file).read_bytes()
    write_file(run_dir / NET_FILE, lambda f: f.write(data), binary=True)

    # every vType of the scenario (fcd.xml names them), then the run-time ones
    additional = ET.Element("additional")
    vtypes = [el for el in ET.parse(sc.vtypes_file).getroot().iter("vType")]
    additional.extend(vtypes)
    if scenario.lead.enabled:
        source = next((el for el in vtypes if el.get("id") == scenario.lead.type), None)
        attrs = dict(source.attrib) if source is not None else {}
        attrs.update(id=LEAD_RUN_TYPE, length=f"{scenario.lead.length_m:g}",
                     width=f"{scenario.lead.width_m:g}")
        ET.SubElement(additional, "vType", attrs)
    ET.indent(additional)
    _write_xml(run_dir / VTYPES_FILE, ET.ElementTree(additional))

    write_layers(run_dir / LAYERS_FILE, layers)

    config = ET.Element("configuration")
    inp = ET.SubElement(config, "input")
    ET.SubElement(inp, "net-file", value=NET_FILE)
    ET.SubElement(inp, "additional-files", value=VTYPES_FILE)
    timing = ET.SubElement(config, "time")
    ET.SubElement(timing, "begin", value="0")
    ET.SubElement(timing, "end", value=f"{end_s + 2 * sc.step_s:.6g}")
    ET.SubElement(timing, "step-length", value=f"{sc.step_s:.6g}")
    device = ET.SubElement(config, "device")
    ET.SubElement(device, "device.fcd-replay.file", value=FCD_REPLAY_FILE)
    report = ET.SubElement(config, "report")
    ET.SubElement(report, "no-warnings", value="true")  # unconnected-edge notes only
    path = run_dir / CONFIG_FILE
    ET.indent(config)
    _write_xml(path, ET.ElementTree(config))
    return path


def write_layers(path: Path, steps: Sequence[StepLayers]) -> None:
    """Every step's shapes as SUMO ``<poly>`` / ``<poi>`` elements, id ``name@time`` (the
    shape's name, the step's scenario time [s]), type the layer."""
    root = ET.Element("additional")
    # (no double hyphen in an XML comment: no option names)
    root.append(ET.Comment(" the planner's view of every step, id = name@time [s]; drawn step "
                           "by step by overtake replay "))
    for step in steps:
        t = f"{step.time_s:.6g}"
        for s in step.shapes:
            color = ",".join(str(c) for c in s.rgba)
            if s.poi:
                x, y = s.points[0]
                el = ET.SubElement(root, "poi", id=f"{s.name}@{t}", type=s.layer, color=color,
                                   layer=str(s.z), x=repr(x), y=repr(y),
                                   width=repr(s.size_m), height=repr(s.size_m))
            else:
                el = ET.SubElement(root, "poly", id=f"{s.name}@{t}", type=s.layer, color=color,
                                   fill="1" if s.fill else "0", layer=str(s.z),
                                   shape=" ".join(f"{x!r},{y!r}" for x, y in s.points))
                if s.line_width_m:
                    el.set("lineWidth", repr(s.line_width_m))
    ET.indent(root)
    _write_xml(path, ET.ElementTree(root))


def read_layers(path: Path) -> dict[float, tuple[Shape, ...]]:
    """layers.xml -> the shapes of each step, by step time [s]."""
    by_time: dict[float, list[Shape]] = {}
    for el in ET.parse(path).getroot():
        if el.tag not in ("poly", "poi"):
            continue
        name, _, t_text = el.get("id", "").rpartition("@")
        t = round(float(t_text), 6)
        rgba = tuple(int(c) for c in el.get("color", "0,0,0,255").split(","))
        common: dict[str, Any] = dict(layer=el.get("type", ""), name=name,
                                      rgba=rgba)
        if el.tag == "poi":
            shape = Shape(points=((float(el.get("x", "0")), float(el.get("y", "0"))),),
                          poi=True, size_m=float(el.get("width", "0")), **common)
        else:
            points = tuple((float(x), float(y)) for x, y in
                           (p.split(",") for p in el.get("shape", "").split()))
            shape = Shape(points=points, fill=el.get("fill") in ("1", "true"),
                          line_width_m=float(el.get("lineWidth", "0")), **common)
        by_time.setdefault(t, []).append(shape)
    return {t: tuple(s) for t, s in by_time.items()}


def _write_xml(path: Path, tree: ET.ElementTree[Any]) -> None:
    write_file(path, lambda f: tree.write(f, encoding="UTF-8", xml_declaration=True),
               binary=True)


# --- replaying -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayResult:
    steps: int  # SUMO steps replayed
    ego_steps: int  # of them, steps that showed the ego (compared with fcd.xml)
    max_ego_error_m: float  # [m] largest distance of the replayed ego from its fcd.xml row
    layer_steps: int  # steps that had recorded shapes to draw


def replay(run_dir: str | Path, gui: GuiOptions | None = None,
           on_step: Callable[[float, ModuleType], None] | None = None) -> ReplayResult:
    """Play ``run_dir/replay.sumocfg`` through TraCI with the recorded layers drawn step by
    step: in sumo-gui with ``gui`` (following the ego, paced to ``gui.speed``), headless
    with plain ``sumo`` otherwise (as fast as it goes). Each step the replayed ego is
    compared with its fcd.xml row. ``on_step(scenario time shown, traci)`` is called after
    each step (tests). RunDirError if the directory is no complete run directory with
    replay files."""
    import traci

    path = Path(run_dir)
    record = read_run(path)  # complete and current, or RunDirError
    missing = [n for n in (FCD_FILE, *REPLAY_FILES) if n not in read_manifest(path)["files"]]
    if missing:
        raise RunDirError(f"{path}: has no {missing[0]}; a run replays when recorded with "
                          f"overtake run --fcd")
    step_s = float(record.scenario["scenario"]["step_s"])
    layers = read_layers(path / LAYERS_FILE)
    maneuvers = {round(float(t), 6): str(m) for t, m in
                 zip(record.trajectory.time_s, record.trajectory.maneuver)}
    ego_rows = _ego_fcd_rows(path / FCD_FILE)
    end_s = max(ego_rows) if ego_rows else 0.0

    cmd = [sumolib.checkBinary("sumo-gui" if gui else "sumo"), "-c", str(path / CONFIG_FILE),
           "--no-step-log", "true", *(sumo_gui_args(gui) if gui else [])]
    process = start_sumo(traci, cmd)
    # drawn headless too: what a replay shows does not depend on a display (tests)
    drawer = ShapeDrawer(traci, gui.layers if gui else LAYERS)
    pacer = Pacer(gui.speed if gui else math.inf)
    steps = ego_steps = layer_steps = 0
    max_error = 0.0
    tracking = False
    ok = False
    try:
        while True:
            # the step from SUMO time T shows the FCD records of scenario time T; before it,
            # the plan of the step before, as the live run drew it (cosim.sim.gui)
            shown = round(traci.simulation.getTime(), 6)
            if shown > end_s + 1e-9:
                break
            plan_t = round(shown - step_s, 6)
            shapes = layers.get(plan_t, ())
            layer_steps += bool(shapes)
            pacer.wait(shown)
            drawer.draw(StepLayers(plan_t, maneuvers.get(plan_t, "-"), shapes))
            traci.simulationStep()
            steps += 1
            if EGO_ID in traci.vehicle.getIDList():
                x, y = traci.vehicle.getPosition(EGO_ID)
                if gui is not None and not tracking:
                    setup_view(traci, gui, x, y)
                    tracking = True
                row = ego_rows.get(shown)
                if row is not None:
                    ego_steps += 1
                    max_error = max(max_error, math.hypot(x - row[0], y - row[1]))
            if on_step is not None:
                on_step(shown, traci)
        ok = True
    finally:
        _close(traci, process, keep=ok and gui is not None and not gui.quit_at_end)
    if ego_steps and max_error > _MATCH_TOL_M:
        logger.warning("the replayed ego was up to %.3f m from its fcd.xml rows", max_error)
    return ReplayResult(steps, ego_steps, max_error, layer_steps)


def _close(sim: ModuleType, process: subprocess.Popen[Any], keep: bool) -> None:
    try:
        sim.close(wait=False)
    finally:
        if keep:
            keep_open(process)
        else:
            if process.poll() is None and not _exits(process):
                process.terminate()
            process.wait()


def _exits(process: subprocess.Popen[Any], timeout_s: float = 5.0) -> bool:
    try:
        process.wait(timeout=timeout_s)
        return True
    except subprocess.TimeoutExpired:
        return False


def _ego_fcd_rows(path: Path) -> dict[float, tuple[float, float]]:
    """fcd.xml's ego rows: scenario time -> front bumper (x, y) [m]."""
    rows: dict[float, tuple[float, float]] = {}
    t = math.nan
    for _, el in ET.iterparse(path, events=("start",)):
        if el.tag == "timestep":
            t = round(float(el.get("time", "nan")), 6)
        elif el.tag == "vehicle" and el.get("id") == EGO_ID:
            rows[t] = (float(el.get("x", "nan")), float(el.get("y", "nan")))
    return rows

