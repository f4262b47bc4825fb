"""What the co-simulation reads from a SUMO net."""

from cosim.sim.netinfo import load_net_info
from cosim.sim.scenario import Scenario


def test_the_shipped_net_gives_the_road_its_speed_limit(paper_scenario: Scenario) -> None:
    sc = paper_scenario.scenario
    road = load_net_info(sc.net_file, sc.ego_edge).road
    assert road.speed_limit_mps == 25.0  # road.edg.xml: speed="25.0"
