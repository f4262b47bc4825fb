"""One sweep at a time in an output directory: a second one (or a second --resume) is
refused with one error line while the first holds the directory's lock."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.sim.scenario import default_scenario_path
from cosim.studies.compare import VARIANTS_DIR, run_compare
from cosim.studies.sweep import JOURNAL, SweepError, run_sweep
from cosim.studies.sweep.run import LOCK_FILE
from tests.helpers import compare_hooks
from tests.helpers import sweep_hooks as hooks


def _spec(tmp_path: Path) -> Path:
    spec = tmp_path / "spec.toml"
    spec.write_text(f'base = "{default_scenario_path()}"\nseeds = 2\n'
                    '[grid]\n"oncoming.flow_veh_per_hour" = [0, 100]\n')
    return spec


@contextmanager
def _held(directory: Path) -> Iterator[None]:
    """Hold the lock as a running sweep does (another open file: flock conflicts)."""
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        yield
    finally:
        os.close(fd)


def _lock_is_free(directory: Path) -> bool:
    fd = os.open(directory / LOCK_FILE, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


def test_a_second_sweep_in_a_locked_directory_is_refused_and_runs_nothing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    counts = tmp_path / "counts"
    counts.mkdir()
    monkeypatch.setenv(hooks.COUNT_DIR_ENV, str(counts))
    out = tmp_path / "out"
    with _held(out):
        for resume in (False, True):
            with pytest.raises(SweepError, match=f"--out {out}: another sweep is running"):
                run_sweep(_spec(tmp_path), out, workers=1, resume=resume, progress=False,
                          run_fn=hooks.fake_run, isolate=False)
    assert not list(counts.iterdir()) and not (out / JOURNAL).exists()
    # free again: it runs, and leaves the lock free behind it
    result = run_sweep(_spec(tmp_path), out, workers=1, progress=False,
                       run_fn=hooks.fake_run, isolate=False)
    assert result.n_executed == 4 and len(list(counts.iterdir())) == 4
    assert _lock_is_free(out)


def test_cli_sweep_on_a_locked_directory_is_one_error_line_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    with _held(out):
        assert main(["sweep", str(_spec(tmp_path)), "--out", str(out), "--no-progress"]) == 2
        assert main(["sweep", str(_spec(tmp_path)), "--out", str(out), "--resume",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") and str(out) in line
                                 for line in err)


def test_compare_refuses_a_variant_directory_another_sweep_holds(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    spec = _spec(tmp_path)
    with _held(out / VARIANTS_DIR / "planner"), \
            pytest.raises(SweepError, match="another sweep is running"):
        run_compare(spec, out, variants=["planner"], workers=1, progress=False,
                    run_fn=compare_hooks.fake_variant_run, isolate=False)
    assert not (out / VARIANTS_DIR / "planner" / JOURNAL).exists()
