"""Real sweeps in SUMO: a tiny sweep on 2 local workers, the same on 1 worker and on a Dask
LocalCluster (2 worker processes, loopback only) must give identical runs.csv apart from the
wall-time columns. Plus the shipped density sweep spec must validate."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from cosim.figures.study_plots import plot_sweep
from cosim.sim.scenario import shipped_data_dir
from cosim.studies.sweep import SweepResult, load_sweep_spec, run_sweep, timing_column
from tests.helpers import sweep_hooks as hooks

DATA = shipped_data_dir()

TINY_SPEC = hooks.tiny_density_spec(8.0)  # the density base, 8 s runs


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def run_files(out: Path, name: str) -> dict[str, bytes]:
    """A saved file of every run, by run id."""
    return {d.name: (d / name).read_bytes() for d in sorted((out / "runs").iterdir())}


def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if not timing_column(k)} for r in rows]


@pytest.fixture(scope="module")
def tiny_spec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("spec") / "tiny.toml"
    path.write_text(TINY_SPEC, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def two_workers(tiny_spec: Path, tmp_path_factory: pytest.TempPathFactory) -> SweepResult:
    out = tmp_path_factory.mktemp("two") / "out"
    return run_sweep(tiny_spec, out, workers=2, progress=False, plot=plot_sweep)


def test_shipped_density_sweep_validates() -> None:
    spec = load_sweep_spec(DATA / "density_sweep.toml")
    assert spec.bases == ((DATA / "density_base.toml").resolve(),)
    assert spec.grid_keys[0] == "oncoming.flow_veh_per_hour"
    flows = dict(spec.grid)["oncoming.flow_veh_per_hour"]
    assert min(flows) == 0 and max(flows) == 800
    assert spec.seeds >= 20
    base = spec.points[0].scenario
    assert base.vehicles == ()  # no scripted oncoming cars: only the swept Poisson flow
    assert (base.lead.speed_mps, base.ego.desired_speed_mps) == (5.0, 10.0)


def test_the_ipopt_density_sweep_differs_from_the_shipped_one_only_in_the_backend() -> None:
    shipped = load_sweep_spec(DATA / "density_sweep.toml")
    ipopt = load_sweep_spec(DATA / "density_sweep_ipopt.toml")
    assert (ipopt.bases, ipopt.seeds) == (shipped.bases, shipped.seeds)
    assert dict(ipopt.grid) == dict(shipped.grid) | {"planner.backend": ("ipopt",)}
    assert len(ipopt.points) == len(shipped.points)


@pytest.mark.sumo
def test_tiny_real_sweep_two_workers(two_workers: SweepResult) -> None:
    out = two_workers.out_dir
    assert (two_workers.n_planned, two_workers.n_ok, two_workers.n_errors) == (4, 4, 0)
    assert two_workers.runs_per_min > 0 and two_workers.sim_s_per_wall_s > 0
    rows = read_rows(out / "runs.csv")
    assert [(r["oncoming.flow_veh_per_hour"], r["seed"]) for r in rows] == [
        ("200", "0"), ("200", "1"), ("800", "0"), ("800", "1")]
    assert all(r["status"] == "ok" and r["maneuvers"].startswith(("L", "F")) for r in rows)
    assert all(float(r["sim_time_s"]) == pytest.approx(8.0) for r in rows)
    assert {"nmpc.median_ms", "overtake_duration_s", "first_abort_t_s",
            "sumo_collisions.ego"} <= set(rows[0])
    # 800 veh/h: oncoming cars are in view and the seeds see different traffic
    dense = [r["run_id"] for r in rows if r["oncoming.flow_veh_per_hour"] == "800"]
    vehicles = run_files(out, "vehicles.csv")
    assert vehicles[dense[0]].count(b",oncoming") > 0
    assert vehicles[dense[0]] != vehicles[dense[1]]
    stat_rows = read_rows(out / "stats.csv")
    assert [(r["oncoming.flow_veh_per_hour"], r["n"], r["n_errors"]) for r in stat_rows] == [
        ("200", "2", "0"), ("800", "2", "0")]
    for name in ("abort_rate.png", "success_collision.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


@pytest.mark.sumo
def test_one_worker_gives_identical_results(two_workers: SweepResult, tiny_spec: Path,
                                            tmp_path: Path) -> None:
    one = run_sweep(tiny_spec, tmp_path / "one", workers=1, progress=False)
    assert one.n_ok == 4
    a = read_rows(two_workers.out_dir / "runs.csv")
    b = read_rows(tmp_path / "one" / "runs.csv")
    assert list(a[0]) == list(b[0])
    assert without_timing(a) == without_timing(b)
    for name in ("trajectory.csv", "vehicles.csv"):
        assert run_files(two_workers.out_dir, name) == run_files(tmp_path / "one", name)


@pytest.mark.sumo
def test_dask_local_cluster_gives_identical_results(two_workers: SweepResult, tiny_spec: Path,
                                                    tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        result = run_sweep(tiny_spec, tmp_path / "dask", scheduler=cluster.scheduler_address,
                           progress=False)
        with distributed.Client(cluster.scheduler_address) as client:
            assert len(client.scheduler_info()["workers"]) == 2
    assert (result.n_ok, result.n_errors, result.workers) == (4, 0, 2)
    assert result.backend.startswith("Dask scheduler tcp://127.0.0.1:")
    a = read_rows(two_workers.out_dir / "runs.csv")
    b = read_rows(tmp_path / "dask" / "runs.csv")
    assert without_timing(a) == without_timing(b)
