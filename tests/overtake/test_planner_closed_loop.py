"""Closed loop without SUMO: the planner drives the numpy bicycle among constant-speed cars."""

from dataclasses import replace

import numpy as np
import pytest

from overtake.config import PlannerConfig
from overtake.planner import Planner
from overtake.snapshot import Direction
from tests.helpers.closed_loop import MovingVehicle, run_closed_loop


def _lead() -> MovingVehicle:
    return MovingVehicle("lead", 60.0, -1.75, 5.0, Direction.SAME)


def _inputs_within_bounds(rec, planner) -> bool:
    v = planner.config.vehicle
    a = np.array([p.accel_mps2 for p in rec.plans])
    d = np.array([p.steer_rad for p in rec.plans])
    return bool((a >= v.a_min_mps2 - 1e-6).all() and (a <= v.a_max_mps2 + 1e-6).all()
                and (np.abs(d) <= v.delta_max_rad + 1e-6).all())


@pytest.fixture(scope="module")
def plain_pass():
    planner = Planner()
    return planner, run_closed_loop(planner, [_lead()], duration_s=25.0)


@pytest.fixture(scope="module")
def interrupted_pass():
    planner = Planner()
    oncoming = MovingVehicle("onc", 400.0, 1.75, 15.0, Direction.ONCOMING, visible_from_s=12.0)
    return planner, run_closed_loop(planner, [_lead(), oncoming], duration_s=30.0)


def test_behind_a_slower_lead_the_ego_follows_overtakes_and_keeps_its_lane(plain_pass):
    planner, rec = plain_pass
    assert rec.maneuvers == ["L", "F", "O", "L"]
    assert rec.overlaps == 0 and rec.min_gap_m > 0.1
    assert _inputs_within_bounds(rec, planner)
    assert all(p.nmpc.ok for p in rec.plans)
    # the pass ends ahead of the lead, back on the lane centre at the set speed
    final = rec.states[-1]
    assert final[0] > 60.0 + 5.0 * 25.0 + 10.0
    assert abs(final[1] + 1.75) < 0.1 and abs(final[3] - 10.0) < 0.2


def test_the_pass_intrudes_only_partly_into_the_opposite_lane(plain_pass):
    planner, rec = plain_pass
    half_w = planner.config.vehicle.width_m / 2
    max_left_edge = max(x[1] + half_w for x in rec.states)
    assert 0.0 < max_left_edge < 3.5  # crosses the centre line but not to the far edge


def test_an_oncoming_car_appearing_mid_pass_makes_the_ego_abort_and_merge_back(interrupted_pass):
    planner, rec = interrupted_pass
    assert rec.maneuvers[:5] == ["L", "F", "O", "A", "F"]
    assert rec.overlaps == 0 and rec.min_gap_m > 0.1
    assert _inputs_within_bounds(rec, planner)
    # the abort is triggered by perception: only once the oncoming car is visible
    assert rec.first_time("A") >= 12.0
    abort = next(p for p in rec.plans if p.maneuver.value == "A")
    assert "sigma_4" in abort.events


def test_after_the_abort_the_ego_retries_and_completes_the_pass(interrupted_pass):
    _, rec = interrupted_pass
    assert rec.maneuvers == ["L", "F", "O", "A", "F", "O", "L"]


def test_without_abort_the_ego_never_enters_the_abort_state():
    cfg = PlannerConfig()
    cfg = replace(cfg, behaviour=replace(cfg.behaviour, abort=False))
    planner = Planner(cfg)
    oncoming = MovingVehicle("onc", 400.0, 1.75, 15.0, Direction.ONCOMING, visible_from_s=12.0)
    rec = run_closed_loop(planner, [_lead(), oncoming], duration_s=18.0)
    assert "A" not in rec.maneuvers


def test_the_full_lane_change_ablation_drives_to_the_opposite_lane_centre(plain_pass):
    _, minimal = plain_pass
    cfg = PlannerConfig()
    cfg = replace(cfg, behaviour=replace(cfg.behaviour, full_lane_change=True))
    rec = run_closed_loop(Planner(cfg), [_lead()], duration_s=25.0)
    assert rec.maneuvers == ["L", "F", "O", "L"]
    assert rec.overlaps == 0
    full_d = max(x[1] for x in rec.states)
    minimal_d = max(x[1] for x in minimal.states)
    assert abs(full_d - 1.75) < 0.2  # opposite lane centre
    # the paper's pass intrudes less (measured with the motion limits: max d 1.32 m against
    # 1.86 m; 0.7 m less before the limits, whose slower lateral moves overshoot more)
    assert minimal_d < full_d - 0.4
