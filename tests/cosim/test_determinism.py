"""The same scenario and seed give the same run, byte for byte apart from wall-time fields:
in this process and in fresh interpreters with other string-hash seeds (so no output may
depend on set or dict order of str keys, nor on state left by an earlier run)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario

pytestmark = pytest.mark.sumo

WALL_TIME_KEYS = {"wall_time_s", "realtime_factor", "step_ms"}
WALL_TIME_NMPC_KEYS = {"median_ms", "p95_ms", "max_ms"}
SEED = 7
# Poisson oncoming traffic already on the road at t = 0 (prefill), so the seed's random
# draws reach the ego's perception within the short run.
OVERRIDES = ("scenario.duration_s=15", "oncoming.flow_veh_per_hour=400",
             "oncoming.prefill=true")
FILES = ("trajectory.csv", "vehicles.csv")


def _strip_wall_time(summary: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in summary.items() if k not in WALL_TIME_KEYS}
    out["nmpc"] = {k: v for k, v in summary["nmpc"].items() if k not in WALL_TIME_NMPC_KEYS}
    return out


def _outputs(out: Path) -> tuple[dict[str, Any], dict[str, bytes]]:
    summary = _strip_wall_time(json.loads((out / "summary.json").read_text()))
    return summary, {name: (out / name).read_bytes() for name in FILES}


@pytest.fixture(scope="module")
def scenario_file(shipped_dir: Path) -> Path:
    return shipped_dir / "density_base.toml"


@pytest.fixture(scope="module")
def in_process(tmp_path_factory: pytest.TempPathFactory, scenario_file: Path) -> Path:
    """The scenario run in the test process, after whatever ran in it before."""
    out = tmp_path_factory.mktemp("in_process")
    scenario = apply_overrides(load_scenario(scenario_file), list(OVERRIDES))
    run_scenario(scenario, seed=SEED, out_dir=out)
    return out


def _run_in_subprocess(scenario_file: Path, out: Path, hash_seed: int, cwd: Path) -> None:
    cmd = [sys.executable, "-m", "cosim", "run", str(scenario_file), "--seed", str(SEED),
           "--out", str(out)]
    for override in OVERRIDES:
        cmd += ["--set", override]
    env = {**os.environ, "PYTHONHASHSEED": str(hash_seed)}
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def test_the_traffic_is_random_and_reaches_the_ego(in_process: Path) -> None:
    with (in_process / "vehicles.csv").open() as f:
        ids = {row["id"] for row in csv.DictReader(f)}
    with (in_process / "trajectory.csv").open() as f:
        seen_oncoming = [row["gap_oncoming_m"] for row in csv.DictReader(f)
                         if row["gap_oncoming_m"] != ""]
    assert len(ids) >= 5  # prefilled and flow cars, placed by the seed's draws
    assert seen_oncoming  # and the ego perceives some of them


def test_fresh_processes_with_other_hash_seeds_give_byte_identical_results(
        tmp_path: Path, in_process: Path, scenario_file: Path, repo_root: Path) -> None:
    expected = _outputs(in_process)
    for hash_seed in (1, 2):
        out = tmp_path / f"hashseed{hash_seed}"
        _run_in_subprocess(scenario_file, out, hash_seed, cwd=repo_root)
        summary, files = _outputs(out)
        for name in FILES:
            assert files[name] == expected[1][name], f"{name} differs at PYTHONHASHSEED={hash_seed}"
        assert json.dumps(summary, sort_keys=True) == json.dumps(expected[0], sort_keys=True)


def test_another_seed_gives_other_traffic(tmp_path: Path, in_process: Path,
                                          scenario_file: Path) -> None:
    scenario = apply_overrides(load_scenario(scenario_file), list(OVERRIDES))
    run_scenario(scenario, seed=SEED + 1, out_dir=tmp_path)
    for name in FILES:
        assert (tmp_path / name).read_bytes() != (in_process / name).read_bytes()
