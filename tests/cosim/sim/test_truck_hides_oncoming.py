"""perception.model = "geometric" end to end (sumo_scenarios/truck_hides_oncoming.toml): a
16.5 m truck hides an oncoming car until the ego pulls out; the pass the ego starts is
abortable against an unseen car just beyond the sight it has, and it aborts when the car
comes into view."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from overtake.snapshot import Snapshot
from tests.helpers.recording import RecordingPlanner, run_recorded

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

HIDDEN = "hidden"  # the oncoming car's id in the scenario


def _run(shipped_dir: Path, out: Path, *overrides: str
         ) -> tuple[dict, RecordingPlanner, list[dict], dict[float, tuple[float, float]]]:
    return run_recorded(shipped_dir / "truck_hides_oncoming.toml", out, HIDDEN,
                        ["scenario.duration_s=14", *overrides])


@pytest.fixture(scope="module")
def geometric(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path):
    return _run(shipped_dir, tmp_path_factory.mktemp("geometric"))


@pytest.fixture(scope="module")
def by_range(tmp_path_factory: pytest.TempPathFactory, shipped_dir: Path):
    return _run(shipped_dir, tmp_path_factory.mktemp("range"), "perception.model=range")


def _sees(snap: Snapshot, vid: str) -> bool:
    return any(v.vehicle_id == vid for v in snap.vehicles)


def test_the_truck_hides_the_car_until_the_ego_pulls_out(geometric) -> None:
    summary, rec, _, hidden = geometric
    assert summary["collisions"] == 0 and summary["sumo_collisions"]["ego"] == 0
    snaps, states = rec.snapshots, rec.states
    first_o = states.index("O")
    first_seen = next(k for k, s in enumerate(snaps) if _sees(s, HIDDEN))
    assert first_o < first_seen  # the pass was started with the car out of sight
    road = snaps[0].road
    lane_d = road.ego_lane_center_d
    ego_d_seen = road.to_road_point(snaps[first_seen].ego.x_m, snaps[first_seen].ego.y_m)[1]
    # ... in sight only once the ego is moving out from behind the truck, not before
    for k in range(first_o, first_seen):
        d = road.to_road_point(snaps[k].ego.x_m, snaps[k].ego.y_m)[1]
        assert d < ego_d_seen
    assert ego_d_seen > lane_d + 0.1
    # the car was within the sensor's range all along: only the truck hid it
    for snap in snaps[:first_seen]:
        hx, hy = hidden[round(snap.time_s, 4)]
        assert math.hypot(hx - snap.ego.x_m, hy - snap.ego.y_m) < snap.visibility_m
    # sigma_4 answers at once: the step that sees it aborts, and the ego falls back behind
    # the truck (F), in its lane, well before the car arrives
    assert states[first_seen] == "A"
    assert "F" in states[first_seen:]
    assert set(states[first_o:first_seen]) == {"O"}
    # it came into view as soon as the ego began to move left, before its footprint
    # reached the centre line: one abort, nothing completed
    assert summary["aborts"] == 1 and summary["overtakes_completed"] == 0


def test_the_pass_started_with_the_sight_it_had(geometric) -> None:
    """At the start of the pass the sight down the opposite lane was the truck's shadow
    (far shorter than range_m), the hidden car beyond it, and the planner placed its unseen
    car at that sight, not at range_m."""
    _, rec, rows, hidden = geometric
    first_o = rec.states.index("O")
    snap = rec.snapshots[first_o]
    assert snap.sight_distance_m < 0.7 * snap.visibility_m
    # the planner's scene puts the unseen car's near end at the end of the sight
    unseen_length_m = rec.inner.config.behaviour.unseen_oncoming_length_m
    assert rec.scenes[first_o].visibility_m == pytest.approx(
        snap.sight_distance_m + 0.5 * unseen_length_m)
    # ... and the car really was beyond it (its near end; the sight is measured from the
    # ego's centre along the road)
    road = snap.road
    s_ego = road.to_road_point(snap.ego.x_m, snap.ego.y_m)[0]
    s_hidden = road.to_road_point(*hidden[round(snap.time_s, 4)])[0]
    assert s_hidden - 0.5 * unseen_length_m - s_ego > snap.sight_distance_m
    # the sight recorded every step is the one the planner was given
    sight_col = [float(r["sight_m"]) for r in rows]
    assert sight_col == [s.sight_distance_m for s in rec.snapshots]
    assert min(sight_col) < 200.0 < max(sight_col)


def test_seen_through_the_truck_by_range_the_pass_waits(by_range) -> None:
    summary, rec, rows, _ = by_range
    assert summary["collisions"] == 0
    assert _sees(rec.snapshots[0], HIDDEN)  # in range from the start, seen through the truck
    assert "O" not in rec.states  # the car is still ahead at 14 s: no pass
    assert all(float(r["sight_m"]) == 600.0 for r in rows)
