"""Shared fixtures. The tests are a package (tests/__init__.py), so helpers import as
``tests.helpers.*`` from the repository root, which pytest puts on sys.path."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from cosim.sim.scenario import Scenario

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The checkout's root (where pyproject.toml is)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def shipped_dir(repo_root: Path) -> Path:
    """The repository's sumo_scenarios/: the scenario, sweep and campaign files shipped."""
    return repo_root / "sumo_scenarios"


@pytest.fixture(scope="session")
def paper_scenario_path() -> Path:
    """The paper scenario the CLI runs by default (the packaged copy of the shipped file)."""
    from cosim.sim.scenario import default_scenario_path  # tests/overtake need no cosim

    return default_scenario_path()


@pytest.fixture(scope="session")
def paper_scenario(paper_scenario_path: Path) -> Scenario:
    """The paper scenario, loaded (a frozen tree: overrides return a new one)."""
    from cosim.sim.scenario import load_scenario

    return load_scenario(paper_scenario_path)
