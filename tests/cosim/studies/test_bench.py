"""overtake bench: structure of its figures (no timing is asserted here)."""

import json

import pytest

from cosim.cli import main

pytestmark = pytest.mark.sumo


def test_bench_replays_the_same_problems_through_each_backend_and_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    code = main(["bench", "--backends", "ipopt,fatrop_c", "--set", "scenario.duration_s=6",
                 "--out", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert set(data["backends"]) == {"ipopt", "fatrop_c"}
    for fig in data["backends"].values():
        assert {"median_ms", "p95_ms", "p99_ms", "max_ms", "failures"} <= set(fig)
        assert fig["solves"] == data["problems"] == 60
        assert fig["failures"] == 0
        assert fig["median_ms"] <= fig["p95_ms"] <= fig["p99_ms"] <= fig["max_ms"]
    assert data["backends"]["ipopt"]["mean_iterations"] >= 1.0  # IPOPT reports its count
    assert data["backends"]["fatrop_c"]["mean_iterations"] is None  # the compiled one none
    assert data["speedup_vs_ipopt"]["ipopt"] == pytest.approx(1.0)
    for stage in ("snapshot", "perception", "reachable", "safe_set_interim", "fsm", "nmpc",
                  "sumo_step"):
        assert data["stages_ms"][stage]["median"] >= 0.0
    assert "fatrop_c" in capsys.readouterr().out


def test_bench_rejects_an_unknown_backend(capsys):
    assert main(["bench", "--backends", "ipopt,acados"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "acados" in err and err.count("\n") == 1
