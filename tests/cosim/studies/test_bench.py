"""overtake bench: what it records and replays, and the JSON it writes (no timing target is
asserted here: the machine may be loaded)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main
from cosim.sim.scenario import apply_overrides, load_scenario, planner_config
from cosim.studies.bench import load_problems, record_problems, replay, save_problems
from overtake.nmpc import Nmpc

pytestmark = pytest.mark.sumo

SHORT = "scenario.duration_s=3"  # the paper scenario's first 3 s: 30 loop steps
STEPS = 30
# the JSON keys the README lists, and the loop stages it names
FIGURE_KEYS = {"median_ms", "p95_ms", "p99_ms", "max_ms", "failures", "mean_iterations"}
STAGES = {"snapshot", "perception", "reachable", "safe_set_interim", "fsm", "nmpc", "safety",
          "sumo_step"}


def test_bench_replays_every_recorded_problem_through_each_backend_and_writes_json(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    code = main(["bench", "--backends", "ipopt,fatrop_c", "--set", SHORT, "--out", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert {"problems", "backends", "speedup_vs_ipopt", "stages_ms", "realtime_factor"} <= set(
        data)
    assert data["problems"] == STEPS  # the planner solves the NMPC once per loop step
    assert list(data["backends"]) == ["ipopt", "fatrop_c"]  # in the order asked for
    for name, fig in data["backends"].items():
        assert FIGURE_KEYS <= set(fig)
        assert fig["backend_used"] == name  # no fallback: a C compiler is there
        assert fig["solves"] == data["problems"]
        assert fig["failures"] == 0  # the paper problems are all solvable
        assert 0.0 < fig["median_ms"] <= fig["p95_ms"] <= fig["p99_ms"] <= fig["max_ms"]
    assert data["backends"]["ipopt"]["mean_iterations"] >= 1.0  # IPOPT reports its count
    assert data["backends"]["fatrop_c"]["mean_iterations"] is None  # the compiled one none
    ipopt, fatrop_c = (data["backends"][n]["median_ms"] for n in ("ipopt", "fatrop_c"))
    assert data["speedup_vs_ipopt"]["fatrop_c"] == pytest.approx(ipopt / fatrop_c)

    stages = data["stages_ms"]
    assert STAGES | {"step"} <= set(stages)
    for name in STAGES:
        assert 0.0 < stages[name]["median"] <= stages[name]["p95"], name
        # each stage runs inside every step, so no stage's median can exceed the step's
        assert stages[name]["median"] <= stages["step"]["median"], name
    assert data["realtime_factor"] > 1.0

    # start-up: whole `overtake run` subprocesses; the sweep: 8 runs of the same 3 s
    startup = data["startup"]
    assert len(startup["samples_s"]) == 3 and min(startup["samples_s"]) > 0.0
    assert startup["run_s"] == sorted(startup["samples_s"])[1]
    # interleaved with whole runs of the benched (3 s) scenario, which take longer
    assert len(startup["whole_samples_s"]) == 3
    assert startup["whole_s"] == sorted(startup["whole_samples_s"])[1]
    assert startup["ratio"] == pytest.approx(startup["run_s"] / startup["whole_s"])
    # the loop with the planner against the same loop with SUMO driving the ego
    loop = data["loop"]
    assert len(loop["planner_samples_s"]) == len(loop["sumo_samples_s"]) == 3
    assert loop["planner_s"] == sorted(loop["planner_samples_s"])[1]
    assert loop["sumo_s"] == sorted(loop["sumo_samples_s"])[1] > 0.0
    assert loop["ratio"] == pytest.approx(loop["planner_s"] / loop["sumo_s"])
    sweep = data["sweep"]
    assert (sweep["runs"], sweep["workers"], sweep["isolate"]) == (8, 2, "worker")
    # the loops ran inside the wall time, at most two at once: the ratio cannot be below 1
    assert sweep["overhead_ratio"] == pytest.approx(
        sweep["wall_s"] / (sweep["loop_s"] / 2)) and sweep["overhead_ratio"] >= 1.0
    assert sweep["overhead_per_run_s"] == pytest.approx(
        (sweep["wall_s"] * 2 - sweep["loop_s"]) / 8)

    printed = capsys.readouterr().out
    assert "start-up: a whole `overtake run" in printed
    assert "wall / (loops / workers)" in printed
    assert "start-up / whole = " in printed and "planner / sumo = " in printed
    assert f"NMPC: {STEPS} problems recorded" in printed
    assert any(line.startswith("fatrop_c ") for line in printed.splitlines())


def test_the_compiled_solver_gives_ipopts_first_input_on_the_recorded_problems(
        paper_scenario_path: Path) -> None:
    problems, summary = record_problems(paper_scenario_path, [SHORT])
    assert len(problems) == summary["nmpc"]["solves"] == STEPS
    config = planner_config(apply_overrides(load_scenario(paper_scenario_path), [SHORT]))
    first_inputs = {}
    for backend in ("ipopt", "fatrop_c"):
        nmpc = Nmpc(config.vehicle, replace(config.nmpc, backend=backend))
        assert nmpc.backend == backend
        rows = []
        for prob in problems:  # in order: each warm-starts from its own previous solution
            res = nmpc.solve(prob.x0, prob.x_ref, list(prob.obstacles), prob.d_bounds,
                             prob.u_prev, prob.limits)
            assert res.ok, (backend, res.solver_message)
            rows.append(res.inputs[0])
        first_inputs[backend] = np.array(rows)
    # (accel [m/s^2], steer [rad]): the command the loop applies
    np.testing.assert_allclose(first_inputs["fatrop_c"], first_inputs["ipopt"], atol=1e-3)
    assert np.ptp(first_inputs["ipopt"][:, 0]) > 0.1  # the problems are not all alike


def test_saved_problems_replay_in_another_process_as_recorded(
        paper_scenario_path: Path, tmp_path: Path) -> None:
    """What the instruction counts of docs/performance.md replay: the file holds every
    recorded problem and the configuration that posed them, and a replay of it solves each
    as the recording run's planner did."""
    out = tmp_path / "problems.pkl"
    assert save_problems(paper_scenario_path, [SHORT], out) == STEPS
    problems, config = load_problems(out)
    recorded, _ = record_problems(paper_scenario_path, [SHORT])
    assert config == planner_config(apply_overrides(load_scenario(paper_scenario_path),
                                                    [SHORT]))
    assert len(problems) == len(recorded) == STEPS
    for got, want in zip(problems, recorded):
        np.testing.assert_array_equal(got.x0, want.x0)
        np.testing.assert_array_equal(got.x_ref, want.x_ref)
        assert got.obstacles == want.obstacles and got.limits == want.limits
    fig = replay(problems, config, "fatrop_c")
    assert (fig.solves, fig.failures) == (STEPS, 0)


def test_bench_rejects_an_unknown_backend(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--backends", "ipopt,acados"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "acados" in err and err.count("\n") == 1


def test_each_problems_time_is_its_fastest_replay(monkeypatch: pytest.MonkeyPatch,
                                                 paper_scenario_path: Path) -> None:
    # a stand-in solver whose k-th instance takes times[k][i] on problem i: load on a shared
    # machine only adds time, so the bench keeps each problem's minimum over the replays
    import cosim.studies.bench as bench

    times = [[3.0, 1.0, 5.0], [1.0, 4.0, 6.0], [2.0, 2.0, 0.5]]
    made: list[int] = []

    class Result:
        def __init__(self, ms: float) -> None:
            self.solve_time_ms, self.iterations, self.ok = ms, 4, True

    class FakeNmpc:
        backend = "fake"

        def __init__(self, *args: object) -> None:
            self.k, self.i = len(made), 0
            made.append(self.k)

        def solve(self, *args: object) -> Result:
            self.i += 1
            return Result(times[self.k][self.i - 1])

    monkeypatch.setattr(bench, "Nmpc", FakeNmpc)
    config = planner_config(load_scenario(paper_scenario_path))
    problem = bench.NmpcProblem(np.zeros(4), np.zeros(4), (), (-1.0, 1.0), None, None)
    fig = bench.replay([problem] * 3, config, "fatrop", repeats=3)
    assert len(made) == 3  # a fresh solver per replay: the same warm-start sequence
    assert (fig.median_ms, fig.max_ms, fig.solves) == (1.0, 1.0, 3)


def test_bench_rejects_zero_repeats(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--repeats", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "--repeats" in err and err.count("\n") == 1
