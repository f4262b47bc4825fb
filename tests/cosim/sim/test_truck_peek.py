"""Peeking past a truck end to end (sumo_scenarios/truck_peek.toml, geometric perception): at
F's 1.5 s headway the truck's shadow leaves ~90 m of the opposite lane in sight and the ego
never passes; peeking (towards the centre line, a 2 s headway) the sight grows several-fold,
the ego starts a pass judged abortable against an unseen car at the end of that sight, and
completes it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from overtake import behaviour
from overtake.snapshot import Snapshot
from tests.helpers.recording import RecordingPlanner, run_recorded

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

HIDDEN = "hidden"  # the oncoming car's id in the scenario
OFF = ("planner.behaviour.peek_offset_m=0", "planner.behaviour.peek_headway_s=0")


def _run(shipped_dir: Path, out: Path, *overrides: str
         ) -> tuple[dict, RecordingPlanner, list[dict], dict[float, tuple[float, float]]]:
    return run_recorded(shipped_dir / "truck_peek.toml", out, HIDDEN,
                        ["scenario.duration_s=20", *overrides])


@pytest.fixture(scope="module")
def peeking(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path):
    return _run(shipped_dir, tmp_path_factory.mktemp("peek"))


@pytest.fixture(scope="module")
def not_peeking(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path):
    return _run(shipped_dir, tmp_path_factory.mktemp("no_peek"), *OFF)


def _runs(states: list[str]) -> list[str]:
    return [s for k, s in enumerate(states) if k == 0 or states[k - 1] != s]


def _d(snap: Snapshot) -> float:
    return snap.road.to_road_point(snap.ego.x_m, snap.ego.y_m)[1]


def test_without_peeking_the_truck_leaves_no_pass(not_peeking) -> None:
    summary, rec, rows, _ = not_peeking
    assert summary["collisions"] == 0
    assert _runs(rec.states) == ["L", "F"]
    settled = [float(r["sight_m"]) for r in rows if float(r["time_s"]) >= 12.0]
    assert max(settled) < 100.0  # the truck's shadow from the lane centre
    lane_d = rec.snapshots[0].road.ego_lane_center_d
    assert all(abs(_d(s) - lane_d) < 0.1 for s in rec.snapshots)  # no peek


def test_peeking_widens_the_sight_and_the_ego_passes(peeking, not_peeking) -> None:
    summary, rec, rows, hidden = peeking
    _, _, rows_off, _ = not_peeking
    assert summary["collisions"] == 0 and summary["sumo_collisions"]["ego"] == 0
    assert _runs(rec.states) == ["L", "F", "O", "L"]
    assert summary["aborts"] == 0 and summary["overtakes_completed"] == 1
    first_o = rec.states.index("O")
    # the sight the pass started with, against the one at the same time without peeking
    sight_on = float(rows[first_o]["sight_m"])
    sight_off = float(rows_off[first_o]["sight_m"])
    assert sight_on > 3.0 * sight_off
    # the ego had moved towards the centre line, its footprint inside its own lane
    road = rec.snapshots[0].road
    veh, b = rec.inner.config.vehicle, rec.inner.config.behaviour
    f_steps = [k for k, s in enumerate(rec.states) if s == "F"]
    assert _d(rec.snapshots[first_o]) > road.ego_lane_center_d + 0.6
    for k in f_steps:
        ego_left_m = _d(rec.snapshots[k]) + 0.5 * veh.width_m
        assert ego_left_m <= road.centre_line_d + b.lane_tolerance_m
        assert ego_left_m < road.centre_line_d  # not even on the line
    # the pass was started abortable against an unseen car at the end of the peeked sight,
    # and the real car was beyond it, within the sensor's range: the truck hid it
    snap, scene = rec.snapshots[first_o], rec.scenes[first_o]
    assert not any(v.vehicle_id == HIDDEN for v in snap.vehicles)
    assert scene.visibility_m == pytest.approx(
        snap.sight_distance_m + 0.5 * b.unseen_oncoming_length_m)
    assert behaviour._abortable_throughout(scene, veh, b)
    hx, hy = hidden[round(snap.time_s, 4)]
    s_ego = road.to_road_point(snap.ego.x_m, snap.ego.y_m)[0]
    assert road.to_road_point(hx, hy)[0] - s_ego > snap.sight_distance_m
    assert math.hypot(hx - snap.ego.x_m, hy - snap.ego.y_m) < snap.visibility_m
    # it came into view during the pass, which went on (sigma_4 found it far enough)
    first_seen = next(k for k, s in enumerate(rec.snapshots)
                      if any(v.vehicle_id == HIDDEN for v in s.vehicles))
    assert first_o < first_seen and rec.states[first_seen] == "O"
