"""Nets of kinds the shipped ones do not cover (netgenerate-like crossroads, OSM ways split in
a bend, 3.75 m and diagonal lanes, sidewalks, loops, internal edges, starts in junctions,
hairpins, traffic lights), built here in code: what is accepted is read right, what is
refused gets one ``error:`` line naming the edge or the key (docs/design.md, "Nets
checked")."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import sumolib

from cosim.sim.netinfo import NetError, load_net_info
from tests.helpers.cli import refused, route_refused, run_ok, run_refused
from tests.helpers.nets import osm_net, plain_net


def _two_way(edges: list[tuple[str, str]], **attrs: str) -> str:
    extra = "".join(f' {k}="{v}"' for k, v in attrs.items())
    return "\n".join(f'  <edge id="{a}{b}" from="{a}" to="{b}" numLanes="1" speed="20"{extra}/>'
                     for x, y in edges for a, b in ((x, y), (y, x)))


@pytest.mark.parametrize("heading_deg, width_m", [(90.0, 3.75), (45.0, 3.75), (35.0, 3.5)])
def test_a_straight_road_is_accepted_within_the_nets_rounding(
        tmp_path: Path, heading_deg: float, width_m: float) -> None:
    """netconvert writes coordinates to 0.01 m: 3.75 m lanes along y lie at -+1.88 m (1 cm
    off +-w/2 together), a diagonal lane's points up to 7 mm each. Such edges were refused
    as "not straight and parallel": 48 of the 80 edges of netgenerate's --default.lanewidth
    3.75 grid, diagonal edges of spider and random nets, and of single 500 m edges headed
    every 5 deg, 16 of 72 with 3.5 m lanes and 22 with 3.75 m ones."""
    h = math.radians(heading_deg)
    net = plain_net(tmp_path, "s", '  <node id="a" x="0" y="0"/>\n'
                    f'  <node id="b" x="{500 * math.cos(h):.2f}" y="{500 * math.sin(h):.2f}"/>',
                    _two_way([("a", "b")], width=f"{width_m}"))
    info = load_net_info(net, "ab")
    assert info.road.straight and info.opposite_edges == ("ba",)
    assert info.road.lane_width_m == width_m


def _rural_osm(path: Path) -> Path:
    """A two-way secondary road, 200 m straight then a 300 m radius left bend (nodes 15 m
    apart), the OSM way split at the bend's fourth node (as mappers split ways where a tag
    changes)."""
    lat0, lon0 = 47.1, 9.55
    pts = [(40.0 * i, 0.0) for i in range(6)]
    pts += [(200.0 + 300.0 * math.sin(0.05 * k), 300.0 - 300.0 * math.cos(0.05 * k))
            for k in range(1, 13)]
    nodes = "".join(
        f'<node id="{i + 1}" lat="{lat0 + y / 111320.0:.7f}" '
        f'lon="{lon0 + x / (111320.0 * math.cos(math.radians(lat0))):.7f}"/>\n'
        for i, (x, y) in enumerate(pts))

    def way(wid: int, first: int, last: int) -> str:
        refs = "".join(f'<nd ref="{r}"/>' for r in range(first, last + 1))
        return f'<way id="{wid}">{refs}<tag k="highway" v="secondary"/></way>\n'

    path.write_text(f'<osm version="0.6">\n{nodes}{way(1, 1, 10)}{way(2, 10, len(pts))}</osm>\n')
    return path


def test_an_osm_way_split_in_a_bend_is_one_road(tmp_path: Path) -> None:
    """At the split node both edges' lanes, moved back to the centre, give the node itself,
    7 mm apart by netconvert's rounding; the segment between them pointed 96 deg off the
    road, and the route was refused ("does not run half a lane from the centre line")."""
    net = osm_net(_rural_osm(tmp_path / "r.osm"), tmp_path / "r.net.xml")
    info = load_net_info(net, "1")
    assert info.ego_edges == ("1", "2") and info.opposite_edges == ("-2", "-1")
    path = info.road.path
    assert path is not None
    # no kink where the edges meet: the heading turns smoothly through the bend
    assert np.abs(np.diff(path.heading_rad)).max() < math.radians(2.0)


def _junction_net(directory: Path) -> Path:
    """Two-way roads a-b-c with a 38 deg right turn at b, a crossroads with two side roads
    (netconvert builds a junction 15 m across there, its internal lanes curved)."""
    cx, cy = 250 + 250 * math.cos(math.radians(-38)), 250 * math.sin(math.radians(-38))
    nodes = ('  <node id="a" x="0" y="0"/>\n  <node id="b" x="250" y="0"/>\n'
             f'  <node id="c" x="{cx:.2f}" y="{cy:.2f}"/>\n  <node id="d" x="250" y="200"/>\n'
             '  <node id="e" x="150" y="-200"/>')
    return plain_net(directory, "j", nodes,
                     _two_way([("a", "b"), ("b", "c"), ("b", "d"), ("b", "e")]))


def _via_shape(net: sumolib.net.Net, lane: str, to_lane: str) -> list[tuple[float, float]]:
    via = next(c.getViaLaneID() for c in net.getLane(lane).getOutgoing()
               if c.getToLane().getID() == to_lane)
    return list(net.getLane(via).getShape())


def test_the_centre_line_follows_the_lanes_through_a_junction(tmp_path: Path) -> None:
    """SUMO's cars drive a junction on its internal lanes, curves outside the chord between
    the lane ends: the frame's lane centre ran straight across, 1.27 m off the ego lane's
    curve through this one, and on a netgenerate random net the lead, passed there, came
    1.1 m towards the centre line into the ego (a collision)."""
    net_file = _junction_net(tmp_path)
    info = load_net_info(net_file, "ab")
    assert info.ego_edges == ("ab", "bc")
    net = sumolib.net.readNet(str(net_file), withInternal=True)
    road, half = info.road, 0.5 * info.road.lane_width_m
    ego = _via_shape(net, "ab_0", "bc_0")
    opposite = _via_shape(net, "cb_0", "ba_0")
    assert len(ego) > 2 and len(opposite) > 2  # curves
    assert max(abs(road.to_road_point(x, y)[1] + half) for x, y in ego) < 0.15
    assert max(abs(road.to_road_point(x, y)[1] - half) for x, y in opposite) < 0.15


@pytest.mark.sumo
def test_the_lead_keeps_its_lane_through_a_junction(tmp_path: Path) -> None:
    """Closed loop: the lead (SUMO-driven) crosses the junction where the ego follows it, and
    the frame sees it in its lane throughout (it was up to 1.2 m towards the centre line)."""
    net = _junction_net(tmp_path)
    run = run_ok(tmp_path, f'[scenario]\nname = "junction"\nduration_s = 20.0\nnet_file = "{net}"\n'
                 'ego_edge = "ab"\n[ego]\ndesired_speed_mps = 7.0\nstart_s_m = 150.0\n'
                 'start_speed_mps = 7.0\n[lead]\nspeed_mps = 7.0\nstart_gap_m = 20.0\n', "j")
    road = load_net_info(net, "ab").road
    lead = run.tracks["lead"]
    s, d = np.array([road.to_road_point(x, y) for x, y in zip(lead.x_m, lead.y_m)]).T
    assert s.min() < 240.0 and s.max() > 275.0  # through the junction (from 243 to 258 m)
    assert np.abs(d + 0.5 * road.lane_width_m).max() < 0.15
    assert run.summary["collisions"] == 0 and run.summary["max_off_road_m"] == 0.0


def test_an_internal_edge_is_refused_as_such(tmp_path: Path, capsys) -> None:
    net = _junction_net(tmp_path)
    internal = next(e.getID() for e in sumolib.net.readNet(str(net), withInternal=True)
                    .getEdges() if e.getFunction() == "internal")
    err = route_refused(tmp_path, net, internal, None, capsys)
    assert f"edge {internal!r} is an internal edge of junction 'b'" in err
    assert "scenario.ego_edge" in err
    err = route_refused(tmp_path, net, "ab", ("ab", internal), capsys)
    assert f"edge {internal!r} is an internal edge" in err and "scenario.ego_route" in err


def _ring_net(directory: Path) -> Path:
    """A two-way ring road of radius 150 m in four quarter-circle edges f0..f3 (b0..b3 back)."""
    def at(a: float) -> str:
        return f"{150.0 * math.cos(a):.2f},{150.0 * math.sin(a):.2f}"

    nodes = "\n".join(f'  <node id="n{i}" x="{at(i * math.pi / 2).split(",")[0]}" '
                      f'y="{at(i * math.pi / 2).split(",")[1]}"/>' for i in range(4))
    edges = []
    for i in range(4):
        arc = [at(i * math.pi / 2 + k * math.pi / 40) for k in range(21)]
        edges.append(f'  <edge id="f{i}" from="n{i}" to="n{(i + 1) % 4}" numLanes="1" '
                     f'speed="20" shape="{" ".join(arc)}"/>')
        edges.append(f'  <edge id="b{i}" from="n{(i + 1) % 4}" to="n{i}" numLanes="1" '
                     f'speed="20" shape="{" ".join(reversed(arc))}"/>')
    return plain_net(directory, "ring", nodes, "\n".join(edges))


def test_a_route_over_an_edge_twice_is_refused(tmp_path: Path, capsys) -> None:
    """Round a ring road and on: the stretch driven twice has two stations at every point
    (it was accepted, and the FSM flickered L F O L F O in one second with emergency
    plans)."""
    net = _ring_net(tmp_path)
    assert load_net_info(net, "f0").ego_edges == ("f0", "f1", "f2", "f3")  # once round
    err = route_refused(tmp_path, net, "f0", ("f0", "f1", "f2", "f3", "f0"), capsys)
    assert "edge 'f0' is on the route twice" in err and "scenario.ego_route" in err


def test_a_one_way_edge_is_refused_as_one_way(tmp_path: Path) -> None:
    """It was advised to build the net with --opposites.guess, which pairs nothing here."""
    net = plain_net(tmp_path, "o", '  <node id="a" x="0" y="0"/>\n  <node id="b" x="300" '
                    'y="0"/>\n  <node id="c" x="600" y="0"/>',
                    _two_way([("a", "b")]) + '\n  <edge id="bc" from="b" to="c" numLanes="1"/>')
    with pytest.raises(NetError, match="edge 'bc' has no opposite lane \\(no edge runs back "
                                       "from junction 'c' to 'b': it is one-way"):
        load_net_info(net, "ab", ("ab", "bc"))


@pytest.mark.parametrize("section, key, value", [
    ("ego", "start_s_m", 245.0),  # its front at 247.4 m: inside (240.9-257.1 m)
    ("lead", "start_gap_m", 190.0),  # the ego's front at 52.4 m, the lead's at 247.2 m
    ("vehicles", "start_s_m", 249.0),  # an oncoming car's centre (240.8-257.3 m)
])
def test_a_start_inside_a_junction_is_refused(tmp_path: Path, section: str, key: str,
                                              value: float) -> None:
    """SUMO inserts vehicles on edges only: an ego there was not inserted (a traceback,
    exit 1), a lead never appeared (the run went on without it: L only), an oncoming car
    appeared at its lane's end instead."""
    from cosim.sim.scenario import ScenarioError, from_dict

    net = _junction_net(tmp_path)
    info = load_net_info(net, "ab")
    assert info.ego_spans[0][1] < 247.0 < info.ego_spans[1][0]
    raw: dict = {"scenario": {"net_file": str(net), "ego_edge": "ab"}, "ego": {"start_s_m": 50.0}}
    if section == "vehicles":
        raw["vehicles"] = [{"id": "onc", "direction": "oncoming", "start_s_m": value,
                            "speed_mps": 10.0}]
        where = "vehicles[0].start_s_m"
    else:
        raw.setdefault(section, {})[key] = value
        where = f"{section}.{key}"
    with pytest.raises(ScenarioError, match="inside the junction between edges") as exc:
        from_dict(raw)
    assert exc.value.key == where


@pytest.mark.sumo
def test_an_ego_sumo_will_not_insert_is_an_error_line(tmp_path: Path, capsys) -> None:
    """10 m before a junction where its route has no priority SUMO will not insert a car at
    10 m/s (it could not brake for it): one error line naming ego.start_s_m, not a
    traceback."""
    net = _junction_net(tmp_path)
    err = run_refused(tmp_path, f'[scenario]\nnet_file = "{net}"\nego_edge = "ab"\n'
                      'duration_s = 3.0\n[ego]\nstart_s_m = 228.0\nstart_speed_mps = 10.0\n',
                      capsys)
    assert "ego.start_s_m: SUMO did not insert the ego at station 228 m" in err


@pytest.mark.sumo
def test_a_road_with_sidewalks_and_cycle_lanes_drives_on_its_car_lanes(tmp_path: Path) -> None:
    """netconvert's --sidewalks.guess and --bikelanes.guess put a sidewalk or a cycle lane at
    lane index 0 of each edge: the road has two lanes for cars all the same (it was refused,
    "2 lanes in the ego's direction"). The ego, the lead and an oncoming car go on the car
    lanes (SUMO's vehicles were all added on lane 0)."""
    osm = _rural_osm(tmp_path / "r.osm")
    for name, option in (("bikes", "--bikelanes.guess"), ("sidewalks", "--sidewalks.guess")):
        net = osm_net(osm, tmp_path / f"{name}.net.xml", option, "true",
                      f"{option}.max-speed", "30")
        lanes = sumolib.net.readNet(str(net)).getEdge("1").getLanes()
        assert len(lanes) == 2 and not lanes[0].allows("passenger")
        info = load_net_info(net, "1")
        assert info.ego_edges == ("1", "2") and info.ego_lane_id == "1_1"
        assert [e.opposite_lane_id for e in info.route] == ["-1_1", "-2_1"]
    run = run_ok(tmp_path, f'[scenario]\nname = "sidewalks"\nduration_s = 12.0\n'
                 f'net_file = "{net}"\nego_edge = "1"\n[ego]\nstart_s_m = 30.0\n'
                 'start_speed_mps = 10.0\n[lead]\nspeed_mps = 7.0\nstart_gap_m = 20.0\n'
                 '[[vehicles]]\nid = "onc"\ndirection = "oncoming"\nstart_s_m = 300.0\n'
                 'speed_mps = 10.0\n')
    road = load_net_info(net, "1").road
    for vid, sign in (("lead", -1.0), ("onc", 1.0)):
        track = run.tracks[vid]
        d = np.array([road.to_road_point(x, y)[1] for x, y in zip(track.x_m, track.y_m)])
        assert len(d) > 50 and np.abs(d - sign * 0.5 * road.lane_width_m).max() < 0.1, vid
    assert run.summary["collisions"] == 0 and run.summary["max_off_road_m"] == 0.0


def _hairpin_net(directory: Path, radius_m: float) -> Path:
    """A two-way road: 150 m east, a right-hand hairpin of ``radius_m`` (the centre line),
    150 m back west; the edge ``fwd`` has its lane on the hairpin's inside."""
    pts = [(0.0, 0.0), (150.0, 0.0)]
    pts += [(150.0 + radius_m * math.sin(a), -radius_m + radius_m * math.cos(a))
            for a in np.linspace(0.0, math.pi, 13)[1:]]
    pts += [(0.0, -2.0 * radius_m)]
    shape = " ".join(f"{x:.2f},{y:.2f}" for x, y in pts)
    back = " ".join(f"{x:.2f},{y:.2f}" for x, y in reversed(pts))
    return plain_net(directory, f"h{radius_m:g}",
                     f'  <node id="a" x="0" y="0"/>\n  <node id="b" x="0" y="{-2 * radius_m}"/>',
                     f'  <edge id="fwd" from="a" to="b" numLanes="1" shape="{shape}"/>\n'
                     f'  <edge id="bwd" from="b" to="a" numLanes="1" shape="{back}"/>')


def test_a_hairpin_tighter_than_the_ego_turns_is_refused(tmp_path: Path) -> None:
    """The inner lane of an 8 m hairpin (down to 6.0 m in the frame) is tighter than the
    ego's 6.9 m turning radius over the whole bend. Steering at its limit behind a 7 m/s lead
    (F throughout) the ego's centre drifted 1.07 m out of its lane here, its body 1.42 m into
    the opposite lane for 5.4 s; on a hand-written OSM road with such a hairpin, into the
    oncoming cars (2 collisions). Its outer lane, and a 14 m hairpin's inner one, are driven."""
    from cosim.sim.scenario import ScenarioError, from_dict

    def scenario(net: Path, edge: str) -> dict:
        return {"scenario": {"net_file": str(net), "ego_edge": edge, "road_end_margin_m": 50.0},
                "lead": {"enabled": False}}

    tight = _hairpin_net(tmp_path, 8.0)
    with pytest.raises(ScenarioError, match="edge 'fwd': the ego lane's bend .* is tighter "
                                            "than the ego turns") as exc:
        from_dict(scenario(tight, "fwd"))
    assert exc.value.key == "scenario.net_file"
    from_dict(scenario(tight, "bwd"))  # the outer lane
    from_dict(scenario(_hairpin_net(tmp_path, 14.0), "fwd"))
    # a SUMO-driven ego follows SUMO's lane, whatever the planner's limits
    from_dict({**scenario(tight, "fwd"), "ego": {"driver": "sumo"}})


@pytest.mark.sumo
def test_attach_refuses_a_vehicle_routed_round_a_hairpin_too_tight(tmp_path: Path,
                                                                    capsys) -> None:
    from tests.helpers.nets import user_routes

    _hairpin_net(tmp_path, 8.0)
    user_routes(tmp_path / "r.rou.xml", "fwd", "bwd", 60, 1.0)
    cfg = tmp_path / "s.sumocfg"
    cfg.write_text('<configuration>\n  <input><net-file value="h8.net.xml"/><route-files '
                   'value="r.rou.xml"/></input>\n  <time><step-length value="0.1"/></time>\n'
                   '</configuration>\n')
    err = refused(["attach", str(cfg), "--ego", "mine"], tmp_path / "att", capsys)
    assert "vehicle 'mine'" in err and "tighter than the ego turns" in err


def test_the_route_ends_before_traffic_lights(tmp_path: Path) -> None:
    """The planner does not see signals: behind a lead that stopped at a red light at the
    crossroads it began a pass and stood across the centre line for the last 16 s of a 40 s
    run (L F O A F O); alone it would drive through the red. The default route ends before
    the junction, a route through it is refused."""
    nodes = ('  <node id="a" x="0" y="0"/>\n  <node id="b" x="400" y="0" type="traffic_light"/>'
             '\n  <node id="c" x="800" y="0"/>\n  <node id="d" x="400" y="300"/>\n'
             '  <node id="e" x="400" y="-300"/>')
    net = plain_net(tmp_path, "t", nodes,
                    _two_way([("a", "b"), ("b", "c"), ("b", "d"), ("b", "e")]))
    assert load_net_info(net, "ab").ego_edges == ("ab",)
    with pytest.raises(NetError, match="the route passes traffic light 'b' from edge 'ab' to "
                                       "edge 'bc': the planner does not see signals"):
        load_net_info(net, "ab", ("ab", "bc"))
