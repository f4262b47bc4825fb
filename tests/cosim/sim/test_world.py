"""The SUMO world: net coordinates, ego placement, insertion, speeds, flows, perception."""

from __future__ import annotations

import math
from typing import Any

import pytest

from cosim.sim.scenario import Scenario, from_dict, lead_start_s_m
from cosim.sim.sumo_world import SumoWorld
from cosim.sim.world import WorldState, perceive
from overtake.config import VehicleParams
from overtake.snapshot import Direction, PerceivedVehicle, Road

PARAMS = VehicleParams()


def _scenario(**sections: Any) -> Scenario:
    raw: dict[str, Any] = {"scenario": {"duration_s": 30.0}, "lead": {"enabled": False}}
    raw.update(sections)
    return from_dict(raw)


def _by_id(ws: WorldState) -> dict[str, PerceivedVehicle]:
    return {v.vehicle_id: v for v in ws.vehicles}


def test_perceive_keeps_vehicles_within_range() -> None:
    road = Road(0.0, 0.0, 0.0)
    cars = tuple(
        PerceivedVehicle(f"c{d}", 100.0 + d, 1.75, math.pi, 10.0, 4.5, 1.8, Direction.ONCOMING)
        for d in (-200, -149, 0, 149, 151)
    )
    ws = WorldState(0.0, road, cars, None, "eastbound", ())
    seen = perceive(ws, (100.0, -1.75), 150.0)
    # centre distance: hypot(d, 3.5); 149 m ahead is 149.04 m away
    assert [v.vehicle_id for v in seen] == ["c-149", "c0", "c149"]
    assert perceive(ws, (100.0, -1.75), 1.0) == ()


@pytest.mark.sumo
def test_lane_coordinates_in_running_sumo() -> None:
    with SumoWorld(_scenario(), PARAMS) as world:
        shapes = world.lane_shapes()
        road = world.read().road
    assert shapes == {
        "eastbound_0": ((0.0, -1.75), (3000.0, -1.75)),
        "westbound_0": ((3000.0, 1.75), (0.0, 1.75)),
    }
    assert (road.origin_x_m, road.origin_y_m, road.heading_rad, road.lane_width_m) == (
        0.0, 0.0, 0.0, 3.5)


@pytest.mark.sumo
def test_initial_state_and_centre_poses() -> None:
    sc = _scenario(
        lead={"enabled": True, "start_gap_m": 20.0, "speed_mps": 5.0},
        vehicles=[{"id": "o", "direction": "oncoming", "start_s_m": 300.0, "speed_mps": 12.0}],
    )
    with SumoWorld(sc, PARAMS) as world:
        ws = world.read()
    assert ws.time_s == 0.0
    assert ws.ego_sumo is not None and ws.ego_edge_id == "eastbound"
    assert (ws.ego_sumo.x_m, ws.ego_sumo.y_m, ws.ego_sumo.psi_rad) == pytest.approx(
        (50.0, -1.75, 0.0))
    assert (ws.ego_sumo.length_m, ws.ego_sumo.width_m) == (PARAMS.length_m, PARAMS.width_m)
    cars = _by_id(ws)
    assert set(cars) == {"lead", "o"}
    lead, onc = cars["lead"], cars["o"]
    assert (lead.x_m, lead.y_m) == pytest.approx((lead_start_s_m(sc), -1.75))
    assert lead.x_m - lead.length_m / 2 - (50.0 + 2.4) == pytest.approx(20.0)  # bumper gap
    assert lead.direction is Direction.SAME and lead.v_mps == pytest.approx(5.0)
    assert (onc.x_m, onc.y_m, abs(onc.psi_rad)) == pytest.approx((300.0, 1.75, math.pi))
    assert onc.direction is Direction.ONCOMING and onc.v_mps == pytest.approx(12.0)


def _lateral_y(t: float) -> float:
    """Ego centre y: pulls out over 2 s from 1 s, holds the opposite lane, back from 5 s."""
    if t < 5.0:
        u = min(max(t - 1.0, 0.0), 2.0) / 2.0
        return -1.75 + 3.5 * 0.5 * (1.0 - math.cos(math.pi * u))
    u = min(t - 5.0, 2.0) / 2.0
    return 1.75 - 3.5 * 0.5 * (1.0 - math.cos(math.pi * u))


def _ego_path(k: int) -> tuple[float, float, float, float]:
    """Centre pose and speed at step k of an ego at 8 m/s that uses the opposite lane."""
    t = 0.1 * k
    dy_dt = (_lateral_y(t + 1e-4) - _lateral_y(t - 1e-4)) / 2e-4
    return 50.0 + 8.0 * t, _lateral_y(t), math.atan2(dy_dt, 8.0), 8.0


@pytest.mark.sumo
def test_move_ego_places_it_exactly_and_maps_edges_both_ways() -> None:
    sc = _scenario(
        lead={"enabled": True, "start_gap_m": 30.0, "speed_mps": 5.0},
        vehicles=[{"id": "o", "direction": "oncoming", "start_s_m": 500.0, "speed_mps": 10.0,
                   "ignores_traffic": True}],
    )
    edges = []
    seen_while_opposite = []
    with SumoWorld(sc, PARAMS) as world:
        for k in range(1, 90):
            x, y, psi, v = _ego_path(k)
            world.move_ego(x, y, psi, v)
            world.step()
            ws = world.read()
            ego = ws.ego_sumo
            assert ego is not None
            assert (ego.x_m, ego.y_m) == pytest.approx((x, y), abs=1e-6)
            assert math.cos(ego.psi_rad - psi) == pytest.approx(1.0)
            assert ego.v_mps == pytest.approx(v)  # followers see the ego's true speed
            edges.append(ws.ego_edge_id)
            front_y = y + 2.4 * math.sin(psi)
            assert ws.ego_edge_id == ("westbound" if front_y > 0 else "eastbound")
            if ws.ego_edge_id == "westbound":
                seen_while_opposite.append(set(_by_id(ws)))
        assert world.move_mismatches == 0 and world.edge_mismatches == 0
        final = _by_id(world.read())
    assert edges[0] == "eastbound" and "westbound" in edges and edges[-1] == "eastbound"
    # SUMO's other vehicles stay in the world while the ego is on the opposite edge.
    assert seen_while_opposite and all(ids == {"lead", "o"} for ids in seen_while_opposite)
    assert final["o"].x_m == pytest.approx(500.0 - 10.0 * 8.9, abs=1e-6)


@pytest.mark.sumo
def test_sumo_brakes_oncoming_cars_for_the_ego_on_their_lane_unless_told_not_to() -> None:
    """SUMO takes the ego on the opposite lane for a leader of the oncoming car."""
    min_speed, collided = {}, {}
    for ignores in (False, True):
        sc = _scenario(vehicles=[{"id": "o", "direction": "oncoming", "start_s_m": 200.0,
                                  "speed_mps": 10.0, "ignores_traffic": ignores}])
        speeds, collisions = [], []
        with SumoWorld(sc, PARAMS) as world:
            for _ in range(100):
                world.move_ego(120.0, 1.75, 0.0, 0.0)  # parked in the opposite lane
                world.step()
                ws = world.read()
                speeds.append(_by_id(ws)["o"].v_mps)
                collisions.extend(c for c in ws.collisions if c.involves("ego"))
        min_speed[ignores], collided[ignores] = min(speeds), bool(collisions)
    assert min_speed[True] == pytest.approx(10.0) and collided[True]  # drives into the ego
    assert min_speed[False] < 1.0  # SUMO's car follows the "leader" and stops


@pytest.mark.sumo
def test_scripted_vehicle_appears_at_its_time_and_station() -> None:
    sc = _scenario(vehicles=[
        {"id": "late", "direction": "oncoming", "depart_s": 1.0, "start_s_m": 400.0,
         "speed_mps": 10.0},
        {"id": "same", "direction": "same", "depart_s": 0.5, "start_s_m": 150.0,
         "speed_mps": 8.0},
    ])
    appeared = {}
    with SumoWorld(sc, PARAMS) as world:
        x, y = 50.0, -1.75
        for _ in range(15):
            world.move_ego(x, y, 0.0, 0.0)
            world.step()
            ws = world.read()
            for vid, v in _by_id(ws).items():
                appeared.setdefault(vid, (ws.time_s, v.x_m, v.y_m))
    assert appeared["late"] == pytest.approx((1.0, 400.0, 1.75))
    assert appeared["same"] == pytest.approx((0.5, 150.0, -1.75))


@pytest.mark.sumo
def test_speeds_held_and_scripted_speed_changes() -> None:
    sc = _scenario(vehicles=[
        {"id": "bg", "direction": "same", "start_s_m": 200.0, "speed_mps": 8.0},
        {"id": "chg", "direction": "oncoming", "start_s_m": 900.0, "speed_mps": 12.0,
         "speed_changes": [{"t_s": 2.0, "speed_mps": 4.0}, {"t_s": 8.0, "speed_mps": 6.0}]},
    ])
    history: dict[str, list[tuple[float, float]]] = {"bg": [], "chg": []}
    with SumoWorld(sc, PARAMS) as world:
        for _ in range(120):
            world.move_ego(50.0, -1.75, 0.0, 0.0)
            world.step()
            ws = world.read()
            for vid, v in _by_id(ws).items():
                history[vid].append((ws.time_s, v.v_mps))
    bg = [v for _, v in history["bg"]]
    assert max(bg) == pytest.approx(8.0) and min(bg) == pytest.approx(8.0)  # not 25 m/s
    before = [v for t, v in history["chg"] if t <= 2.0]
    assert all(v == pytest.approx(12.0) for v in before)
    slowed = [v for t, v in history["chg"] if 5.0 <= t <= 8.0]
    assert all(v == pytest.approx(4.0) for v in slowed)
    # gradual, within the vType's decel (4.5 m/s^2 by default)
    series = [v for _, v in history["chg"]]
    assert max(abs(b - a) for a, b in zip(series, series[1:])) <= 0.45 + 1e-9
    assert history["chg"][-1][1] == pytest.approx(6.0)


def _flow_snapshot(seed: int) -> tuple[tuple[str, float, float], ...]:
    sc = _scenario(
        scenario={"duration_s": 40.0, "seed": seed},
        oncoming={"flow_veh_per_hour": 900.0, "speed_mean_mps": 15.0, "speed_std_mps": 3.0},
        same_direction={"flow_veh_per_hour": 600.0, "speed_mean_mps": 12.0},
    )
    first_seen: dict[str, tuple[float, float]] = {}
    with SumoWorld(sc, PARAMS) as world:
        for _ in range(200):
            world.move_ego(50.0, -1.75, 0.0, 0.0)
            world.step()
            for v in world.read().vehicles:
                first_seen.setdefault(v.vehicle_id, (v.x_m, v.y_m))
        final = world.read()
    for vid, (x, y) in first_seen.items():  # flows enter at the start of their edge
        assert (x > 2990.0 and y > 0) if vid.startswith("flow_oncoming") else (x < 10 and y < 0)
    return tuple((v.vehicle_id, round(v.x_m, 6), round(v.v_mps, 6)) for v in final.vehicles)


@pytest.mark.sumo
def test_poisson_flows_are_seeded() -> None:
    a, b, c = _flow_snapshot(3), _flow_snapshot(3), _flow_snapshot(4)
    assert a == b
    assert a != c
    assert any(vid.startswith("flow_oncoming") for vid, _, _ in a)
    assert any(vid.startswith("flow_same") for vid, _, _ in a)


@pytest.mark.sumo
def test_one_simulation_per_process() -> None:
    with SumoWorld(_scenario(), PARAMS):
        with pytest.raises(RuntimeError, match="one simulation per process"):
            SumoWorld(_scenario(), PARAMS).start()
    with SumoWorld(_scenario(), PARAMS) as world:  # and it can start again afterwards
        assert world.read().ego_sumo is not None


def _overtook(sc: Scenario) -> bool:
    """Did the fast same-direction car ever use the opposite lane to pass the slow one?"""
    with SumoWorld(sc, PARAMS) as world:
        for _ in range(300):
            world.move_ego(20.0, -1.75, 0.0, 0.0)
            world.step()
            if any(v.y_m > 0 for v in world.read().vehicles if v.vehicle_id == "fast"):
                return True
    return False


@pytest.mark.sumo
def test_background_traffic_does_not_overtake_with_lcopposite_0(tmp_path) -> None:
    vehicles = [
        {"id": "slow", "direction": "same", "start_s_m": 200.0, "speed_mps": 5.0},
        {"id": "fast", "direction": "same", "start_s_m": 100.0, "speed_mps": 15.0},
    ]
    assert not _overtook(_scenario(vehicles=vehicles))  # shipped vtypes: lcOpposite="0"
    # The same cars with SUMO's default lcOpposite do overtake through the oncoming lane.
    eager = tmp_path / "eager.xml"
    eager.write_text('<additional><vType id="ego" length="4.8" width="1.9"/>'
                     '<vType id="background" length="4.5" width="1.8" sigma="0"/>'
                     '<vType id="oncoming"/><vType id="lead"/></additional>')
    assert _overtook(_scenario(vehicles=vehicles, scenario={"vtypes_file": str(eager)}))


@pytest.mark.sumo
def test_prefilled_traffic_is_on_the_road_at_t0() -> None:
    sc = _scenario(oncoming={"flow_veh_per_hour": 600.0, "speed_mean_mps": 15.0,
                             "prefill": True})
    with SumoWorld(sc, PARAMS) as world:
        ws = world.read()
        n_pre = len(world.prefilled[Direction.ONCOMING])
        expected = {f"flow_oncoming.pre{i}" for i in range(n_pre)}
        for _ in range(30):
            world.move_ego(50.0, -1.75, 0.0, 0.0)
            world.step()
        later = world.read()
    assert len(expected) > 20
    assert {v.vehicle_id for v in ws.vehicles} == expected  # all inserted at once
    xs = [v.x_m for v in ws.vehicles]
    assert min(xs) < 500.0 and max(xs) > 2500.0  # spread over the whole road
    assert not later.collisions
