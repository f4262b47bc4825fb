"""What the behaviour layer computes once and reuses (overtake.behaviour): a value kept for a
scene must be the one its inputs give, and change when they do."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from overtake import behaviour
from overtake.behaviour import (
    EgoRoadState,
    beside_offset_m,
    build_scene,
    peek_wanted,
    remaining_pass_time_s,
)
from overtake.config import BehaviourParams, RiskMapParams, VehicleParams
from overtake.fsm import Maneuver
from overtake.geometry import RoadVehicle, obstacle_shape
from overtake.snapshot import Direction, Road

ROAD = Road(0.0, 0.0, 0.0, 3.5)
VEH = VehicleParams()
RISK = RiskMapParams()
B = replace(BehaviourParams(), desired_speed_mps=25.0)
F, O = Maneuver.FOLLOW, Maneuver.OVERTAKE
TRUCK = RoadVehicle("truck", 200.0, -1.75, 0.0, 15.0, 16.5, 2.55, Direction.SAME)


def _scene(ego: EgoRoadState, visibility_m: float = math.inf, state: Maneuver = F,
           lead: RoadVehicle = TRUCK) -> behaviour.Scene:
    return build_scene(state, lead.vehicle_id, ego, ROAD, (lead,), VEH, RISK,
                       visibility_m=visibility_m, b=B)


def test_the_remaining_pass_time_kept_for_a_scene_follows_the_parameters_asked_with():
    scene = _scene(EgoRoadState(170.0, -1.75, 0.0, 15.0))
    first = remaining_pass_time_s(scene, VEH, B)
    slower = replace(B, desired_speed_mps=20.0)  # a lower pass speed: a longer pass
    assert remaining_pass_time_s(scene, VEH, slower) > first
    gentle = replace(VEH, lat_accel_max_mps2=1.0)  # a slower merge back
    assert remaining_pass_time_s(scene, gentle, B) > first
    # asked again with the first parameters: the first answer, as a fresh scene gives it
    assert remaining_pass_time_s(scene, VEH, B) == first
    fresh = _scene(EgoRoadState(170.0, -1.75, 0.0, 15.0))
    assert remaining_pass_time_s(fresh, VEH, B) == first
    # a scene replaced with another ego (replace copies no kept values): its own time
    ahead = replace(scene, ego=EgoRoadState(185.0, -1.75, 0.0, 15.0))
    assert remaining_pass_time_s(ahead, VEH, B) < first
    # and the pass speed cap, which the planner sets by replace after build_scene
    capped = replace(scene, pass_speed_cap_mps=18.0)
    assert remaining_pass_time_s(capped, VEH, B) > first


def test_the_offset_beside_the_lead_kept_for_a_scene_is_that_scenes():
    scene = _scene(EgoRoadState(190.0, 0.0, 0.0, 20.0), state=O)
    before = beside_offset_m(scene)
    assert before == beside_offset_m(scene)  # kept: the same
    wider = replace(TRUCK, width_m=3.0)
    moved = replace(scene, lead=wider, lead_shape=obstacle_shape(wider, 20.0, VEH, RISK))
    assert beside_offset_m(moved) == pytest.approx(before + 0.5 * RISK.polygon_inflation * 0.45)
    assert beside_offset_m(scene) == before


@pytest.mark.parametrize("speed_mps", [12.0, 15.0])
def test_one_walk_along_the_pass_answers_as_one_walk_per_sight_distance(speed_mps):
    """``peek_wanted`` asks ``_abortable`` about two sight distances in one walk; each
    answer must be the one a walk with that sight alone gives, over short to long sights
    (the short ones fail early in the walk, the long ones only near its end, or never)."""
    lead = replace(TRUCK, v_mps=speed_mps)
    ego = EgoRoadState(200.0 - 8.25 - 24.5 - 0.5 * VEH.length_m, -1.75, 0.0, speed_mps)
    sights = [60.0 + 20.0 * k for k in range(25)] + [math.inf]
    alone = {v: behaviour._abortable_throughout(_scene(ego, v, lead=lead), VEH, B)
             for v in sights}
    assert not all(alone.values()) and any(alone.values())  # both answers occur
    for near in sights:
        for far in sights:
            scene = _scene(ego, near, lead=lead)
            assert behaviour._abortable(scene, VEH, B, (near, far)) == (alone[near],
                                                                      alone[far])
            # and peek_wanted is "not abortable with this sight, abortable with that one"
            assert peek_wanted(scene, far, VEH, B) == (
                near < far and not alone[near] and alone[far])


def _progress_reference_s(width_m, moved_m, v_mps, acc_max_mps2, wheelbase_m, delta_max_rad,
                          steer_rate_radps):
    """The lane change's sampled profile as first written (np.linspace, np.where,
    np.concatenate), which ``behaviour._progress_time_s`` computes without their wrappers."""
    curv = v_mps * v_mps / wheelbase_m
    acc = min(acc_max_mps2, curv * math.tan(delta_max_rad))
    jerk = curv * steer_rate_radps
    w_peak = 0.5 * acc * (-acc / jerk + math.sqrt((acc / jerk) ** 2 + 4.0 * width_m / acc))
    if w_peak >= acc * acc / jerk:
        t_jerk, t_hold = acc / jerk, w_peak / acc - acc / jerk
    else:
        t_jerk, t_hold = math.sqrt(w_peak / jerk), 0.0
        acc = jerk * t_jerk
    half = 2.0 * t_jerk + t_hold
    t = np.linspace(0.0, 2.0 * half, 801)
    tau = np.where(t <= half, t, t - half)
    a = np.minimum(np.minimum(jerk * tau, acc), jerk * np.maximum(half - tau, 0.0))
    a = np.where(t <= half, a, -a)
    dt = t[1] - t[0]
    w = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
    y *= width_m / y[-1]
    return float(np.interp(moved_m, y, t))


def test_the_lane_change_profile_is_the_sampled_one_to_the_bit():
    """Every miss of its cache computes the profile anew: the same floats as the plain
    numpy formulation, over slow and fast moves, narrow and wide ones, and both the
    trapezoidal (peak acceleration reached) and the triangular profile."""
    rng = np.random.default_rng(5)
    for _ in range(400):
        width = float(rng.uniform(0.05, 7.0))
        args = (width, float(rng.uniform(0.0, width)), float(rng.uniform(0.2, 40.0)),
                float(rng.uniform(0.5, 9.0)), float(rng.uniform(2.0, 4.0)),
                float(rng.uniform(0.2, 0.7)), float(rng.uniform(0.05, 1.0)))
        assert behaviour._progress_time_s.__wrapped__(*args) == _progress_reference_s(*args)


def test_the_nearest_vehicle_ahead_in_the_lane_is_the_first_of_the_nearest():
    def car(vid: str, s: float, d: float = -1.75, direction: Direction = Direction.SAME):
        return RoadVehicle(vid, s, d, 0.0, 10.0, 4.5, 1.8, direction)

    ego = EgoRoadState(100.0, -1.75, 0.0, 10.0)
    cars = (car("behind", 90.0), car("far", 160.0), car("twin_a", 130.0),
            car("opposite_lane", 110.0, 1.75), car("oncoming", 105.0, -1.75, Direction.ONCOMING),
            car("twin_b", 130.0), car("off_road", 101.0, -3.6))
    assert behaviour.nearest_ahead_in_lane(ego, cars, ROAD).vehicle_id == "twin_a"
    assert behaviour.nearest_ahead_in_lane(ego, cars[::-1], ROAD).vehicle_id == "twin_b"
    assert behaviour.nearest_ahead_in_lane(replace(ego, s_m=170.0), cars, ROAD) is None
    # on the lane's edges (the centre line, the right edge) still in it
    edges = (car("on_centre_line", 140.0, 0.0), car("on_right_edge", 150.0, -3.5))
    assert behaviour.nearest_ahead_in_lane(ego, edges, ROAD).vehicle_id == "on_centre_line"
    assert behaviour.nearest_ahead_in_lane(ego, edges[1:], ROAD).vehicle_id == "on_right_edge"


def test_sigma_4_skips_the_fall_back_only_where_it_decides_nothing():
    """``_collision_predicted`` leaves the fall back's times out when no conflict is possible
    whatever they are: its answer must be the full rule's, over a pass with and without a
    visibility limit and with an oncoming car near and far."""
    lead = replace(TRUCK, length_m=4.5, width_m=1.8, v_mps=10.0)
    answers = set()
    for k in range(60):
        ego = EgoRoadState(170.0 + k, -1.75 + min(k, 20) * 0.15, 0.0, 13.0, -1.0)
        for visibility in (math.inf, 250.0, 120.0):
            for gap in (None, 400.0, 150.0, 60.0):
                cars = (lead,) if gap is None else (lead, RoadVehicle(
                    "car", ego.s_m + gap, 1.75, math.pi, 20.0, 4.5, 1.8, Direction.ONCOMING))
                scene = build_scene(O, "truck", ego, ROAD, cars, VEH, RISK,
                                    visibility_m=visibility, b=B, target_id="truck")
                t_c, t_unseen, t_f, t_f_next = behaviour._unseen_terms(scene, VEH, B)
                seen = behaviour.meeting_time_s(scene, VEH) < t_c + B.abort_margin_s
                unseen = t_c > t_unseen and t_f_next > t_unseen
                full = (seen or unseen) and t_f <= t_c
                assert behaviour._collision_predicted(scene, VEH, B) == full
                answers.add(full)
    assert answers == {True, False}
