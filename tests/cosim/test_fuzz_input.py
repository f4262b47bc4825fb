"""Fuzzed input keeps the bad-input contract: a scenario file or ``--set`` value either loads
(and gives a planner config) or raises ``ScenarioError`` with one line; never another exception
type, and through the command line exit code 0 or 2 with one ``error:`` line.

Seeded (``random.Random``) and bounded, so a failure is reproducible and the module takes a few
seconds. The values mix types (strings, ints, floats, bools, arrays, tables), extremes
(NaN, inf, 1e-300, 2**63, negative zero), unicode and control characters, empty strings and
names that look like paths; the keys are the scenario's real ones, near misses and nonsense.
"""

from __future__ import annotations

import math
import random
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from cosim.cli import main
from cosim.sim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    default_scenario_path,
    load_scenario,
    planner_config,
)
from cosim.studies.sweep import toml_literal

SEED = 20240521
N_OVERRIDES = 1500
N_FILES = 400
N_CLI = 4

_STRINGS = ["", " ", "planner", "sumo", "ego", "lead", "oncoming", "same", "../../x", "/etc",
            "..", ".", "a\x00b", "a\nb", "caf\u00e9", "\u2603\u200b", "x" * 300, "1e400",
            "nan", "true", "fatrop", "ipopt", "road.net.xml", "a,b.xml", "flow_1"]
_NUMBERS = [0, -0.0, 1, -1, 2, 3, 10, 55.6, 56, 100, 1e-300, 5e-324, 1e300, 2**31 - 1, 2**31,
            2**63 - 1, -(2**63), 0.001, 0.0009, 1_000, 0.5, 1.5, 4.0, 1e6]
_FLOATS = [math.nan, math.inf, -math.inf]


def _value(rng: random.Random, depth: int = 0) -> Any:
    kind = rng.random()
    if kind < 0.35:
        return rng.choice(_NUMBERS) * (rng.choice([1, -1]) if rng.random() < 0.2 else 1)
    if kind < 0.45:
        return rng.choice(_FLOATS)
    if kind < 0.55:
        return rng.uniform(-1e3, 1e3)
    if kind < 0.65:
        return rng.choice([True, False])
    if kind < 0.82:
        return rng.choice(_STRINGS)
    if kind < 0.92 and depth < 2:
        return [_value(rng, depth + 1) for _ in range(rng.randrange(0, 5))]
    if depth < 2:
        return {rng.choice(["t_s", "speed_mps", "x", ""]): _value(rng, depth + 1)
                for _ in range(rng.randrange(0, 3))}
    return rng.randrange(-5, 50)


def _keys(sc: Scenario) -> list[str]:
    keys = []
    for section, table in sc.to_dict().items():
        if section == "vehicles":
            keys += [f"vehicles.{i}.{k}" for i, v in enumerate(table) for k in v]
            keys += [f"vehicles.{v['id']}.speed_mps" for v in table]
        else:
            keys += [f"{section}.{k}" for k in table if not isinstance(table[k], dict)]
    keys += ["planner.max_iter", "planner.horizon_steps", "planner.step_s", "planner.q_diag",
             "planner.r_diag", "planner.grid_resolution_m", "planner.sensing_radius_m",
             "planner.risk.risk_threshold", "planner.nmpc.backend", "planner.ellipse_order",
             "planner.pass_prediction_step_s", "planner.unseen_oncoming_speed_mps",
             "planner.vehicle.delta_max_rad", "planner.a_min_mps2", "planner.v_max_mps",
             "lead.speed", "ego.desired_speed", "planner.nmpc_backend"]
    keys += ["lead.sped", "scenario", "nosuch.key", "planner.nmpc.nosuch", "vehicles.99.id",
             "vehicles.0", "ego.start_s_m.x", "planner.vehicle", "a.b.c.d"]
    return keys


def _check(fn: Any, *args: Any) -> Any:
    """The contract: a value, or a one-line ScenarioError. Anything else fails the test."""
    try:
        return fn(*args)
    except ScenarioError as exc:
        text = str(exc)
        assert text and "\n" not in text and "\r" not in text, repr(text)
        assert text.isprintable(), repr(text)
        return None


@pytest.fixture(scope="module")
def base() -> Scenario:
    return load_scenario(default_scenario_path())


def test_fuzzed_overrides_load_or_raise_one_line_scenario_errors(base: Scenario) -> None:
    rng = random.Random(SEED)
    keys = _keys(base)
    loaded = 0
    for _ in range(N_OVERRIDES):
        items = []
        for _ in range(rng.randrange(1, 4)):
            key = rng.choice(keys)
            if rng.random() < 0.15:  # raw text: not always a TOML literal
                items.append(f"{key}={rng.choice(_STRINGS)}")
            else:
                items.append(f"{key}={toml_literal(_value(rng))}")
        if rng.random() < 0.05:
            items.append(rng.choice(["noequals", "=1", ".=1", "a.=1", "vehicles.x=1"]))
        scenario = _check(apply_overrides, base, items)
        if scenario is not None:
            loaded += 1
            assert _check(planner_config, scenario) is not None, items
    assert 0 < loaded < N_OVERRIDES  # the fuzz reaches both outcomes


def test_fuzzed_scenario_files_load_or_raise_one_line_scenario_errors(
        base: Scenario, tmp_path: Path) -> None:
    rng = random.Random(SEED + 1)
    sections = list(base.to_dict())
    keys = {s: list(t[0] if s == "vehicles" and t else t) for s, t in base.to_dict().items()}
    path = tmp_path / "fuzz.toml"
    for _ in range(N_FILES):
        roll = rng.random()
        if roll < 0.1:  # bytes that are no UTF-8 TOML at all
            path.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
        elif roll < 0.15:  # Latin-1
            path.write_bytes("[scenario]\nname = 'd\u00e9j\u00e0'\n".encode("latin-1"))
        else:
            doc: dict[str, Any] = {}
            for _ in range(rng.randrange(1, 4)):
                section = rng.choice([*sections, "bogus"])
                names = keys.get(section) or ["x"]
                table = {rng.choice([*names, "nope"]): _value(rng)
                         for _ in range(rng.randrange(1, 4))}
                doc[section] = [table] if section == "vehicles" else table
            try:
                path.write_text(tomli_w.dumps(doc), encoding="utf-8")
            except (TypeError, ValueError):  # tomli_w cannot write every shape: skip it
                continue
        scenario = _check(load_scenario, path)
        if scenario is not None:
            assert _check(planner_config, scenario) is not None, path.read_text()


@pytest.mark.sumo
def test_fuzzed_command_lines_exit_0_or_2_with_one_error_line(tmp_path: Path, capsys) -> None:
    rng = random.Random(SEED + 2)
    menu = ["lead.speed=56", "lead.speed=7", "ego.start_speed_mps=100", "ego.start_speed_mps=3",
            "planner.max_iter=-1", "lead.speed=6", "scenario.name=\"../x\"",
            "scenario.name=\"fuzz\"", "oncoming.speed_mean_mps=nan", "faults.dropout_rate=0.1"]
    codes = []
    for i in range(N_CLI):
        out = tmp_path / f"out{i}"
        argv = ["run", "--out", str(out), "--set", "scenario.duration_s=0.3"]
        for item in rng.sample(menu, 2):
            argv += ["--set", item]
        code = main(argv)
        err = capsys.readouterr().err
        codes.append(code)
        assert code in (0, 2), (argv, err)
        if code == 2:
            assert err.startswith("error:") and err.count("\n") == 1, err
            assert not out.exists()
        else:
            assert (out / "summary.json").is_file()
    assert 2 in codes
