"""The run worker (``isolate="worker"``): real SUMO runs, one after another in one process,
give byte-identical results to the same runs in fresh processes, also right after a run that
failed mid-simulation, one that left SUMO open and one that timed out (its worker replaced).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from cosim.studies.sweep import RunTask, execute_in_worker, execute_run, load_sweep_spec
from cosim.studies.sweep import executors as ex
from cosim.studies.sweep.spec import plan_runs
from tests.helpers import sweep_hooks as hooks

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

SPEC = hooks.tiny_density_spec(6.0)  # the density base, 6 s runs
# Fields of summary.json that measure the machine, not the run.
TIMING = {"wall_time_s", "realtime_factor", "step_ms"}
NMPC_TIMING = {"median_ms", "p95_ms", "max_ms"}


def without_timing(summary: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in summary.items() if k not in TIMING}
    if isinstance(out.get("nmpc"), dict):
        out["nmpc"] = {k: v for k, v in out["nmpc"].items() if k not in NMPC_TIMING}
    return out


@pytest.fixture
def tasks(tmp_path: Path) -> list[RunTask]:
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC, encoding="utf-8")
    return plan_runs(load_sweep_spec(spec_path), tmp_path / "plan")


@pytest.fixture
def fresh_worker() -> Iterator[None]:
    """This process is the supervisor: no run worker before the test, none left after it."""
    ex._close_worker()
    yield
    ex._close_worker()


def moved(task: RunTask, out: Path, **changes: Any) -> RunTask:
    return dataclasses.replace(task, out_dir=str(out / task.run_id), **changes)


def outputs(task: RunTask) -> tuple[dict[str, Any], bytes, bytes]:
    run = Path(task.out_dir or "")
    summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    return (without_timing(summary), (run / "trajectory.csv").read_bytes(),
            (run / "vehicles.csv").read_bytes())


def test_reused_worker_matches_fresh_processes(tasks: list[RunTask], tmp_path: Path,
                                               fresh_worker: None) -> None:
    a, b, c, d = tasks  # (200, 0), (200, 1), (800, 0), (800, 1)
    w = tmp_path / "worker"
    sequence = [
        moved(c, w),
        moved(a, w, run_fn=hooks.failing_real_run),  # raises mid-run, planner warm
        moved(b, w),
        moved(d, w, run_fn=hooks.leaking_real_run),  # raises with SUMO left open
        moved(a, w),
        moved(b, w, run_fn=hooks.hanging_real_run, timeout_s=4.0),  # killed: new worker
        moved(d, w),
        moved(c, tmp_path / "worker2"),
    ]
    outcomes, pids = [], []
    for task in sequence:
        outcomes.append(execute_in_worker(task))
        pids.append(ex._WORKER.proc.pid if ex._WORKER and ex._WORKER.proc else None)
    statuses = [o.status for o in outcomes]
    assert statuses == ["ok", "error", "ok", "error", "ok", "error", "ok", "ok"], \
        [o.error for o in outcomes]
    assert "planner failed mid-run on purpose" in outcomes[1].error
    assert "left SUMO open on purpose" in outcomes[3].error
    assert "timed out after 4 s" in outcomes[5].error
    # one worker until the timeout, then one other
    assert len(set(pids[:5])) == 1 and pids[5] is None and len(set(pids[6:])) == 1
    assert pids[6] != pids[0]

    fresh = tmp_path / "fresh"
    for task in (a, b, c, d):
        assert execute_run(moved(task, fresh)).status == "ok"
    reused = {t.run_id: t for t, o in zip(sequence, outcomes, strict=True) if o.status == "ok"}
    assert set(reused) == {a.run_id, b.run_id, c.run_id, d.run_id}
    for task in (a, b, c, d):
        got, want = outputs(reused[task.run_id]), outputs(moved(task, fresh))
        assert got[0] == want[0], task.params
        assert got[1] == want[1], f"trajectory.csv differs for {task.params}"
        assert got[2] == want[2], f"vehicles.csv differs for {task.params}"
    # the comparisons see real differences: another seed draws other traffic, another flow
    # makes the ego drive otherwise
    assert outputs(moved(c, fresh))[2] != outputs(moved(d, fresh))[2]
    assert outputs(moved(a, fresh))[1] != outputs(moved(c, fresh))[1]
    # c ran twice in worker order (first run of the first worker, last of the second)
    assert outputs(moved(c, w)) == outputs(moved(c, tmp_path / "worker2"))
