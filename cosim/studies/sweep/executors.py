"""Where sweep runs execute: the isolated run process, the local pool and Dask backends,
and the driver that keeps them busy and recovers from broken pools."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import logging
import math
import multiprocessing
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cosim.studies.sweep.spec import RunTask, SweepError
from overtake.files import atomic_write_text

logger = logging.getLogger(__name__)

_DASK_CONNECT_TIMEOUT_S = 20.0
_DASK_CAPACITY_REFRESH_S = 10.0
_WORKER_EXIT_S = 5.0  # [s] an interrupted sweep waits this long for its workers to exit
_MAX_STARTUP_BREAKS = 3  # pool breaks without any finished run before the sweep gives up
# Environment of each run process: one BLAS/OpenMP thread (K workers x N threads would
# oversubscribe the cores, and threaded reductions are not bit-reproducible) and a fixed
# string hash seed (set iteration order must not vary between runs).
_RUN_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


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



# --- worker side -----------------------------------------------------------------------------


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _summary_dict(summary: Any) -> dict[str, Any]:
    return dict(summary.to_dict() if hasattr(summary, "to_dict") else summary)


def _call_run(task: RunTask) -> dict[str, Any]:
    fn = task.run_fn
    if fn is None:
        # the simulation stack (SUMO bindings, solvers): loaded only where a run executes
        from cosim.sim.runner import run_scenario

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
        key = object()
        _IN_FLIGHT[key] = (tmp, None)  # for _on_worker_sigterm: removed even then
        result_path = Path(tmp) / "result.json"
        log_path = Path(tmp) / "output.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-c",
                 "from cosim.studies.sweep.executors import _child_main; _child_main()",
                 str(result_path)],
                stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, env=env)
            _IN_FLIGHT[key] = (tmp, proc)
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
                _IN_FLIGHT.pop(key, None)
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


def _die_with_parent(sig: int = signal.SIGKILL) -> None:
    """Linux: send this process ``sig`` when its parent dies (no orphaned runs or workers).
    The caller checks ``os.getppid()`` afterwards: the parent may have died before."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, int(sig))


# Isolated runs this process supervises: their temporary directory and process (None until
# started). Only a local pool worker's SIGTERM handler reads it.
_IN_FLIGHT: dict[object, tuple[str, subprocess.Popen[bytes] | None]] = {}


def _pool_worker_init(sweep_pid: int) -> None:
    """Initializer of each local pool worker: it ends with the sweep, however that ends.

    The sweep's death (even SIGKILL) sends it SIGTERM, as does an interrupted sweep's
    clean-up; on SIGTERM it kills its run process (which would die with it anyway) and
    removes the run's temporary directory before exiting.
    """
    _die_with_parent(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _on_worker_sigterm)
    if os.getppid() != sweep_pid:  # the sweep died before prctl took effect
        os._exit(1)


def _on_worker_sigterm(signum: int, frame: Any) -> None:
    for tmp, proc in list(_IN_FLIGHT.values()):
        if proc is not None:
            # Not proc.kill()/wait(): the interrupted Popen.wait holds the lock they need.
            with contextlib.suppress(OSError):
                os.kill(proc.pid, signal.SIGKILL)
                os.waitpid(proc.pid, 0)  # gone before its directory is removed
        shutil.rmtree(tmp, ignore_errors=True)
    os._exit(128 + signum)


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
    atomic_write_text(result_path, json.dumps(result, allow_nan=True))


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
            max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_pool_worker_init, initargs=(os.getpid(),))
        return self._executor

    def capacity(self) -> int:
        # Exactly one in-flight task per worker: when the pool breaks, the culprit is one of
        # the in-flight tasks, and each of them was really running.
        return self.workers

    def close(self, wait: bool = True, kill: bool = False) -> None:
        ex, self._executor = self._executor, None
        if ex is None:
            return
        procs = list(getattr(ex, "_processes", {}).values())  # no public API before 3.14
        if kill:
            # Interrupted: stop the supervisors now rather than waiting for their runs (on
            # SIGTERM each kills its run and removes its temporary directory, see
            # _pool_worker_init).
            for proc in procs:
                with contextlib.suppress(Exception):
                    proc.terminate()
        ex.shutdown(wait=wait, cancel_futures=True)
        if kill:  # gone before the sweep returns: nothing of it outlives it
            deadline = time.monotonic() + _WORKER_EXIT_S
            for proc in procs:
                with contextlib.suppress(Exception):
                    proc.join(max(0.0, deadline - time.monotonic()))
                    if proc.is_alive():
                        proc.kill()
                        proc.join(1.0)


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
            raise SweepError(f"--scheduler {address}: cannot connect "
                             f"({_one_line(str(exc))})") from exc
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
