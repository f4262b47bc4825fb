"""``run_sweep``: plan, execute (or resume) and write a sweep's outputs."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cosim.sim.interrupts import sigterm_as_interrupt
from cosim.studies import stats as sweep_stats
from cosim.studies.sweep.executors import (
    Isolation,
    RunOutcome,
    _DaskBackend,
    _drive,
    _LocalBackend,
    default_workers,
    execute_in_worker,
    execute_inline,
    execute_run,
    isolation_mode,
)
from cosim.studies.sweep.journal import (
    JOURNAL,
    RUNS_CSV,
    _Journal,
    read_journal,
    run_row,
    write_csv_atomic,
)
from cosim.studies.sweep.spec import (
    RunFunction,
    RunTask,
    SweepError,
    SweepSpec,
    load_sweep_spec,
    plan_runs,
)
from overtake.files import atomic_write_text

logger = logging.getLogger(__name__)

# Draws a sweep's statistics (stats.csv rows) into its output directory; returns the files.
SweepPlot = Callable[[SweepSpec, Sequence[Mapping[str, Any]], Path], tuple[Path, ...]]

STATS_CSV = "stats.csv"
SPEC_COPY = "sweep_spec.toml"
SWEEP_JSON = "sweep.json"
LOCK_FILE = "sweep.lock"  # flock-ed by the sweep running in the directory
_CSV_REWRITE_S = 1.0  # [s] at most this often runs.csv is regenerated while running


@dataclass(frozen=True)
class SweepResult:
    out_dir: Path
    runs_csv: Path
    stats_csv: Path
    plots: tuple[Path, ...]
    n_planned: int
    n_skipped: int  # already done (--resume)
    n_executed: int  # finished in this invocation
    n_ok: int  # rows in runs.csv with status ok
    n_errors: int  # rows in runs.csv with status error
    wall_time_s: float  # [s] of this invocation's execution phase
    runs_per_min: float  # executed runs per wall-clock minute
    sim_s_per_wall_s: float  # simulated seconds (ok runs) per wall-clock second
    backend: str
    workers: int
    isolate: str = "worker"  # how runs executed (see cosim.studies.sweep.executors)
    loop_s: float = 0.0  # [s] sum of the executed ok runs' own wall_time_s (their loops)
    # wall_time_s / (loop_s / workers): 1.0 when the workers did nothing but run loops;
    # above it, start-up, scheduling and idle workers (0.0: no ok run executed)
    overhead_ratio: float = 0.0


@dataclass
class _Progress:
    """What this invocation has done so far (updated as outcomes arrive)."""

    executed: int = 0  # runs finished, of any status
    failed: int = 0
    sim_s: float = 0.0  # [s] simulated by the ok runs
    loop_s: float = 0.0  # [s] the ok runs' own wall_time_s
    csv_at: float = -math.inf  # [s] time.monotonic() of the last runs.csv write


# --- the sweep -------------------------------------------------------------------------------


def run_sweep(
    spec_path: str | Path,
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: bool = True,
    *,
    run_fn: RunFunction | None = None,
    isolate: bool | Isolation = "worker",
    plot: SweepPlot | None = None,
) -> SweepResult:
    """Run (or resume) a sweep and write runs.csv, stats.csv and the plots to ``out_dir``.

    ``workers``: local worker processes (default: the CPUs available); with ``scheduler``
    (a Dask address such as tcp://host:8786) it caps the runs in flight on the cluster.
    ``run_fn``: replaces ``cosim.sim.runner.run_scenario`` (same signature; must be importable by
    the workers). ``isolate``: ``"worker"`` (or True; the default) runs one run after another
    in a long-lived run worker process per pool worker, replaced when a run times out or
    kills it; ``"process"`` starts a fresh Python process per run (~1 s start-up each; Dask
    always does); ``"none"`` (or False) runs in the pool worker itself: no ``timeout_s``, and
    a crashing run takes its worker (recovered as a broken pool).
    ``plot``: draws the statistics into ``out_dir`` (``cosim.figures.study_plots.plot_sweep``
    for abort_rate.png and success_collision.png); None: no plots.
    Raises ``SweepError`` (a ``ScenarioError``) before writing anything if the spec is invalid.
    """
    out_dir = Path(out_dir)
    spec = load_sweep_spec(spec_path)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise SweepError(f"--workers: must be >= 1, got {workers!r}")
    mode = isolation_mode(isolate)
    if spec.timeout_s is not None and mode == "none":
        raise SweepError(f"{spec.path}: timeout_s: needs isolated runs (isolate=True)")
    if out_dir.exists() and not out_dir.is_dir():
        raise SweepError(f"--out {out_dir}: exists and is not a directory")
    _check_fresh(out_dir, resume)  # refused before anything is written; again under the lock
    tasks = plan_runs(spec, out_dir, run_fn)
    if resume:  # again under the lock, with the journal as it is then
        check_resumable(spec.path, tasks, out_dir)
    dask = _DaskBackend(scheduler, workers) if scheduler else None  # before creating anything
    try:
        lock = _lock_out_dir(out_dir)
    except BaseException:
        if dask is not None:
            dask.close()
        raise
    # SIGTERM ends the sweep as Ctrl-C does: the runs in flight are stopped, the finished
    # ones kept, runs.csv and stats.csv written
    with lock, sigterm_as_interrupt():
        return _run_locked(spec, tasks, out_dir, workers, dask, resume, progress, mode, plot)


def _run_locked(
    spec: SweepSpec, tasks: Sequence[RunTask], out_dir: Path, workers: int | None,
    dask: _DaskBackend | None, resume: bool, progress: bool, isolate: Isolation,
    plot: SweepPlot | None,
) -> SweepResult:
    """run_sweep with ``out_dir`` locked: the journal is read and written by this sweep only."""
    journal_path = out_dir / JOURNAL
    try:
        _check_fresh(out_dir, resume)  # a sweep started just before this one, now finished
    except SweepError:
        if dask is not None:
            dask.close()
        raise
    records = read_journal(journal_path) if resume else {}
    if resume:
        try:
            check_resumable(spec.path, tasks, out_dir, records)
        except SweepError:
            if dask is not None:
                dask.close()
            raise
    todo = [t for t in tasks if records.get(t.run_id, {}).get("status") != "ok"]
    n_skipped = len(tasks) - len(todo)
    if resume:
        logger.info("resume: %d of %d runs already done", n_skipped, len(tasks))

    backend: _LocalBackend | _DaskBackend
    if dask is not None:
        backend = dask
        if isolate == "worker":
            isolate = "process"  # Dask worker threads share a process: one run process each
    else:
        backend = _LocalBackend(max(1, min(workers or default_workers(), len(todo) or 1)))

    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / SPEC_COPY, spec.path.read_text(encoding="utf-8"))
    grid_keys = spec.grid_keys
    journal = _Journal(journal_path)
    state = _Progress()

    def write_runs_csv() -> list[dict[str, Any]]:
        rows = [run_row(t, records[t.run_id], grid_keys) for t in tasks if t.run_id in records]
        write_csv_atomic(out_dir / RUNS_CSV, rows)
        state.csv_at = time.monotonic()
        return rows

    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="sweep", unit="run", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)

    def on_outcome(task: RunTask, outcome: RunOutcome) -> None:
        if outcome.status == "interrupted":
            return  # not a result: the run is simply not done
        record = {
            "run_id": task.run_id, "status": outcome.status, "error": outcome.error,
            "scenario": task.label, "params": dict(task.params), "seed": task.seed,
            "summary": outcome.summary, "traceback": outcome.traceback,
            "run_wall_s": outcome.run_wall_s, "host": outcome.host,
            "log_tail": outcome.log_tail,
        }
        journal.append(record)
        records[task.run_id] = record
        state.executed += 1
        if outcome.status == "ok":
            state.sim_s += float((outcome.summary or {}).get("sim_time_s") or 0.0)
            state.loop_s += float((outcome.summary or {}).get("wall_time_s") or 0.0)
        else:
            state.failed += 1
            logger.warning("run %s (%s seed %d) failed: %s", task.run_id,
                           ", ".join(f"{k}={v}" for k, v in task.params) or task.label,
                           task.seed, outcome.error)
        bar.set_postfix(failed=state.failed, refresh=False)
        bar.update(1)
        if time.monotonic() - state.csv_at >= _CSV_REWRITE_S:
            write_runs_csv()

    t0 = time.perf_counter()
    interrupted = False
    try:
        if todo:
            execute = {"worker": execute_in_worker, "process": execute_run,
                       "none": execute_inline}[isolate]
            _drive(todo, backend, execute, on_outcome)
    except BaseException as exc:
        interrupted = True
        if isinstance(exc, KeyboardInterrupt):
            logger.warning("sweep interrupted: %d runs finished in this invocation are kept in "
                           "%s; --resume continues", state.executed, journal_path)
        raise
    finally:
        wall_s = time.perf_counter() - t0
        backend.close(wait=not interrupted, kill=interrupted)
        bar.close()
        journal.close()
        rows = write_runs_csv()  # also after an interrupt: what finished is kept
        group_keys = ["scenario", *grid_keys] if spec.is_batch else list(grid_keys)
        stat_rows = sweep_stats.aggregate(rows, group_keys)
        # no rows yet: still a header, so readers of stats.csv find the file well-formed
        write_csv_atomic(out_dir / STATS_CSV, stat_rows, None if stat_rows else group_keys)
        plots = _draw(plot, spec, stat_rows, out_dir)
    executed = state.executed
    result = SweepResult(
        out_dir=out_dir, runs_csv=out_dir / RUNS_CSV, stats_csv=out_dir / STATS_CSV,
        plots=plots, n_planned=len(tasks), n_skipped=n_skipped, n_executed=executed,
        n_ok=sum(1 for r in rows if r["status"] == "ok"),
        n_errors=sum(1 for r in rows if r["status"] != "ok"),
        wall_time_s=wall_s,
        runs_per_min=60.0 * executed / wall_s if executed and wall_s > 0 else 0.0,
        sim_s_per_wall_s=state.sim_s / wall_s if executed and wall_s > 0 else 0.0,
        backend=backend.description, workers=backend.workers, isolate=isolate,
        loop_s=state.loop_s,
        overhead_ratio=(wall_s * backend.workers / state.loop_s
                        if state.loop_s > 0 and wall_s > 0 else 0.0),
    )
    info = {k: (str(v) if isinstance(v, Path) else v)
            for k, v in dataclasses.asdict(result).items() if k != "plots"}
    info.update(spec=str(spec.path), bases=[str(b) for b in spec.bases], seeds=spec.seeds,
                grid={k: list(v) for k, v in spec.grid}, python=sys.version.split()[0])
    atomic_write_text(out_dir / SWEEP_JSON, json.dumps(info, indent=2) + "\n")
    return result


def check_resumable(spec_path: Path, tasks: Sequence[RunTask], out_dir: Path,
                    records: Mapping[str, Any] | None = None) -> None:
    """--resume adds this spec's runs to those journaled in ``out_dir``: it may extend the
    sweep (more seeds, more grid values), but a journaled run this spec does not plan is
    another sweep's, whose outputs it would replace and whose runs it would mix in: refused."""
    if records is None:
        journal = out_dir / JOURNAL
        if not journal.exists():
            return
        records = read_journal(journal)
    planned = {t.run_id for t in tasks}
    foreign = [run_id for run_id in records if run_id not in planned]
    if foreign:
        raise SweepError(f"differs from the sweep {out_dir} was started with: {len(foreign)} "
                         f"of its {len(records)} journaled runs are not among this spec's "
                         f"(e.g. {foreign[0]}); use another --out, or the spec it was "
                         "started with (extended by seeds or grid values if need be)",
                         file=spec_path)


def _check_fresh(out_dir: Path, resume: bool) -> None:
    if (out_dir / JOURNAL).exists() and not resume:
        raise SweepError(f"--out {out_dir}: already holds a sweep ({JOURNAL}); "
                         f"use --resume to continue it or choose another directory")


def _lock_out_dir(out_dir: Path) -> contextlib.AbstractContextManager[None]:
    """Hold an exclusive lock on ``out_dir`` (created if needed) for the sweep, or raise.

    Two sweeps in one directory would both run every remaining run and interleave their
    journal lines. The lock is an flock on ``out_dir/sweep.lock``: the OS drops it when the
    holder exits, however it exits, so a crashed sweep never leaves it stale.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK_FILE
    if sys.platform == "win32":  # pragma: no cover - no flock; runs unguarded there
        return contextlib.nullcontext()
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise SweepError(f"--out {out_dir}: another sweep is running in this directory "
                         f"(it holds {path}); wait for it to finish") from None
    except BaseException:
        os.close(fd)
        raise

    @contextlib.contextmanager
    def held() -> Iterator[None]:
        try:
            yield
        finally:
            os.close(fd)  # releases the lock

    return held()


def _draw(plot: SweepPlot | None, spec: SweepSpec, stat_rows: Sequence[Mapping[str, Any]],
          out_dir: Path) -> tuple[Path, ...]:
    if plot is None:
        return ()
    try:
        return plot(spec, stat_rows, out_dir)
    except Exception:  # a plot must never cost the user the CSVs
        logger.exception("could not write the plots")
        return ()
