"""The randomized safety campaign: reproducible samples, validation, a tiny real campaign."""

import csv
from dataclasses import replace
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.sim.scenario import load_scenario
from cosim.studies.campaign import (
    NEAR_MISS_GAP_M,
    NEAR_MISS_TTC_S,
    draw_samples,
    load_campaign_spec,
    report,
    run_campaign,
    write_samples,
)

SHIPPED = Path(__file__).resolve().parents[3] / "sumo_scenarios"


def _spec(tmp_path: Path, samples: int = 2, seed: int = 0, extra: str = "") -> Path:
    p = tmp_path / "campaign.toml"
    p.write_text(f'base = "{SHIPPED / "campaign_base.toml"}"\nsamples = {samples}\n'
                 f'seed = {seed}\n[variants]\nplanner = ["scenario.duration_s=6"]\n'
                 'no_abort = ["scenario.duration_s=6", "planner.abort=false"]\n[sample]\n'
                 '"lead.speed" = [4.0, 8.0]\n'
                 '"ego.desired_speed" = { offset_from = "lead.speed", range = [3.0, 5.0] }\n'
                 '"oncoming.flow_veh_per_hour" = [100.0, 600.0]\n' + extra)
    return p


def test_samples_are_reproducible_from_the_seed_and_respect_their_ranges(tmp_path):
    a = draw_samples(load_campaign_spec(_spec(tmp_path, samples=50, seed=3)))
    b = draw_samples(load_campaign_spec(_spec(tmp_path, samples=50, seed=3)))
    c = draw_samples(load_campaign_spec(_spec(tmp_path, samples=50, seed=4)))
    assert a == b and a != c
    for s in a:
        assert 4.0 <= s["lead.speed"] <= 8.0
        assert s["lead.speed"] + 3.0 <= s["ego.desired_speed"] <= s["lead.speed"] + 5.0
        assert 100.0 <= s["oncoming.flow_veh_per_hour"] <= 600.0


def test_an_unknown_sample_key_is_rejected_before_anything_is_written(tmp_path, capsys):
    spec = _spec(tmp_path, extra='"lead.sped" = [1.0, 2.0]\n')
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "lead.sped" in err
    assert not out.exists()


@pytest.mark.sumo
def test_a_tiny_campaign_runs_every_sample_under_every_variant_with_the_same_seed(
        tmp_path, monkeypatch):
    # --out relative to the working directory, as the README's example has it (the generated
    # sweep spec once named its samples relative to that, and the sweep read them relative
    # to itself: out/out/samples)
    monkeypatch.chdir(tmp_path)
    out = Path("out")
    reports, result = run_campaign(_spec(tmp_path), out, workers=2, progress=False)
    assert result.n_errors == 0
    assert [r.variant for r in reports] == ["planner", "no_abort"]
    assert all(r.runs == 2 and r.errors == 0 for r in reports)
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    seeds = {row["scenario"]: row["seed"] for row in rows}
    assert seeds["planner__0000"] == seeds["no_abort__0000"] == "0"
    assert seeds["planner__0001"] == seeds["no_abort__0001"] == "1"
    with (out / "campaign.csv").open() as f:
        table = list(csv.DictReader(f))
    assert {row["variant"] for row in table} == {"planner", "no_abort"}
    assert "collisions_at_fault" in table[0]
    assert (out / "campaign.md").read_text().startswith("| variant |")


def test_a_near_miss_is_a_run_without_contact_that_came_closer_than_the_thresholds(tmp_path):
    runs = tmp_path / "runs.csv"
    rows = [  # scenario, status, collisions, min_ttc_oncoming_s, min_distance_m
        ("a__0", "ok", 0, NEAR_MISS_TTC_S - 0.1, 2.0),  # near miss by TTC
        ("a__1", "ok", 0, "", NEAR_MISS_GAP_M - 0.05),  # by gap, no oncoming car met
        ("a__2", "ok", 0, NEAR_MISS_TTC_S + 0.1, NEAR_MISS_GAP_M + 0.05),  # clear
        ("a__3", "ok", 1, 0.0, 0.0),  # a collision, not a near miss
        ("a__4", "error", 0, 0.1, 0.1),  # a failed run counts for nothing
        ("b__0", "ok", 0, 0.5, 0.1),
    ]
    with runs.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "status", "collisions", "min_ttc_oncoming_s", "min_distance_m"])
        w.writerows(rows)
    a, b = report(runs, ["a", "b"])
    assert (a.runs, a.errors, a.near_misses, a.runs_with_collision) == (5, 1, 2, 1)
    assert b.near_misses == 1


def test_the_dynamic_plant_campaign_draws_the_same_samples_as_the_safety_campaign():
    kinematic = load_campaign_spec(SHIPPED / "safety_campaign.toml")
    dynamic = load_campaign_spec(SHIPPED / "safety_campaign_dynamic.toml")
    assert draw_samples(kinematic) == draw_samples(dynamic)
    for _, overrides in dynamic.variants:
        assert "ego.plant=dynamic" in overrides


def test_the_curved_road_campaign_samples_scenarios_on_the_winding_road(tmp_path: Path):
    """curvy_campaign.toml: every sample is a scenario on the shipped winding road, the same
    sample under every variant (only the variant's keys differ), and its geometric variant
    plans by sight lines past a roadside 4 m out."""
    spec = load_campaign_spec(SHIPPED / "curvy_campaign.toml")
    assert spec.samples == 150 and [v for v, _ in spec.variants] == [
        "planner", "no_abort", "geometric"]
    spec = replace(spec, samples=2)
    paths = write_samples(spec, tmp_path)
    scenarios = {p.stem: load_scenario(p) for p in paths}
    assert len(scenarios) == 6
    for i in ("0000", "0001"):
        planner, no_abort, geometric = (scenarios[f"{v}__{i}"]
                                        for v in ("planner", "no_abort", "geometric"))
        assert planner.scenario.net_file.name == "curvy_road.net.xml"
        assert not planner.net_info().road.straight
        assert (planner.lead.speed_mps, planner.oncoming.flow_veh_per_hour) == (
            no_abort.lead.speed_mps, no_abort.oncoming.flow_veh_per_hour)
        assert planner.planner.abort and not no_abort.planner.abort
        assert (planner.perception.model, geometric.perception.model) == ("range", "geometric")
        assert geometric.perception.roadside_offset_m == 4.0
        assert 3.0 <= planner.ego.desired_speed_mps - planner.lead.speed_mps <= 7.0
