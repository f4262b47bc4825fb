"""Killing the sweep process itself (SIGKILL, no clean-up) loses no finished run."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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
