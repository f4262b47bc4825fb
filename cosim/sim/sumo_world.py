"""The traffic world: SUMO through libsumo (or TraCI). The only module that drives the simulator.

The simulation module is injectable: ``sim="libsumo"`` (default, in-process, fast) or
``sim="traci"`` (a SUMO process over a socket; needed for ``gui=True``, which runs sumo-gui).
Both expose the same API, so the loop code is the same; the runs are identical.

What SUMO does and what it does not (checked with SUMO 1.28, see tests/test_cosim_sumo.py):

- Positions are FRONT-BUMPER middles and angles compass degrees; this module converts to
  footprint centres and psi (``cosim.sim.geometry``) in both directions.
- The ego is a SUMO vehicle that SUMO never drives (speedMode 0, laneChangeMode 0): each
  step it is placed with ``moveToXY(..., keepRoute=2)``, which keeps the exact x, y, angle
  and maps the ego onto the nearest lane. Once its front bumper is across the centre line
  that is the opposite edge (its route becomes that one edge); when it comes back, SUMO maps
  it back onto its own edge. ``step`` checks both the pushed position and that mapping.
- On the opposite edge SUMO's oncoming cars treat the ego as a leader driving their way, so
  SUMO's collision list and gaps are unreliable there: ``cosim.sim.safety`` computes its own.
- libsumo runs one simulation per process; a second ``SumoWorld`` while one is open raises.
- ``ego.driver = "sumo"``: SUMO drives the ego itself (vType ``ego.sumo_type``, its desired
  speed as the vehicle's maximum speed, continuous lane changes of ``ego.sumo_lane_change_s``
  via ``--lanechange.duration``); ``move_ego`` is then not used and ``read().ego_sumo`` is
  the ego's state.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import sumolib
from traci import constants as tc  # pure Python; the same values as self._sim.constants

from cosim.sim.geometry import centre_from_front, front_from_centre
from cosim.sim.netinfo import NetInfo
from cosim.sim.rundir import write_file
from cosim.sim.scenario import Scenario, ScenarioError, flow_vtype, lead_start_s_m
from cosim.sim.traffic import (
    ArrivalFeed,
    Occupant,
    PrefillVehicle,
    flow_rngs,
    iter_poisson_arrivals,
    prefill,
    prefill_rngs,
)
from cosim.sim.world import EGO_ID, SumoCollision, WorldState, perceive
from overtake.config import VehicleParams
from overtake.snapshot import Direction, PerceivedVehicle

__all__ = ["SumoWorld", "WorldState", "perceive", "EGO_ID", "LEAD_ID", "write_fcd_replay"]

logger = logging.getLogger(__name__)

LEAD_ID = "lead"
LEAD_RUN_TYPE = "lead@run"  # the run's copy of the lead's vType (the scenario sets its size)
FCD_FILE = "fcd.xml"
REPLAY_FILES = ("fcd_replay.xml", "replay_vtypes.xml", "replay.sumocfg")
_EGO_ROUTE = "route_ego_edge"
_OPP_ROUTE = "route_opposite_edge"
# Read every step. A vehicle's length and width never change once it is inserted (the run's
# vTypes are sized before), so they are read once at departure (``_sizes``), and only the
# ego's edge is needed: fewer variables for libsumo to collect and convert each step.
_SUBSCRIBED = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED)
_SUBSCRIBED_EGO = (*_SUBSCRIBED, tc.VAR_ROAD_ID)
_MOVE_TOL_M = 1e-3  # [m] SUMO must put the ego's front bumper where it was pushed
# speedMode bits: 1 safe speed, 2 max accel, 4 max decel, 8/16/32 junction rules.
_SPEED_MODE_IGNORE_TRAFFIC = 2 | 4  # only its own accel/decel limits
_INSERT_LATE_S = 1.0  # [s] warn when SUMO delays an insertion longer (blocked departPos)
# Flow arrivals are handed to SUMO this long before they depart (more than one step, so none
# is ever added with a departure in SUMO's past); only these are drawn ahead of time.
_FLOW_LOOKAHEAD_S = 1.0  # [s]
# A flow is reported as above the lane's capacity when, at the end of the run, at least this
# many of its vehicles (and this share of those due) are still waiting to be inserted.
_SATURATED_BACKLOG = 10
_SATURATED_SHARE = 0.1

SIM_MODULES = ("libsumo", "traci")
_GUI_DELAY_MS = 100  # sumo-gui waits this long per step: about real time at 0.1 s steps

_active = False  # libsumo: one simulation per process


def close_libsumo() -> None:
    """Close a libsumo simulation still open in this process, if any: a process that runs
    one scenario after another (a sweep's run worker) starts each from a closed libsumo."""
    global _active
    _active = False
    lib = sys.modules.get("libsumo")
    if lib is not None:
        with contextlib.suppress(Exception):  # e.g. SUMO died with the run
            if lib.simulation.isLoaded():
                lib.close()


def has_display() -> bool:
    """Whether a GUI can open (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def load_sim_module(sim: str | ModuleType) -> ModuleType:
    """``"libsumo"`` / ``"traci"`` -> the module; a module is returned as it is."""
    if isinstance(sim, ModuleType):
        return sim
    if sim not in SIM_MODULES:
        raise ValueError(f"sim must be one of {list(SIM_MODULES)}, got {sim!r}")
    return importlib.import_module(sim)


@dataclass
class _Flow:
    """A random flow during the run (mutable: counts what SUMO has inserted)."""

    feed: ArrivalFeed
    vtype: str
    prefix: str  # vehicle ids: prefix.<arrival index> (prefix.pre<i> when prefilled)
    flow_veh_per_hour: float
    inserted: int = 0  # its vehicles SUMO inserted, prefilled ones included


@dataclass(frozen=True)
class _Planned:
    """A non-ego vehicle this world will insert."""

    vehicle_id: str
    depart_s: float  # [s] scenario time
    speed_mps: float  # [m/s] initial target speed
    direction: Direction
    scripted: bool  # False: random flow traffic, for which a late insertion is normal


class SumoWorld:
    """Context manager around one SUMO run: ``with SumoWorld(sc, params) as world: ...``."""

    def __init__(
        self, scenario: Scenario, vehicle_params: VehicleParams, seed: int | None = None,
        *, sim: str | ModuleType = "libsumo", gui: bool = False,
        fcd_file: str | Path | None = None,
    ) -> None:
        if gui and sim == "libsumo":
            sim = "traci"  # sumo-gui is a separate process: only TraCI can drive it
        self._sim = load_sim_module(sim)
        self.gui = gui
        self.fcd_file = Path(fcd_file) if fcd_file is not None else None
        self.sumo_driven = scenario.ego.driver == "sumo"
        self.scenario = scenario
        self.vehicle_params = vehicle_params
        self.seed = scenario.scenario.seed if seed is None else seed
        self.net: NetInfo = scenario.net_info()
        self.step_s = scenario.scenario.step_s
        self._t0_s = 0.0  # SUMO time that is scenario time 0
        self._now_s: float | None = None  # time_s until the next SUMO step (None: ask SUMO)
        self._started = False
        self._targets: dict[str, float] = {}  # vehicle id -> commanded speed [m/s]
        self._pending: dict[str, _Planned] = {}  # planned, not yet inserted
        self._late_warned: set[str] = set()
        self._speed_changes: list[tuple[float, str, float]] = []  # (t_s, id, speed)
        self._speed_mode: dict[str, int] = {}  # vehicles not on SUMO's default speed mode
        self._pushed_front: tuple[float, float] | None = None
        self._sizes: dict[str, tuple[float, float]] = {}  # vehicle id -> (length, width) [m]
        self.move_mismatches = 0  # steps where SUMO did not put the ego where it was pushed
        self.edge_mismatches = 0  # steps where the ego was mapped to the unexpected edge
        # Random flows: arrivals drawn as the run reaches them; counts for the capacity check.
        self._flows: dict[Direction, _Flow] = {}
        self.prefilled: dict[Direction, tuple[PrefillVehicle, ...]] = {}
        # Vehicles on each lane at t = 0, which prefilled traffic keeps clear of.
        self._occupants: dict[Direction, list[Occupant]] = {d: [] for d in Direction}

    # --- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> SumoWorld:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def sumo_command(self) -> list[str]:
        s = self.scenario.scenario
        cmd = [
            # the eclipse-sumo pip package's binaries
            sumolib.checkBinary("sumo-gui" if self.gui else "sumo"),
            "--net-file", str(s.net_file),
            "--additional-files", str(s.vtypes_file),
            "--step-length", f"{self.step_s:.6g}",
            "--begin", "0",
            "--seed", str(self.seed),
            # Keep colliding vehicles in place (teleporting would hide the ego's collisions),
            # count only physical overlap, also on junctions.
            "--collision.action", "warn",
            "--collision.mingap-factor", "0",
            "--collision.check-junctions", "true",
            # Never teleport jammed vehicles (the ego above all).
            "--time-to-teleport", "-1",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]
        if self.sumo_driven:
            cmd += ["--lanechange.duration", f"{self.scenario.ego.sumo_lane_change_s:.6g}"]
        if self.fcd_file is not None:
            cmd += ["--fcd-output", str(self.fcd_file)]
        if self.gui:
            cmd += ["--start", "true", "--quit-on-end", "true", "--delay", str(_GUI_DELAY_MS)]
        return cmd

    def start(self) -> None:
        global _active
        if self._started:
            return
        if _active:
            raise RuntimeError("libsumo runs one simulation per process; close the other first")
        if self.gui and not has_display():
            raise RuntimeError("sumo-gui needs a display (DISPLAY is not set)")
        refused: tuple[type[BaseException], ...] = (
            self._sim.TraCIException, *([self._sim.FatalTraCIError]
                                        if hasattr(self._sim, "FatalTraCIError") else []))
        try:
            if self._sim.__name__ == "traci":
                # SUMO's own start-up chatter would mix with the CLI's summary on stdout.
                self._sim.start(self.sumo_command(), stdout=subprocess.DEVNULL)
            else:
                self._sim.start(self.sumo_command())
        except refused as exc:  # SUMO printed its reason ("Error: ...") on stderr already
            s = self.scenario.scenario
            raise ScenarioError(f"SUMO refused to load the net or the vehicle types ({exc}; "
                                f"its message is above)", file=s.vtypes_file,
                                key="scenario.vtypes_file") from None
        _active = True
        self._started = True
        try:
            self._setup()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        global _active
        if self._started:
            with contextlib.suppress(Exception):  # e.g. SUMO died: nothing to report then
                self._warn_saturated_flows()
            self._started = False
            _active = False
            self._sim.close()

    # --- setup -------------------------------------------------------------------------------

    def lane_shapes(self) -> dict[str, tuple[tuple[float, float], ...]]:
        """The two lanes' shapes as the running SUMO has them (world x, y in metres)."""
        return {
            lane: tuple(self._sim.lane.getShape(lane))
            for lane in (self.net.ego_lane_id, self.net.opposite_lane_id)
        }

    def _check_net(self) -> None:
        """The loaded net must agree with the Road read from the file by sumolib."""
        road = self.net.road
        expected = {
            self.net.ego_lane_id: road.ego_lane_center_d,
            self.net.opposite_lane_id: road.opposite_lane_center_d,
        }
        for lane, shape in self.lane_shapes().items():
            for x, y in shape:
                _, d = road.to_road(x, y)
                if abs(float(d) - expected[lane]) > 0.01:
                    raise RuntimeError(f"SUMO's lane {lane} point ({x}, {y}) is off the road model")

    def _setup(self) -> None:
        sc = self.scenario
        self._check_net()
        self._sim.route.add(_EGO_ROUTE, [self.net.ego_edge_id])
        self._sim.route.add(_OPP_ROUTE, [self.net.opposite_edge_id])
        self._sim.simulation.subscribe([tc.VAR_DEPARTED_VEHICLES_IDS])

        # The ego has the planner's footprint (also when SUMO drives it, for the same metrics).
        ego_type = sc.ego.sumo_type if self.sumo_driven else "ego"
        self._sim.vehicletype.setLength(ego_type, self.vehicle_params.length_m)
        self._sim.vehicletype.setWidth(ego_type, self.vehicle_params.width_m)
        self._add(EGO_ID, ego_type, Direction.SAME, 0.0, sc.ego.start_s_m,
                  sc.ego.start_speed_mps, self.vehicle_params.length_m)

        if sc.lead.enabled:
            lead_type = LEAD_RUN_TYPE  # a copy: the scenario's lead size leaves the type alone
            self._sim.vehicletype.copy(sc.lead.type, lead_type)
            self._sim.vehicletype.setLength(lead_type, sc.lead.length_m)
            self._sim.vehicletype.setWidth(lead_type, sc.lead.width_m)
            self._add(LEAD_ID, lead_type, Direction.SAME, 0.0, lead_start_s_m(sc),
                      sc.lead.speed_mps, sc.lead.length_m)
            self._schedule(LEAD_ID, sc.lead.speed_changes)

        for spec in sc.vehicles:
            length = self._sim.vehicletype.getLength(spec.vtype)
            self._add(spec.id, spec.vtype, spec.direction, spec.depart_s, spec.start_s_m,
                      spec.speed_mps, length)
            self._schedule(spec.id, spec.speed_changes)
            if spec.ignores_traffic:
                self._speed_mode[spec.id] = _SPEED_MODE_IGNORE_TRAFFIC

        rng_same, rng_onc = flow_rngs(self.seed)
        pre_same, pre_onc = prefill_rngs(self.seed)
        for direction, flow, rng, pre_rng, prefix in (
            (Direction.SAME, sc.same_direction, rng_same, pre_same, "flow_same"),
            (Direction.ONCOMING, sc.oncoming, rng_onc, pre_onc, "flow_oncoming"),
        ):
            vtype = flow_vtype(flow, direction)
            if flow.prefill:
                self._prefill(direction, flow, vtype, pre_rng, prefix)
            self._flows[direction] = _Flow(
                ArrivalFeed(iter_poisson_arrivals(
                    flow.flow_veh_per_hour, flow.speed_mean_mps, flow.speed_std_mps,
                    sc.scenario.duration_s, rng)),
                vtype, prefix, flow.flow_veh_per_hour)
            self._feed_flow(direction, self._sim.simulation.getTime())
        self._speed_changes.sort()

        # A vehicle added with depart d is inserted during the SUMO step starting at d and
        # shows up (at its departPos, not yet moved) after it. One step here inserts the ego
        # and everything departing at 0; that moment is scenario time 0.
        self._sim.simulationStep()
        self._t0_s = self._sim.simulation.getTime()
        self._now_s = None
        self._after_step()
        if EGO_ID not in self._sim.vehicle.getIDList():
            raise RuntimeError("SUMO did not insert the ego at its start position")

    def _prefill(self, direction: Direction, flow: Any, vtype: str, rng: Any, prefix: str
                 ) -> None:
        lane = self.net.ego_lane_id if direction is Direction.SAME else self.net.opposite_lane_id
        vehicles = prefill(
            flow.flow_veh_per_hour, flow.speed_mean_mps, flow.speed_std_mps,
            self._sim.lane.getLength(lane), self._sim.vehicletype.getLength(vtype), rng,
            tuple(self._occupants[direction]),
        )
        self.prefilled[direction] = vehicles
        for i, v in enumerate(vehicles):
            self._add(f"{prefix}.pre{i}", vtype, direction, 0.0, None, v.speed_mps, 0.0,
                      front_pos_m=v.front_pos_m)

    def _feed_flow(self, direction: Direction, sumo_now_s: float) -> None:
        """Add the flow's arrivals departing within the look-ahead (SUMO time ``sumo_now_s``:
        before the step that starts then)."""
        flow = self._flows[direction]
        first = flow.feed.handed_out
        for i, arrival in enumerate(flow.feed.until(sumo_now_s + _FLOW_LOOKAHEAD_S), first):
            self._add(f"{flow.prefix}.{i}", flow.vtype, direction, arrival.depart_s, None,
                      arrival.speed_mps, 0.0)

    def _warn_saturated_flows(self) -> None:
        """A flow above what its lane can take is capped by SUMO, which keeps the rest
        waiting at the lane start: say so, with the numbers."""
        now = self.time_s
        for direction, flow in self._flows.items():
            waiting = sum(1 for p in self._pending.values()
                          if not p.scripted and p.direction is direction and p.depart_s <= now)
            requested = flow.inserted + waiting
            if waiting >= _SATURATED_BACKLOG and waiting >= _SATURATED_SHARE * requested:
                rate = 3600.0 * flow.inserted / now if now > 0 else 0.0
                logger.warning(
                    "%s flow of %g veh/h is more than its lane can take: of %d vehicles due "
                    "by t = %.1f s, SUMO inserted %d (~%.0f veh/h); %d were still waiting at "
                    "the start of the lane",
                    "same-direction" if direction is Direction.SAME else "oncoming",
                    flow.flow_veh_per_hour, requested, now, flow.inserted, rate, waiting)

    def _add(
        self, vehicle_id: str, vtype: str, direction: Direction, depart_s: float,
        start_s_m: float | None, speed_mps: float, length_m: float,
        front_pos_m: float | None = None,
    ) -> None:
        """Queue a vehicle at its centre's station ``start_s_m`` or its front bumper's lane
        position ``front_pos_m``; neither: at the start of its edge."""
        if direction is Direction.SAME:
            route = _EGO_ROUTE
            lane_pos = self.net.ego_lane_pos_m
        else:
            route = _OPP_ROUTE
            lane_pos = self.net.opposite_lane_pos_m
        if front_pos_m is None and start_s_m is not None:
            front_pos_m = lane_pos(start_s_m) + 0.5 * length_m
        # departPos is the front bumper's lane position; "base" puts the rear at the lane start.
        depart_pos = "base" if front_pos_m is None else f"{front_pos_m:.4f}"
        if depart_s == 0.0 and front_pos_m is not None:
            self._occupants[direction].append(Occupant(front_pos_m, length_m, speed_mps))
        # SUMO depart = scenario depart: inserted during the SUMO step starting then, visible
        # after it, i.e. at scenario time depart_s (scenario time = SUMO time - one step).
        self._sim.vehicle.add(
            vehicle_id, route, typeID=vtype, depart=f"{depart_s:.4f}",
            departLane="0", departPos=depart_pos, departSpeed=f"{speed_mps:.4f}",
        )
        self._targets[vehicle_id] = speed_mps
        scripted = not vehicle_id.startswith("flow_")
        self._pending[vehicle_id] = _Planned(vehicle_id, depart_s, speed_mps, direction, scripted)

    def _schedule(self, vehicle_id: str, changes: tuple) -> None:
        for change in changes:
            self._speed_changes.append((change.t_s, vehicle_id, change.speed_mps))

    # --- stepping ----------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Scenario time of the current state (0 when the ego appears)."""
        if self._now_s is None:  # asked several times a step; it changes only in a step
            self._now_s = round(self._sim.simulation.getTime() - self._t0_s, 9)
        return self._now_s

    def move_ego(self, x_m: float, y_m: float, psi_rad: float, v_mps: float) -> None:
        """Place the ego (centre pose) for the next step; followers see speed ``v_mps``."""
        if self.sumo_driven:
            raise RuntimeError("the ego is driven by SUMO (ego.driver = 'sumo')")
        fx, fy, angle = front_from_centre(x_m, y_m, psi_rad, self.vehicle_params.length_m)
        self._sim.vehicle.moveToXY(EGO_ID, "", -1, fx, fy, angle, keepRoute=2)
        # moveToXY alone reports the speed implied by the displacement; set the true one.
        self._sim.vehicle.setSpeed(EGO_ID, v_mps)
        self._sim.vehicle.setPreviousSpeed(EGO_ID, v_mps)
        self._pushed_front = (fx, fy)

    def step(self) -> None:
        """Advance SUMO by one step (scripted speed changes due now are applied first)."""
        now = self.time_s
        for direction in self._flows:
            self._feed_flow(direction, now + self._t0_s)
        while self._speed_changes and self._speed_changes[0][0] <= now + 1e-9:
            _, vehicle_id, speed = self._speed_changes.pop(0)
            self._targets[vehicle_id] = speed
            if vehicle_id not in self._pending:
                try:
                    self._sim.vehicle.setSpeed(vehicle_id, speed)
                except self._sim.TraCIException:
                    logger.debug("speed change for %s skipped: it has left", vehicle_id)
        self._sim.simulationStep()
        self._now_s = None
        self._after_step()

    def _after_step(self) -> None:
        departed = self._sim.simulation.getSubscriptionResults().get(
            tc.VAR_DEPARTED_VEHICLES_IDS, ()
        )
        for vehicle_id in departed:
            self._sim.vehicle.subscribe(vehicle_id,
                                        _SUBSCRIBED_EGO if vehicle_id == EGO_ID else _SUBSCRIBED)
            self._sizes[vehicle_id] = (self._sim.vehicle.getLength(vehicle_id),
                                       self._sim.vehicle.getWidth(vehicle_id))
            planned = self._pending.pop(vehicle_id, None)
            if planned is not None and not planned.scripted:
                self._flows[planned.direction].inserted += 1
            if vehicle_id == EGO_ID:
                if self.sumo_driven:  # SUMO's driver, at most the scenario's desired speed
                    self._sim.vehicle.setMaxSpeed(EGO_ID, self.scenario.ego.desired_speed_mps)
                    continue
                self._sim.vehicle.setSpeedMode(EGO_ID, 0)  # no SUMO safety checks, no limits
                self._sim.vehicle.setLaneChangeMode(EGO_ID, 0)
                continue
            # setSpeed with the default speed mode: the car holds this speed, never speeds up
            # beyond it, still brakes for its leader and respects its accel/decel limits.
            if vehicle_id in self._speed_mode:
                self._sim.vehicle.setSpeedMode(vehicle_id, self._speed_mode[vehicle_id])
            self._sim.vehicle.setSpeed(vehicle_id, self._targets[vehicle_id])
            if planned is not None and self.time_s - planned.depart_s > _INSERT_LATE_S:
                logger.log(logging.INFO if planned.scripted else logging.DEBUG,
                           "%s inserted %.1f s late", vehicle_id, self.time_s - planned.depart_s)
        if self._pushed_front is not None:
            r = self._sim.vehicle.getSubscriptionResults(EGO_ID)
            front_x_m, front_y_m = r[tc.VAR_POSITION]
            self._check_ego(front_x_m, front_y_m, r[tc.VAR_ROAD_ID])
            self._pushed_front = None
        now = self.time_s
        for planned in self._pending.values():
            if now - planned.depart_s > _INSERT_LATE_S and planned.vehicle_id not in \
                    self._late_warned:
                self._late_warned.add(planned.vehicle_id)
                logger.log(logging.WARNING if planned.scripted else logging.DEBUG,
                           "SUMO has not inserted %s yet (due at %.1f s): its start is "
                           "blocked or unsafe", planned.vehicle_id, planned.depart_s)

    # --- reading -----------------------------------------------------------------------------

    def read(self) -> WorldState:
        """All vehicles (centre poses), SUMO's collisions of the last step, the road."""
        results = self._sim.vehicle.getAllSubscriptionResults()
        road = self.net.road
        sizes = self._sizes
        vehicles = []
        ego_sumo = None
        ego_edge = ""
        for vehicle_id in sorted(results):
            r = results[vehicle_id]
            length, width = sizes[vehicle_id]
            fx, fy = r[tc.VAR_POSITION]
            cx, cy, psi = centre_from_front(fx, fy, r[tc.VAR_ANGLE], length)
            direction = (
                Direction.SAME if math.cos(psi - road.heading_rad) >= 0.0 else Direction.ONCOMING
            )
            vehicle = PerceivedVehicle(
                vehicle_id=vehicle_id, x_m=cx, y_m=cy, psi_rad=psi, v_mps=r[tc.VAR_SPEED],
                length_m=length, width_m=width, direction=direction,
            )
            if vehicle_id == EGO_ID:
                ego_sumo = vehicle
                ego_edge = r[tc.VAR_ROAD_ID]
            else:
                vehicles.append(vehicle)
        collisions = tuple(
            SumoCollision(c.collider, c.victim, c.type, c.lane, c.pos)
            for c in self._sim.simulation.getCollisions()
        )
        return WorldState(
            time_s=self.time_s, road=road, vehicles=tuple(vehicles), ego_sumo=ego_sumo,
            ego_edge_id=ego_edge, collisions=collisions,
        )

    def _check_ego(self, front_x_m: float, front_y_m: float, edge_id: str) -> None:
        assert self._pushed_front is not None
        px, py = self._pushed_front
        error = math.hypot(front_x_m - px, front_y_m - py)
        if error > _MOVE_TOL_M:
            self.move_mismatches += 1
            logger.warning("SUMO put the ego %.3f m from where it was pushed", error)
        # Expected mapping: the edge whose lane the front bumper is on.
        _, d = self.net.road.to_road_point(px, py)
        if abs(d) > 0.05:  # right on the centre line either edge is fine
            expected = self.net.opposite_edge_id if d > 0 else self.net.ego_edge_id
            if edge_id != expected:
                self.edge_mismatches += 1
                logger.warning("ego mapped to edge %r, expected %r", edge_id, expected)


# --- FCD replay --------------------------------------------------------------------------------


def write_fcd_replay(run_dir: Path, scenario: Scenario, end_s: float) -> Path:
    """Files to replay ``run_dir/fcd.xml`` in sumo-gui: ``sumo-gui -c run_dir/replay.sumocfg``.

    SUMO's fcd-replay device (``--device.fcd-replay.file``) routes each vehicle over the
    lanes its FCD records name. The ego's records name the opposite lane while it overtakes,
    and the two edges are not connected, so the device rejects that route: fcd_replay.xml
    is fcd.xml with the ego's opposite-lane records mapped onto its own lane at the same
    station (x, y and angle unchanged, which is what the device displays).
    replay_vtypes.xml defines the run-time vTypes (the lead's copy) that fcd.xml names.
    """
    net = scenario.net_info()
    tree = ET.parse(run_dir / FCD_FILE)
    for veh in tree.getroot().iter("vehicle"):
        if veh.get("id") == EGO_ID and veh.get("lane") == net.opposite_lane_id:
            s_m = net.opposite_start_s_m - float(veh.get("pos", "0"))
            veh.set("lane", net.ego_lane_id)
            veh.set("pos", f"{net.ego_lane_pos_m(s_m):.2f}")
    _write_xml(run_dir / REPLAY_FILES[0], tree)

    additional = ET.Element("additional")
    sc = scenario
    if sc.lead.enabled:
        source = next((el for el in ET.parse(sc.scenario.vtypes_file).getroot().iter("vType")
                       if el.get("id") == sc.lead.type), None)
        attrs = dict(source.attrib) if source is not None else {}
        attrs.update(id=LEAD_RUN_TYPE, length=f"{sc.lead.length_m:g}",
                     width=f"{sc.lead.width_m:g}")
        ET.SubElement(additional, "vType", attrs)
    ET.indent(additional)
    _write_xml(run_dir / REPLAY_FILES[1], ET.ElementTree(additional))

    config = ET.Element("configuration")
    inp = ET.SubElement(config, "input")
    ET.SubElement(inp, "net-file", value=str(sc.scenario.net_file))
    ET.SubElement(inp, "additional-files",
                  value=f"{sc.scenario.vtypes_file},{REPLAY_FILES[1]}")
    timing = ET.SubElement(config, "time")
    ET.SubElement(timing, "begin", value="0")
    ET.SubElement(timing, "end", value=f"{end_s + 2 * sc.scenario.step_s:.6g}")
    ET.SubElement(timing, "step-length", value=f"{sc.scenario.step_s:.6g}")
    device = ET.SubElement(config, "device")
    ET.SubElement(device, "device.fcd-replay.file", value=REPLAY_FILES[0])
    report = ET.SubElement(config, "report")
    ET.SubElement(report, "no-warnings", value="true")  # unconnected-edge notes only
    path = run_dir / REPLAY_FILES[2]
    ET.indent(config)
    _write_xml(path, ET.ElementTree(config))
    return path


def _write_xml(path: Path, tree: ET.ElementTree[Any]) -> None:
    write_file(path, lambda f: tree.write(f, encoding="UTF-8", xml_declaration=True),
               binary=True)
