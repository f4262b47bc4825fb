"""Killing the sweep process itself (SIGKILL, no clean-up) loses no finished run; SIGTERM
ends it like Ctrl-C; either way nothing it started outlives it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from cosim.sim.scenario import default_scenario_path
from cosim.studies.sweep import JOURNAL, read_journal, run_sweep
from tests.helpers import sweep_hooks as hooks

REPO = Path(__file__).resolve().parents[3]


def test_resume_after_the_sweep_process_is_killed_loses_no_finished_run(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(f'base = "{default_scenario_path()}"\nseeds = 8\n'
                    '[grid]\n"oncoming.flow_veh_per_hour" = [0, 100]\n')
    out = tmp_path / "out"
    script = tmp_path / "sweep_then_die.py"
    script.write_text(
        f"import sys\nsys.path.insert(0, {str(REPO)!r})\n"
        "from tests.helpers import sweep_hooks as hooks\n"
        "from cosim.studies.sweep import run_sweep\n"
        "if __name__ == '__main__':\n"
        f"    run_sweep({str(spec)!r}, {str(out)!r}, workers=2, progress=False,\n"
        "              run_fn=hooks.slow_fake_run)\n")
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    journal = out / JOURNAL
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if journal.exists() and len(journal.read_text().splitlines()) >= 4:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {rid: r for rid, r in read_journal(journal).items() if r["status"] == "ok"}
    finished = set(before)
    assert 4 <= len(finished) < 16  # killed mid-sweep, after some runs finished

    result = run_sweep(spec, out, workers=2, resume=True, progress=False,
                       run_fn=hooks.fake_run)
    assert result.n_skipped == len(finished)
    assert result.n_executed == 16 - len(finished) and result.n_errors == 0
    records = read_journal(journal)
    assert finished <= set(records) and len(records) == 16
    # the runs finished before the kill are kept as they were, not re-run
    assert all(records[r]["summary"] == before[r]["summary"] for r in finished)


_CLI_SWEEP = """
import functools, sys
sys.path.insert(0, {repo!r})
from tests.helpers import sweep_hooks as hooks
import cosim.studies.sweep as sweep
from cosim.cli import main
if __name__ == "__main__":
    sweep.run_sweep = functools.partial(sweep.run_sweep, run_fn=hooks.hanging_run)
    sys.exit(main(["sweep", {spec!r}, "--out", {out!r}, "--workers", "2", "--no-progress"]))
"""


def _sweep_with_runs_hanging(tmp_path: Path) -> tuple[subprocess.Popen, list, Path, Path]:
    """`overtake sweep` (4 runs on 2 workers) once seeds 0 and 1 are done and 2 and 3 hang;
    with every process it started (pool workers, run processes, resource tracker)."""
    spec = tmp_path / "spec.toml"
    spec.write_text(f'base = "{default_scenario_path()}"\nseeds = 4\n'
                    '[grid]\n"oncoming.flow_veh_per_hour" = [100]\n')
    out, counts, tmp = tmp_path / "out", tmp_path / "counts", tmp_path / "tmp"
    counts.mkdir()
    tmp.mkdir()
    script = tmp_path / "cli_sweep.py"
    script.write_text(_CLI_SWEEP.format(repo=str(REPO), spec=str(spec), out=str(out)))
    env = {**os.environ, "TMPDIR": str(tmp), hooks.COUNT_DIR_ENV: str(counts)}
    proc = subprocess.Popen([sys.executable, str(script)], env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while len(list(counts.iterdir())) < 4 and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    time.sleep(0.2)  # the hanging runs are in their sleep
    children = psutil.Process(proc.pid).children(recursive=True)
    assert len(children) >= 4  # 2 workers, 2 run processes (and the resource tracker)
    return proc, children, out, tmp


def _assert_nothing_left(proc: subprocess.Popen, children: list, tmp: Path) -> None:
    try:
        _, alive = psutil.wait_procs(children, timeout=5.0)
        assert not alive, [p.cmdline() for p in alive]
        assert not list(tmp.glob("overtake-run-*"))  # the runs' temporary directories
    finally:
        with __import__("contextlib").suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # only if the test failed


@pytest.mark.slow
def test_sigterm_ends_a_sweep_like_ctrl_c_and_leaves_no_process(tmp_path):
    proc, children, out, tmp = _sweep_with_runs_hanging(tmp_path)
    proc.send_signal(signal.SIGTERM)  # the sweep's process only, not its group
    try:
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        _assert_nothing_left(proc, children, tmp)
    assert proc.returncode == 130
    assert stderr.strip().splitlines()[-1] == "error: interrupted"
    assert "--resume continues" in stderr
    # the finished runs are kept and summarised; the killed ones are not results
    records = read_journal(out / JOURNAL)
    assert sorted(r["seed"] for r in records.values()) == [0, 1]
    assert all(r["status"] == "ok" for r in records.values())
    stats = (out / "stats.csv").read_text().splitlines()
    assert len(stats) == 2 and stats[1].startswith("100,")
    result = run_sweep(out / "sweep_spec.toml", out, workers=2, resume=True, progress=False,
                       run_fn=hooks.fake_run, isolate=False)
    assert result.n_skipped == 2 and result.n_executed == 2


@pytest.mark.slow
def test_sigkill_of_the_sweep_takes_its_workers_and_runs_along(tmp_path):
    proc, children, out, tmp = _sweep_with_runs_hanging(tmp_path)
    proc.send_signal(signal.SIGKILL)  # no clean-up in the sweep itself
    proc.communicate(timeout=30)
    _assert_nothing_left(proc, children, tmp)
