"""docs/results.md sections from (small) real runs and a synthetic comparison table."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.figures import report
from cosim.sim.runner import run_scenario
from cosim.sim.scenario import apply_overrides, default_scenario_path, from_dict, load_scenario
from cosim.studies.compare import VARIANT_NAMES, compare_rows, markdown_table
from tests.helpers import compare_hooks as hooks


def _table_ok(text: str) -> None:
    """Every Markdown table row has as many cells as its header (no stray pipes)."""
    rows = [line for line in text.splitlines() if line.startswith("|")]
    assert rows
    widths = {len(re.split(r"(?<!\\)\|", line)) for line in rows}
    assert len(widths) == 1, widths


def _compare_rows() -> list[dict]:
    rows = []
    for variant, overrides in zip(VARIANT_NAMES, ([], ["planner.abort=false"],
                                                  ["planner.intermediate_reference=false"],
                                                  ["planner.full_lane_change=true"],
                                                  ["ego.plant=dynamic"],
                                                  ["ego.driver=sumo"])):
        for flow in (0, 400):
            sc = apply_overrides(from_dict({"oncoming": {"flow_veh_per_hour": flow}}),
                                 overrides)
            for seed in (0, 1):
                summary = hooks.fake_variant_run(sc, seed)
                flat = {k: v for k, v in summary.items() if not isinstance(v, (dict, list))}
                rows.append({"variant": variant, "oncoming.flow_veh_per_hour": flow,
                             "status": "ok", **flat})
    return compare_rows(rows, ["oncoming.flow_veh_per_hour"])


def test_compare_markdown_is_a_well_formed_table() -> None:
    table = markdown_table(_compare_rows(), ["oncoming.flow_veh_per_hour"])
    _table_ok(table)
    assert "nan" not in table


@pytest.mark.sumo
def test_sections_quote_the_measured_numbers(tmp_path: Path) -> None:
    paper_sc = apply_overrides(load_scenario(default_scenario_path()),
                               ["scenario.duration_s=14"])
    paper = run_scenario(paper_sc, out_dir=tmp_path / "paper").to_dict()
    sumo = run_scenario(apply_overrides(paper_sc, ["ego.driver=sumo"]),
                        out_dir=tmp_path / "sumo").to_dict()
    dyn = run_scenario(apply_overrides(paper_sc, ["ego.plant=dynamic"]),
                       out_dir=tmp_path / "dynamic").to_dict()
    speed = [report.SpeedRow(5.0, 10.0, paper, tmp_path / "paper")]
    text = "\n".join(report._paper_section(paper, sumo, dyn) + report._speed_section(speed)
                     + report._differences_section(paper, tmp_path / "paper",
                                                   tmp_path / "sumo", speed, _compare_rows(),
                                                   dyn))
    _table_ok("\n".join(line for line in text.splitlines() if "manoeuvre starts" in line
                        or line.startswith("| F") or line.startswith("| O")))
    _table_ok("\n".join(line for line in text.splitlines() if line.startswith("| 5")
                        or "lead [m/s]" in line))
    first_o = next(m["t_start"] for m in paper["maneuvers"] if m["state"] == "O")
    assert f"| O | 9.9 s | {first_o:.1f} s |" in text  # the paper's time beside the run's
    assert f"{paper['max_lat_accel_mps2']:.1f} m/s² lateral" in text
    assert f"max steering rate {paper['max_steer_rate_radps']:.2f} rad/s" in text
    assert f"peak tyre utilisation {dyn['peak_tyre_utilisation']:.2f}" in text
    assert "nan" not in text and "None" not in text


def test_report_bad_out_is_exit_2(tmp_path: Path, capsys) -> None:
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    assert main(["report", "--out", str(not_a_dir), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --out") and err.count("\n") == 1
