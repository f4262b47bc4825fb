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

import argparse
import json
import logging
import os
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import (
    ScenarioError,
    apply_overrides,
    default_scenario_path,
    load_scenario,
    planner_config,
)
from overtake.config import NMPC_BACKENDS, PlannerConfig
from overtake.nmpc import Nmpc, Obstacle
from overtake.planner import Planner

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NmpcProblem:
    x0: np.ndarray
    x_ref: np.ndarray
    obstacles: tuple[Obstacle, ...]
    d_bounds: tuple[float, float]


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

        def recording_solve(x0, x_ref, obstacles, d_bounds):  # type: ignore[no-untyped-def]
            problems.append(NmpcProblem(np.array(x0, dtype=float), np.array(x_ref, dtype=float),
                                        tuple(obstacles), tuple(d_bounds)))
            return solve(x0, x_ref, obstacles, d_bounds)

        planner.nmpc.solve = recording_solve  # type: ignore[method-assign]
        return planner

    summary = run_scenario(scenario, planner_factory=factory).to_dict()
    return problems, summary


def replay(problems: list[NmpcProblem], config: PlannerConfig, backend: str) -> BackendFigures:
    nmpc = Nmpc(config.vehicle, replace(config.nmpc, backend=backend))
    times, iterations, failures = [], [], 0
    for prob in problems:
        res = nmpc.solve(prob.x0, prob.x_ref, list(prob.obstacles), prob.d_bounds)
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


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", type=Path, default=None,
                   help="scenario TOML whose NMPC problems are replayed (default: the paper's)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.json",
                   help="also write the figures as JSON")
    p.add_argument("--backends", default=",".join(NMPC_BACKENDS),
                   help=f"comma-separated, from {', '.join(NMPC_BACKENDS)}")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a scenario key (repeatable)")


def cmd_bench(args: argparse.Namespace) -> int:
    backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    unknown = [b for b in backends if b not in NMPC_BACKENDS]
    if unknown or not backends:
        print(f"error: --backends: unknown backend {unknown[0] if unknown else '(none)'!r}; "
              f"choose from {', '.join(NMPC_BACKENDS)}", file=sys.stderr)
        return 2
    if args.out is not None and not args.out.parent.exists():
        print(f"error: --out: directory {args.out.parent} does not exist", file=sys.stderr)
        return 2
    try:
        result = run_bench(args.scenario, args.overrides, backends)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"NMPC: {result.problems} problems recorded in one closed-loop run, replayed "
          "per backend in this process")
    print(f"{'backend':10s} {'median':>8s} {'p95':>8s} {'p99':>8s} {'max':>8s} "
          f"{'failures':>8s} {'iters':>6s} {'vs ipopt':>8s}")
    for name, f in result.backends.items():
        used = "" if f.backend == name else f"  (fell back to {f.backend})"
        speed = result.speedup_vs_ipopt.get(name)
        iters = "-" if f.mean_iterations is None else format(f.mean_iterations, ".2f")
        print(f"{name:10s} {f.median_ms:7.3f}ms {f.p95_ms:7.3f}ms {f.p99_ms:7.3f}ms "
              f"{f.max_ms:7.2f}ms {f.failures:8d} {iters:>6s} "
              f"{'' if speed is None else format(speed, '7.1f') + 'x'}{used}")
    print("loop step by stage (the recording run, default backend), median / p95 ms:")
    for name, v in result.stages_ms.items():
        print(f"  {name:18s} {v['median']:7.3f} / {v['p95']:7.3f}")
    print(f"realtime factor of the recording run: {result.realtime_factor:.1f}x")
    if args.out is not None:
        fd, tmp = tempfile.mkstemp(dir=args.out.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(result.to_dict(), f, indent=2)
        os.replace(tmp, args.out)
        print(f"wrote {args.out}")
    return 0
