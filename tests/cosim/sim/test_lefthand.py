"""Left-hand-traffic nets (``netconvert --lefthand``): cosim drives them in a mirror
(cosim.sim.geometry.Mirror), and writes everything in the net's own coordinates.

The strongest check: a right-hand net and its exact mirror image built for left-hand traffic
give the same run, mirrored."""

from __future__ import annotations

import math
import re
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import shapely
import sumolib

from cosim.cli import main
from cosim.sim.geometry import Mirror
from cosim.sim.netinfo import load_net_info
from cosim.sim.rundir import RunRecord, read_run
from overtake.refpath import RefPath
from overtake.snapshot import Road
from tests.helpers.nets import user_routes

# [m] the ego's integrated state on the two nets: the same up to the last bits of SUMO's
# angles reflected (measured on these nets: 2.8e-14 m, 7e-15 m in y, 1.4e-15 rad)
_TOL = 1e-9


def _build(directory: Path, lefthand: bool, one_way: bool = False) -> Path:
    """A winding two-lane road of two edges each way (a left bend, then a right one, joined
    at node m), 1200 m, 3.2 m lanes, 20 m/s. The left-hand one is the right-hand one's mirror
    image: y negated in its nodes and shapes (netconvert keeps the coordinates as given)."""
    sign = -1.0 if lefthand else 1.0
    pts = [(float(x), sign * 40.0 * math.sin(x / 600.0 * math.pi)) for x in range(0, 1201, 20)]
    nodes = {"a": pts[0], "m": pts[30], "b": pts[-1]}
    (directory / "n.nod.xml").write_text("<nodes>" + "".join(
        f'<node id="{k}" x="{x:.6f}" y="{y:.6f}"/>' for k, (x, y) in nodes.items()) + "</nodes>")
    edges = [("ab1", "a", "m", pts[:31]), ("ab2", "m", "b", pts[30:])]
    if not one_way:
        edges += [("ba2", "b", "m", pts[30:][::-1]), ("ba1", "m", "a", pts[:31][::-1])]
    (directory / "n.edg.xml").write_text("<edges>" + "".join(
        f'<edge id="{i}" from="{f}" to="{t}" numLanes="1" speed="20" shape="'
        + " ".join(f"{x:.6f},{y:.6f}" for x, y in p) + '"/>' for i, f, t, p in edges)
        + "</edges>")
    out = directory / f"{'lh' if lefthand else 'rh'}{'_oneway' if one_way else ''}.net.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "--node-files", "n.nod.xml",
                    "--edge-files", "n.edg.xml", "--opposites.guess", "true",
                    "--no-turnarounds", "true", "--default.lanewidth", "3.2",
                    "--offset.disable-normalization", "true",
                    *(["--lefthand", "true"] if lefthand else []), "-o", out.name],
                   cwd=directory, check=True, capture_output=True)
    return out


@pytest.fixture(scope="module")
def nets(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    directory = tmp_path_factory.mktemp("nets")
    return _build(directory, False), _build(directory, True)


# --- the mirror itself ----------------------------------------------------------------------


def test_the_mirror_is_its_own_inverse_and_keeps_east_and_west() -> None:
    m = Mirror()
    for angle in (0.0, 30.0, 90.0, 180.0, 255.5, 270.0):
        x, y, a = m.sumo(*m.sumo(12.5, -3.25, angle))
        assert (x, y) == (12.5, -3.25) and a == pytest.approx(angle, abs=1e-12)
    assert m.sumo(0.0, 1.0, 90.0)[1:] == (-1.0, 90.0)  # east stays east
    assert m.sumo(0.0, 1.0, 0.0)[2] == 180.0  # north becomes south
    assert m.sumo(0.0, 1.0, 45.0)[2] == 135.0  # north-east becomes south-east


@pytest.mark.parametrize("curved", [False, True])
def test_the_mirrored_road_frame_is_the_mirror_image(curved: bool) -> None:
    x = np.linspace(0.0, 400.0, 41)
    y = 30.0 * np.sin(x / 200.0) if curved else 0.3 * x + 5.0
    path = RefPath.from_polyline(x, y, np.full(41, 3.2), np.full(41, 20.0)) if curved else None
    road = Road(0.0, 5.0, math.atan(0.3), 3.2, 400.0, 20.0, path)
    mirrored = Mirror.road(road)
    for px, py in ((50.0, 20.0), (210.0, 35.0), (333.0, 80.0)):
        s, d = road.to_road_point(px, py)
        s_m, d_m = mirrored.to_road_point(px, -py)
        assert s_m == pytest.approx(s, abs=1e-9) and d_m == pytest.approx(-d, abs=1e-9)


def test_a_lefthand_net_is_read_as_its_right_hand_mirror_image(nets: tuple[Path, Path]
                                                                ) -> None:
    rh, lh = (load_net_info(n, "ab1") for n in nets)
    assert rh.mirror is None and not rh.lefthand
    assert lh.lefthand and lh.mirror is not None
    assert lh.ego_edges == rh.ego_edges == ("ab1", "ab2")
    assert lh.opposite_edges == rh.opposite_edges == ("ba2", "ba1")
    # netconvert --lefthand builds the mirror image exactly: the planner's roads agree
    assert rh.road.path is not None and lh.road.path is not None
    for name in ("x_m", "y_m", "heading_rad", "lane_width_m", "speed_limit_mps"):
        np.testing.assert_allclose(getattr(lh.road.path, name), getattr(rh.road.path, name),
                                   rtol=0, atol=1e-9)
    # the net's own ego lane (sumolib, unreflected) is the reflection of the planner's
    real = sumolib.net.readNet(str(nets[1])).getLane("ab1_0").getShape()
    assert Mirror.shape(real) == lh.route[0].lane_shape


def test_a_lefthand_net_that_is_neither_is_refused_in_one_line(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]
                                                               ) -> None:
    net = _build(tmp_path, True, one_way=True)
    toml = tmp_path / "s.toml"
    toml.write_text(f'[scenario]\nnet_file = "{net}"\nego_edge = "ab1"\n[lead]\nenabled = false\n')
    out = tmp_path / "out"
    assert main(["run", str(toml), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, err
    assert "edge 'ab1' has no opposite lane" in err and not out.exists()


def test_a_lefthand_lane_off_the_road_is_named_in_the_nets_coordinates(
        nets: tuple[Path, Path], tmp_path: Path) -> None:
    """The refusal names the point as the file has it, d in the net's own road frame (the
    opposite lane to the right, d < 0)."""
    from cosim.sim.netinfo import NetError

    text = nets[1].read_text()
    lane = re.search(r'<lane id="ba1_0"[^>]* shape="([^"]*)"', text)
    assert lane is not None
    points = lane.group(1).split()
    x, y = (float(v) for v in points[10].split(","))
    moved = f"{x:.2f},{y + 1.0:.2f}"  # 1 m off its place
    bad = tmp_path / "bad.net.xml"
    bad.write_text(text.replace(lane.group(1), " ".join([*points[:10], moved, *points[11:]])))
    with pytest.raises(NetError) as info:
        load_net_info(bad, "ab1")
    message = str(info.value)
    assert "opposite lane 'ba1_0'" in message and f"point {moved} " in message
    assert "at d = -1.60 m" in message


# --- closed-loop runs on both nets ----------------------------------------------------------


def _run(shipped_dir: Path, net: Path, out: Path, *overrides: str) -> RunRecord:
    from cosim.sim.runner import run_scenario
    from cosim.sim.scenario import apply_overrides, load_scenario

    # a 7 m/s lead and a 300 veh/h oncoming flow: the ego waits for a gap, then passes
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_oncoming.toml"), [
        f'scenario.net_file="{net}"', 'scenario.ego_edge="ab1"', "ego.start_s_m=100",
        "scenario.duration_s=25", *overrides])
    run_scenario(scenario, out_dir=out, record_sets=not overrides, fcd=not overrides)
    return read_run(out)


@pytest.fixture(scope="module")
def runs(nets: tuple[Path, Path], shipped_dir: Path, tmp_path_factory: pytest.TempPathFactory
         ) -> tuple[RunRecord, RunRecord]:
    directory = tmp_path_factory.mktemp("runs")
    return (_run(shipped_dir, nets[0], directory / "rh"),
            _run(shipped_dir, nets[1], directory / "lh"))


def _same_passes(a: list[dict], b: list[dict]) -> None:
    """The same pass records (outcome, lead, times; floats to the last bits)."""
    assert len(a) == len(b) >= 1
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key, value in x.items():
            assert (y[key] == pytest.approx(value, abs=1e-9) if isinstance(value, float)
                    else y[key] == value), key


def _angle_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.angle(np.exp(1j * (a - b))))))


@pytest.mark.slow
def test_the_mirror_image_of_a_net_drives_the_mirror_image_of_the_run(
        runs: tuple[RunRecord, RunRecord]) -> None:
    rh, lh = runs
    states = [m["state"] for m in rh.summary["maneuvers"]]
    assert states == ["L", "F", "O", "L"]  # it passes, between oncoming cars
    assert lh.summary["maneuvers"] == rh.summary["maneuvers"]  # the same times too
    _same_passes(lh.summary["passes"], rh.summary["passes"])
    assert lh.summary["collisions"] == rh.summary["collisions"] == 0
    assert lh.summary["min_ttc_oncoming_s"] == pytest.approx(rh.summary["min_ttc_oncoming_s"],
                                                             abs=1e-9)
    a, b = rh.trajectory, lh.trajectory
    assert np.array_equal(a.time_s, b.time_s) and np.array_equal(a.maneuver, b.maneuver)
    assert np.max(np.abs(b.x_m - a.x_m)) < _TOL
    assert np.max(np.abs(b.y_m + a.y_m)) < _TOL
    assert np.max(np.abs(b.psi_rad + a.psi_rad)) < _TOL
    assert np.max(np.abs(b.v_mps - a.v_mps)) < _TOL
    assert np.nanmax(np.abs(b.p_ref_y_m + a.p_ref_y_m)) < _TOL
    assert np.nanmax(np.abs(b.gap_oncoming_m - a.gap_oncoming_m)) < _TOL
    # SUMO's own traffic, on both nets the same (vehicles.csv rounds to 0.1 mm)
    v, w = rh.vehicles, lh.vehicles
    assert np.array_equal(v.vehicle_id, w.vehicle_id)
    assert any(str(i).startswith("flow_oncoming") for i in v.vehicle_id)
    assert np.max(np.abs(w.x_m - v.x_m)) <= 1e-4 and np.max(np.abs(w.y_m + v.y_m)) <= 1e-4
    assert _angle_diff(w.psi_rad, -v.psi_rad) <= 1e-4
    # the plans, the sets and the road model are written mirrored too
    p, q = rh.plans, lh.plans
    assert np.nanmax(np.abs(q.predicted_xy * [1.0, -1.0] - p.predicted_xy)) < _TOL
    assert rh.sets is not None and lh.sets is not None
    assert np.max(np.abs(lh.sets.reach_xy * [1.0, -1.0] - rh.sets.reach_xy)) < 1e-3  # float32
    assert rh.road.path is not None and lh.road.path is not None
    np.testing.assert_allclose(lh.road.path.y_m, -rh.road.path.y_m, atol=1e-9)


@pytest.mark.slow
def test_sight_lines_on_the_mirror_image_are_the_mirror_image(
        nets: tuple[Path, Path], shipped_dir: Path, tmp_path: Path) -> None:
    """Geometric perception: the bends hide the oncoming lane alike (the driver's eye, left
    of the centre line in the planner's frame, is right of it in the left-hand net)."""
    rh, lh = (_run(shipped_dir, net, tmp_path / name, 'perception.model="geometric"')
              for net, name in zip(nets, ("rh", "lh")))
    assert lh.summary["maneuvers"] == rh.summary["maneuvers"]
    a, b = rh.trajectory, lh.trajectory
    assert np.nanmin(a.sight_m) < 150.0  # the bends limit the sight
    assert np.array_equal(a.sight_m, b.sight_m)
    assert np.max(np.abs(b.y_m + a.y_m)) < _TOL and np.max(np.abs(b.psi_rad + a.psi_rad)) < _TOL


def _fcd(path: Path) -> dict[tuple[str, str], tuple[float, float, float]]:
    return {(ts.get("time", ""), v.get("id", "")): (float(v.get("x", "nan")),
                                                    float(v.get("y", "nan")),
                                                    float(v.get("angle", "nan")))
            for ts in ET.parse(path).getroot().iter("timestep") for v in ts.iter("vehicle")}


@pytest.mark.slow
def test_sumos_own_output_is_the_mirror_image(runs: tuple[RunRecord, RunRecord]) -> None:
    rh, lh = runs
    assert rh.path is not None and lh.path is not None
    a, b = _fcd(rh.path / "fcd.xml"), _fcd(lh.path / "fcd.xml")
    assert a.keys() == b.keys() and any(k[1] == "ego" for k in a)
    for key, (x, y, angle) in a.items():
        bx, by, b_angle = b[key]
        assert bx == pytest.approx(x, abs=0.011) and by == pytest.approx(-y, abs=0.011)
        assert math.cos(math.radians(b_angle - (180.0 - angle))) > math.cos(math.radians(0.1))


@pytest.mark.slow
def test_on_a_lefthand_net_the_pass_goes_right(nets: tuple[Path, Path],
                                               runs: tuple[RunRecord, RunRecord]) -> None:
    """In the net's own coordinates: the ego keeps left and passes on the right, into the
    oncoming lane, and every vehicle is on its lane."""
    _, lh = runs
    net = sumolib.net.readNet(str(nets[1]))
    own = shapely.LineString([p for e in ("ab1", "ab2") for p in net.getLane(f"{e}_0").getShape()])
    oncoming = shapely.MultiLineString([net.getLane(f"{e}_0").getShape() for e in ("ba1", "ba2")])
    t = lh.trajectory

    def right_of_own_lane(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed distance [m] to the ego lane's centre line, positive to its right."""
        s = shapely.line_locate_point(own, shapely.points(x, y))
        ahead = shapely.get_coordinates(shapely.line_interpolate_point(own, s + 0.5))
        at = shapely.get_coordinates(shapely.line_interpolate_point(own, s))
        ex, ey = ahead[:, 0] - at[:, 0], ahead[:, 1] - at[:, 1]
        cross = ex * (y - at[:, 1]) - ey * (x - at[:, 0])
        return -np.sign(cross) * shapely.distance(shapely.points(x, y), own)

    offset = right_of_own_lane(t.x_m, t.y_m)
    passing = t.maneuver == "O"
    # at the start the ego is on its lane's centre line, in the net's coordinates
    assert abs(offset[0]) < 0.1
    # during the pass its centre goes a lane width to the right: its footprint is across the
    # centre line (1.6 m to the right), never to the left of its lane
    assert offset[passing].max() > 2.8
    assert offset.min() > -0.5
    width = float(lh.limits.width_m)
    assert (offset + 0.5 * width).max() > 1.6 + 0.5 * width
    # the lead on the ego's lane, the oncoming cars on theirs (their direction's)
    for vid, track in lh.tracks.items():
        if vid == "ego":
            continue
        on = oncoming if vid.startswith("flow_oncoming") else own
        gap = shapely.distance(shapely.points(track.x_m, track.y_m), on)
        assert gap.max() < 0.3, vid


@pytest.mark.slow
def test_the_planners_view_and_the_replay_are_in_the_nets_coordinates(
        runs: tuple[RunRecord, RunRecord]) -> None:
    from cosim.sim.replay import read_layers, replay

    _, lh = runs
    assert lh.path is not None
    layers = read_layers(lh.path / "layers.xml")
    t = lh.trajectory
    errors = []
    for i, time_s in enumerate(t.time_s):
        shapes = {s.name: s for s in layers.get(round(float(time_s), 6), ())}
        if "path" in shapes:  # the NMPC's predicted path starts where the ego is
            x, y = shapes["path"].points[0]
            errors.append(math.hypot(x - t.x_m[i], y - t.y_m[i]))
    assert len(errors) > 200 and max(errors) < 0.01  # the layers round to 1 cm
    result = replay(lh.path)
    assert result.ego_steps > 200 and result.max_ego_error_m <= 0.011


# --- overtake attach ------------------------------------------------------------------------


def _attach(net: Path, directory: Path) -> RunRecord:
    directory.mkdir()
    user_routes(directory / "r.rou.xml", "ab1 ab2", "ba2 ba1", 150, 32.0, truck_depart_s=30.0)
    cfg = directory / "s.sumocfg"
    cfg.write_text(f"""<configuration><input>
        <net-file value="{net}"/><route-files value="r.rou.xml"/></input>
        <time><end value="70"/><step-length value="0.1"/></time>
        <processing><collision.action value="warn"/></processing></configuration>""")
    out = directory / "out"
    assert main(["attach", str(cfg), "--ego", "mine", "--out", str(out),
                 "--set", "perception.range_m=200"]) == 0
    return read_run(out)


@pytest.mark.slow
def test_an_attached_vehicle_on_the_mirror_image_drives_the_mirror_image(
        nets: tuple[Path, Path], tmp_path: Path) -> None:
    rh, lh = _attach(nets[0], tmp_path / "rh"), _attach(nets[1], tmp_path / "lh")
    assert [m["state"] for m in rh.summary["maneuvers"]] == list("LFOL")
    assert lh.summary["maneuvers"] == rh.summary["maneuvers"]
    assert lh.summary["collisions"] == rh.summary["collisions"] == 0
    a, b = rh.trajectory, lh.trajectory
    assert np.max(np.abs(b.x_m - a.x_m)) < _TOL and np.max(np.abs(b.y_m + a.y_m)) < _TOL
    assert np.max(np.abs(b.psi_rad + a.psi_rad)) < _TOL
    _same_passes(lh.summary["passes"], rh.summary["passes"])


@pytest.mark.slow
def test_the_shipped_osm_road_imported_for_left_hand_traffic_drives(
        shipped_dir: Path, tmp_path: Path) -> None:
    """netconvert's OSM import with --lefthand (no <neigh>: the opposite lanes are found by
    geometry, in the mirror): the same winding road with the traffic on its left."""
    from cosim.sim.runner import run_scenario
    from cosim.sim.scenario import apply_overrides, load_scenario

    net = tmp_path / "osm_lh.net.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "--osm-files",
                    str(shipped_dir / "curvy_road.osm"), "--lefthand", "true", "-o", str(net)],
                   check=True, capture_output=True)
    assert load_net_info(net, "100").lefthand
    scenario = apply_overrides(load_scenario(shipped_dir / "curvy_oncoming.toml"),
                               [f'scenario.net_file="{net}"', "scenario.duration_s=30"])
    summary = run_scenario(scenario).to_dict()
    assert [m["state"] for m in summary["maneuvers"]] == ["L", "F", "O", "L"]
    assert summary["collisions"] == 0 and summary["max_off_road_m"] == 0.0
