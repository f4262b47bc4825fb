"""What the co-simulation reads from a SUMO net."""

from cosim.sim.netinfo import load_net_info
from cosim.sim.scenario import Scenario


def test_the_shipped_net_gives_the_road_its_speed_limit(paper_scenario: Scenario) -> None:
    sc = paper_scenario.scenario
    road = load_net_info(sc.net_file, sc.ego_edge).road
    assert road.speed_limit_mps == 25.0  # road.edg.xml: speed="25.0"


def test_the_shipped_straight_net_gives_the_straight_road_of_before(
        paper_scenario: Scenario) -> None:
    """One straight edge: no reference path, the road frame's fields as they always were
    (origin on the centre line at the west end, heading east, 3.5 m lanes, 3000 m)."""
    info = paper_scenario.net_info()
    assert info.road.straight and info.ego_edges == ("eastbound",)
    assert (info.road.origin_x_m, info.road.origin_y_m, info.road.heading_rad) == (0.0, 0.0, 0.0)
    assert (info.road.lane_width_m, info.road.length_m) == (3.5, 3000.0)
    assert info.ego_place(100.0) == (0, 100.0)
    assert info.opposite_place(100.0) == (0, 2900.0)
