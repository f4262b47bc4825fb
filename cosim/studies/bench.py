"""``overtake bench``: NMPC backends side by side on the same recorded problems, and the
per-stage cost of one loop step.

1. The paper scenario (or any scenario) runs once in SUMO with the default planner; every
   NMPC problem it poses (measured state, intermediate reference, obstacles, road bounds) is
   recorded, and the run's per-stage step timings are kept.
2. Each backend replays that same sequence in this process, warm-starting from its own
   previous solution as in closed loop. Solve times are wall time around the solver call.

Figures are printed and optionally written as JSON:
``backends.<name>.{median_ms, p95_ms, p99_ms, max_ms, failures, mean_iterations}``
(mean_iterations: null for the compiled solver, which reports none),
``speedup_vs_ipopt.<name>`` (ratio of median solve times, same run),
``stages_ms.<stage>.median`` (and ``p95``), ``realtime_factor``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import (
    apply_overrides,
    default_scenario_path,
    load_scenario,
    planner_config,
)
from overtake.config import NMPC_BACKENDS, PlannerConfig
from overtake.files import atomic_write
from overtake.nmpc import MotionLimits, Nmpc, NmpcResult, Obstacle
from overtake.planner import Planner

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NmpcProblem:
    x0: np.ndarray
    x_ref: np.ndarray
    obstacles: tuple[Obstacle, ...]
    d_bounds: tuple[float, float]
    u_prev: np.ndarray | None  # the input applied the step before (rate limits start there)
    limits: MotionLimits | None  # the manoeuvre's motion limits


@dataclass(frozen=True)
class BackendFigures:
    backend: str  # the backend actually used (fatrop_c may fall back)
    median_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float
    failures: int
    solves: int
    mean_iterations: float | None  # None: the solver reports none (compiled)


@dataclass(frozen=True)
class BenchResult:
    problems: int
    backends: dict[str, BackendFigures]
    speedup_vs_ipopt: dict[str, float]
    stages_ms: dict[str, dict[str, float]]
    realtime_factor: float | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "problems": self.problems,
            "backends": {
                name: {"backend_used": f.backend, "median_ms": f.median_ms, "p95_ms": f.p95_ms,
                       "p99_ms": f.p99_ms, "max_ms": f.max_ms, "failures": f.failures,
                       "solves": f.solves, "mean_iterations": f.mean_iterations}
                for name, f in self.backends.items()
            },
            "speedup_vs_ipopt": self.speedup_vs_ipopt,
            "stages_ms": self.stages_ms,
            "realtime_factor": self.realtime_factor,
        }


def record_problems(scenario_path: Path, overrides: list[str]) -> tuple[list[NmpcProblem],
                                                                           dict[str, Any]]:
    """Run the scenario once; return the NMPC problems it posed and its summary dict."""
    scenario = apply_overrides(load_scenario(scenario_path), overrides)
    problems: list[NmpcProblem] = []

    def factory(config: PlannerConfig) -> Planner:
        planner = Planner(config)
        solve = planner.nmpc.solve

        def recording_solve(x0: np.ndarray, x_ref: np.ndarray, obstacles: list[Obstacle],
                            d_bounds: tuple[float, float], u_prev: np.ndarray | None = None,
                            limits: MotionLimits | None = None) -> NmpcResult:
            problems.append(NmpcProblem(
                np.array(x0, dtype=float), np.array(x_ref, dtype=float), tuple(obstacles),
                (d_bounds[0], d_bounds[1]), None if u_prev is None else np.array(u_prev),
                limits))
            return solve(x0, x_ref, obstacles, d_bounds, u_prev, limits)

        planner.nmpc.solve = recording_solve  # type: ignore[method-assign]
        return planner

    summary = run_scenario(scenario, planner_factory=factory).to_dict()
    return problems, summary


def replay(problems: list[NmpcProblem], config: PlannerConfig, backend: str) -> BackendFigures:
    nmpc = Nmpc(config.vehicle, replace(config.nmpc, backend=backend))
    times, iterations, failures = [], [], 0
    for prob in problems:
        res = nmpc.solve(prob.x0, prob.x_ref, list(prob.obstacles), prob.d_bounds,
                         prob.u_prev, prob.limits)
        times.append(res.solve_time_ms)
        iterations.append(res.iterations)
        failures += not res.ok
    t = np.asarray(times)
    mean_iter = float(np.mean(iterations)) if min(iterations, default=-1) >= 0 else None
    return BackendFigures(nmpc.backend, float(np.median(t)), float(np.percentile(t, 95)),
                          float(np.percentile(t, 99)), float(t.max()), failures, len(t),
                          mean_iter)


def run_bench(scenario_path: Path | None = None, overrides: list[str] | None = None,
              backends: tuple[str, ...] = NMPC_BACKENDS) -> BenchResult:
    path = scenario_path or default_scenario_path()
    overrides = list(overrides or [])
    problems, summary = record_problems(path, overrides)
    config = planner_config(apply_overrides(load_scenario(path), overrides))
    figures = {name: replay(problems, config, name) for name in backends}
    speedup = {}
    if "ipopt" in figures:
        base = figures["ipopt"].median_ms
        speedup = {name: base / f.median_ms for name, f in figures.items() if f.median_ms > 0}
    stages = {name: {"median": v["median"], "p95": v["p95"]}
              for name, v in summary["step_ms"]["stages"].items()}
    stages["step"] = {"median": summary["step_ms"]["median"], "p95": summary["step_ms"]["p95"]}
    return BenchResult(len(problems), figures, speedup, stages, summary["realtime_factor"])


def write_bench_json(result: BenchResult, path: Path) -> None:
    """The figures as JSON (``overtake bench --out``), written atomically."""
    atomic_write(path, lambda f: json.dump(result.to_dict(), f, indent=2))
