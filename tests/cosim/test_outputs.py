"""Output directories that cannot be written, and run directories that cannot be read: one
`error:` line naming the file or directory, no traceback, nothing half-written. An --out that
cannot be written is bad input (exit 2) found before anything runs; a write that fails
during or after a run (a full disk) is exit 1, the run directory then refusing to be read.

Tests run as root, where chmod 0o555 does not stop writes: the read-only and full-disk
cases inject the error through the one atomic writer (overtake.files.atomic_write)."""

from __future__ import annotations

import errno
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cosim.cli import main
from cosim.sim import rundir
from cosim.sim.rundir import FORMAT_VERSION, MANIFEST_FILE, TRAJECTORY_FILE
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, default_scenario_path, load_scenario
from overtake import files

SHORT = ["--set", "scenario.duration_s=0.5"]


def _one_error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    return err


def _never(name: str) -> Callable[..., Any]:
    def called(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError(f"{name} ran although --out cannot be written")
    return called


def _failing_writes(under: Path, error: OSError) -> Callable[..., Any]:
    """atomic_write, failing with ``error`` for every file under ``under``."""
    real = files.atomic_write

    def write(path: Any, *args: Any, **kwargs: Any) -> None:
        if Path(path).resolve().is_relative_to(under.resolve()):
            raise error
        real(path, *args, **kwargs)
    return write


def _read_only(path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path.mkdir()
    path.chmod(0o555)  # enough when not root; as root, the writer refuses as the OS would
    monkeypatch.setattr(files, "atomic_write", _failing_writes(
        path, PermissionError(errno.EACCES, "Permission denied", str(path / ".x.tmp"))))
    return path


@pytest.fixture(autouse=True)
def _no_simulation(monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> None:
    """Unless a test runs SUMO, nothing may start: the checks must come first."""
    if request.node.get_closest_marker("sumo") is None:
        import cosim.studies.bench
        import cosim.studies.compare
        import cosim.studies.sweep
        monkeypatch.setattr("cosim.sim.runner.run_scenario", _never("run_scenario"))
        monkeypatch.setattr(cosim.studies.sweep, "run_sweep", _never("run_sweep"))
        monkeypatch.setattr(cosim.studies.compare, "run_compare", _never("run_compare"))
        monkeypatch.setattr(cosim.studies.bench, "run_bench", _never("run_bench"))


# --- an --out that cannot be written: exit 2 before anything runs --------------------------


@pytest.mark.parametrize("command", ["run", "sweep", "compare"])
def test_out_under_an_existing_file(tmp_path: Path, capsys, command: str) -> None:
    somefile = tmp_path / "somefile"
    somefile.write_text("not a directory")
    spec = [] if command == "run" else [str(tmp_path / "spec.toml")]
    assert main([command, *spec, "--out", str(somefile / "sub")]) == 2
    _one_error_line(capsys, "--out", str(somefile / "sub"))
    assert somefile.read_text() == "not a directory"


@pytest.mark.parametrize("command", ["run", "sweep", "compare"])
def test_out_is_an_existing_file(tmp_path: Path, capsys, command: str) -> None:
    somefile = tmp_path / "somefile"
    somefile.write_text("not a directory")
    spec = [] if command == "run" else [str(tmp_path / "spec.toml")]
    assert main([command, *spec, "--out", str(somefile)]) == 2
    _one_error_line(capsys, "--out", "not a directory")


@pytest.mark.parametrize("command", ["run", "sweep", "compare"])
def test_out_in_a_read_only_directory(tmp_path: Path, monkeypatch, capsys, command: str
                                      ) -> None:
    ro = _read_only(tmp_path / "ro", monkeypatch)
    spec = [] if command == "run" else [str(tmp_path / "spec.toml")]
    assert main([command, *spec, "--out", str(ro / "new" / "deeper")]) == 2
    _one_error_line(capsys, "--out", str(ro / "new"), "Permission denied")
    ro.chmod(0o755)
    assert list(ro.iterdir()) == []  # the directories it made for the probe are gone


def test_out_on_a_full_disk(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(files, "atomic_write", _failing_writes(
        tmp_path, OSError(errno.ENOSPC, "No space left on device")))
    out = tmp_path / "out"
    assert main(["run", *SHORT, "--out", str(out)]) == 2
    _one_error_line(capsys, str(out), "No space left on device")
    assert not out.exists()


def test_an_existing_writable_out_is_left_as_it_was(tmp_path: Path, capsys) -> None:
    """The probe leaves nothing behind (the run itself is stubbed out here)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(AssertionError, match="run_scenario ran"):
        main(["run", *SHORT, "--out", str(out)])
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_bench_out_must_be_a_writable_file_path(tmp_path: Path, monkeypatch, capsys) -> None:
    assert main(["bench", "--out", str(tmp_path)]) == 2  # an existing directory
    _one_error_line(capsys, "--out", "is a directory")
    assert main(["bench", "--out", str(tmp_path / "nowhere" / "b.json")]) == 2
    _one_error_line(capsys, "does not exist")
    ro = _read_only(tmp_path / "ro", monkeypatch)
    assert main(["bench", "--out", str(ro / "b.json")]) == 2
    _one_error_line(capsys, str(ro / "b.json"), "Permission denied")
    assert [p.name for p in tmp_path.iterdir()] == ["ro"]  # no stray .tmp anywhere
    assert list(ro.iterdir()) == []


# --- a write that fails after the run: exit 1, one line naming the file ---------------------


@pytest.mark.sumo
def test_a_full_disk_while_writing_the_run_names_the_file(tmp_path: Path, monkeypatch,
                                                          capsys) -> None:
    out = tmp_path / "out"
    assert main(["run", *SHORT, "--out", str(out)]) == 0  # a complete first run
    capsys.readouterr()
    real = rundir.atomic_write
    calls: list[str] = []

    def third_fails(path: Any, *args: Any, **kwargs: Any) -> None:
        calls.append(Path(path).name)
        if len(calls) == 3:  # after summary.json and scenario.json: trajectory.csv
            raise OSError(errno.ENOSPC, "No space left on device")  # no file name, as write()
        real(path, *args, **kwargs)

    monkeypatch.setattr(rundir, "atomic_write", third_fails)
    assert main(["run", *SHORT, "--seed", "5", "--out", str(out)]) == 1
    _one_error_line(capsys, str(out / TRAJECTORY_FILE), "No space left on device")
    assert not (out / MANIFEST_FILE).exists()
    assert list(out.glob(".*")) == []  # no temporary file left
    monkeypatch.undo()
    # half old run, half new: plot refuses it in one line, nothing drawn
    assert main(["plot", str(out), "--no-animation"]) == 2
    _one_error_line(capsys, str(out), "not a run directory")
    assert not list(out.glob("*.png"))


# --- run directories that cannot be read ------------------------------------------------------


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("short_run") / "run"
    sc = apply_overrides(load_scenario(default_scenario_path()), ["scenario.duration_s=2"])
    run_scenario(sc, out_dir=out, record_sets=True)
    return out


def _copy(run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run, tmp_path / "copy"))


@pytest.mark.sumo
@pytest.mark.parametrize("window", [["--from", "100"], ["--to", "-1"], ["--from", "1.5",
                                                                       "--to", "1.2"]])
def test_plot_with_no_steps_in_range_writes_nothing(short_run: Path, tmp_path: Path, capsys,
                                                    window: list[str]) -> None:
    run = _copy(short_run, tmp_path)
    before = sorted(p.name for p in run.iterdir())
    assert main(["plot", str(run), *window]) == 2
    _one_error_line(capsys, "no steps between")
    assert sorted(p.name for p in run.iterdir()) == before


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["plans.npz", "sets.npz", "vehicles.csv", "summary.json"])
def test_plot_of_a_corrupt_file_names_it(short_run: Path, tmp_path: Path, capsys,
                                         name: str) -> None:
    run = _copy(short_run, tmp_path)
    (run / name).write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    assert main(["plot", str(run)]) == 2
    _one_error_line(capsys, str(run), name)
    assert not list(run.glob("*.png")) and not list(run.glob("*.gif"))


def test_plot_in_a_fresh_interpreter_prints_no_traceback(tmp_path: Path) -> None:
    import subprocess

    run = tmp_path / "run"
    run.mkdir()
    (run / MANIFEST_FILE).write_text(f'{{"version": {FORMAT_VERSION}, "files": '
                                     '["summary.json", "scenario.json", "trajectory.csv", '
                                     '"vehicles.csv", "plans.npz"]}')
    for name in ("summary.json", "scenario.json", "trajectory.csv", "vehicles.csv"):
        (run / name).write_text("")
    (run / "plans.npz").write_bytes(b"\x00garbage")
    proc = subprocess.run([sys.executable, "-m", "cosim", "plot", str(run)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error:") and proc.stderr.count("\n") == 1, proc.stderr
    assert "summary.json unreadable" in proc.stderr  # the first file read


@pytest.mark.sumo
def test_a_reader_that_stops_reading_stdout_is_not_reported_as_a_file_error(
        tmp_path: Path) -> None:
    """`overtake run | head -1`: the pipe closes before the summary is printed."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "cosim", "run", "--set", "scenario.duration_s=1.0",
         "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before the run prints anything
    stderr = proc.stderr.read().decode()
    assert proc.wait(timeout=120) in (0, 1)
    assert "Traceback" not in stderr and "error:" not in stderr, stderr
    assert (tmp_path / "run" / MANIFEST_FILE).is_file()  # the run itself was written
