"""Fake run functions for the sweep tests (no SUMO).

They live in their own module so worker processes (spawned pool workers, Dask workers, the
per-run processes) can import them by name: pickling a function pickles its module path.
No tests here; pytest collects nothing from this file.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

from cosim.sim.scenario import Scenario

# Set by the tests (inherited by spawned workers through the environment): every executed
# run touches a file here, so a test can count what really ran.
COUNT_DIR_ENV = "OVERTAKE_SWEEP_TEST_COUNT_DIR"


def _mark(scenario: Scenario, seed: int) -> None:
    d = os.environ.get(COUNT_DIR_ENV)
    if d:
        flow = scenario.oncoming.flow_veh_per_hour
        name = f"{flow:g}_{seed}_{os.getpid()}_{time.monotonic_ns()}"
        Path(d, name).touch()


def fake_summary(scenario: Scenario, seed: int) -> dict[str, Any]:
    """A summary.json-shaped dict that depends only on (scenario, seed)."""
    flow = scenario.oncoming.flow_veh_per_hour
    aborted = (seed + int(flow)) % 3 == 0
    maneuvers = [{"state": "L", "t_start": 0.0, "t_end": 5.0},
                 {"state": "F", "t_start": 5.0, "t_end": 9.0}]
    if aborted:
        maneuvers += [{"state": "O", "t_start": 9.0, "t_end": 11.0},
                      {"state": "A", "t_start": 11.0, "t_end": 14.0},
                      {"state": "F", "t_start": 14.0, "t_end": 20.0}]
    maneuvers += [{"state": "O", "t_start": 20.0, "t_end": 26.5 + 0.1 * seed},
                  {"state": "L", "t_start": 26.5 + 0.1 * seed, "t_end": None}]
    return {
        "scenario": scenario.scenario.name, "seed": seed,
        "sim_time_s": scenario.scenario.duration_s, "wall_time_s": 0.01,
        "realtime_factor": 100.0, "end_reason": "duration",
        "collisions": 1 if (seed == 1 and flow >= 400) else 0, "sumo_collisions": 0,
        "overtakes_started": 2 if aborted else 1, "overtakes_completed": 1,
        "aborts": 1 if aborted else 0, "maneuvers": maneuvers,
        "min_distance_m": 2.0 + seed, "min_ttc_oncoming_s": None if flow == 0 else 10.0 - seed,
        "time_in_opposite_lane_s": 6.0 + (2.0 if aborted else 0.0), "max_intrusion_m": 3.0,
        "intrusion_integral_m_s": 12.0, "max_abs_accel_mps2": 2.0, "max_abs_steer_rad": 0.1,
        "nmpc": {"backend": "fake", "solves": 10, "failures": 0, "median_ms": 1.0,
                 "p95_ms": 2.0, "max_ms": 3.0},
        "step_ms": {"median": 1.0, "p95": 2.0, "stages": {"plan": 0.5}},
    }


def fake_run(scenario: Scenario, seed: int | None = None, out_dir: Path | None = None) -> dict:
    _mark(scenario, seed)
    summary = fake_summary(scenario, seed)
    logging.getLogger("fake.runner").warning("fake warning seed %d", seed)  # -> log_tail
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary))
    return summary


def worker_killing_run(scenario: Scenario, seed: int | None = None,
                       out_dir: Path | None = None):
    """Every run kills its process (with isolate=False: the pool worker)."""
    os._exit(9)


def raising_run(scenario: Scenario, seed: int | None = None, out_dir: Path | None = None):
    """Raises for flow 100, seed 1."""
    _mark(scenario, seed)
    if scenario.oncoming.flow_veh_per_hour == 100 and seed == 1:
        raise RuntimeError("planner exploded on purpose")
    return fake_summary(scenario, seed)


def dying_run(scenario: Scenario, seed: int | None = None, out_dir: Path | None = None):
    """Kills its process (a hard crash, as a segfault in libsumo would) for flow 100, seed 0.

    The first time, it dies only while another process is early in a run (started < 0.3 s
    ago, or after 10 s): the others mark themselves running with their start for their 1 s,
    so another run is still in flight when the pool sees the death, however loaded the machine
    is. (A mark of a finished run was not enough: the other worker
    could be between two runs, and the crash was then convicted alone, not quarantined.) Run
    again (alone, by the quarantine) it dies at once.
    """
    _mark(scenario, seed)
    d = os.environ.get(COUNT_DIR_ENV)
    running = Path(f"{d}.running") if d else None
    if scenario.oncoming.flow_veh_per_hour == 100 and seed == 0:
        first = d is not None and sum(p.name.startswith("100_0_") for p in Path(d).iterdir()) == 1
        deadline = time.monotonic() + 10.0
        while first and running is not None and time.monotonic() < deadline:
            if running.is_dir() and any(
                    p.name != str(os.getpid()) and now_s() - _started_s(p) < 0.3
                    for p in running.iterdir()):
                break
            time.sleep(0.02)
        os._exit(7)
    marker = None
    if running is not None:
        running.mkdir(exist_ok=True)
        marker = running / str(os.getpid())
        marker.write_text(repr(now_s()))
    time.sleep(1.0)
    if marker is not None:
        marker.unlink(missing_ok=True)
    return fake_summary(scenario, seed)


def now_s() -> float:
    return time.monotonic()  # CLOCK_MONOTONIC: one clock for all processes on the machine


def _started_s(marker: Path) -> float:
    try:
        return float(marker.read_text() or "-inf")
    except (OSError, ValueError):  # unlinked, or not written yet
        return -math.inf


def slow_run(scenario: Scenario, seed: int | None = None, out_dir: Path | None = None):
    """Hangs for flow 100, seed 0 (for timeout_s)."""
    _mark(scenario, seed)
    if scenario.oncoming.flow_veh_per_hour == 100 and seed == 0:
        time.sleep(60.0)
    return fake_summary(scenario, seed)


def slow_fake_run(scenario: Scenario, seed: int | None = None,
                  out_dir: Path | None = None) -> dict:
    """fake_run that takes a while, so a test can kill the sweep while runs are in flight."""
    time.sleep(0.4)
    return fake_run(scenario, seed, out_dir)


def hanging_run(scenario: Scenario, seed: int | None = None,
                out_dir: Path | None = None) -> dict:
    """fake_run for seeds 0 and 1; the others hang for a minute (to be killed in flight)."""
    if seed is not None and seed >= 2:
        _mark(scenario, seed)
        time.sleep(60.0)
    return fake_run(scenario, seed, out_dir)


# --- real runs (SUMO) that fail in the middle, for the run-worker tests -----------------------


class _FailingPlanner:
    """The real planner for a few steps, then an exception: the run dies with SUMO open and
    the solver warm-started."""

    def __init__(self, planner: Any, steps: int) -> None:
        self._planner, self._left = planner, steps

    def step(self, snapshot: Any, **kwargs: Any) -> Any:
        self._left -= 1
        if self._left < 0:
            raise RuntimeError("planner failed mid-run on purpose")
        return self._planner.step(snapshot, **kwargs)


def failing_real_run(scenario: Scenario, seed: int | None = None,
                     out_dir: Path | None = None) -> dict:
    """A real SUMO run whose planner raises after 20 steps."""
    from cosim.sim.runner import default_planner_factory, run_scenario

    run_scenario(scenario, seed=seed, out_dir=out_dir,
                 planner_factory=lambda c: _FailingPlanner(default_planner_factory(c), 20))
    raise AssertionError("unreachable: the planner raises")


def leaking_real_run(scenario: Scenario, seed: int | None = None,
                     out_dir: Path | None = None) -> dict:
    """Starts SUMO, steps it and raises without closing it (as a crash in a run_fn would)."""
    from cosim.sim.scenario import planner_config
    from cosim.sim.sumo_world import SumoWorld

    world = SumoWorld(scenario, planner_config(scenario).vehicle, seed or 0)
    world.start()
    for _ in range(10):
        world.step()
    raise RuntimeError("left SUMO open on purpose")


def hanging_real_run(scenario: Scenario, seed: int | None = None,
                     out_dir: Path | None = None) -> dict:
    """A real run's first steps, then a hang (to be killed by timeout_s) with SUMO open."""
    from cosim.sim.scenario import planner_config
    from cosim.sim.sumo_world import SumoWorld

    world = SumoWorld(scenario, planner_config(scenario).vehicle, seed or 0)
    world.start()
    world.step()
    time.sleep(60.0)
    raise AssertionError("unreachable: killed by the timeout")


def tiny_density_spec(duration_s: float) -> str:
    """A sweep spec of the shipped density base, two seeds at 200 and 800 veh/h, started
    where random oncoming traffic comes into view within ``duration_s``: short runs where
    the seed and the planner matter (each run's files kept, to compare them byte for byte)."""
    from cosim.sim.scenario import shipped_data_dir

    return f"""
base = "{shipped_data_dir() / 'density_base.toml'}"
seeds = 2
save_runs = true
[grid]
"oncoming.flow_veh_per_hour" = [200, 800]
"ego.start_s_m" = [2700.0]
"lead.start_gap_m" = [25.0]
"scenario.duration_s" = [{duration_s}]
"""
