"""Watching a run in sumo-gui: the view that follows the ego, and the planner's view drawn as
SUMO shapes.

Each planner step becomes a ``StepLayers``: the ego's FSM state and the planner's outputs as
SUMO polygons and POIs in world coordinates, one switchable layer each (``LAYERS``):

    path   the NMPC's predicted path (a polyline)
    refs   p_ref (a cross, the manoeuvre target) and p_interim (a dot, eq. (13)'s point)
    reach  the reachable set R (filled)
    safe   the safe-and-reachable set S_SR: the union of its risk-map lattice cells (filled;
           split where it would have holes, which SUMO polygons cannot)
    lead   the lead's configuration-space hexagon with its velocity triangles (outline)
    fsm    the ego's colour: the manoeuvre's colour of the plots (L green, F blue, O gold,
           A red); the lead grey as in the plots (its vType's yellow is too close to O's)

Nothing is recomputed here: the shapes are read from the planner's ``Plan`` (S_SR is the
plan's own lattice query, evaluated in full as for the plots). ``ShapeDrawer`` puts a step's
shapes into a running SUMO through the TraCI API (libsumo and plain ``sumo`` take polygons
too, which the tests use); ``LiveView`` adds what only sumo-gui has (tracking the ego at a
readable zoom) and paces the loop to wall-clock time. A step's shapes are drawn before the
SUMO step that shows the vehicles one step later: sumo-gui redraws only on a step, so the
window shows the plan made at t with the vehicles at t + dt (the predicted path starts where
the ego was, its second point is where the ego is drawn). The FCD replay
(``cosim.sim.replay``) draws the recorded layers with the same convention.
"""

from __future__ import annotations

import logging
import math
import subprocess
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from types import ModuleType
from typing import Any

import numpy as np
import sumolib

from cosim.sim.geometry import Mirror
from cosim.sim.world import EGO_ID

LEAD_ID = "lead"  # cosim.sim.sumo_world's id of the lead (it imports this module)

logger = logging.getLogger(__name__)

LAYERS = ("path", "refs", "reach", "safe", "lead", "fsm")
VIEW_ID = "View #0"  # sumo-gui's first (and here only) view

# RGBA, the plots' colours (cosim.figures.style, matplotlib's names; a test checks them)
MANEUVER_RGBA = {"L": (44, 160, 44, 255), "F": (31, 119, 180, 255), "O": (255, 215, 0, 255),
                 "A": (214, 39, 40, 255)}
_PURPLE = (128, 0, 128, 255)  # the animation's prediction and references
# see-through, light enough to show on sumo-gui's "real world" grass and on the road
_REACH_RGBA = (80, 160, 255, 90)  # blue
_SAFE_RGBA = (150, 255, 150, 120)  # green
_LEAD_RGBA = (255, 127, 14, 255)  # tab:orange
LEAD_RGBA = (140, 140, 140, 255)  # the plots' grey lead: the lead's own yellow is O's
# SUMO draw layers, above the lanes (sumo-gui draws a shape of layer 1 under them), the
# sets under the markers
_Z = {"reach": 10, "safe": 11, "lead": 12, "path": 13, "refs": 14}
_LINE_M = {"path": 0.25, "refs": 0.25, "lead": 0.2}  # [m] polyline widths
_CROSS_ARM_M = 0.8  # [m] p_ref's cross
_DOT_M = 1.0  # [m] p_interim's dot diameter

_CONNECT_TIMEOUT_S = 60.0  # [s] for SUMO to load and listen (traci's default: 60 x 1 s)
DEFAULT_WINDOW_PX = (1280, 800)  # sumo-gui's window; its view is ~1270 x 610 px of it
DEFAULT_VIEW_WIDTH_M = 80.0  # [m] along the road: a 4.8 m car is ~75 px long


@dataclass(frozen=True)
class Shape:
    """One SUMO polygon (``points`` >= 2) or POI (one point), world coordinates."""

    layer: str  # one of LAYERS
    name: str  # unique within a step, e.g. "reach", "safe.1", "p_ref"
    points: tuple[tuple[float, float], ...]  # [m]
    rgba: tuple[int, int, int, int]
    poi: bool = False  # a POI at points[0] of diameter size_m
    fill: bool = False
    line_width_m: float = 0.0  # [m] outline / polyline width (not filled)
    size_m: float = 0.0  # [m] POI diameter

    @property
    def z(self) -> int:
        return _Z[self.layer]


@dataclass(frozen=True)
class StepLayers:
    """What the planner saw at ``time_s``: the ego's FSM state and the shapes."""

    time_s: float  # [s] scenario time of the plan
    maneuver: str  # "L" | "F" | "O" | "A"; "-" without a planner
    shapes: tuple[Shape, ...] = ()

    def only(self, layers: Iterable[str]) -> StepLayers:
        keep = frozenset(layers)
        return StepLayers(self.time_s, self.maneuver,
                          tuple(s for s in self.shapes if s.layer in keep))

    def mirrored(self, mirror: Mirror) -> StepLayers:
        """The shapes reflected: a left-hand net's planner frame -> the net's coordinates."""
        return StepLayers(self.time_s, self.maneuver,
                          tuple(replace(s, points=mirror.shape(s.points)) for s in self.shapes))


@dataclass(frozen=True)
class GuiOptions:
    """How sumo-gui shows a run (``overtake run --gui``, ``overtake replay --gui``)."""

    speed: float = 1.0  # simulated time per wall time; math.inf: as fast as SUMO goes
    quit_at_end: bool = False  # False: the window stays open until the user closes it
    layers: frozenset[str] = field(default_factory=lambda: frozenset(LAYERS))
    window_px: tuple[int, int] = DEFAULT_WINDOW_PX
    view_width_m: float = DEFAULT_VIEW_WIDTH_M  # [m]
    schema: str = "real world"  # sumo-gui's scheme that draws cars as cars

    def __post_init__(self) -> None:
        if not self.speed > 0.0:  # also NaN
            raise ValueError(f"gui speed must be > 0, got {self.speed}")
        unknown = sorted(self.layers - set(LAYERS))
        if unknown:
            raise ValueError(f"unknown layer(s) {', '.join(unknown)} (known: {', '.join(LAYERS)})")


def run_options(gui: bool | GuiOptions, fcd: bool) -> GuiOptions | None:
    """The options a run uses (None: no sumo-gui). With FCD output the window closes at the
    end: sumo-gui completes its output files only when it exits, and the run's files are
    written after SUMO is done (``overtake replay DIR --gui`` shows the run again and stays
    open)."""
    options = GuiOptions() if gui is True else (gui or None)
    if options is not None and fcd and not options.quit_at_end:
        logger.info("sumo-gui closes at the end of the run: fcd.xml is complete only then")
        options = replace(options, quit_at_end=True)
    return options


def parse_layers(text: str) -> frozenset[str]:
    """``"all"``, ``"none"`` or a comma-separated subset of LAYERS; ValueError otherwise."""
    text = text.strip()
    if text == "all":
        return frozenset(LAYERS)
    if text == "none":
        return frozenset()
    names = {n.strip() for n in text.split(",") if n.strip()}
    unknown = sorted(names - set(LAYERS))
    if unknown or not names:
        raise ValueError(f"unknown layer(s) {', '.join(unknown) or repr(text)} "
                         f"(known: {', '.join(LAYERS)}, or all, none)")
    return frozenset(names)


def sumo_gui_args(options: GuiOptions) -> list[str]:
    """sumo-gui's command-line options for a TraCI-driven run."""
    w, h = options.window_px
    # --delay 0: under TraCI sumo-gui does not pace the steps by its delay, LiveView does
    return ["--start", "true", "--quit-on-end", "true" if options.quit_at_end else "false",
            "--window-size", f"{w},{h}", "--delay", "0"]


# --- the planner's view as shapes ---------------------------------------------------------------


def step_layers(plan: Any, time_s: float) -> StepLayers:
    """The shapes of the plan made at ``time_s`` (an ``overtake.plan.Plan``; a plan without
    its fields gives what it has, at least its manoeuvre)."""
    maneuver = str(getattr(plan.maneuver, "value", plan.maneuver))
    shapes: list[Shape] = []
    predicted = getattr(plan, "predicted_xy", None)
    if predicted is not None:
        p = np.asarray(predicted, dtype=float)
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) >= 2:
            shapes.append(Shape("path", "path", _points(p), _PURPLE,
                                line_width_m=_LINE_M["path"]))
    ref = getattr(plan, "p_ref_xy", None)
    if ref is not None and all(math.isfinite(v) for v in ref):
        x, y = float(ref[0]), float(ref[1])
        a = _CROSS_ARM_M
        cross = ((x, y), (x + a, y + a), (x, y), (x - a, y + a), (x, y), (x - a, y - a),
                 (x, y), (x + a, y - a), (x, y))
        shapes.append(Shape("refs", "p_ref", _points(cross), _PURPLE,
                            line_width_m=_LINE_M["refs"]))
    interim = getattr(plan, "p_interim_xy", None)
    if interim is not None and all(math.isfinite(v) for v in interim):
        shapes.append(Shape("refs", "p_interim", _points([interim]), _PURPLE, poi=True,
                            size_m=_DOT_M))
    query = getattr(plan, "safe_set_query", None)
    if query is not None:
        reach = plan.reachable_set
        if not reach.is_empty:
            shapes.append(Shape("reach", "reach", _points(reach.exterior.coords[:-1]),
                                _REACH_RGBA, fill=True))
        for i, ring in enumerate(safe_rings(query)):
            shapes.append(Shape("safe", f"safe.{i}", ring, _SAFE_RGBA, fill=True))
        lead = getattr(plan, "lead_shape", None)
        if lead is not None:
            v = np.asarray(lead.vertices, dtype=float)
            x, y = query.road.to_world(v[:, 0], v[:, 1])
            hexagon = np.column_stack([x, y])
            shapes.append(Shape("lead", "lead", _points(np.vstack([hexagon, hexagon[:1]])),
                                _LEAD_RGBA, line_width_m=_LINE_M["lead"]))
    return StepLayers(float(time_s), maneuver, tuple(shapes))


def safe_rings(query: Any) -> list[tuple[tuple[float, float], ...]]:
    """S_SR (``query.full``, the safe lattice points of the area) as world polygons without
    holes: each lattice point is the cell of one grid step around it; the cells are joined
    row by row into runs, the runs into polygons."""
    import shapely  # here: the CLI's parser imports this module for LAYERS

    full = query.full
    if full.empty:
        return []
    step = float(query.params.grid_resolution_m)
    # integer indices from a lattice point (the lattice is aligned to the lane centre, not
    # to 0): neighbouring cells share their edges exactly
    s0, d0 = float(full.s_m.min()), float(full.d_m.min())
    ij = np.unique(np.column_stack([np.round((full.d_m - d0) / step),
                                    np.round((full.s_m - s0) / step)]).astype(np.int64),
                   axis=0)  # sorted by row (d), then s
    row, col = ij[:, 0], ij[:, 1]
    cut = np.flatnonzero((np.diff(row) != 0) | (np.diff(col) != 1)) + 1
    first = np.concatenate([[0], cut])
    last = np.concatenate([cut, [len(ij)]]) - 1
    union = shapely.union_all(shapely.box(col[first] - 0.5, row[first] - 0.5,
                                          col[last] + 0.5, row[first] + 0.5))
    rings = []
    for poly in _without_holes(union):
        ring = np.asarray(shapely.simplify(poly, 0.0).exterior.coords, dtype=float)[:-1]
        x, y = query.road.to_world(s0 + ring[:, 0] * step, d0 + ring[:, 1] * step)
        rings.append(_points(np.column_stack([x, y])))
    return rings


def _without_holes(geom: Any) -> list[Any]:
    """The polygons of ``geom``, each with holes cut apart along a line through a hole."""
    import shapely

    todo, done = _polygons(geom), []
    while todo:
        poly = todo.pop()
        if not poly.interiors:
            done.append(poly)
            continue
        # a vertical line through a point inside the hole opens it into two notches
        x = shapely.Polygon(poly.interiors[0]).representative_point().x
        lo_x, lo_y, _, hi_y = poly.bounds
        left = shapely.box(lo_x - 1.0, lo_y - 1.0, x, hi_y + 1.0)
        todo += _polygons(shapely.intersection(poly, left))
        todo += _polygons(shapely.difference(poly, left))
    return done


def _polygons(geom: Any) -> list[Any]:
    import shapely

    return [g for g in getattr(geom, "geoms", [geom])
            if isinstance(g, shapely.Polygon) and not g.is_empty]


def _points(xy: Any) -> tuple[tuple[float, float], ...]:
    return tuple((round(float(x), 2), round(float(y), 2)) for x, y in xy)  # [m] to 1 cm


# --- drawing into SUMO --------------------------------------------------------------------------


class ShapeDrawer:
    """Keeps a running SUMO's polygons and POIs equal to one step's shapes (TraCI API of the
    ``sim`` module: traci or libsumo). Ids are ``overtake.<name>``; a shape that stays is
    reshaped, not re-added."""

    PREFIX = "overtake."

    def __init__(self, sim: ModuleType, layers: Iterable[str] = LAYERS) -> None:
        self.sim = sim
        self.layers = frozenset(layers)
        self._polys: dict[str, Shape] = {}
        self._pois: dict[str, Shape] = {}
        self._ego_rgba: tuple[int, int, int, int] | None = None
        self._lead_grey = False

    def draw(self, step: StepLayers) -> None:
        shapes = step.only(self.layers).shapes
        polys = {self.PREFIX + s.name: s for s in shapes if not s.poi}
        pois = {self.PREFIX + s.name: s for s in shapes if s.poi}
        sim = self.sim
        for sid in [k for k in self._polys if k not in polys]:
            sim.polygon.remove(sid, self._polys.pop(sid).z)
        for sid in [k for k in self._pois if k not in pois]:
            sim.poi.remove(sid, self._pois.pop(sid).z)
        for sid, s in polys.items():
            old = self._polys.get(sid)
            if old is not None and (old.fill, old.rgba, old.line_width_m) == (
                    s.fill, s.rgba, s.line_width_m):
                if old.points != s.points:
                    sim.polygon.setShape(sid, s.points)
            else:
                if old is not None:
                    sim.polygon.remove(sid, old.z)
                sim.polygon.add(sid, s.points, s.rgba, fill=s.fill, polygonType=s.layer,
                                layer=s.z, lineWidth=s.line_width_m or 1.0)
            self._polys[sid] = s
        for sid, s in pois.items():
            if sid in self._pois:
                x, y = s.points[0]
                sim.poi.setPosition(sid, x, y)
            else:
                x, y = s.points[0]
                sim.poi.add(sid, x, y, s.rgba, poiType=s.layer, layer=s.z, width=s.size_m,
                            height=s.size_m)
            self._pois[sid] = s
        if "fsm" in self.layers:
            present = sim.vehicle.getIDList()
            rgba = MANEUVER_RGBA.get(step.maneuver)
            if rgba is not None and rgba != self._ego_rgba and EGO_ID in present:
                sim.vehicle.setColor(EGO_ID, rgba)
                self._ego_rgba = rgba
            if not self._lead_grey and LEAD_ID in present:
                sim.vehicle.setColor(LEAD_ID, LEAD_RGBA)
                self._lead_grey = True


class Pacer:
    """Sleeps so that simulated time runs at ``speed`` x wall-clock time."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self._start: tuple[float, float] | None = None  # (wall [s], simulated [s])

    def wait(self, sim_time_s: float) -> None:
        if math.isinf(self.speed):
            return
        now = time.perf_counter()
        if self._start is None:
            self._start = (now, sim_time_s)
            return
        due = self._start[0] + (sim_time_s - self._start[1]) / self.speed
        if due > now:
            time.sleep(due - now)


def setup_view(sim: ModuleType, options: GuiOptions, x_m: float, y_m: float) -> None:
    """sumo-gui's view: ``view_width_m`` of road around (x, y) (the height follows the
    window's shape), then tracking the ego, which keeps that zoom."""
    half = 0.5 * options.view_width_m
    sim.gui.setSchema(VIEW_ID, options.schema)
    sim.gui.setBoundary(VIEW_ID, x_m - half, y_m - 0.25 * half, x_m + half, y_m + 0.25 * half)
    sim.gui.trackVehicle(VIEW_ID, EGO_ID)


class LiveView:
    """What ``overtake run`` does for sumo-gui and for the replay's layers, once per step:
    ``update(time_s, plan)`` before the SUMO step. With ``options`` (sumo-gui) it paces the
    loop and draws the shapes; with ``record`` it keeps every step's shapes (all layers) for
    the FCD replay. ``mirror`` (a left-hand net's): the plan and the ego's position are in the
    planner's mirrored frame; what is drawn and kept is in the net's coordinates."""

    def __init__(self, sim: ModuleType | None, options: GuiOptions | None, record: bool,
                 mirror: Mirror | None = None) -> None:
        self.options = options
        self._mirror = mirror
        self.recorded: list[StepLayers] | None = [] if record else None
        self._drawer = ShapeDrawer(sim, options.layers) if sim is not None and options \
            else None
        self._pacer = Pacer(options.speed) if options is not None else None
        self._sim = sim
        self._tracking = False

    def update(self, time_s: float, plan: Any, ego_xy: tuple[float, float]) -> None:
        """``plan``: this step's (None: a SUMO-driven ego, no planner to draw)."""
        if self._pacer is not None:
            self._pacer.wait(time_s)
        if self._drawer is None and self.recorded is None:
            return
        step = step_layers(plan, time_s) if plan is not None else StepLayers(time_s, "-")
        if self._mirror is not None:
            step = step.mirrored(self._mirror)
            ego_xy = self._mirror.point(*ego_xy)
        if self.recorded is not None:
            self.recorded.append(step)
        if self._drawer is not None:
            assert self.options is not None and self._sim is not None
            if not self._tracking:
                setup_view(self._sim, self.options, *ego_xy)
                self._tracking = True
            self._drawer.draw(step)


def start_sumo(traci: ModuleType, cmd: list[str]) -> subprocess.Popen[Any]:
    """Start SUMO (``cmd``) as a TraCI server and connect ``traci`` to it; returns the
    process, which outlives the connection when sumo-gui keeps its window open."""
    port = sumolib.miscutils.getFreeSocketPort()
    # SUMO's start-up chatter would mix with the CLI's output on stdout
    process = subprocess.Popen([*cmd, "--remote-port", str(port)], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + _CONNECT_TIMEOUT_S
    try:
        # one attempt at a time: traci's own retries print to stdout and wait 1 s each
        while True:
            try:
                traci.init(port, numRetries=0, proc=process)
                break
            except traci.FatalTraCIError:  # not listening yet; a dead SUMO raises another
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
    except BaseException:
        if process.poll() is None:
            process.terminate()
        process.wait()
        raise
    return process


# --- windows left open ---------------------------------------------------------------------------

_open_windows: list[subprocess.Popen[Any]] = []


def keep_open(process: subprocess.Popen[Any]) -> None:
    """A sumo-gui whose TraCI client is done but whose window stays until the user closes it
    (``wait_for_windows``)."""
    _open_windows.append(process)


def open_windows() -> int:
    return sum(1 for p in _open_windows if p.poll() is None)


def wait_for_windows() -> None:
    """Block until every sumo-gui window left open is closed; on an interrupt close them."""
    try:
        while _open_windows:
            _open_windows[0].wait()
            _open_windows.pop(0)
    except BaseException:
        close_windows()
        raise


def close_windows() -> None:
    """Close the windows left open (the command that opened them failed)."""
    while _open_windows:
        process = _open_windows.pop()
        if process.poll() is None:
            process.terminate()
        process.wait()

