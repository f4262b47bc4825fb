"""Where sweep runs execute: the run worker (a long-lived process running one run after
another), the fresh run process, the local pool and Dask backends, and the driver that keeps
them busy and recovers from broken pools.

Isolation modes (``run_sweep(isolate=...)``):

- ``"worker"`` (default): each local pool worker supervises one long-lived run worker
  process and hands it one task at a time over a pipe. The worker imports the simulation
  stack once and reuses its per-process caches (the parsed net, compiled solvers on disk
  and loaded); libsumo is started and closed for every run. A run that raises is an error
  and the worker goes on; one that hangs past ``timeout_s`` or kills its process is an error
  and the worker is replaced.
- ``"process"``: a fresh Python process per run (the start-up, ~1 s, is paid by every run).
  Dask always uses this: its worker threads share one process, and libsumo is one
  simulation per process.
- ``"none"``: in the pool worker itself (no timeout; a crash breaks the pool).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import logging
import math
import multiprocessing
import os
import pickle
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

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
_WORKER_QUIT_S = 2.0  # [s] a run worker told to quit gets this long before it is killed
_HEADER = struct.Struct("<Q")  # length prefix of each message between supervisor and worker

Isolation = Literal["worker", "process", "none"]
ISOLATION_MODES: tuple[Isolation, ...] = ("worker", "process", "none")


def isolation_mode(isolate: bool | str) -> Isolation:
    """``isolate`` as a mode: True is ``"worker"`` (runs isolated from the sweep and from
    each other's failures), False is ``"none"``."""
    if isinstance(isolate, bool):
        return "worker" if isolate else "none"
    if isolate not in ISOLATION_MODES:
        raise SweepError(f"isolate: expected one of {', '.join(ISOLATION_MODES)}, "
                         f"got {isolate!r}")
    return isolate


@dataclass(frozen=True)
class RunOutcome:
    run_id: str
    status: str  # "ok" | "error" | "interrupted" (never journaled)
    error: str = ""
    summary: Mapping[str, Any] | None = None
    traceback: str = ""
    run_wall_s: float = 0.0  # [s] as the supervisor saw it (with isolate="process": start-up too)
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
    env = _run_env()
    payload = _task_payload(task)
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


def _run_env() -> dict[str, str]:
    env = dict(os.environ)
    for k, v in _RUN_ENV.items():
        env.setdefault(k, v)
    env["PYTHONHASHSEED"] = "0"
    return env


def _task_payload(task: RunTask) -> bytes:
    # The run process gets the supervisor's sys.path so the task (and an injected run
    # function) unpickles there exactly as here.
    return pickle.dumps((list(sys.path), pickle.dumps(task)))


def _unpack_task(payload: bytes) -> RunTask:
    sys_path, blob = pickle.loads(payload)
    sys.path[:] = sys_path
    task: RunTask = pickle.loads(blob)
    return task


# --- the run worker: one long-lived process, one run after another ----------------------------


class _WorkerGone(Exception):
    """The run worker closed its end of the pipe (it died, or quit)."""


def _read_exact(fd: int, n: int, deadline: float | None) -> bytes | None:
    """``n`` bytes from ``fd``; None when ``deadline`` (time.monotonic()) passes first."""
    chunks: list[bytes] = []
    while n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
        chunk = os.read(fd, min(n, 1 << 20))
        if not chunk:
            raise _WorkerGone
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def _write_message(fd: int, data: bytes) -> None:
    view = memoryview(_HEADER.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _read_message(fd: int, deadline: float | None = None) -> bytes | None:
    header = _read_exact(fd, _HEADER.size, deadline)
    if header is None:
        return None
    return _read_exact(fd, _HEADER.unpack(header)[0], deadline)


class _RunWorker:
    """A run worker process and its pipes, owned by one supervisor (a pool worker).

    Tasks go to its stdin, results come back on a pipe of their own: the run's output
    (warnings, SUMO's messages on fds 1 and 2) goes to a log file that is emptied before each
    run, so each run keeps its own ``log_tail``.
    """

    def __init__(self) -> None:
        self.tmp = tempfile.mkdtemp(prefix="overtake-run-")
        self.log_path = Path(self.tmp) / "output.log"
        self.runs = 0
        self.proc: subprocess.Popen[bytes] | None = None
        _IN_FLIGHT[self] = (self.tmp, None)  # for _on_worker_sigterm: removed even then
        read_fd, write_fd = os.pipe()
        try:
            # O_APPEND: after the truncation between runs, writes start at 0 again.
            with open(self.log_path, "ab") as log:
                self.proc = subprocess.Popen(
                    [sys.executable, "-c",
                     "from cosim.studies.sweep.executors import _worker_main; _worker_main()",
                     str(write_fd)],
                    stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT,
                    env=_run_env(), pass_fds=(write_fd,))
        except BaseException:
            os.close(read_fd)
            self.close()
            raise
        finally:
            os.close(write_fd)
        self._results = read_fd
        _IN_FLIGHT[self] = (self.tmp, self.proc)

    def run(self, task: RunTask) -> dict[str, Any] | None:
        """The task's result dict; None if it timed out. Raises ``_WorkerGone`` if the worker
        died (or was dead already): the caller reads ``returncode``."""
        assert self.proc is not None and self.proc.stdin is not None
        os.truncate(self.log_path, 0)
        self.runs += 1
        try:
            _write_message(self.proc.stdin.fileno(), _task_payload(task))
        except BrokenPipeError:
            raise _WorkerGone from None
        deadline = None if task.timeout_s is None else time.monotonic() + task.timeout_s
        blob = _read_message(self._results, deadline)
        if blob is None:
            return None
        result: dict[str, Any] = json.loads(blob.decode("utf-8"))
        return result

    def returncode(self) -> int:
        assert self.proc is not None
        return self.proc.wait()

    def close(self, kill: bool = False) -> None:
        """Stop the worker (EOF on its stdin ends it; killed if it does not end) and remove
        its directory."""
        proc, self.proc = self.proc, None
        if proc is not None:
            if not kill and proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(_WORKER_QUIT_S)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
        if getattr(self, "_results", None) is not None:
            with contextlib.suppress(OSError):
                os.close(self._results)
            self._results = -1
        _IN_FLIGHT.pop(self, None)
        shutil.rmtree(self.tmp, ignore_errors=True)


_WORKER: _RunWorker | None = None  # this supervisor's run worker (started on first use)


def _close_worker() -> None:
    global _WORKER
    worker, _WORKER = _WORKER, None
    if worker is not None:
        worker.close()


def execute_in_worker(task: RunTask) -> RunOutcome:
    """Supervisor: run ``task`` in this process's run worker (started if there is none),
    wait (with the timeout), report; a worker that timed out or died is replaced by the
    next task. One task at a time per supervisor process."""
    global _WORKER
    t0 = time.perf_counter()
    host = socket.gethostname()
    if _WORKER is None:
        _WORKER = _RunWorker()
    worker = _WORKER
    try:
        result = worker.run(task)
    except _WorkerGone:
        _WORKER = None
        rc = worker.returncode()
        wall = time.perf_counter() - t0
        log_tail = _log_tail(worker.log_path, n_lines=20, max_chars=4000, join="\n")
        tail = _log_tail(worker.log_path)
        worker.close(kill=True)
        if rc == -signal.SIGINT:
            return RunOutcome(task.run_id, "interrupted", "interrupted", host=host)
        how = (f"killed by {signal.Signals(-rc).name}" if rc < 0
               else f"exited with code {rc}")
        error = f"run process {how} without a result" + (f"; last output: {tail}" if tail else "")
        return RunOutcome(task.run_id, "error", _one_line(error), host=host, run_wall_s=wall,
                          log_tail=log_tail)
    except BaseException:  # interrupted while waiting: do not leave the run going
        _WORKER = None
        worker.close(kill=True)
        raise
    wall = time.perf_counter() - t0
    if result is None:
        _WORKER = None
        worker.close(kill=True)
        return RunOutcome(task.run_id, "error", f"timed out after {task.timeout_s:g} s (timeout_s)",
                          host=host, run_wall_s=wall)
    log_tail = _log_tail(worker.log_path, n_lines=20, max_chars=4000, join="\n")
    if result.get("interrupted"):
        _WORKER = None
        worker.close(kill=True)
        return RunOutcome(task.run_id, "interrupted", "interrupted", host=host)
    if "summary" in result:
        return RunOutcome(task.run_id, "ok", summary=result["summary"], host=host,
                          run_wall_s=wall, log_tail=log_tail)
    return RunOutcome(task.run_id, "error", result.get("error", "unknown error"),
                      traceback=result.get("traceback", ""), host=host, run_wall_s=wall,
                      log_tail=log_tail)


def _reset_run_state() -> None:
    """Between two runs in a run worker: nothing of one run may reach the next. Every run
    builds its own world, planner and solver instances; what outlives a run is libsumo
    (closed here should a run have left it open) and garbage (collected now, so solver
    memory is released at the same point of every run)."""
    sumo_world = sys.modules.get("cosim.sim.sumo_world")
    if sumo_world is not None:
        sumo_world.close_libsumo()
    import gc

    gc.collect()


def _worker_main() -> None:
    """Entry point of a run worker: tasks on stdin, results (JSON) on the fd in argv[1], one
    at a time, until stdin closes."""
    _die_with_parent()
    parent = os.getppid()
    out_fd = int(sys.argv[1])
    in_fd = sys.stdin.buffer.fileno()
    while True:
        try:
            payload = _read_message(in_fd)
        except (_WorkerGone, KeyboardInterrupt):
            return  # the supervisor is done with this worker
        assert payload is not None
        stop = False
        try:
            task = _unpack_task(payload)
            if os.getppid() != parent:  # the supervisor died before prctl took effect
                os._exit(1)
            result: dict[str, Any] = {"summary": _call_run(task)}
        except KeyboardInterrupt:
            result, stop = {"interrupted": True}, True
        except Exception as exc:
            result = {"error": _one_line(f"{type(exc).__name__}: {exc}"),
                      "traceback": traceback.format_exc()}
        _reset_run_state()
        sys.stdout.flush()
        sys.stderr.flush()
        _write_message(out_fd, json.dumps(result, allow_nan=True).encode("utf-8"))
        if stop:
            return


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
# (run workers too: their directory and process, for as long as they live)


def _pool_worker_init(sweep_pid: int) -> None:
    """Initializer of each local pool worker: it ends with the sweep, however that ends.

    The sweep's death (even SIGKILL) sends it SIGTERM, as does an interrupted sweep's
    clean-up; on SIGTERM it kills its run process (which would die with it anyway) and
    removes the run's temporary directory before exiting.
    """
    _die_with_parent(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _on_worker_sigterm)
    import atexit

    atexit.register(_close_worker)  # the pool shuts down: its run worker with it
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
        task = _unpack_task(sys.stdin.buffer.read())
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


def _check_scheduler_address(address: str) -> None:
    """[scheme://]host:port with a host that resolves, refused before Dask sees it: a Client
    half-made from a bad address hung for 40 s at exit and printed a traceback."""
    scheme, sep, rest = address.rpartition("://")
    if sep and scheme not in ("tcp", "tls"):
        raise SweepError(f"--scheduler {address}: expected tcp://host:port or tls://host:port")
    host, colon, port = rest.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SweepError(f"--scheduler {address}: expected host:port, e.g. tcp://host:8786")
    try:
        socket.getaddrinfo(host.strip("[]"), int(port))
    except (OSError, UnicodeError) as exc:
        raise SweepError(f"--scheduler {address}: cannot resolve host {host!r} "
                         f"({_one_line(str(exc))})") from None


class _DaskBackend:
    def __init__(self, address: str, max_in_flight: int | None) -> None:
        try:
            from distributed import Client
        except ImportError as exc:
            raise SweepError(
                "--scheduler needs Dask distributed: pip install 'overtake[distributed]'"
            ) from exc
        _check_scheduler_address(address)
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
