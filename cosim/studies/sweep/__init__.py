"""Seeded batch runs over a grid of scenario overrides, on local processes or a Dask cluster.

A sweep spec (TOML)::

    base = "paper_overtake_abort.toml"   # scenario file(s), relative to this spec or absolute;
                                         # a list runs each scenario crossed with the grid
    seeds = 20                           # seeds 0..19 for every grid point
    timeout_s = 600                      # optional per-run wall-time limit
    save_runs = false                    # optional: keep each run's summary.json/trajectory
    [grid]                               # any `overtake run --set` key -> list of values
    "oncoming.flow_veh_per_hour" = [0, 100, 200, 400, 600, 800]

Outputs in the --out directory:

- ``runs.jsonl``: the journal, one JSON line appended (and fsync'd) as each run finishes;
  ``--resume`` reads it and skips runs that finished "ok" (runs that errored are run again).
  A run is keyed by ``run_id``, a hash of its fully resolved scenario (after overrides, with
  the seed; net/vtype files by content, not path), so a changed spec reuses what still applies.
- ``runs.csv``: one row per run, in plan order (scenario, grid point, seed), regenerated
  atomically from the journal; ``stats.csv`` (see ``cosim.studies.stats``) and the plots
  that ``run_sweep``'s ``plot`` callback draws (``overtake sweep``: ``abort_rate.png``,
  ``success_collision.png``); ``sweep_spec.toml`` (a copy of the spec), ``sweep.json``
  (throughput).

Modules: ``spec`` (the spec, grid points, run plan and run ids), ``journal`` (runs.jsonl and
the runs.csv rows), ``executors`` (the run process, the local pool and Dask), ``run``
(``run_sweep``). Everything public is importable from ``cosim.studies.sweep``.

Execution: runs execute on a concurrent.futures executor: a local ``ProcessPoolExecutor``
(spawn context) or Dask's ``Client.get_executor()``. Locally (``isolate="worker"``, the
default) each pool worker supervises a long-lived run worker process and hands it one task
at a time over a pipe: the interpreter, the imports and the per-process caches (the parsed
net, the loaded compiled solvers) are paid once per worker, not per run, while libsumo is
started and closed for every run and each run builds its own world and planner, so a run's
results are byte-identical to those of a fresh process (tested). A run that raises is
recorded and the worker goes on; a run past ``timeout_s``, or one that kills its process
(segfault, ``os._exit``), is recorded and its worker is replaced. ``isolate="process"``
starts a fresh Python process per run instead (~1 s of start-up per run); Dask runs always
do, because Dask's worker threads share one process and libsumo is one simulation per
process. Run processes are started with ``subprocess``, not ``multiprocessing``, because
Dask workers are daemonic and may not have multiprocessing children. A supervisor that dies
itself (broken local pool) is handled too: the pool is recreated and the runs that were in
flight are re-run one at a time, so the one that breaks the pool alone is recorded as the
culprit. Run output (warnings, SUMO messages) is not shown; each run's last lines are kept
in the journal (``log_tail``).

Seeds: seed k is the same at every grid point, so neighbouring densities see correlated
traffic draws (common random numbers), which makes differences between points less noisy.

Scripts calling ``run_sweep`` need the ``if __name__ == "__main__":`` guard: the local pool
uses the spawn start method, which re-imports the main module in each worker.

Determinism: a run's numbers depend only on its resolved scenario and seed (run processes and
workers have PYTHONHASHSEED=0 and one BLAS/OpenMP thread; nothing of a run reaches the next
one in a worker), not on the number of workers or the completion order; columns that
measure wall time (``timing_column``) are excluded from that claim.
"""

from cosim.studies.sweep.executors import (
    ISOLATION_MODES,
    Isolation,
    RunOutcome,
    _child_main,
    default_workers,
    execute_in_worker,
    execute_inline,
    execute_run,
)
from cosim.studies.sweep.journal import (
    JOURNAL,
    RUNS_CSV,
    first_abort_t_s,
    first_overtake_duration_s,
    maneuver_string,
    read_journal,
    run_row,
    timing_column,
    write_csv_atomic,
)
from cosim.studies.sweep.run import (
    SPEC_COPY,
    STATS_CSV,
    SWEEP_JSON,
    SweepPlot,
    SweepResult,
    check_resumable,
    run_sweep,
)
from cosim.studies.sweep.spec import (
    DENSITY_KEY,
    SPEC_KEYS,
    GridPoint,
    RunFunction,
    RunTask,
    SweepError,
    SweepSpec,
    config_hash,
    load_sweep_spec,
    plan_runs,
    toml_literal,
    toml_safe,
)

__all__ = [
    "DENSITY_KEY", "ISOLATION_MODES", "JOURNAL", "RUNS_CSV", "SPEC_COPY", "SPEC_KEYS",
    "STATS_CSV", "SWEEP_JSON", "Isolation", "check_resumable",
    "GridPoint", "RunFunction", "RunOutcome", "RunTask", "SweepError", "SweepPlot",
    "SweepResult", "SweepSpec", "_child_main", "config_hash",
    "default_workers", "execute_in_worker", "execute_inline", "execute_run", "first_abort_t_s",
    "first_overtake_duration_s", "load_sweep_spec", "maneuver_string", "plan_runs",
    "read_journal", "run_row", "run_sweep", "timing_column", "toml_literal", "toml_safe",
    "write_csv_atomic",
]
