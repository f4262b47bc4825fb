"""One loop step, shared by ``overtake run`` (``cosim.sim.runner``) and a vehicle attached to
a user's simulation (``cosim.sim.attach``), so both drive, perceive and record alike.

A step has two halves around SUMO's own step, which only the caller takes (the runner
steps SUMO itself; an attached controller waits for the user's ``simulationStep()``)::

    step.at_road_end()  # the ego's station; True: the run ends here
    step.plan()         # perceive (range or sight lines) [-> faults] -> Snapshot -> planner
    step.actuate()      # [actuation delay ->] the plant integrates: the pose to push to SUMO
    ... the caller pushes the pose, SUMO steps, the caller reads the world ...
    step.finish(ws)     # safety monitor at t + dt, row t recorded, timings; t + dt is current

A SUMO-driven ego (``ego.driver = "sumo"``) skips ``plan``/``actuate``: ``driven(plan,
next_state)`` gives the step SUMO took, and ``finish`` records it the same way.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from cosim.sim.safety import SafetyMonitor, StepSafety
from cosim.sim.scenario import FaultsSection
from cosim.sim.sight import Perceive
from cosim.sim.world import WorldState
from overtake.plant import Plant
from overtake.snapshot import EgoState, PerceivedVehicle, Road, Snapshot


class PlannerLike(Protocol):
    def step(self, snapshot: Snapshot) -> Any: ...  # returns an overtake.plan.Plan


class StepRecorder(Protocol):
    """What a step records into (``cosim.sim.runner.Recorder``)."""

    def record(self, ws: WorldState, state: np.ndarray, plan: Any,
               applied: tuple[float, float], safety: StepSafety, sight_m: float = ...
               ) -> None: ...

    def timing(self, step_ms: float, own: dict[str, float], planner: dict[str, float]
               ) -> None: ...

    def record_sets(self, plan: Any) -> None: ...


def ego_state(state: np.ndarray) -> EgoState:
    """The EgoState of an (x, y, psi, v) state vector."""
    return EgoState(float(state[0]), float(state[1]), float(state[2]), float(state[3]))


@dataclass(frozen=True)
class FaultCounts:
    nmpc_discarded: int  # planner steps whose NMPC result was discarded
    noisy_observations: int  # perceived vehicle-steps with position/speed noise
    dropouts: int  # perceived vehicle-steps removed from the snapshot
    actuation_delay_steps: int  # the configured delay k


class FaultInjector:
    """The ``[faults]`` of a run, each from its own stream of the run seed (none: each call
    passes its input through)."""

    def __init__(self, faults: FaultsSection, seed: int) -> None:
        self.faults = faults
        # Children 0-3 of the seed are the traffic's (cosim.sim.traffic); 4-7 are the faults'.
        streams = np.random.SeedSequence(seed).spawn(8)[4:]
        self._rng_nmpc, self._rng_pos, self._rng_speed, self._rng_drop = (
            np.random.default_rng(s) for s in streams)
        self.nmpc_discarded = 0
        self.noisy_observations = 0
        self.dropouts = 0
        k = faults.actuation_delay_steps
        # Before the first plan is due the plant holds a zero input (coasts).
        self._pending: deque[tuple[float, float]] = deque([(0.0, 0.0)] * k)

    def discard_solve(self) -> bool:
        if self.faults.nmpc_failure_rate <= 0.0:
            return False
        hit = bool(self._rng_nmpc.random() < self.faults.nmpc_failure_rate)
        self.nmpc_discarded += hit
        return hit

    def perceive(self, vehicles: tuple[PerceivedVehicle, ...]) -> tuple[PerceivedVehicle, ...]:
        f = self.faults
        if f.dropout_rate > 0.0 and vehicles:
            keep = self._rng_drop.random(len(vehicles)) >= f.dropout_rate
            self.dropouts += int(np.count_nonzero(~keep))
            vehicles = tuple(v for v, k in zip(vehicles, keep) if k)
        if (f.position_noise_m <= 0.0 and f.speed_noise_mps <= 0.0) or not vehicles:
            return vehicles
        n = len(vehicles)
        dxy = self._rng_pos.normal(0.0, f.position_noise_m, (n, 2)) if f.position_noise_m \
            else np.zeros((n, 2))
        dv = self._rng_speed.normal(0.0, f.speed_noise_mps, n) if f.speed_noise_mps \
            else np.zeros(n)
        self.noisy_observations += n
        return tuple(
            replace(v, x_m=v.x_m + float(d[0]), y_m=v.y_m + float(d[1]),
                    v_mps=max(0.0, v.v_mps + float(e)))
            for v, d, e in zip(vehicles, dxy, dv)
        )

    def actuate(self, accel_mps2: float, steer_rad: float) -> tuple[float, float]:
        """The control the plant gets this step: the planned one ``k`` steps ago."""
        if self.faults.actuation_delay_steps == 0:
            return (accel_mps2, steer_rad)
        self._pending.append((accel_mps2, steer_rad))
        return self._pending.popleft()

    def counts(self) -> FaultCounts:
        return FaultCounts(self.nmpc_discarded, self.noisy_observations, self.dropouts,
                           self.faults.actuation_delay_steps)


class PlannerStep:
    """The loop step of one run (see the module docstring). Between steps it holds the
    current step's start: ``state`` (the integrated ego, never read back from SUMO for the
    planner), ``ego`` (its EgoState), ``ws`` (the world then) and ``safety`` (its footprint
    metrics); during a step ``plan_``, ``applied``, ``next_state`` and ``sight_m``."""

    __slots__ = ("planner", "plant", "see", "faults", "monitor", "recorder", "road", "step_s",
                 "visibility_m", "end_s_m", "state", "ego", "ws", "safety", "s_ego",
                 "plan_", "applied", "next_state", "sight_m", "perceived_at")
    state: np.ndarray  # (x, y, psi, v) at the step's start
    ego: EgoState
    ws: WorldState
    safety: StepSafety
    plan_: Any  # an overtake.plan.Plan (or the runner's stand-in for a SUMO-driven step)
    applied: tuple[float, float]  # (accel [m/s^2], steer [rad]) from t to t + dt
    next_state: np.ndarray

    def __init__(self, planner: PlannerLike | None, plant: Plant, see: Perceive,
                 faults: FaultInjector, monitor: SafetyMonitor, recorder: StepRecorder,
                 road: Road, step_s: float, visibility_m: float,
                 road_end_margin_m: float) -> None:
        self.planner = planner
        self.plant = plant
        self.see = see  # cosim.sim.sight.perception_for: range, or sight lines
        self.faults = faults
        self.monitor = monitor
        self.recorder = recorder
        self.road = road
        self.step_s = step_s  # [s]
        self.visibility_m = visibility_m  # [m] perception.range_m
        self.end_s_m = road.length_m - road_end_margin_m  # [m] the run ends at this station
        self.s_ego = 0.0  # [m] the ego's station at the step's start (at_road_end)
        self.sight_m = math.nan  # [m] the sight the planner was given (NaN: SUMO drove)
        self.perceived_at = 0.0  # perf_counter when the snapshot was ready

    def start(self, ws: WorldState, state: np.ndarray) -> None:
        """The first step's start: the world before any step (no time counted yet)."""
        self.state = state
        self.ego = ego_state(state)  # made once per step, for the monitor and the planner
        self.ws = ws
        self.safety = self.monitor.update(ws.time_s, self.ego, ws.vehicles,
                                          sumo_collisions=ws.collisions, count_time=False)

    def at_road_end(self) -> bool:
        """True when the ego's centre is within ``road_end_margin_m`` of the road end."""
        ego = self.ego
        self.s_ego = s_ego = self.road.to_road_point(ego.x_m, ego.y_m)[0]
        return bool(s_ego >= self.end_s_m)

    def plan(self) -> Any:
        """Perceive, build the snapshot and plan (after ``at_road_end``); the plan."""
        ws, ego, s_ego = self.ws, self.ego, self.s_ego
        seen, sight_m = self.see(ws, ego, s_ego)
        visible = self.faults.perceive(seen)
        # a curved road's lane width and speed limit where the ego is
        snapshot = Snapshot(time_s=ws.time_s, ego=ego, road=self.road.at(s_ego),
                            vehicles=visible,
                            visibility_m=self.visibility_m,
                            sight_distance_m=sight_m)
        self.perceived_at = time.perf_counter()
        planner = self.planner
        assert planner is not None
        if self.faults.discard_solve():
            plan = planner.step(snapshot, discard_solve=True)  # type: ignore[call-arg]
        else:
            plan = planner.step(snapshot)
        self.plan_, self.sight_m = plan, sight_m
        return plan

    def actuate(self) -> np.ndarray:
        """The plan's control [delayed] integrated over the step: the state at t + dt."""
        plan = self.plan_
        self.applied = applied = self.faults.actuate(float(plan.accel_mps2),
                                                     float(plan.steer_rad))
        self.next_state = next_state = self.plant.step(self.state, applied, self.step_s)
        return next_state

    def driven(self, plan: Any, next_state: np.ndarray) -> None:
        """A step SUMO drove: its plan stand-in (applied acceleration, steering) and the
        state SUMO shows at t + dt."""
        self.plan_ = plan
        self.applied = (plan.accel_mps2, plan.steer_rad)
        self.next_state = next_state
        self.sight_m = math.nan

    def finish(self, next_ws: WorldState, stages: dict[str, float], began_at: float,
               read_at: float) -> None:
        """The world at t + dt is read: score it, record row t and the step's timings
        (``stages`` [s] so far, the step from ``began_at``, the bookkeeping from ``read_at``,
        perf_counter values), and make t + dt the current step's start."""
        next_state, plan, applied = self.next_state, self.plan_, self.applied
        next_ego = ego_state(next_state)
        next_safety = self.monitor.update(
            next_ws.time_s, next_ego, next_ws.vehicles,
            applied[0], applied[1], next_ws.collisions,
        )
        recorder = self.recorder
        recorder.record(self.ws, self.state, plan, applied, self.safety, self.sight_m)
        t_end = time.perf_counter()
        stages["safety"] = t_end - read_at
        recorder.timing((t_end - began_at) * 1e3, {k: v * 1e3 for k, v in stages.items()},
                        getattr(plan, "timings_ms", None) or {})
        recorder.record_sets(plan)  # outside the timed step: only for plotting
        self.state, self.ws, self.safety, self.ego = next_state, next_ws, next_safety, next_ego

    def record_unfinished(self) -> None:
        """Record row t of a step whose t + dt never came (the vehicle left the simulation):
        its footprint metrics are those at t."""
        self.recorder.record(self.ws, self.state, self.plan_, self.applied, self.safety,
                             self.sight_m)
