"""The command line run the way the bad-input and net tests run it: a refused command is one
``error:`` line, exit 2, no traceback and nothing written; a scenario written as TOML text and
run with ``overtake run``."""

from __future__ import annotations

from pathlib import Path

import pytest

from cosim.cli import main
from cosim.sim.rundir import RunRecord, read_run


def refused(argv: list[str], out: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """``argv`` with ``--out out`` fails as bad input; its one error line."""
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and not out.exists()
    return err


def _write(tmp_path: Path, toml_text: str, name: str) -> Path:
    toml = tmp_path / f"{name}.toml"
    toml.write_text(toml_text)
    return toml


def run_refused(tmp_path: Path, toml_text: str, capsys: pytest.CaptureFixture[str],
                name: str = "s") -> str:
    """``overtake run`` of the scenario ``toml_text`` is refused; its one error line."""
    return refused(["run", str(_write(tmp_path, toml_text, name))], tmp_path / "out", capsys)


def run_ok(tmp_path: Path, toml_text: str, name: str = "s") -> RunRecord:
    """``overtake run`` of the scenario ``toml_text`` succeeds; its run directory, read."""
    out = tmp_path / "out"
    assert main(["run", str(_write(tmp_path, toml_text, name)), "--out", str(out)]) == 0
    return read_run(out)


def route_refused(tmp_path: Path, net: Path, ego_edge: str, route: tuple[str, ...] | None,
                  capsys: pytest.CaptureFixture[str]) -> str:
    """``overtake run`` on ``net`` from ``ego_edge`` (along ``route`` if given, no lead) is
    refused; its one error line."""
    lines = [f'net_file = "{net}"', f'ego_edge = "{ego_edge}"']
    if route is not None:
        lines.append("ego_route = [" + ", ".join(f'"{e}"' for e in route) + "]")
    return run_refused(tmp_path, "[scenario]\n" + "\n".join(lines)
                       + "\n[lead]\nenabled = false\n", capsys)
