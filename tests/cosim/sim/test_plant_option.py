"""``ego.plant`` in scenario files and ``--set``: "kinematic" (default) or "dynamic"."""

from __future__ import annotations

import pytest

from cosim.sim.scenario import Scenario, ScenarioError, apply_overrides


def test_the_plant_is_kinematic_unless_asked(paper_scenario: Scenario) -> None:
    assert paper_scenario.ego.plant == "kinematic"
    assert apply_overrides(paper_scenario, ["ego.plant=dynamic"]).ego.plant == "dynamic"
    assert apply_overrides(paper_scenario, ['ego.plant="dynamic"']).ego.plant == "dynamic"
    assert apply_overrides(paper_scenario, ["ego.plant=dynamic"]).to_dict()["ego"]["plant"] \
        == "dynamic"


def test_a_bad_plant_is_refused_by_key(paper_scenario: Scenario) -> None:
    with pytest.raises(ScenarioError, match=r"ego\.plant: expected one of \['kinematic', "
                                            r"'dynamic'\]"):
        apply_overrides(paper_scenario, ["ego.plant=pacejka"])
    with pytest.raises(ScenarioError, match=r"ego\.plant") as exc:
        apply_overrides(paper_scenario, ["ego.driver=sumo", "ego.plant=dynamic"])
    assert exc.value.key == "ego.plant"
    # the default plant with SUMO's driver is fine (nothing to apply)
    assert apply_overrides(paper_scenario, ["ego.driver=sumo"]).ego.plant == "kinematic"
