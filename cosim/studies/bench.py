"""``overtake bench``: NMPC backends side by side on the same recorded problems, and the
per-stage cost of one loop step.

1. The paper scenario (or any scenario) runs once in SUMO with the default planner; every
   NMPC problem it poses (measured state, intermediate reference, obstacles, road bounds) is
   recorded, and the run's per-stage step timings are kept.
2. Each backend replays that same sequence in this process, warm-starting from its own
   previous solution as in closed loop. Solve times are wall time around the solver call.

Figures are printed and optionally written as JSON:
``backends.<name>.{median_ms, p95_ms, p99_ms, max_ms, failures, mean_iterations,
p99_iterations, max_iterations}`` (the iterations: null for the compiled solver, which
reports none),
``speedup_vs_ipopt.<name>`` (ratio of median solve times, same run),
``stages_ms.<stage>.median`` (and ``p95``), ``realtime_factor``.

3. Start-up: a whole ``overtake run --set scenario.duration_s=0.1`` subprocess (interpreter,
   imports, SUMO start, net, solver load; 1 loop step), median of a few: ``startup.run_s``;
   interleaved with whole ``overtake run`` subprocesses of the scenario (``startup.whole_s``),
   and ``startup.ratio`` = run_s / whole_s, the share of a whole run that is start-up.
4. Per-run overhead of a sweep: a small sweep of the same scenario (seeds 0..n-1, the same
   --set overrides) on the local pool: ``sweep.overhead_ratio`` = wall / (sum of the runs'
   own ``wall_time_s`` / workers) (1.0: the workers did nothing but run loops) and
   ``sweep.overhead_per_run_s`` = (wall x workers - sum of the loops) / runs.
The recorded problems can be kept in a file (``save_problems``, ``load_problems``) and replayed
by another process, e.g. one under ``valgrind --tool=callgrind`` for instruction counts
(docs/performance.md, "The NMPC stage, round five").

5. What the planner costs beside SUMO: the scenario's loop (``wall_time_s``) with the planner
   and with ``ego.driver = "sumo"`` (the same loop, recording and safety bookkeeping, SUMO
   driving the ego), in turn in this process, medians: ``loop.planner_s``, ``loop.sumo_s``
   and ``loop.ratio`` = planner_s / sumo_s.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import (
    apply_overrides,
    default_scenario_path,
    load_scenario,
    parse_literal,
    planner_config,
)
from cosim.studies.sweep import run_sweep, toml_literal
from overtake.config import NMPC_BACKENDS, PlannerConfig
from overtake.files import atomic_write, atomic_write_bytes
from overtake.nmpc import DBounds, MotionLimits, Nmpc, NmpcResult, Obstacle
from overtake.planner import Planner

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NmpcProblem:
    x0: np.ndarray
    x_ref: np.ndarray
    obstacles: tuple[Obstacle, ...]
    d_bounds: DBounds
    u_prev: np.ndarray | None  # the input applied the step before (rate limits start there)
    limits: MotionLimits | None  # the manoeuvre's motion limits
    curvature: np.ndarray | None = None  # [1/m] per stage on a curved road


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
    p99_iterations: float | None = None  # the tail the warm start sets (interpreted only)
    max_iterations: int | None = None


@dataclass(frozen=True)
class StartupFigures:
    run_s: float  # [s] median wall time of a whole 0.1 s `overtake run` subprocess
    samples: tuple[float, ...]  # [s] each subprocess's wall time
    whole_s: float  # [s] median wall time of a whole `overtake run` of the scenario
    whole_samples: tuple[float, ...]  # [s]
    ratio: float  # run_s / whole_s: the share of a whole run that is start-up


@dataclass(frozen=True)
class LoopRatio:
    planner_s: float  # [s] median loop wall time (summary wall_time_s) with the planner
    sumo_s: float  # [s] the same with ego.driver = "sumo"
    ratio: float  # planner_s / sumo_s
    planner_samples: tuple[float, ...]  # [s]
    sumo_samples: tuple[float, ...]  # [s]


@dataclass(frozen=True)
class SweepOverhead:
    runs: int
    workers: int
    isolate: str  # how the sweep's runs executed (cosim.studies.sweep.executors)
    wall_s: float  # [s] the sweep's execution phase
    loop_s: float  # [s] sum of the runs' own wall_time_s
    overhead_ratio: float  # wall_s / (loop_s / workers)
    overhead_per_run_s: float  # [s] (wall_s * workers - loop_s) / runs


@dataclass(frozen=True)
class BenchResult:
    problems: int
    backends: dict[str, BackendFigures]
    speedup_vs_ipopt: dict[str, float]
    stages_ms: dict[str, dict[str, float]]
    realtime_factor: float | None
    startup: StartupFigures | None = None
    sweep: SweepOverhead | None = None
    loop: LoopRatio | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "problems": self.problems,
            "backends": {
                name: {"backend_used": f.backend, "median_ms": f.median_ms, "p95_ms": f.p95_ms,
                       "p99_ms": f.p99_ms, "max_ms": f.max_ms, "failures": f.failures,
                       "solves": f.solves, "mean_iterations": f.mean_iterations,
                       "p99_iterations": f.p99_iterations, "max_iterations": f.max_iterations}
                for name, f in self.backends.items()
            },
            "speedup_vs_ipopt": self.speedup_vs_ipopt,
            "stages_ms": self.stages_ms,
            "realtime_factor": self.realtime_factor,
            "startup": None if self.startup is None else {
                "run_s": self.startup.run_s, "samples_s": list(self.startup.samples),
                "whole_s": self.startup.whole_s,
                "whole_samples_s": list(self.startup.whole_samples),
                "ratio": self.startup.ratio},
            "sweep": None if self.sweep is None else {
                "runs": self.sweep.runs, "workers": self.sweep.workers,
                "isolate": self.sweep.isolate, "wall_s": self.sweep.wall_s,
                "loop_s": self.sweep.loop_s, "overhead_ratio": self.sweep.overhead_ratio,
                "overhead_per_run_s": self.sweep.overhead_per_run_s},
            "loop": None if self.loop is None else {
                "planner_s": self.loop.planner_s, "sumo_s": self.loop.sumo_s,
                "ratio": self.loop.ratio, "planner_samples_s": list(self.loop.planner_samples),
                "sumo_samples_s": list(self.loop.sumo_samples)},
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
                            d_bounds: DBounds, u_prev: np.ndarray | None = None,
                            limits: MotionLimits | None = None,
                            curvature: np.ndarray | None = None) -> NmpcResult:
            problems.append(NmpcProblem(
                np.array(x0, dtype=float), np.array(x_ref, dtype=float), tuple(obstacles),
                d_bounds, None if u_prev is None else np.array(u_prev),
                limits, None if curvature is None else np.array(curvature)))
            return solve(x0, x_ref, obstacles, d_bounds, u_prev, limits, curvature)

        planner.nmpc.solve = recording_solve  # type: ignore[method-assign]
        return planner

    summary = run_scenario(scenario, planner_factory=factory).to_dict()
    return problems, summary


def save_problems(scenario_path: Path, overrides: list[str], out: Path) -> int:
    """Record the scenario's NMPC problems (``record_problems``) and write them with the
    planner configuration that posed them to ``out`` (a pickle, for ``load_problems``): the
    number of problems."""
    problems, _ = record_problems(scenario_path, overrides)
    config = planner_config(apply_overrides(load_scenario(scenario_path), overrides))
    atomic_write_bytes(out, pickle.dumps((problems, config)))
    return len(problems)


def load_problems(path: Path) -> tuple[list[NmpcProblem], PlannerConfig]:
    """What ``save_problems`` wrote (a file of this code's classes: read only your own)."""
    problems, config = pickle.loads(Path(path).read_bytes())
    return problems, config


def replay(problems: list[NmpcProblem], config: PlannerConfig, backend: str,
           repeats: int = 1) -> BackendFigures:
    """Solve the recorded problems in their order (each warm-started from the one before,
    as in the loop), ``repeats`` times with a fresh solver; each problem's time is its
    minimum over the repeats. A shared machine only ever adds time, so the minimum is the
    solver's own cost and the tail percentiles are not the neighbours' load."""
    best: np.ndarray | None = None
    iterations: list[int] = []
    failures = 0
    for _ in range(max(1, repeats)):
        nmpc = Nmpc(config.vehicle, replace(config.nmpc, backend=backend))
        times, iterations, failures = [], [], 0
        for prob in problems:
            res = nmpc.solve(prob.x0, prob.x_ref, list(prob.obstacles), prob.d_bounds,
                             prob.u_prev, prob.limits, prob.curvature)
            times.append(res.solve_time_ms)
            iterations.append(res.iterations)
            failures += not res.ok
        best = np.asarray(times) if best is None else np.minimum(best, times)
    assert best is not None
    t = best
    counted = min(iterations, default=-1) >= 0
    return BackendFigures(nmpc.backend, float(np.median(t)), float(np.percentile(t, 95)),
                          float(np.percentile(t, 99)), float(t.max()), failures, len(t),
                          float(np.mean(iterations)) if counted else None,
                          float(np.percentile(iterations, 99)) if counted else None,
                          max(iterations) if counted else None)


def measure_startup(scenario_path: Path, overrides: list[str], samples: int = 3
                    ) -> StartupFigures:
    """Wall time of whole ``overtake run ... --set scenario.duration_s=0.1`` subprocesses:
    what every fresh process pays before its first loop step (and after its last); in turn
    with whole ``overtake run`` subprocesses of the scenario, so that both see the same
    machine."""
    whole = [sys.executable, "-m", "cosim", "run", str(scenario_path),
             *(f"--set={o}" for o in overrides)]
    short = [*whole, "--set", "scenario.duration_s=0.1"]
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])  # the checkout holding cosim/
    env["PYTHONPATH"] = os.pathsep.join(filter(None, (root, env.get("PYTHONPATH"))))
    walls: dict[int, list[float]] = {0: [], 1: []}
    with tempfile.TemporaryDirectory(prefix="overtake-bench-") as tmp:
        for i in range(samples):
            for which, cmd in enumerate((short, whole)):
                t0 = time.perf_counter()
                subprocess.run([*cmd, "--out", str(Path(tmp) / f"{which}-{i}")], env=env,
                               check=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
                walls[which].append(time.perf_counter() - t0)
    run_s, whole_s = statistics.median(walls[0]), statistics.median(walls[1])
    return StartupFigures(run_s, tuple(walls[0]), whole_s, tuple(walls[1]), run_s / whole_s)


def measure_loop_ratio(scenario_path: Path, overrides: list[str], samples: int = 3
                       ) -> LoopRatio:
    """The scenario's loop with the planner against the same loop with SUMO driving the ego
    (``ego.driver = "sumo"``), run in turn in this process: what the planner adds."""
    planned = apply_overrides(load_scenario(scenario_path), overrides)
    sumo = apply_overrides(planned, ["ego.driver=sumo"])
    walls: dict[str, list[float]] = {"planner": [], "sumo": []}
    for _ in range(samples):
        walls["planner"].append(run_scenario(planned).wall_time_s)
        walls["sumo"].append(run_scenario(sumo).wall_time_s)
    planner_s, sumo_s = statistics.median(walls["planner"]), statistics.median(walls["sumo"])
    return LoopRatio(planner_s, sumo_s, planner_s / sumo_s, tuple(walls["planner"]),
                     tuple(walls["sumo"]))


def measure_sweep_overhead(scenario_path: Path, overrides: list[str], runs: int = 4,
                           workers: int = 2) -> SweepOverhead:
    """A small sweep of the scenario (seeds 0..runs-1) on the local pool: its wall time
    against the time its runs spent in their loops."""
    grid = "".join(f'"{k.strip()}" = [{toml_literal(parse_literal(v.strip()))}]\n'
                   for k, v in (o.split("=", 1) for o in overrides))
    with tempfile.TemporaryDirectory(prefix="overtake-bench-") as tmp:
        spec = Path(tmp) / "sweep.toml"
        spec.write_text(f"base = {json.dumps(str(scenario_path.resolve()))}\n"
                        f"seeds = {runs}\n[grid]\n{grid}", encoding="utf-8")
        result = run_sweep(spec, Path(tmp) / "out", workers=workers, progress=False)
    if result.n_errors:
        raise RuntimeError(f"bench sweep: {result.n_errors} of {runs} runs failed")
    per_run = (result.wall_time_s * result.workers - result.loop_s) / max(1, result.n_executed)
    return SweepOverhead(result.n_executed, result.workers, result.isolate,
                         result.wall_time_s, result.loop_s, result.overhead_ratio, per_run)


def run_bench(scenario_path: Path | None = None, overrides: list[str] | None = None,
              backends: tuple[str, ...] = NMPC_BACKENDS, startup_samples: int = 3,
              sweep_runs: int = 8, loop_samples: int = 3, repeats: int = 5) -> BenchResult:
    """``startup_samples`` / ``sweep_runs`` / ``loop_samples``: 0 skips that measurement;
    ``repeats``: replays per backend, each problem's time the minimum over them."""
    path = scenario_path or default_scenario_path()
    overrides = list(overrides or [])
    problems, summary = record_problems(path, overrides)
    config = planner_config(apply_overrides(load_scenario(path), overrides))
    figures = {name: replay(problems, config, name, repeats) for name in backends}
    speedup = {}
    if "ipopt" in figures:
        base = figures["ipopt"].median_ms
        speedup = {name: base / f.median_ms for name, f in figures.items() if f.median_ms > 0}
    stages = {name: {"median": v["median"], "p95": v["p95"]}
              for name, v in summary["step_ms"]["stages"].items()}
    stages["step"] = {"median": summary["step_ms"]["median"], "p95": summary["step_ms"]["p95"]}
    startup = measure_startup(path, overrides, startup_samples) if startup_samples else None
    sweep = (measure_sweep_overhead(path, overrides, sweep_runs, min(2, sweep_runs))
             if sweep_runs else None)
    loop = measure_loop_ratio(path, overrides, loop_samples) if loop_samples else None
    return BenchResult(len(problems), figures, speedup, stages, summary["realtime_factor"],
                       startup, sweep, loop)


def write_bench_json(result: BenchResult, path: Path) -> None:
    """The figures as JSON (``overtake bench --out``), written atomically."""
    atomic_write(path, lambda f: json.dump(result.to_dict(), f, indent=2))
