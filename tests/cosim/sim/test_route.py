"""The ego's route through a net of several edges (cosim.sim.route, cosim.sim.netinfo), and
the refusals of nets the planner cannot drive: one ``error:`` line naming the edge, exit 2,
nothing written."""

from __future__ import annotations

import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import sumolib

from cosim.sim.netinfo import load_net_info
from overtake.refpath import SMOOTH_REACH_M
from tests.helpers.cli import route_refused
from tests.helpers.nets import osm_net, plain_net

# A curved road of three edges per direction: a left bend, a right bend, a straight.
_NODES = [("n0", 0.0, 0.0), ("n1", 200.0, 30.0), ("n2", 380.0, 20.0), ("n3", 520.0, 20.0)]


def _bend(a: tuple[float, float], b: tuple[float, float], bulge_m: float) -> list[tuple]:
    """Points of a circular-ish arc from a to b bulging ``bulge_m`` to the left."""
    (x0, y0), (x1, y1) = a, b
    length = math.hypot(x1 - x0, y1 - y0)
    nx, ny = -(y1 - y0) / length, (x1 - x0) / length
    pts = []
    for i in range(21):
        t = i / 20
        off = 4.0 * bulge_m * t * (1.0 - t)
        pts.append((x0 + t * (x1 - x0) + off * nx, y0 + t * (y1 - y0) + off * ny))
    return pts


def _write_net(directory: Path, lanes_fwd1: int = 1, one_way_1: bool = False) -> Path:
    nodes = "\n".join(f'  <node id="{n}" x="{x}" y="{y}"/>' for n, x, y in _NODES)
    (directory / "c.nod.xml").write_text(f"<nodes>\n{nodes}\n</nodes>\n")
    edges = []
    for i, bulge in enumerate((15.0, -12.0, 0.0)):
        (a, ax, ay), (b, bx, by) = _NODES[i], _NODES[i + 1]
        pts = _bend((ax, ay), (bx, by), bulge)
        fwd = " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)
        bwd = " ".join(f"{x:.3f},{y:.3f}" for x, y in reversed(pts))
        lanes = lanes_fwd1 if i == 1 else 1
        edges.append(f'  <edge id="fwd{i}" from="{a}" to="{b}" numLanes="{lanes}" '
                     f'speed="{20.0 if i != 1 else 15.0}" shape="{fwd}"/>')
        if not (one_way_1 and i == 1):
            edges.append(f'  <edge id="bwd{i}" from="{b}" to="{a}" numLanes="1" '
                         f'speed="{20.0 if i != 1 else 15.0}" shape="{bwd}"/>')
    (directory / "c.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    out = directory / "c.net.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "--node-files", "c.nod.xml",
                    "--edge-files", "c.edg.xml", "--opposites.guess", "true",
                    "--no-turnarounds", "true", "-o", out.name], cwd=directory, check=True,
                   capture_output=True)
    return out


@pytest.fixture(scope="module")
def curved_net(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write_net(tmp_path_factory.mktemp("net"))


def test_default_route_follows_the_successors_with_an_opposite_lane(curved_net: Path) -> None:
    info = load_net_info(curved_net, "fwd0")
    assert info.ego_edges == ("fwd0", "fwd1", "fwd2")
    assert info.opposite_edges == ("bwd2", "bwd1", "bwd0")
    road = info.road
    assert not road.straight
    assert road.length_m == pytest.approx(sum(
        sumolib.net.readNet(str(curved_net)).getEdge(e).getLength() for e in info.ego_edges),
        rel=0.02)
    # both bends are in the curvature, with their signs
    assert road.path is not None
    assert road.path.curvature_1pm.max() > 1e-3 and road.path.curvature_1pm.min() < -1e-3
    # the speed limit per station: 15 m/s on the middle edge
    mid = 0.5 * sum(info.ego_spans[1])
    assert road.at(mid).speed_limit_mps == 15.0 and road.at(20.0).speed_limit_mps == 20.0


def test_stations_map_onto_the_edge_that_holds_them(curved_net: Path) -> None:
    info = load_net_info(curved_net, "fwd0")
    for s in (10.0, 250.0, 480.0):
        k, pos = info.ego_place(s)
        lo, hi = info.ego_spans[k]
        assert lo - 1.0 <= s <= hi + 1.0
        # back to the station from the lane position
        assert info.lane_station_m(info.route[k].lane_id, pos) == pytest.approx(s, abs=0.05)
        j, opp_pos = info.opposite_place(s)
        lane = info.route[len(info.route) - 1 - j].opposite_lane_id
        assert info.lane_station_m(lane, opp_pos) == pytest.approx(s, abs=0.05)


def test_an_explicit_route_may_stop_early(curved_net: Path) -> None:
    info = load_net_info(curved_net, "fwd0", ("fwd0", "fwd1"))
    assert info.ego_edges == ("fwd0", "fwd1")
    assert info.road.length_m < load_net_info(curved_net, "fwd0").road.length_m - 100.0


def test_an_ego_edge_beside_a_route_that_starts_elsewhere_is_named_in_a_warning(
        curved_net: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """ego_edge only picks the default route: set beside an ego_route that starts on another
    edge it is unused, and the scenario's load says so; the route's own first edge, or the
    default ego_edge a base scenario leaves, draws no warning."""
    from cosim.sim.scenario import load_scenario

    def load(edge: str | None, route: tuple[str, ...]) -> None:
        toml = tmp_path / "s.toml"
        lines = [f'net_file = "{curved_net}"', "ego_route = ["
                 + ", ".join(f'"{e}"' for e in route) + "]"]
        if edge is not None:
            lines.append(f'ego_edge = "{edge}"')
        toml.write_text("[scenario]\n" + "\n".join(lines) + "\n[ego]\nstart_s_m = 20.0\n"
                        "[lead]\nenabled = false\n")
        caplog.clear()
        load_scenario(toml)

    with caplog.at_level("WARNING", logger="cosim.sim.scenario"):
        load("fwd0", ("fwd1", "fwd2"))
        assert len(caplog.records) == 1
        msg = caplog.records[0].getMessage()
        assert "scenario.ego_edge 'fwd0' is not used" in msg and "starts at edge 'fwd1'" in msg
        assert "s.toml" in msg
        load("fwd1", ("fwd1", "fwd2"))
        assert not caplog.records
        load(None, ("fwd1", "fwd2"))
        assert not caplog.records


def test_a_route_edge_without_opposite_lane_is_refused(tmp_path: Path, capsys) -> None:
    bad = _write_net(tmp_path, one_way_1=True)  # the middle edge is one-way
    err = route_refused(tmp_path, bad, "fwd0", ("fwd0", "fwd1", "fwd2"), capsys)
    assert "edge 'fwd1' has no opposite lane" in err and "scenario.ego_route" in err


def test_without_neigh_the_edge_running_back_beside_is_the_opposite(curved_net: Path,
                                                                   tmp_path: Path) -> None:
    # netconvert writes <neigh> only with --opposites.guess: the pair is the same without it
    bare = tmp_path / "bare.net.xml"
    bare.write_text(re.sub(r'<neigh lane="[^"]*"/>', "", curved_net.read_text()))
    with_neigh, without = load_net_info(curved_net, "fwd0"), load_net_info(bare, "fwd0")
    assert without.ego_edges == with_neigh.ego_edges == ("fwd0", "fwd1", "fwd2")
    assert [e.opposite_lane_id for e in without.route] == [
        e.opposite_lane_id for e in with_neigh.route] == ["bwd0_0", "bwd1_0", "bwd2_0"]


def test_a_route_that_is_not_connected_is_refused(curved_net: Path, tmp_path: Path,
                                                  capsys) -> None:
    err = route_refused(tmp_path, curved_net, "fwd0", ("fwd0", "fwd2"), capsys)
    assert "edge 'fwd2' does not follow edge 'fwd0'" in err and "not connected" in err


def test_an_edge_with_two_lanes_in_one_direction_is_refused(tmp_path: Path, capsys) -> None:
    net = _write_net(tmp_path, lanes_fwd1=2)
    err = route_refused(tmp_path, net, "fwd0", ("fwd0", "fwd1", "fwd2"), capsys)
    assert "edge 'fwd1' has 2 lanes in the ego's direction" in err


def test_a_default_route_that_stops_short_says_why(curved_net: Path, tmp_path: Path) -> None:
    # the run's summary names the reason: a short run is otherwise all a user sees
    two_lanes = load_net_info(_write_net(tmp_path, lanes_fwd1=2), "fwd0")
    assert two_lanes.ego_edges == ("fwd0",)
    assert two_lanes.route_end == "'fwd1' has 2 lanes in the ego's direction"
    corner = load_net_info(_corner_net(tmp_path), "ab")
    assert corner.route_end.startswith("the edges on from 'ab' turn by more than 45 deg")
    # where the net ends, or the route is given, there is nothing to say
    assert load_net_info(curved_net, "fwd0").route_end == ""
    assert load_net_info(curved_net, "fwd0", ("fwd0",)).route_end == ""


def test_a_side_road_meeting_the_route_is_a_junction_of_its_road(tmp_path: Path) -> None:
    # a straight road a -> b -> c with a side road from b to the north: the road's one
    # junction is where the ego lane of ab ends (b, less the junction's half size)
    net = plain_net(
        tmp_path, "t",
        '  <node id="a" x="0" y="0"/>\n  <node id="b" x="400" y="0"/>\n'
        '  <node id="c" x="800" y="0"/>\n  <node id="n" x="400" y="300"/>',
        "\n".join(f'  <edge id="{i}" from="{f}" to="{t}" numLanes="1" speed="20"/>'
                  for i, f, t in (("ab", "a", "b"), ("ba", "b", "a"), ("bc", "b", "c"),
                                  ("cb", "c", "b"), ("bn", "b", "n"), ("nb", "n", "b"))))
    info = load_net_info(net, "ab", ("ab", "bc"))
    assert len(info.road.junctions_m) == 1
    entry, exit_ = info.road.junctions_m[0]
    assert (entry, exit_) == (info.ego_spans[0][1], info.ego_spans[1][0])
    assert 380.0 < entry < 400.0 < exit_ < 420.0
    # a road that merely changes its edge has none
    assert load_net_info(_write_net(tmp_path), "fwd0").road.junctions_m == ()


def test_an_unknown_route_edge_is_refused(curved_net: Path, tmp_path: Path, capsys) -> None:
    err = route_refused(tmp_path, curved_net, "fwd0", ("fwd0", "fwd9"), capsys)
    assert "no edge 'fwd9'" in err and "scenario.ego_route" in err


def test_sharp_corners_of_an_imported_polyline_are_accepted(tmp_path: Path) -> None:
    """OSM geometry has a corner at every node; a 40 degree one inside an edge is a road, and
    the frame's centre line rounds it without refusing the net."""
    corner = (150.0, 0.0)
    end = (150.0 + 150.0 * math.cos(math.radians(40)), 150.0 * math.sin(math.radians(40)))
    fwd = f"0,0 {corner[0]},{corner[1]} {end[0]:.3f},{end[1]:.3f}"
    bwd = f"{end[0]:.3f},{end[1]:.3f} {corner[0]},{corner[1]} 0,0"
    (tmp_path / "b.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{end[0]:.3f}" y="{end[1]:.3f}"/>'
        "</nodes>")
    (tmp_path / "k.edg.xml").write_text(
        f'<edges><edge id="f" from="a" to="b" numLanes="1" shape="{fwd}"/>'
        f'<edge id="r" from="b" to="a" numLanes="1" shape="{bwd}"/></edges>')
    subprocess.run([sumolib.checkBinary("netconvert"), "--node-files", "b.nod.xml",
                    "--edge-files", "k.edg.xml", "--opposites.guess", "true",
                    "--no-turnarounds", "true", "-o", "k.net.xml"], cwd=tmp_path, check=True,
                   capture_output=True)
    info = load_net_info(tmp_path / "k.net.xml", "f")
    road = info.road
    assert not road.straight and info.opposite_edges == ("r",)
    # the frame's lane centre is the rounded corner: 0.63 m inside SUMO's lane vertex at the
    # corner itself (the centre line's rounding, 0.1388 SMOOTH_KNOT_M c = 0.52 m at 40
    # degrees, and the mitred lane's corner beyond it), on the lane elsewhere
    lane = info.route[0].lane_shape
    offsets = [abs(road.to_road_point(x, y)[1] + 0.5 * road.lane_width_m) for x, y in lane]
    assert max(offsets) < 0.7
    assert offsets[0] < 0.01 and offsets[-1] < 0.01


def _osm_net(directory: Path, shipped_dir: Path, *options: str) -> Path:
    out = directory / "osm.net.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "--osm-files",
                    str(shipped_dir / "curvy_road.osm"), *options, "-o", str(out)],
                   check=True, capture_output=True)
    return out


@pytest.mark.sumo
def test_an_osm_import_with_default_options_drives(tmp_path: Path, shipped_dir: Path) -> None:
    """netconvert does not pair an OSM two-way road's directions (no <neigh>) by itself; the
    edges running back beside the route's are its opposites all the same."""
    from cosim.sim.runner import run_scenario
    from cosim.sim.scenario import apply_overrides, load_scenario

    net = _osm_net(tmp_path, shipped_dir)
    assert "<neigh" not in net.read_text()
    assert load_net_info(net, "100").ego_edges == ("100", "101", "102")
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_overtake.toml"),
                               [f'scenario.net_file="{net}"', "scenario.duration_s=15"])
    summary = run_scenario(scenario).to_dict()
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]


@pytest.mark.sumo
def test_an_osm_import_with_opposites_and_its_u_turns_drives(tmp_path: Path,
                                                             shipped_dir: Path) -> None:
    """Only --opposites.guess on top of the defaults (the U-turn lanes at the road ends kept):
    the default route still follows the road, and a pass runs on it."""
    from cosim.sim.runner import run_scenario
    from cosim.sim.scenario import apply_overrides, load_scenario

    net = _osm_net(tmp_path, shipped_dir, "--opposites.guess", "true")
    info = load_net_info(net, "100")
    assert info.ego_edges == ("100", "101", "102")
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_overtake.toml"),
                               [f'scenario.net_file="{net}"', "scenario.duration_s=15"])
    summary = run_scenario(scenario).to_dict()
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]


def test_on_a_real_osm_road_with_junctions_every_edge_finds_the_one_running_back(
        tmp_path: Path, repo_root: Path) -> None:
    """Real OpenStreetMap data (tests/data/bergstrasse_junctions.osm: a secondary road with
    the 16 roads that join it) imported with netconvert's defaults: no <neigh>, and at the
    junctions netconvert cuts the two directions' lanes back differently (up to 4.9 m apart
    at an end, 3.45 m at a node kink, 3.2 m elsewhere on 3.2 m lanes). Every edge of the
    road still finds its opposite."""
    net = osm_net(repo_root / "tests" / "data" / "bergstrasse_junctions.osm",
                  tmp_path / "berg.net.xml")
    text = net.read_text(encoding="utf-8")
    assert "<neigh" not in text
    edges = sorted(set(re.findall(r'<edge id="(2960#\d+)"', text)))
    assert len(edges) >= 10  # split at the junctions
    for edge in edges:
        info = load_net_info(net, edge, (edge,))
        assert info.opposite_edges == (f"-{edge}",), edge


def _corner_net(directory: Path) -> Path:
    """Two-way edges a -> b -> c with a 90 degree corner at b, and b -> d straight on."""
    edges = [("ab", "a", "b"), ("ba", "b", "a"), ("bc", "b", "c"), ("cb", "c", "b")]
    return plain_net(
        directory, "k",
        '  <node id="a" x="0" y="0"/>\n  <node id="b" x="300" y="0"/>\n'
        '  <node id="c" x="300" y="300"/>',
        "\n".join(f'  <edge id="{i}" from="{f}" to="{t}" numLanes="1" speed="20"/>'
                  for i, f, t in edges))


def test_the_default_route_stops_before_a_corner(tmp_path: Path) -> None:
    # ab's only successor is bc, 90 degrees to the left: a turn, not the road going on
    info = load_net_info(_corner_net(tmp_path), "ab")
    assert info.ego_edges == ("ab",) and info.road.straight


def test_a_route_round_a_corner_is_refused(tmp_path: Path, capsys) -> None:
    err = route_refused(tmp_path, _corner_net(tmp_path), "ab", ("ab", "bc"), capsys)
    assert "scenario.ego_route" in err
    assert "turns by 90 deg from edge 'ab' to edge 'bc'" in err


def test_the_default_route_follows_the_main_road_through_its_junctions(
        tmp_path: Path, repo_root: Path) -> None:
    """On the real secondary road with the 16 side streets that join it, the default route
    from its first edge takes the road on at every junction (netconvert's priority from the
    OSM class: 11 against the side streets' 1-3, which also turn off by 56-151 deg) and stops
    where the road itself turns by 60 deg at a junction node."""
    net = osm_net(repo_root / "tests" / "data" / "bergstrasse_junctions.osm",
                  tmp_path / "berg.net.xml")
    info = load_net_info(net, "2960#0")
    assert info.ego_edges == tuple(f"2960#{i}" for i in range(10))
    assert info.opposite_edges == tuple(f"-2960#{i}" for i in reversed(range(10)))


def test_an_edge_has_the_same_planner_path_alone_and_on_the_longer_default_route(
        tmp_path: Path, repo_root: Path) -> None:
    """Bergstrasse's 2960#14 (a hairpin-like stretch: nodes 6-9 m apart, one of them a
    45 degree corner at 410 m) alone, and on the default route from it (on to 313#0 and
    313#1): the same path on the edge, to 1e-9 m in x and y and 1e-9 /m in curvature, away
    from the edge's end by the corners' rounding reach. Resampled over the whole route, the
    two had their vertices at other places on the edge (vertex for vertex up to 0.41 m
    apart), and each node's corner rounded at another phase."""
    net = osm_net(repo_root / "tests" / "data" / "bergstrasse_junctions.osm",
                  tmp_path / "berg.net.xml")
    alone = load_net_info(net, "2960#14", ("2960#14",))
    longer = load_net_info(net, "2960#14")
    assert longer.ego_edges == ("2960#14", "313#0", "313#1")
    a, b = alone.road.path, longer.road.path
    assert a is not None and b is not None and b.length_m > a.length_m + 1000.0
    # the vertices before its end by the rounding's reach
    n = int(np.searchsorted(a.s_m, a.length_m - SMOOTH_REACH_M))
    assert np.abs(b.x_m[:n] - a.x_m[:n]).max() < 1e-9
    assert np.abs(b.y_m[:n] - a.y_m[:n]).max() < 1e-9
    # a segment's curvature takes in the vertex after it (its end's heading)
    assert np.abs(b.curvature_1pm[:n - 2] - a.curvature_1pm[:n - 2]).max() < 1e-9
    assert np.abs(a.curvature_1pm[:n - 2]).max() > 1.0 / 8.0  # the tight corners are on it
