"""The randomized safety campaign: reproducible samples, validation, a tiny real campaign."""

import csv
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.studies.campaign import draw_samples, load_campaign_spec, run_campaign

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
def test_a_tiny_campaign_runs_every_sample_under_every_variant_with_the_same_seed(tmp_path):
    out = tmp_path / "out"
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
