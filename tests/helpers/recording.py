"""A scenario run whose planner keeps, every step, the snapshot it was given, the state it
chose and its behaviour scene; with the run's trajectory rows and one vehicle's track."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cosim.sim.runner import default_planner_factory, run_scenario
from cosim.sim.scenario import apply_overrides, load_scenario
from overtake import behaviour
from overtake.config import PlannerConfig
from overtake.snapshot import Snapshot


@dataclass
class RecordingPlanner:
    """The real planner, keeping every snapshot, the state it chose and its scene."""

    inner: Any
    snapshots: list[Snapshot] = field(default_factory=list)
    states: list[str] = field(default_factory=list)
    scenes: list[behaviour.Scene] = field(default_factory=list)

    def step(self, snapshot: Snapshot, **kwargs: Any) -> Any:
        plan = self.inner.step(snapshot, **kwargs)
        self.snapshots.append(snapshot)
        self.states.append(str(plan.maneuver.value))
        self.scenes.append(self.inner._scene)
        return plan

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def run_recorded(scenario_path: Path, out: Path, track_id: str, overrides: list[str]
                 ) -> tuple[dict, RecordingPlanner, list[dict], dict[float, tuple[float, float]]]:
    """The summary, the recording planner, trajectory.csv's rows and ``track_id``'s (x, y)
    by time from vehicles.csv (the world's view of it, seen or not)."""
    scenario = apply_overrides(load_scenario(scenario_path), overrides)
    made: list[RecordingPlanner] = []

    def factory(config: PlannerConfig) -> RecordingPlanner:
        made.append(RecordingPlanner(default_planner_factory(config)))
        return made[0]

    summary = run_scenario(scenario, out_dir=out, planner_factory=factory).to_dict()
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(out / "vehicles.csv", newline="") as f:
        track = {float(r["time_s"]): (float(r["x_m"]), float(r["y_m"]))
                 for r in csv.DictReader(f) if r["id"] == track_id}
    return summary, made[0], rows, track
