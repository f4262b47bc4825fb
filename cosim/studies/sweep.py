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
  atomically from the journal; ``stats.csv``, ``abort_rate.png``, ``success_collision.png``
  (see ``cosim.studies.stats``); ``sweep_spec.toml`` (a copy of the spec), ``sweep.json``
  (throughput).

Execution: every run executes in a fresh Python process (``isolate=True``, the default),
started by a supervisor task that runs on a worker of a concurrent.futures executor: a local
``ProcessPoolExecutor`` (spawn context) or Dask's ``Client.get_executor()``. A fresh process
per run means libsumo state can never leak between runs, a crash or ``os._exit`` in a run
only kills that run, a run past ``timeout_s`` can be killed, and multi-threaded Dask workers
are safe (libsumo is one simulation per process). Run processes are started with
``subprocess``, not ``multiprocessing``, because Dask workers are daemonic and may not have
multiprocessing children. The cost is the interpreter start and imports, ~0.5 s per run
(measured: invisible next to 60 s runs on 2 workers). A supervisor that dies itself (broken
local pool) is handled too: the pool is recreated and the runs that were in flight are re-run
one at a time, so the one that breaks the pool alone is recorded as the culprit. Run output
(warnings, SUMO messages) is not shown; its last lines are kept in the journal (``log_tail``).

Seeds: seed k is the same at every grid point, so neighbouring densities see correlated
traffic draws (common random numbers), which makes differences between points less noisy.

Scripts calling ``run_sweep`` need the ``if __name__ == "__main__":`` guard: the local pool
uses the spawn start method, which re-imports the main module in each worker.

Determinism: a run's numbers depend only on its resolved scenario and seed (each run is its own
process, with PYTHONHASHSEED=0 and one BLAS/OpenMP thread), not on the number of workers or
the completion order; columns that measure wall time (``timing_column``) are excluded from
that claim.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import csv
import dataclasses
import functools
import hashlib
import io
import itertools
import json
import logging
import math
import multiprocessing
import os
import pickle
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cosim.sim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    from_dict,
    load_scenario,
    read_toml,
    suggest,
    with_seed,
)
from cosim.studies import stats as sweep_stats

logger = logging.getLogger(__name__)

SPEC_KEYS = ("base", "seeds", "grid", "timeout_s", "save_runs", "seed_from_scenario")
JOURNAL = "runs.jsonl"
RUNS_CSV = "runs.csv"
STATS_CSV = "stats.csv"
SPEC_COPY = "sweep_spec.toml"
SWEEP_JSON = "sweep.json"
DENSITY_KEY = "oncoming.flow_veh_per_hour"  # the preferred x axis of the plots
_CSV_REWRITE_S = 1.0  # [s] at most this often runs.csv is regenerated while running
_DASK_CONNECT_TIMEOUT_S = 20.0
_DASK_CAPACITY_REFRESH_S = 10.0
_MAX_STARTUP_BREAKS = 3  # pool breaks without any finished run before the sweep gives up
# Environment of each run process: one BLAS/OpenMP thread (K workers x N threads would
# oversubscribe the cores, and threaded reductions are not bit-reproducible) and a fixed
# string hash seed (set iteration order must not vary between runs).
_RUN_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

RunFunction = Callable[..., Any]  # run_scenario(scenario, seed=..., out_dir=...) -> RunSummary


class SweepError(ScenarioError):
    """A sweep spec or invocation is invalid. One line, naming the key or file."""


# --- the spec --------------------------------------------------------------------------------


@dataclass(frozen=True)
class GridPoint:
    label: str  # the scenario's label (its name, or the base path if names clash)
    params: tuple[tuple[str, Any], ...]  # (grid key, value) in spec order
    scenario: Scenario  # the base scenario with this point's overrides applied

    @property
    def overrides(self) -> tuple[str, ...]:
        return tuple(f"{k}={toml_literal(v)}" for k, v in self.params)


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    bases: tuple[Path, ...]
    seeds: int
    grid: tuple[tuple[str, tuple[Any, ...]], ...]  # (key, values) in spec order
    timeout_s: float | None
    save_runs: bool
    points: tuple[GridPoint, ...]  # scenario-major, then the grid's product in spec order
    # True: a base's seeds are its own [scenario] seed + 0..seeds-1 instead of 0..seeds-1, so
    # the scenarios of a batch (e.g. a randomized campaign) see different traffic
    seed_from_scenario: bool = False

    @property
    def grid_keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.grid)

    @property
    def is_batch(self) -> bool:
        return len(self.bases) > 1

    @property
    def n_runs(self) -> int:
        return len(self.points) * self.seeds


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run (pickled to the worker and the run process).

    The scenario travels as its plain TOML-shaped dict and is rebuilt (and validated) where it
    runs: a pickled ``Scenario`` would carry this process's class layout, and a run process
    or Dask worker with a newer ``cosim.sim.scenario`` (a field added since) would then fail.
    """

    index: int  # position in the deterministic plan order
    run_id: str
    label: str
    params: tuple[tuple[str, Any], ...]
    seed: int
    scenario_data: Mapping[str, Any]  # Scenario.to_dict() of the resolved scenario, seeded
    source: str | None = None  # the base scenario file (error messages, relative paths)
    timeout_s: float | None = None
    out_dir: str | None = None  # per-run output directory (save_runs), else nothing written
    run_fn: RunFunction | None = None  # None: cosim.sim.runner.run_scenario (tests inject others)

    def build_scenario(self) -> Scenario:
        source = Path(self.source) if self.source else None
        return from_dict(self.scenario_data, base_dir=source.parent if source else None,
                         source=source)


@dataclass(frozen=True)
class RunOutcome:
    run_id: str
    status: str  # "ok" | "error" | "interrupted" (never journaled)
    error: str = ""
    summary: Mapping[str, Any] | None = None
    traceback: str = ""
    run_wall_s: float = 0.0  # [s] including process start-up
    host: str = ""
    log_tail: str = ""  # last lines the run printed or logged (isolated runs only)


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


def toml_literal(value: Any) -> str:
    """``value`` as a TOML literal, for ``apply_overrides`` ("key=<literal>")."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 'inf' / 'nan' / '1e+20' are valid TOML floats
    if isinstance(value, str):
        # JSON escapes are valid TOML basic-string escapes; ensure_ascii=False avoids the
        # surrogate pairs TOML rejects.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_literal(v)}"
                               for k, v in value.items()) + "}"
    raise SweepError(f"cannot use {value!r} ({type(value).__name__}) as an override value")


def load_sweep_spec(path: str | Path) -> SweepSpec:
    """Read and fully validate a sweep spec: every grid point's overrides are applied to every
    base scenario here, so a bad key or value fails before anything runs or is written."""
    path = Path(path)
    raw = read_toml(path, "sweep spec", SweepError)
    for key in raw:
        if key not in SPEC_KEYS:
            raise SweepError(f"{path}: {key}: unknown key{suggest(key, SPEC_KEYS)}; expected "
                             f"{', '.join(SPEC_KEYS)}")

    base_raw = raw.get("base")
    if base_raw is None:
        raise SweepError(f"{path}: base: missing required key (a scenario file or a list)")
    base_list = base_raw if isinstance(base_raw, list) else [base_raw]
    if not base_list or not all(isinstance(b, str) and b for b in base_list):
        raise SweepError(f"{path}: base: expected a file path string or a non-empty list of them")
    spec_dir = path.resolve().parent
    bases = []
    for b in base_list:
        p = Path(b).expanduser()
        bases.append(p if p.is_absolute() else (spec_dir / p).resolve())
    if len(set(bases)) != len(bases):
        raise SweepError(f"{path}: base: lists the same scenario file twice")

    seeds = raw.get("seeds")
    if isinstance(seeds, bool) or not isinstance(seeds, int):
        raise SweepError(f"{path}: seeds: expected an integer >= 1, got {seeds!r}")
    if seeds < 1:
        raise SweepError(f"{path}: seeds: must be >= 1, got {seeds}")

    timeout_s = raw.get("timeout_s")
    if timeout_s is not None:
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) \
                or not math.isfinite(timeout_s) or timeout_s <= 0:
            raise SweepError(f"{path}: timeout_s: expected a number of seconds > 0, "
                             f"got {timeout_s!r}")
        timeout_s = float(timeout_s)
    save_runs = raw.get("save_runs", False)
    if not isinstance(save_runs, bool):
        raise SweepError(f"{path}: save_runs: expected true or false, got {save_runs!r}")
    seed_from_scenario = raw.get("seed_from_scenario", False)
    if not isinstance(seed_from_scenario, bool):
        raise SweepError(f"{path}: seed_from_scenario: expected true or false, "
                         f"got {seed_from_scenario!r}")

    grid_raw = raw.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise SweepError(f"{path}: grid: expected a table of key = [values]")
    grid: list[tuple[str, tuple[Any, ...]]] = []
    for key, values in grid_raw.items():
        where = f"{path}: grid.{json.dumps(key)}"
        if isinstance(values, dict):
            # An unquoted dotted key (oncoming.flow = [...]) parses as a nested table.
            raise SweepError(f"{where}: expected a list of values; quote dotted keys: "
                             f"\"{key}.<key>\" = [...]")
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}: expected a non-empty list of values, got {values!r}")
        if key in ("scenario.seed", "seed"):
            raise SweepError(f"{where}: seeds are set by the top-level 'seeds' key")
        literals = [toml_literal(v) for v in values]
        dupes = sorted({lit for lit in literals if literals.count(lit) > 1})
        if dupes:
            raise SweepError(f"{where}: duplicate value {dupes[0]}")
        grid.append((key, tuple(values)))

    scenarios = []
    for b in bases:
        try:
            scenarios.append(load_scenario(b))
        except ScenarioError as exc:
            raise SweepError(f"{path}: base: {exc}") from None
    names = [s.scenario.name for s in scenarios]
    if len(set(names)) == len(names):
        labels = names
    else:  # clashing names: the path as written in the spec tells them apart
        labels = [str(b) for b in base_list]

    points: list[GridPoint] = []
    for label, sc in zip(labels, scenarios):
        combos = itertools.product(*(vals for _, vals in grid)) if grid else [()]
        for combo in combos:
            params = tuple((k, v) for (k, _), v in zip(grid, combo))
            overrides = [f"{k}={toml_literal(v)}" for k, v in params]
            try:
                resolved = apply_overrides(sc, overrides)
                # Keys addressing one field (an alias, a sub-table path) would let the last
                # one win silently, and runs.csv would show a value that was not used.
                if len(overrides) > 1 and config_hash(resolved) != config_hash(
                        apply_overrides(sc, overrides[::-1])):
                    raise SweepError(f"grid keys {', '.join(k for k, _ in grid)}: two of them "
                                     f"set the same scenario field")
            except ScenarioError as exc:
                point = ", ".join(overrides)
                raise SweepError(f"{path}: grid point {point} on {label}: {exc}") from None
            points.append(GridPoint(label, params, resolved))
    spec = SweepSpec(path=path.resolve(), bases=tuple(bases), seeds=seeds, grid=tuple(grid),
                     timeout_s=timeout_s, save_runs=save_runs, points=tuple(points),
                     seed_from_scenario=seed_from_scenario)
    _check_distinct(spec)
    return spec


def _check_distinct(spec: SweepSpec) -> None:
    """Two grid points resolving to one configuration (e.g. a key and its alias) would share
    run ids; say so instead of silently merging them."""
    seen: dict[str, GridPoint] = {}
    for p in spec.points:
        digest = config_hash(p.scenario)
        if digest in seen:
            a, b = seen[digest], p
            raise SweepError(
                f"{spec.path}: grid: points {', '.join(a.overrides) or '(none)'} on {a.label} "
                f"and {', '.join(b.overrides) or '(none)'} on {b.label} resolve to the same "
                f"scenario")
        seen[digest] = p


@functools.lru_cache(maxsize=64)
def _file_digest(path: str) -> str:
    try:
        return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return path


def config_hash(scenario: Scenario | Mapping[str, Any]) -> str:
    """Hash of a resolved scenario (its seed included), stable across machines and checkouts:
    the TOML-shaped dict serialised with sorted keys, data files named by content."""
    d = json.loads(json.dumps(scenario if isinstance(scenario, Mapping) else scenario.to_dict()))
    for key in ("net_file", "vtypes_file"):
        if isinstance(d["scenario"].get(key), str):
            d["scenario"][key] = _file_digest(d["scenario"][key])
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def plan_runs(
    spec: SweepSpec, out_dir: Path | None = None, run_fn: RunFunction | None = None
) -> tuple[RunTask, ...]:
    """All runs of the spec in the deterministic order: scenario, grid point, seed."""
    tasks = []
    for point in spec.points:
        first = point.scenario.scenario.seed if spec.seed_from_scenario else 0
        for seed in range(first, first + spec.seeds):
            data = with_seed(point.scenario, seed).to_dict()
            run_id = config_hash(data)[:16]
            run_out = str(out_dir / "runs" / run_id) if (spec.save_runs and out_dir) else None
            source = point.scenario.source
            tasks.append(RunTask(index=len(tasks), run_id=run_id, label=point.label,
                                 params=point.params, seed=seed, scenario_data=data,
                                 source=str(source) if source else None,
                                 timeout_s=spec.timeout_s, out_dir=run_out, run_fn=run_fn))
    return tuple(tasks)


# --- worker side -----------------------------------------------------------------------------


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _summary_dict(summary: Any) -> dict[str, Any]:
    return dict(summary.to_dict() if hasattr(summary, "to_dict") else summary)


def _call_run(task: RunTask) -> dict[str, Any]:
    fn = task.run_fn
    if fn is None:
        from cosim.sim.runner import run_scenario  # imports libsumo: only inside the run process

        fn = run_scenario
    out_dir = Path(task.out_dir) if task.out_dir else None
    return _summary_dict(fn(task.build_scenario(), seed=task.seed, out_dir=out_dir))


def execute_inline(task: RunTask) -> RunOutcome:
    """Run in the calling (worker) process: no timeout, and a crash takes the worker along.
    Only for ``isolate=False``; one run at a time per process (libsumo is not thread-safe)."""
    t0 = time.perf_counter()
    try:
        summary = _call_run(task)
    except Exception as exc:
        return RunOutcome(task.run_id, "error", _one_line(f"{type(exc).__name__}: {exc}"),
                          traceback=traceback.format_exc(), host=socket.gethostname(),
                          run_wall_s=time.perf_counter() - t0)
    return RunOutcome(task.run_id, "ok", summary=summary, host=socket.gethostname(),
                      run_wall_s=time.perf_counter() - t0)


def execute_run(task: RunTask) -> RunOutcome:
    """Supervisor: run ``task`` in a fresh Python process, wait (with the timeout), report."""
    t0 = time.perf_counter()
    host = socket.gethostname()
    env = dict(os.environ)
    for k, v in _RUN_ENV.items():
        env.setdefault(k, v)
    env["PYTHONHASHSEED"] = "0"
    # The run process gets the supervisor's sys.path so the task (and an injected run
    # function) unpickles there exactly as here.
    payload = pickle.dumps((list(sys.path), pickle.dumps(task)))
    with tempfile.TemporaryDirectory(prefix="overtake-run-") as tmp:
        result_path = Path(tmp) / "result.json"
        log_path = Path(tmp) / "output.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-c", "from cosim.studies.sweep import _child_main; _child_main()",
                 str(result_path)],
                stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, env=env)
            try:
                proc.communicate(payload, timeout=task.timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                return RunOutcome(task.run_id, "error",
                                  f"timed out after {task.timeout_s:g} s (timeout_s)",
                                  host=host, run_wall_s=time.perf_counter() - t0)
            finally:
                if proc.poll() is None:  # interrupted while waiting: do not leave it running
                    proc.kill()
                    proc.wait()
        wall = time.perf_counter() - t0
        log_tail = _log_tail(log_path, n_lines=20, max_chars=4000, join="\n")
        if result_path.is_file():
            result = json.loads(result_path.read_text(encoding="utf-8"))
            if result.get("interrupted"):
                return RunOutcome(task.run_id, "interrupted", "interrupted", host=host)
            if "summary" in result:
                return RunOutcome(task.run_id, "ok", summary=result["summary"], host=host,
                                  run_wall_s=wall, log_tail=log_tail)
            return RunOutcome(task.run_id, "error", result.get("error", "unknown error"),
                              traceback=result.get("traceback", ""), host=host,
                              run_wall_s=wall, log_tail=log_tail)
        rc = proc.returncode
        if rc == -signal.SIGINT:
            return RunOutcome(task.run_id, "interrupted", "interrupted", host=host)
        how = (f"killed by {signal.Signals(-rc).name}" if rc < 0
               else f"exited with code {rc}")
        tail = _log_tail(log_path)
        error = f"run process {how} without a result" + (f"; last output: {tail}" if tail else "")
        return RunOutcome(task.run_id, "error", _one_line(error), host=host, run_wall_s=wall,
                          log_tail=log_tail)


def _log_tail(path: Path, n_lines: int = 3, max_chars: int = 300, join: str = " | ") -> str:
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
    except OSError:
        return ""
    text = join.join(lines[-n_lines:])
    return (text if join == "\n" else _one_line(text))[-max_chars:]


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when its supervisor dies (no orphaned runs)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)


def _child_main() -> None:
    """Entry point of a run process: task on stdin (pickle), result as JSON to argv[1]."""
    _die_with_parent()
    result_path = Path(sys.argv[1])
    parent = os.getppid()
    try:
        sys_path, blob = pickle.load(sys.stdin.buffer)
        sys.path[:] = sys_path
        task: RunTask = pickle.loads(blob)
        if os.getppid() != parent:  # the supervisor died before prctl took effect
            os._exit(1)
        result: dict[str, Any] = {"summary": _call_run(task)}
    except KeyboardInterrupt:
        result = {"interrupted": True}
    except Exception as exc:
        result = {"error": _one_line(f"{type(exc).__name__}: {exc}"),
                  "traceback": traceback.format_exc()}
    tmp = result_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, allow_nan=True), encoding="utf-8")
    os.replace(tmp, result_path)


# --- rows and files --------------------------------------------------------------------------


def timing_column(name: str) -> bool:
    """Columns that measure wall-clock time: excluded from any determinism claim."""
    return (name in ("wall_time_s", "realtime_factor", "run_wall_s")
            or name.endswith("_ms") or name.startswith("step_ms."))


def maneuver_string(maneuvers: Sequence[Mapping[str, Any]]) -> str:
    return " ".join(str(m.get("state", "?")) for m in maneuvers)


def first_overtake_duration_s(maneuvers: Sequence[Mapping[str, Any]]) -> float | None:
    """From entering O to the O -> L transition of the first completed overtake."""
    for cur, nxt in zip(maneuvers, maneuvers[1:]):
        if cur.get("state") == "O" and nxt.get("state") == "L":
            end = nxt.get("t_start", cur.get("t_end"))
            if end is not None and cur.get("t_start") is not None:
                # times are step multiples: rounding drops the float noise of the difference
                return round(float(end) - float(cur["t_start"]), 9)
    return None


def first_abort_t_s(maneuvers: Sequence[Mapping[str, Any]]) -> float | None:
    for m in maneuvers:
        if m.get("state") == "A" and m.get("t_start") is not None:
            return float(m["t_start"])
    return None


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{name}."))
        elif isinstance(value, (list, tuple)):
            out[name] = json.dumps(value, sort_keys=True)
        else:
            out[name] = value
    return out


def run_row(task: RunTask, record: Mapping[str, Any], grid_keys: Sequence[str]) -> dict[str, Any]:
    """One runs.csv row: scenario, grid values, seed, id, status, error, flattened summary."""
    row: dict[str, Any] = {"scenario": task.label}
    params = dict(task.params)
    row.update({k: params[k] for k in grid_keys})
    row.update(seed=task.seed, run_id=task.run_id, status=record["status"],
               error=record.get("error", ""))
    summary = record.get("summary") or {}
    maneuvers = summary.get("maneuvers") or []
    flat_src = {k: v for k, v in summary.items() if k not in ("scenario", "seed", "maneuvers")}
    if summary:
        row["maneuvers"] = maneuver_string(maneuvers)
    row.update(_flatten(flat_src))
    if summary:
        row["overtake_duration_s"] = first_overtake_duration_s(maneuvers)
        row["first_abort_t_s"] = first_abort_t_s(maneuvers)
    return row


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value, sort_keys=True)
    return str(value)


def _columns(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    cols: dict[str, None] = {}
    for row in rows:
        cols.update(dict.fromkeys(row))
    return list(cols)


def write_csv_atomic(path: Path, rows: Sequence[Mapping[str, Any]],
                     columns: Sequence[str] | None = None) -> None:
    """Write to a temp file in the same directory, then os.replace: readers never see half."""
    columns = list(columns) if columns is not None else _columns(rows)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    os.replace(tmp, path)


def read_journal(path: Path) -> dict[str, dict[str, Any]]:
    """Latest record per run_id. A torn last line (killed mid-write) is skipped."""
    records: dict[str, dict[str, Any]] = {}
    if not path.is_file():
        return records
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                records[rec["run_id"]] = rec
            except (json.JSONDecodeError, KeyError, TypeError):
                logger.warning("%s:%d: skipping an unreadable journal line", path, lineno)
    return records


class _Journal:
    def __init__(self, path: Path) -> None:
        torn = path.is_file() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
        self._fh = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        if torn:  # killed mid-write: end that line, or the next record would join it
            self._fh.write("\n")

    def append(self, record: Mapping[str, Any]) -> None:
        self._fh.write(json.dumps(record, allow_nan=True, sort_keys=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())  # a finished run survives a crash of this process

    def close(self) -> None:
        self._fh.close()


# --- executors -------------------------------------------------------------------------------


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))  # respects taskset / cgroup CPU pinning
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class _LocalBackend:
    def __init__(self, workers: int) -> None:
        self.workers = workers
        self.description = f"{workers} local worker process{'es' if workers != 1 else ''}"
        self._executor: cf.ProcessPoolExecutor | None = None

    def new_executor(self) -> cf.Executor:
        self.close(wait=False)
        # spawn: a forked worker would inherit whatever the parent holds (libsumo state,
        # threads, locks); the supervisors need nothing from it.
        self._executor = cf.ProcessPoolExecutor(
            max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"))
        return self._executor

    def capacity(self) -> int:
        # Exactly one in-flight task per worker: when the pool breaks, the culprit is one of
        # the in-flight tasks, and each of them was really running.
        return self.workers

    def close(self, wait: bool = True, kill: bool = False) -> None:
        ex, self._executor = self._executor, None
        if ex is None:
            return
        if kill:
            # Interrupted: stop the supervisors now rather than waiting for their runs (their
            # run processes die with them, see _die_with_parent). No public API before 3.14.
            for proc in list(getattr(ex, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
        ex.shutdown(wait=wait, cancel_futures=True)


class _DaskBackend:
    def __init__(self, address: str, max_in_flight: int | None) -> None:
        try:
            from distributed import Client
        except ImportError as exc:
            raise SweepError(
                "--scheduler needs Dask distributed: pip install 'overtake[distributed]'"
            ) from exc
        try:
            self._client = Client(address, timeout=_DASK_CONNECT_TIMEOUT_S,
                                  set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SweepError(f"--scheduler {address}: cannot connect ({_one_line(exc)})") from exc
        self._limit = max_in_flight
        self._capacity = 1
        self._checked = -math.inf
        self._executor: cf.Executor | None = None
        self.description = f"Dask scheduler {address}"
        self.workers = self._threads()

    def _threads(self) -> int:
        return sum(self._client.nthreads().values())

    def new_executor(self) -> cf.Executor:
        if self._executor is None:
            # pure=False: Dask would otherwise merge submissions with equal arguments.
            self._executor = self._client.get_executor(pure=False)
        return self._executor

    def capacity(self) -> int:
        now = time.monotonic()
        if now - self._checked > _DASK_CAPACITY_REFRESH_S:  # workers may come and go
            self._checked = now
            self.workers = self._threads()
            # Two per thread keeps every worker busy while results travel back.
            self._capacity = max(1, 2 * self.workers)
        return min(self._capacity, self._limit) if self._limit else self._capacity

    def close(self, wait: bool = True, kill: bool = False) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=wait and not kill)  # wait=False cancels on Dask
            self._executor = None
        with contextlib.suppress(Exception):
            self._client.close()


def _drive(
    tasks: Sequence[RunTask],
    backend: _LocalBackend | _DaskBackend,
    fn: Callable[[RunTask], RunOutcome],
    on_outcome: Callable[[RunTask, RunOutcome], None],
) -> None:
    """Submit the tasks, keep at most capacity() in flight, recover from broken pools."""
    pending = deque(tasks)
    quarantine: deque[RunTask] = deque()  # suspects of a pool break, re-run one at a time
    in_flight: dict[cf.Future, RunTask] = {}
    finished = [0]  # outcomes that came back from a worker, of any status
    breaks = 0  # pool breaks since the last outcome

    def collect(fut: cf.Future, suspects: list[RunTask]) -> None:
        if _collect(fut, in_flight.pop(fut), suspects, on_outcome):
            finished[0] += 1

    def broke() -> None:
        nonlocal breaks
        breaks += 1
        if breaks >= _MAX_STARTUP_BREAKS and not finished[0]:
            # Workers that die before any run ever finished are not killed by runs.
            raise SweepError(
                f"worker processes died {breaks} times before any run finished: every run "
                f"crashes its worker, or a script calls run_sweep without the "
                f"'if __name__ == \"__main__\":' guard (spawned workers re-import it)")

    executor = backend.new_executor()
    while pending or quarantine or in_flight:
        source, limit = (quarantine, 1) if quarantine else (pending, backend.capacity())
        while source and len(in_flight) < limit:
            task = source.popleft()
            try:
                in_flight[executor.submit(fn, task)] = task
            except cf.BrokenExecutor:
                source.appendleft(task)
                break
        if not in_flight:  # the executor broke between a result and our submission
            broke()
            executor = backend.new_executor()
            continue
        done, _ = cf.wait(list(in_flight), return_when=cf.FIRST_COMPLETED)
        suspects: list[RunTask] = []
        for fut in done:
            collect(fut, suspects)
        if not suspects:
            breaks = 0
            continue
        # The pool is broken: every other in-flight future fails too, shortly.
        for fut in cf.as_completed(list(in_flight)):
            collect(fut, suspects)
        broke()
        suspects.sort(key=lambda t: t.index)
        if len(suspects) == 1:  # alone in flight (or the only one not finished): the culprit
            task = suspects[0]
            logger.warning("run %s (seed %d) killed its worker process", task.run_id, task.seed)
            on_outcome(task, RunOutcome(task.run_id, "error",
                                        "worker process died (broken process pool)"))
        else:
            logger.warning("a worker process died with %d runs in flight; re-running them "
                           "one at a time to find the culprit", len(suspects))
            quarantine.extendleft(reversed(suspects))
        executor = backend.new_executor()


def _collect(fut: cf.Future, task: RunTask, suspects: list[RunTask],
             on_outcome: Callable[[RunTask, RunOutcome], None]) -> bool:
    """Hand the future's outcome on; False if it is a suspect of a broken pool instead."""
    try:
        outcome = fut.result()
    except cf.BrokenExecutor:
        suspects.append(task)
        return False
    except cf.CancelledError:
        outcome = RunOutcome(task.run_id, "error", "cancelled by the executor")
    except Exception as exc:  # e.g. Dask's KilledWorker: Dask already retried it elsewhere
        outcome = RunOutcome(task.run_id, "error", _one_line(f"{type(exc).__name__}: {exc}"))
    on_outcome(task, outcome)
    return True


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
    isolate: bool = True,
) -> SweepResult:
    """Run (or resume) a sweep and write runs.csv, stats.csv and the plots to ``out_dir``.

    ``workers``: local worker processes (default: the CPUs available); with ``scheduler``
    (a Dask address such as tcp://host:8786) it caps the runs in flight on the cluster.
    ``run_fn``: replaces ``cosim.sim.runner.run_scenario`` (same signature; must be importable by
    the workers). ``isolate=False`` runs in the worker process itself: less start-up cost, but
    no ``timeout_s`` and a crashing run takes its worker (recovered as a broken pool).
    Raises ``SweepError`` (a ``ScenarioError``) before writing anything if the spec is invalid.
    """
    out_dir = Path(out_dir)
    spec = load_sweep_spec(spec_path)
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise SweepError(f"--workers: must be >= 1, got {workers!r}")
    if spec.timeout_s is not None and not isolate:
        raise SweepError(f"{spec.path}: timeout_s: needs isolated runs (isolate=True)")
    if out_dir.exists() and not out_dir.is_dir():
        raise SweepError(f"--out {out_dir}: exists and is not a directory")
    journal_path = out_dir / JOURNAL
    if journal_path.exists() and not resume:
        raise SweepError(f"--out {out_dir}: already holds a sweep ({JOURNAL}); "
                         f"use --resume to continue it or choose another directory")
    tasks = plan_runs(spec, out_dir, run_fn)
    records = read_journal(journal_path) if resume else {}
    todo = [t for t in tasks if records.get(t.run_id, {}).get("status") != "ok"]
    n_skipped = len(tasks) - len(todo)
    if resume:
        logger.info("resume: %d of %d runs already done", n_skipped, len(tasks))

    backend: _LocalBackend | _DaskBackend
    if scheduler:
        backend = _DaskBackend(scheduler, workers)  # connect before creating anything
    else:
        backend = _LocalBackend(max(1, min(workers or default_workers(), len(todo) or 1)))

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / SPEC_COPY).write_text(spec.path.read_text(encoding="utf-8"), encoding="utf-8")
    grid_keys = spec.grid_keys
    journal = _Journal(journal_path)
    state = {"executed": 0, "failed": 0, "sim_s": 0.0, "csv_at": -math.inf}

    def write_runs_csv() -> list[dict[str, Any]]:
        rows = [run_row(t, records[t.run_id], grid_keys) for t in tasks if t.run_id in records]
        write_csv_atomic(out_dir / RUNS_CSV, rows)
        state["csv_at"] = time.monotonic()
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
        state["executed"] += 1
        if outcome.status == "ok":
            state["sim_s"] += float((outcome.summary or {}).get("sim_time_s") or 0.0)
        else:
            state["failed"] += 1
            logger.warning("run %s (%s seed %d) failed: %s", task.run_id,
                           ", ".join(f"{k}={v}" for k, v in task.params) or task.label,
                           task.seed, outcome.error)
        bar.set_postfix(failed=state["failed"], refresh=False)
        bar.update(1)
        if time.monotonic() - state["csv_at"] >= _CSV_REWRITE_S:
            write_runs_csv()

    t0 = time.perf_counter()
    interrupted = False
    try:
        if todo:
            _drive(todo, backend, execute_run if isolate else execute_inline, on_outcome)
    except BaseException:
        interrupted = True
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
        plots = _plot(spec, stat_rows, out_dir)
    executed = state["executed"]
    result = SweepResult(
        out_dir=out_dir, runs_csv=out_dir / RUNS_CSV, stats_csv=out_dir / STATS_CSV,
        plots=plots, n_planned=len(tasks), n_skipped=n_skipped, n_executed=executed,
        n_ok=sum(1 for r in rows if r["status"] == "ok"),
        n_errors=sum(1 for r in rows if r["status"] != "ok"),
        wall_time_s=wall_s,
        runs_per_min=60.0 * executed / wall_s if executed and wall_s > 0 else 0.0,
        sim_s_per_wall_s=state["sim_s"] / wall_s if executed and wall_s > 0 else 0.0,
        backend=backend.description, workers=backend.workers,
    )
    info = {k: (str(v) if isinstance(v, Path) else v)
            for k, v in dataclasses.asdict(result).items() if k != "plots"}
    info.update(spec=str(spec.path), bases=[str(b) for b in spec.bases], seeds=spec.seeds,
                grid={k: list(v) for k, v in spec.grid}, python=sys.version.split()[0])
    (out_dir / SWEEP_JSON).write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    return result


def _plot(spec: SweepSpec, stat_rows: list[dict[str, Any]], out_dir: Path) -> tuple[Path, ...]:
    keys = list(spec.grid_keys)
    if spec.is_batch:
        keys = ["scenario", *keys]
    if spec.grid_keys:
        x_key = DENSITY_KEY if DENSITY_KEY in keys else spec.grid_keys[0]
        others = [k for k in keys if k != x_key]
    else:
        x_key, others = None, keys
    try:
        return sweep_stats.plot_rates(stat_rows, x_key, others, out_dir)
    except Exception:  # a plot must never cost the user the CSVs
        logger.exception("could not write the plots")
        return ()


# --- CLI layer -------------------------------------------------------------------------------


def add_sweep_arguments(subparser: argparse.ArgumentParser) -> None:
    """Arguments of ``overtake sweep``; ``cosim.cli`` calls this on its sub-parser."""
    subparser.add_argument("spec", type=Path, metavar="SPEC.toml",
                           help="sweep spec: base scenario(s), [grid] of --set keys, seeds")
    subparser.add_argument("--out", type=Path, required=True, metavar="DIR",
                           help="output directory (runs.jsonl, runs.csv, stats.csv, plots)")
    subparser.add_argument("--workers", type=int, default=None, metavar="K",
                           help="local worker processes (default: the CPUs available); with "
                                "--scheduler: at most K runs in flight on the cluster")
    subparser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                           help="run on a Dask cluster, e.g. tcp://host:8786 "
                                "(needs pip install 'overtake[distributed]')")
    subparser.add_argument("--resume", action="store_true",
                           help="continue the sweep in DIR: skip runs that finished ok")
    subparser.add_argument("--no-progress", dest="progress", action="store_false",
                           help="no progress bar on stderr")


def cmd_sweep(args: argparse.Namespace) -> int:
    """``overtake sweep``: 0 = all runs ok, 1 = some runs failed (recorded), 2 = bad input."""
    try:
        result = run_sweep(args.spec, args.out, workers=args.workers,
                           scheduler=args.scheduler, resume=args.resume,
                           progress=getattr(args, "progress", True))
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    skipped = f", {result.n_skipped} already done" if result.n_skipped else ""
    ran = f"ran {result.n_executed} on {result.backend}" if result.n_executed else "ran none"
    print(f"sweep       {result.n_planned} runs{skipped}; {ran}")
    if result.n_executed:
        print(f"throughput  {result.runs_per_min:.1f} runs/min, "
              f"{result.sim_s_per_wall_s:.1f} simulated s per wall s "
              f"({result.wall_time_s:.1f} s wall)")
    else:
        print("throughput  n/a (nothing left to run)")
    files = [result.runs_csv, result.stats_csv, *result.plots]
    print(f"wrote       {', '.join(str(p) for p in files)}")
    if result.n_errors:
        print(f"warning: {result.n_errors} runs failed, see the error column of "
              f"{result.runs_csv}", file=sys.stderr)
        return 1
    return 0


__all__ = [
    "GridPoint", "RunOutcome", "RunTask", "SweepError", "SweepResult", "SweepSpec",
    "add_sweep_arguments", "cmd_sweep", "config_hash", "load_sweep_spec", "plan_runs",
    "run_sweep", "toml_literal",
]
