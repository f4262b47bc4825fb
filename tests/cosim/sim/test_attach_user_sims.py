"""``overtake attach`` on user simulations written the ways SUMO allows (gzipped routes, a
begin time, a trip or a flow as the ego, routes that leave the two-lane road): each either
runs with the planner driving, or is one ``error:`` line naming the file, exit 2, nothing
written."""

from __future__ import annotations

import gzip
from pathlib import Path

import pytest

from cosim.cli import main
from tests.helpers.cli import refused

pytestmark = pytest.mark.sumo

_ROUTES = """<routes>
    <vType id="car" length="4.5" width="1.8" maxSpeed="20" speedDev="0" lcOpposite="0"/>
    <vType id="mine" length="4.8" width="1.9" maxSpeed="25"/>
    <route id="east" edges="eastbound"/><route id="west" edges="westbound"/>
    <flow id="west" type="car" route="west" begin="0" end="3600" vehsPerHour="200"
          departSpeed="max"/>
    {ego}
</routes>"""
_EGO = '<vehicle id="ego" type="mine" route="east" depart="{depart}" departSpeed="max"/>'


def _sim(tmp_path: Path, shipped_dir: Path, *, ego: str | None = None, depart_s: float = 2.0,
         begin_s: float = 0.0, end_s: float = 30.0, step_s: float = 0.1,
         routes_name: str = "r.rou.xml") -> Path:
    """A sumocfg on the shipped straight road: oncoming cars and the vehicle "ego"."""
    text = _ROUTES.format(ego=ego if ego is not None else _EGO.format(depart=f"{depart_s:g}"))
    routes = tmp_path / routes_name
    if routes_name.endswith(".gz"):
        routes.write_bytes(gzip.compress(text.encode()))
    else:
        routes.write_text(text)
    cfg = tmp_path / "s.sumocfg"
    cfg.write_text(f"""<configuration><input>
        <net-file value="{shipped_dir / 'road.net.xml'}"/>
        <route-files value="{routes_name}"/></input>
        <time><begin value="{begin_s:g}"/><end value="{end_s:g}"/>
        <step-length value="{step_s:g}"/></time></configuration>""")
    return cfg


def _refused(cfg: Path, ego: str, out: Path, capsys: pytest.CaptureFixture[str]) -> str:
    return refused(["attach", str(cfg), "--ego", ego], out, capsys)


def test_sumo_refusing_a_routes_file_names_the_file_and_the_reason(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """libsumo raises SUMO's message about a routes file and writes nothing to fd 2: the
    error line said "SUMO refused it: no reason given"."""
    cfg = _sim(tmp_path, shipped_dir)
    (tmp_path / "r.rou.xml").write_text("<routes><vehicle id='ego'")
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "SUMO refused it" in err and "r.rou.xml" in err and "line/column" in err
    import libsumo

    # and libsumo is closed again: the next simulation of this process starts (it was
    # refused: "libsumo runs one simulation per process")
    assert not libsumo.simulation.isLoaded()
    _sim(tmp_path, shipped_dir, ego='<vehicle id="ego" type="nope" route="east" depart="1"/>')
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "vehicle type 'nope' for vehicle 'ego' is not known" in err


def test_a_step_other_than_the_planners_is_refused_before_the_run(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """It was found out at the departure, after running the simulation up to it (and a
    vehicle that never departed was "never departed" instead); the hint named an option
    `overtake attach` does not have (--step-length)."""
    cfg = _sim(tmp_path, shipped_dir, step_s=1.0, depart_s=25.0, end_s=20.0)
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "the simulation steps 1 s and the planner 0.1 s" in err
    assert '<step-length value="0.1"/>' in err and "--step-length" not in err
    # the planner's own step set to the simulation's: accepted up to the departure check
    assert main(["attach", str(cfg), "--ego", "ego", "--set", "planner.nmpc.step_s=1.0",
                 "--out", str(tmp_path / "o")]) == 2
    assert "not before the simulation's end" in capsys.readouterr().err


@pytest.mark.parametrize("depart_s, begin_s, end_s, expected", [
    (5.0, 20.0, 40.0, "it departs at t = 5 s, before the simulation's begin (t = 20 s)"),
    (50.0, 0.0, 30.0, "it departs at t = 50 s, not before the simulation's end (t = 30 s)"),
])
def test_an_ego_due_outside_the_simulated_time_is_said_before_the_run(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str],
        depart_s: float, begin_s: float, end_s: float, expected: str) -> None:
    """SUMO drops a vehicle due before its begin time; both were "never departed" after
    the whole simulation had run."""
    cfg = _sim(tmp_path, shipped_dir, depart_s=depart_s, begin_s=begin_s, end_s=end_s)
    assert expected in _refused(cfg, "ego", tmp_path / "o", capsys)


def test_a_depart_in_hours_minutes_seconds_is_read_as_sumo_reads_it(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _sim(tmp_path, shipped_dir, begin_s=20.0, ego='<vehicle id="ego" type="mine" '
               'route="east" depart="0:00:05"/>')
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "it departs at t = 5 s, before the simulation's begin (t = 20 s)" in err


def test_gzipped_routes_are_read_for_the_vehicle_ids(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """SUMO reads .rou.xml.gz; the ids were not looked up in it, and a misspelt --ego ran the
    whole simulation to say "never departed"."""
    cfg = _sim(tmp_path, shipped_dir, routes_name="r.rou.xml.gz")
    err = _refused(cfg, "eg", tmp_path / "o", capsys)
    assert "no such vehicle in its route files (did you mean 'ego'?)" in err


def test_a_vtype_wider_than_the_lane_is_blamed_on_the_simulation(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The width came from the user's vType, but the error line blamed "--set: ego.width_m",
    which the user had not set."""
    cfg = _sim(tmp_path, shipped_dir, ego='<vType id="wide" length="5" width="3.9"/>'
               '<vehicle id="ego" type="wide" route="east" depart="2"/>')
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert err.startswith(f"error: {cfg}: vehicle 'ego': its vType 'wide' is 3.9 m wide, "
                          "wider than its lane (3.5 m)"), err
    assert "--set" not in err


def test_an_ego_departing_within_the_end_margin_is_refused_not_an_empty_run(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Control ended before its first step: exit 0 and a run directory with no rows."""
    cfg = _sim(tmp_path, shipped_dir, ego='<vehicle id="ego" type="mine" route="east" '
               'depart="2" departSpeed="max" departPos="2950"/>')
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "vehicle 'ego' departed 52 m before the end of the road" in err
    assert "scenario.road_end_margin_m = 100 m" in err


# --- a route that leaves the two-lane road -----------------------------------------------------


def _edges(*pairs: tuple[str, str], two_way: bool = True) -> str:
    rows = []
    for a, b in pairs:
        rows.append(f'  <edge id="{a}{b}" from="{a}" to="{b}" numLanes="1" speed="20"/>')
        if two_way:
            rows.append(f'  <edge id="{b}{a}" from="{b}" to="{a}" numLanes="1" speed="20"/>')
    return "\n".join(rows)


def _leaving_sim(directory: Path, kind: str) -> Path:
    """A 500 m two-lane road a-b, then "bc" on from b: one-way, or past traffic lights at b
    (side roads b-d, b-e); the vehicle "mine" routed over both, a slow truck ahead of it."""
    from tests.helpers.nets import plain_net

    light = ' type="traffic_light"' if kind == "lights" else ""
    nodes = (f'  <node id="a" x="0" y="0"/>\n  <node id="b" x="500" y="0"{light}/>\n'
             '  <node id="c" x="900" y="0"/>\n  <node id="d" x="500" y="300"/>\n'
             '  <node id="e" x="500" y="-300"/>')
    edges = _edges(("a", "b"), ("b", "d"), ("b", "e")) + "\n" + _edges(
        ("b", "c"), two_way=kind != "one-way")
    net = plain_net(directory, "n", nodes, edges)
    (directory / "r.rou.xml").write_text("""<routes>
        <vType id="truck" length="10" width="2.4" maxSpeed="6" sigma="0" lcOpposite="0"/>
        <vType id="mine" length="4.8" width="1.9" maxSpeed="14"/>
        <vehicle id="truck" type="truck" depart="0" departPos="80" departSpeed="max">
            <route edges="ab bc"/></vehicle>
        <vehicle id="mine" type="mine" depart="1" departPos="10" departSpeed="10">
            <route edges="ab bc"/></vehicle>
    </routes>""")
    cfg = directory / "s.sumocfg"
    cfg.write_text(f"""<configuration><input><net-file value="{net.name}"/>
        <route-files value="r.rou.xml"/></input>
        <time><end value="90"/><step-length value="0.1"/></time></configuration>""")
    return cfg


def test_the_planner_drives_to_where_the_route_leaves_the_road_and_sumo_on(
        tmp_path: Path) -> None:
    """A route on past the two-lane road (here one-way on from b) was refused whole, the
    planner driving nothing of it: now it drives the two-lane start and hands the vehicle
    back there, and SUMO drives it on along the rest of its route."""
    import libsumo
    import sumolib

    from cosim.sim.attach import OvertakeController

    cfg = _leaving_sim(tmp_path, "one-way")
    libsumo.start([sumolib.checkBinary("sumo"), "-c", str(cfg), "--no-step-log", "true"])
    edges = set()
    try:
        ctl = OvertakeController(libsumo, "mine", {"perception": {"range_m": 200.0}})
        while libsumo.simulation.getMinExpectedNumber() > 0:
            libsumo.simulationStep()
            ctl.step()
            if ctl.done and "mine" in libsumo.vehicle.getIDList():
                edges.add(libsumo.vehicle.getRoadID("mine"))
        summary = ctl.summary().to_dict()
    finally:
        libsumo.close()
    assert ctl.departure is not None
    assert ctl.departure.route == ("ab",) and ctl.departure.route_beyond == ("bc",)
    assert "edge 'bc' has no opposite lane" in ctl.departure.beyond_reason
    assert summary["end_reason"] == "road_end" and summary["collisions"] == 0
    assert "bc" in edges  # SUMO drove it on along its own route after the hand-back


def test_attach_records_the_route_beyond_the_road(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from cosim.sim.rundir import read_run

    cfg = _leaving_sim(tmp_path, "lights")
    out = tmp_path / "out"
    assert main(["attach", str(cfg), "--ego", "mine", "--out", str(out)]) == 0
    assert "the planner drives it over ['ab'], SUMO from 'bc' on" in caplog.text
    run = read_run(out)
    meta = run.scenario["attach"]
    assert meta["route"] == ["ab"] and meta["route_beyond"] == ["bc"]
    assert "traffic light 'b'" in meta["route_beyond_reason"]
    s = run.summary
    assert s["end_reason"] == "road_end" and s["collisions"] == 0
    assert s["max_off_road_m"] <= 0.0
    ego = run.tracks["ego"]
    assert max(ego.x_m) < 500.0  # handed back before the lights


def test_a_hand_back_by_duration_waits_until_it_is_back_in_its_lane(tmp_path: Path) -> None:
    """scenario.duration_s running out mid-overtake handed the vehicle back in the opposite
    lane: SUMO's driver, its route then the opposite edge alone, turned it round there (it
    drove back west at 14 m/s); just back on its edge 1.5 m off its lane's centre, SUMO kept
    it 0.85 m across the centre line."""
    import libsumo
    import sumolib

    from cosim.sim.attach import OvertakeController

    cfg = _leaving_sim(tmp_path, "two-lane")

    def drive(duration_s: float | None) -> tuple[dict, list[tuple[float, float, str, float]]]:
        """The summary, and (x [m], angle [deg], edge, lateral offset [m]) after the end."""
        settings: dict = {"perception": {"range_m": 200.0}}
        if duration_s is not None:
            settings["scenario"] = {"duration_s": duration_s}
        libsumo.start([sumolib.checkBinary("sumo"), "-c", str(cfg), "--no-step-log", "true"])
        after = []
        try:
            ctl = OvertakeController(libsumo, "mine", settings)
            while libsumo.simulation.getMinExpectedNumber() > 0:
                libsumo.simulationStep()
                ctl.step()
                v = libsumo.vehicle
                if ctl.done and "mine" in v.getIDList():
                    after.append((v.getPosition("mine")[0], v.getAngle("mine"),
                                  v.getRoadID("mine"), v.getLateralLanePosition("mine")))
            return ctl.summary().to_dict(), after
        finally:
            libsumo.close()

    whole, _ = drive(None)
    o = next(m for m in whole["maneuvers"] if m["state"] == "O")
    summary, after = drive(0.5 * (o["t_start"] + o["t_end"]))  # ends mid-overtake
    assert summary["end_reason"] == "duration" and summary["collisions"] == 0
    assert summary["sim_time_s"] >= o["t_end"]  # control went on until back in its lane
    xs = [x for x, *_ in after]
    assert all(b > a for a, b in zip(xs, xs[1:]))  # never turned round
    # eastwards (SUMO recentring it in its first step turns it by ~11 deg; round: 270)
    assert all(abs(angle - 90.0) < 15.0 for _, angle, _, _ in after)
    assert all(abs(offset) <= 0.3 + 1e-6 for *_, offset in after)
    assert after[-1][2] == "bc"  # on along its route


# --- the controller in a loop that does not step it once per simulation step ------------------


def _loop(cfg: Path, out: Path, calls_per_step: int, every: int = 1) -> None:
    """libsumo to t = 12 s, ``ctl.step()`` ``calls_per_step`` times after every ``every``-th
    simulation step; the run written to ``out``."""
    import libsumo
    import sumolib

    from cosim.sim.attach import OvertakeController

    libsumo.start([sumolib.checkBinary("sumo"), "-c", str(cfg), "--no-step-log", "true"])
    ctl = OvertakeController(libsumo, "ego")
    try:
        n = 0
        while libsumo.simulation.getTime() < 12.0:
            libsumo.simulationStep()
            n += 1
            if n % every == 0:
                for _ in range(calls_per_step):
                    ctl.step()
        ctl.write(out)
    finally:
        if ctl.move_pending:  # SUMO carries out the last push before libsumo closes
            libsumo.simulationStep()
        libsumo.close()


def test_two_calls_per_simulation_step_drive_as_one(tmp_path: Path, shipped_dir: Path
                                                    ) -> None:
    """The second call integrated the plan again: the vehicle went twice as far as SUMO's
    time, each time recorded twice (the only sign a "did not put it where pushed" warning)."""
    cfg = _sim(tmp_path, shipped_dir)
    _loop(cfg, tmp_path / "once", 1)
    _loop(cfg, tmp_path / "twice", 2)
    once = (tmp_path / "once" / "trajectory.csv").read_bytes()
    assert (tmp_path / "twice" / "trajectory.csv").read_bytes() == once
    assert once.count(b"\n") > 90  # 2.1 s to 12 s


def test_a_call_after_two_simulation_steps_ends_control_with_an_error(
        tmp_path: Path, shipped_dir: Path) -> None:
    """Each 0.1 s plan was held for 0.2 s: the vehicle drove on, wrongly, with a warning."""
    import libsumo

    cfg = _sim(tmp_path, shipped_dir)
    with pytest.raises(Exception, match=r"went from t = 2\.\d s to 2\.\d s since the last "
                                        r"step\(\) \(one call after each simulationStep"):
        _loop(cfg, tmp_path / "o", 1, every=2)
    assert not (tmp_path / "o").exists()
    assert not libsumo.simulation.isLoaded()


def test_a_push_left_at_the_callers_finish_stays_pending_until_sumo_steps(
        tmp_path: Path, shipped_dir: Path) -> None:
    """finish() and summary() cleared move_pending though SUMO had not carried out the last
    moveToXY: a loop stepping once more while it is set closed libsumo with it pending, and
    the next simulation of the process lost vehicles (here the oncoming car "west.0" was
    missing from the second of two identical runs)."""
    import libsumo
    import sumolib

    from cosim.sim.attach import OvertakeController

    cfg = _sim(tmp_path, shipped_dir)
    libsumo.start([sumolib.checkBinary("sumo"), "-c", str(cfg), "--no-step-log", "true"])
    try:
        ctl = OvertakeController(libsumo, "ego")
        while libsumo.simulation.getTime() < 5.0:
            libsumo.simulationStep()
            ctl.step()
        ctl.summary()  # the caller's end: the last push not carried out yet
        assert ctl.done and ctl.move_pending
        ctl.step()  # no simulation step since: still pending
        assert ctl.move_pending
        libsumo.simulationStep()
        ctl.step()
        assert not ctl.move_pending
    finally:
        libsumo.close()
    for run in ("a", "b"):  # two runs in this process: the same vehicles
        _loop(cfg, tmp_path / run, 1)
    seen = [{row.split(",")[1] for row in (tmp_path / r / "vehicles.csv").read_text()
             .splitlines()[1:]} for r in ("a", "b")]
    assert seen[0] == seen[1] == {"ego", "west.0"}


def test_an_ego_sumo_cannot_insert_says_so(tmp_path: Path, shipped_dir: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A car stopped where the ego is to depart: it waited for insertion all along, and the
    error line read as if the id were wrong ("never departed")."""
    cfg = _sim(tmp_path, shipped_dir, ego='<vehicle id="parked" type="car" route="east" '
               'depart="0" departPos="30"><stop lane="eastbound_0" endPos="30" '
               'duration="1000"/></vehicle><vehicle id="ego" type="mine" route="east" '
               'depart="2" departPos="25"/>', end_s=10.0)
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "vehicle 'ego' never departed (the simulation ran to t = 10 s): SUMO could not " \
           "insert it" in err


def test_an_error_sumo_finds_at_insertion_is_an_error_line(
        tmp_path: Path, shipped_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """departLane="1" on a one-lane edge: SUMO raises FatalTraCIError when the vehicle is
    due, which was not caught (a traceback, exit 1)."""
    import libsumo

    cfg = _sim(tmp_path, shipped_dir, ego='<vehicle id="ego" type="mine" route="east" '
               'depart="2" departLane="1"/>')
    err = _refused(cfg, "ego", tmp_path / "o", capsys)
    assert "SUMO stopped at t = 2 s: Invalid departLane definition for vehicle 'ego'" in err
    assert not libsumo.simulation.isLoaded()  # the next run of the process starts
    (tmp_path / "ok").mkdir()
    ok = _sim(tmp_path / "ok", shipped_dir, end_s=6.0)
    assert main(["attach", str(ok), "--ego", "ego", "--out", str(tmp_path / "o2")]) == 0
