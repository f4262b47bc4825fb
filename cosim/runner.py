"""The closed loop: SUMO world -> perception -> planner -> bicycle plant -> SUMO.

Each step (``scenario.step_s``, 0.1 s by default)::

    world state at t -> perceive (visibility range) -> Snapshot(t, ego, road, vehicles)
    -> planner.step -> integrate the ego (overtake.dynamics.step, RK4, 4 substeps)
    -> world.move_ego -> world.step -> safety monitor (footprints at t + dt) -> record row t

The ego's state is the integrated one; it is never read back from SUMO (SUMO only mirrors it
for the other vehicles). A row of trajectory.csv holds the state at t, the plan computed
from it and the gaps at t. The run ends at ``duration_s`` ("duration") or when the ego's
centre is within ``road_end_margin_m`` of the road end ("road_end").

summary.json (``RunSummary.to_dict``) is a contract; undefined values are JSON null.
``sumo_collisions`` is ``{"ego": n, "total": m}`` (distinct SUMO collisions, a second
opinion); ``realtime_factor`` = simulated time / wall time of the loop (> 1: faster than
real time); ``nmpc.solves`` counts planner steps and ``nmpc.failures`` those whose
``plan.nmpc`` is None or not ok.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from cosim.safety import SafetyMonitor, SafetySummary, StepSafety
from cosim.scenario import Scenario, planner_config, with_seed
from cosim.sumo_world import SumoWorld
from cosim.world import perceive
from overtake import dynamics
from overtake.config import PlannerConfig
from overtake.snapshot import EgoState, Snapshot

logger = logging.getLogger(__name__)

PLANT_SUBSTEPS = 4  # RK4 substeps per co-simulation step for the ego plant

TRAJECTORY_COLUMNS = (
    "time_s", "x_m", "y_m", "psi_rad", "v_mps", "accel_mps2", "steer_rad", "maneuver",
    "p_ref_x_m", "p_ref_y_m", "p_interim_x_m", "p_interim_y_m",
    "gap_nearest_m", "gap_lead_m", "gap_oncoming_m", "control_source",
)


class PlannerLike(Protocol):
    def step(self, snapshot: Snapshot) -> Any: ...  # returns an overtake.plan.Plan


PlannerFactory = Callable[[PlannerConfig], PlannerLike]


@dataclass(frozen=True)
class ManeuverSpan:
    state: str  # "L" | "F" | "O" | "A"
    t_start: float  # [s]
    t_end: float  # [s]


@dataclass(frozen=True)
class NmpcStats:
    backend: str
    solves: int  # planner steps
    failures: int  # steps with no NMPC result or a failed one
    median_ms: float | None
    p95_ms: float | None
    max_ms: float | None


@dataclass(frozen=True)
class TimingStats:
    median: float | None  # [ms]
    p95: float | None  # [ms]


@dataclass(frozen=True)
class StepTimings:
    median: float | None  # [ms] wall time of a whole loop step
    p95: float | None  # [ms]
    stages: tuple[tuple[str, TimingStats], ...]  # per stage, sorted by name


@dataclass(frozen=True)
class RunSummary:
    scenario: str
    seed: int
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float | None
    end_reason: str  # "duration" | "road_end"
    collisions: int
    sumo_collisions_ego: int
    sumo_collisions_total: int
    overtakes_started: int
    overtakes_completed: int
    aborts: int
    maneuvers: tuple[ManeuverSpan, ...]
    min_distance_m: float | None
    min_ttc_oncoming_s: float | None
    time_in_opposite_lane_s: float
    max_intrusion_m: float
    intrusion_integral_m_s: float
    max_abs_accel_mps2: float
    max_abs_steer_rad: float
    nmpc: NmpcStats
    step_ms: StepTimings
    safety: SafetySummary = field(repr=False)  # details (contacts), not in summary.json
    out_dir: Path | None = None

    def to_dict(self) -> dict[str, Any]:
        """The summary.json dict (exact keys; None for undefined values)."""
        out = {
            "scenario": self.scenario,
            "seed": self.seed,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "realtime_factor": self.realtime_factor,
            "end_reason": self.end_reason,
            "collisions": self.collisions,
            "sumo_collisions": {"ego": self.sumo_collisions_ego,
                                "total": self.sumo_collisions_total},
            "overtakes_started": self.overtakes_started,
            "overtakes_completed": self.overtakes_completed,
            "aborts": self.aborts,
            "maneuvers": [
                {"state": m.state, "t_start": m.t_start, "t_end": m.t_end}
                for m in self.maneuvers
            ],
            "min_distance_m": self.min_distance_m,
            "min_ttc_oncoming_s": self.min_ttc_oncoming_s,
            "time_in_opposite_lane_s": self.time_in_opposite_lane_s,
            "max_intrusion_m": self.max_intrusion_m,
            "intrusion_integral_m_s": self.intrusion_integral_m_s,
            "max_abs_accel_mps2": self.max_abs_accel_mps2,
            "max_abs_steer_rad": self.max_abs_steer_rad,
            "nmpc": {
                "backend": self.nmpc.backend,
                "solves": self.nmpc.solves,
                "failures": self.nmpc.failures,
                "median_ms": self.nmpc.median_ms,
                "p95_ms": self.nmpc.p95_ms,
                "max_ms": self.nmpc.max_ms,
            },
            "step_ms": {
                "median": self.step_ms.median,
                "p95": self.step_ms.p95,
                "stages": {
                    name: {"median": st.median, "p95": st.p95} for name, st in self.step_ms.stages
                },
            },
        }
        return _json_safe(out)


def default_planner_factory(config: PlannerConfig) -> PlannerLike:
    from overtake.planner import Planner  # imported late: the planner is optional here

    return Planner(config)


def run_scenario(
    scenario: Scenario,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    planner_factory: PlannerFactory | None = None,
) -> RunSummary:
    """Run one closed-loop co-simulation; with ``out_dir`` write its files there."""
    if seed is not None:
        scenario = with_seed(scenario, seed)
    seed = scenario.scenario.seed
    config = planner_config(scenario)  # validated before anything runs or is written
    out_path = Path(out_dir) if out_dir is not None else None
    planner = (planner_factory or default_planner_factory)(config)
    recorder = _Recorder()

    sc = scenario.scenario
    step_s = sc.step_s
    n_steps = int(round(sc.duration_s / step_s))
    end_reason = "duration"
    with SumoWorld(scenario, config.vehicle, seed) as world:
        road = world.net.road
        x0, y0 = road.to_world(scenario.ego.start_s_m, road.ego_lane_center_d)
        state = np.array([float(x0), float(y0), road.heading_rad, scenario.ego.start_speed_mps])
        monitor = SafetyMonitor(road, config.vehicle.length_m, config.vehicle.width_m, step_s)
        ws = world.read()
        step_safety = monitor.update(ws.time_s, _ego(state), ws.vehicles,
                                     sumo_collisions=ws.collisions, count_time=False)
        loop_start = time.perf_counter()
        for _ in range(n_steps):
            t_begin = time.perf_counter()
            s_ego, _ = road.to_road(state[0], state[1])
            if float(s_ego) >= road.length_m - sc.road_end_margin_m:
                end_reason = "road_end"
                break
            ego = _ego(state)
            visible = perceive(ws, (ego.x_m, ego.y_m), scenario.perception.range_m)
            snapshot = Snapshot(time_s=ws.time_s, ego=ego, road=road, vehicles=visible)
            t_perceived = time.perf_counter()

            plan = planner.step(snapshot)
            t_planned = time.perf_counter()

            control = np.array([plan.accel_mps2, plan.steer_rad], dtype=float)
            next_state = dynamics.step(state, control, config.vehicle, step_s, PLANT_SUBSTEPS)
            world.move_ego(*(float(v) for v in next_state))
            world.step()
            next_ws = world.read()
            t_stepped = time.perf_counter()

            next_safety = monitor.update(
                next_ws.time_s, _ego(next_state), next_ws.vehicles,
                plan.accel_mps2, plan.steer_rad, next_ws.collisions,
            )
            recorder.record(ws.time_s, state, plan, step_safety)
            t_end = time.perf_counter()

            stages = {
                "perception": t_perceived - t_begin,
                "sumo_step": t_stepped - t_planned,
                "safety": t_end - t_stepped,
            }
            recorder.timing((t_end - t_begin) * 1e3, {k: v * 1e3 for k, v in stages.items()},
                            getattr(plan, "timings_ms", None) or {})
            state, ws, step_safety = next_state, next_ws, next_safety
        wall_s = time.perf_counter() - loop_start
        sim_time_s = ws.time_s
        if world.move_mismatches or world.edge_mismatches:
            logger.warning("ego placement mismatches: %d position, %d edge",
                           world.move_mismatches, world.edge_mismatches)

    summary = recorder.summary(scenario, seed, config, sim_time_s, wall_s, end_reason,
                               monitor.summary(), out_path)
    logger.info("%s seed %d: %s after %.1f s, %d collisions, %d overtakes, %d aborts",
                sc.name, seed, end_reason, sim_time_s, summary.collisions,
                summary.overtakes_completed, summary.aborts)
    if out_path is not None:
        write_outputs(out_path, scenario, summary, recorder)
    return summary


def _ego(state: np.ndarray) -> EgoState:
    return EgoState(float(state[0]), float(state[1]), float(state[2]), float(state[3]))


def _maneuver_name(maneuver: Any) -> str:
    return str(getattr(maneuver, "value", maneuver))


class _Recorder:
    """Collects the per-step rows, plans and timings of one run."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self.plans: list[dict[str, Any]] = []
        self.step_ms: list[float] = []
        self.stage_ms: dict[str, list[float]] = {}
        self.spans: list[list[Any]] = []  # [state, t_start, t_end]
        self.transitions: list[tuple[str, str]] = []
        self.nmpc_steps = 0
        self.nmpc_failures = 0
        self.nmpc_ms: list[float] = []

    def record(self, time_s: float, state: np.ndarray, plan: Any, safety: StepSafety) -> None:
        maneuver = _maneuver_name(plan.maneuver)
        if not self.spans:
            self.spans.append([maneuver, time_s, time_s])
        elif self.spans[-1][0] != maneuver:
            self.transitions.append((self.spans[-1][0], maneuver))
            logger.info("t = %5.1f s: %s -> %s", time_s, self.spans[-1][0], maneuver)
            self.spans[-1][2] = time_s
            self.spans.append([maneuver, time_s, time_s])

        nmpc = getattr(plan, "nmpc", None)
        self.nmpc_steps += 1
        if nmpc is None or not nmpc.ok:
            self.nmpc_failures += 1
        if nmpc is not None:
            self.nmpc_ms.append(float(nmpc.solve_time_ms))

        p_ref = _pair(getattr(plan, "p_ref_xy", None))
        p_interim = _pair(getattr(plan, "p_interim_xy", None))
        source = getattr(plan, "control_source", "")
        self.rows.append({
            "time_s": time_s,
            "x_m": state[0], "y_m": state[1], "psi_rad": state[2], "v_mps": state[3],
            "accel_mps2": plan.accel_mps2, "steer_rad": plan.steer_rad,
            "maneuver": maneuver,
            "p_ref_x_m": p_ref[0], "p_ref_y_m": p_ref[1],
            "p_interim_x_m": p_interim[0], "p_interim_y_m": p_interim[1],
            "gap_nearest_m": safety.gap_nearest_m,
            "gap_lead_m": safety.gap_lead_m,
            "gap_oncoming_m": safety.gap_oncoming_m,
            "control_source": str(getattr(source, "value", source)),
        })
        self.plans.append({
            "time_s": time_s,
            "state": np.asarray(state, dtype=float).copy(),
            "maneuver": maneuver,
            "p_ref_xy": p_ref,
            "p_interim_xy": p_interim,
            "predicted_xy": _array_or_none(getattr(plan, "predicted_xy", None)),
            "predicted_psi_rad": _array_or_none(getattr(plan, "predicted_psi_rad", None)),
            "predicted_v_mps": _array_or_none(getattr(plan, "predicted_v_mps", None)),
            "nmpc_ok": bool(nmpc is not None and nmpc.ok),
        })

    def timing(self, step_ms: float, own: dict[str, float], planner: dict[str, float]) -> None:
        self.step_ms.append(step_ms)
        for name, value in {**planner, **own}.items():
            self.stage_ms.setdefault(name, []).append(float(value))

    def summary(
        self, scenario: Scenario, seed: int, config: PlannerConfig, sim_time_s: float,
        wall_s: float, end_reason: str, safety: SafetySummary, out_dir: Path | None,
    ) -> RunSummary:
        spans = tuple(
            ManeuverSpan(state, t0, sim_time_s if i == len(self.spans) - 1 else t1)
            for i, (state, t0, t1) in enumerate(self.spans)
        )
        return RunSummary(
            scenario=scenario.scenario.name,
            seed=seed,
            sim_time_s=sim_time_s,
            wall_time_s=wall_s,
            realtime_factor=sim_time_s / wall_s if wall_s > 0 else None,
            end_reason=end_reason,
            collisions=safety.collisions,
            sumo_collisions_ego=safety.sumo_collisions_ego,
            sumo_collisions_total=safety.sumo_collisions_total,
            overtakes_started=sum(1 for _, new in self.transitions if new == "O"),
            overtakes_completed=self.transitions.count(("O", "L")),
            aborts=self.transitions.count(("O", "A")),
            maneuvers=spans,
            min_distance_m=safety.min_distance_m,
            min_ttc_oncoming_s=safety.min_ttc_oncoming_s,
            time_in_opposite_lane_s=safety.time_in_opposite_lane_s,
            max_intrusion_m=safety.max_intrusion_m,
            intrusion_integral_m_s=safety.intrusion_integral_m_s,
            max_abs_accel_mps2=safety.max_abs_accel_mps2,
            max_abs_steer_rad=safety.max_abs_steer_rad,
            nmpc=NmpcStats(
                backend=config.nmpc.backend,
                solves=self.nmpc_steps,
                failures=self.nmpc_failures,
                median_ms=_percentile(self.nmpc_ms, 50),
                p95_ms=_percentile(self.nmpc_ms, 95),
                max_ms=max(self.nmpc_ms) if self.nmpc_ms else None,
            ),
            step_ms=StepTimings(
                median=_percentile(self.step_ms, 50),
                p95=_percentile(self.step_ms, 95),
                stages=tuple(
                    (name, TimingStats(_percentile(v, 50), _percentile(v, 95)))
                    for name, v in sorted(self.stage_ms.items())
                ),
            ),
            safety=safety,
            out_dir=out_dir,
        )

    def plans_arrays(self) -> dict[str, np.ndarray]:
        """The per-step plans as arrays for plans.npz (predictions NaN-padded)."""
        k = len(self.plans)
        n = max((len(p["predicted_xy"]) for p in self.plans
                 if p["predicted_xy"] is not None), default=0)
        xy = np.full((k, n, 2), np.nan)
        psi = np.full((k, n), np.nan)
        v = np.full((k, n), np.nan)
        for i, p in enumerate(self.plans):
            for arr, key in ((xy, "predicted_xy"), (psi, "predicted_psi_rad"),
                             (v, "predicted_v_mps")):
                if p[key] is not None:
                    arr[i, : len(p[key])] = p[key]
        return {
            "time_s": np.array([p["time_s"] for p in self.plans], dtype=float),
            "ego_state": np.array([p["state"] for p in self.plans], dtype=float).reshape(k, 4),
            "maneuver": np.array([p["maneuver"] for p in self.plans], dtype="U1"),
            "p_ref_xy": np.array([p["p_ref_xy"] for p in self.plans], dtype=float).reshape(k, 2),
            "p_interim_xy": np.array(
                [p["p_interim_xy"] for p in self.plans], dtype=float).reshape(k, 2),
            "predicted_xy": xy,
            "predicted_psi_rad": psi,
            "predicted_v_mps": v,
            "nmpc_ok": np.array([p["nmpc_ok"] for p in self.plans], dtype=bool),
        }


def _pair(value: Any) -> tuple[float, float]:
    if value is None:
        return (math.nan, math.nan)
    a, b = value
    return (float(a), float(b))


def _array_or_none(value: Any) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=float)


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _json_safe(value: Any) -> Any:
    """NaN / inf -> None, numpy scalars -> Python, recursively."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


# --- output files ------------------------------------------------------------------------------


def write_outputs(out_dir: Path, scenario: Scenario, summary: RunSummary, recorder: _Recorder
                  ) -> None:
    """summary.json, trajectory.csv, plans.npz and scenario.json (the resolved scenario)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(out_dir / "summary.json",
                  lambda f: f.write(json.dumps(summary.to_dict(), indent=2, allow_nan=False)))
    _atomic_write(out_dir / "scenario.json",
                  lambda f: f.write(json.dumps(_json_safe(scenario.to_dict()), indent=2)))
    _atomic_write(out_dir / "trajectory.csv", lambda f: _write_csv(f, recorder.rows))
    _atomic_write(out_dir / "plans.npz", lambda f: np.savez(f, **recorder.plans_arrays()),
                  binary=True)


def _write_csv(f: IO[str], rows: Iterable[dict[str, Any]]) -> None:
    writer = csv.writer(f, lineterminator="\n")
    writer.writerow(TRAJECTORY_COLUMNS)
    for row in rows:
        writer.writerow([_csv_cell(row[c]) for c in TRAJECTORY_COLUMNS])


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        return repr(float(value)) if math.isfinite(value) else ""  # shortest exact form
    return str(value)


def _atomic_write(path: Path, write: Callable[[Any], Any], binary: bool = False) -> None:
    """Write to a temporary file in the same directory, then os.replace it into place."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    mode: dict[str, Any] = {"mode": "wb"} if binary else {
        "mode": "w", "encoding": "utf-8", "newline": ""}
    try:
        with os.fdopen(fd, **mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
