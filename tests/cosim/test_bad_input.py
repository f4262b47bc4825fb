"""Bad input fails loudly and cleanly: one `error:` line naming the key or file, exit code 2,
no traceback, and nothing written to --out."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.cli import main

SHIPPED = Path(__file__).resolve().parents[2] / "sumo_scenarios"

CASES = {
    "malformed TOML": ("[scenario\nname = 1\n", "malformed TOML"),
    "unknown key": ("[ego]\ndesired_sped = 10\n", "did you mean 'desired_speed'"),
    "wrong type": ('[ego]\ndesired_speed_mps = "fast"\n', "ego.desired_speed_mps"),
    "negative speed": ("[lead]\nspeed_mps = -5\n", "lead.speed_mps"),
    "N < 1": ("[planner.nmpc]\nhorizon_steps = 0\n", "horizon_steps"),
    "Ts <= 0": ("[planner.nmpc]\nstep_s = 0\n", "step_s"),
    "sensing radius <= 0": ("[planner.risk]\nsensing_radius_m = 0\n", "sensing_radius_m"),
    "missing net file": ('[scenario]\nnet_file = "nope.net.xml"\n', "nope.net.xml"),
    "unreadable net file": ('[scenario]\nnet_file = "garbage.net.xml"\n', "garbage.net.xml"),
    "net without opposite lanes": ('[scenario]\nnet_file = "noopp.net.xml"\n', "opposite"),
}


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bad")
    (d / "garbage.net.xml").write_text("this is not a SUMO network")
    netconvert = shutil.which("netconvert") or str(Path(__import__("sumo").SUMO_HOME) / "bin" /
                                                    "netconvert")
    subprocess.run([netconvert, "--node-files", str(SHIPPED / "road.nod.xml"), "--edge-files",
                    str(SHIPPED / "road.edg.xml"), "--no-turnarounds", "-o",
                    str(d / "noopp.net.xml")], check=True, capture_output=True)
    for i, (text, _) in enumerate(CASES.values()):
        (d / f"case{i}.toml").write_text(text)
    return d


@pytest.mark.parametrize("index,case", list(enumerate(CASES)))
def test_bad_scenario_input_gives_one_error_line_exit_2_and_writes_nothing(
        bad_dir, index, case, capsys):
    out = bad_dir / f"out{index}"
    code = main(["run", str(bad_dir / f"case{index}.toml"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error:") and err.count("\n") == 1, err
    assert CASES[case][1] in err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("override,needle", [
    ("lead.sped=3", "lead.sped"),
    ("ego.desired_speed=-1", "desired_speed"),
    ("nosuchsection.key=1", "nosuchsection"),
    ("planner.abort", "planner.abort"),
])
def test_bad_overrides_give_one_error_line_and_exit_2(tmp_path, capsys, override, needle):
    out = tmp_path / "out"
    assert main(["run", "--set", override, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1 and needle in err
    assert not out.exists()


def test_a_sweep_grid_over_an_unknown_key_is_rejected_before_anything_runs(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(f'base = "{SHIPPED / "paper_overtake_abort.toml"}"\nseeds = 1\n'
                    '[grid]\n"oncoming.flow_veh_per_huor" = [0, 100]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "flow_veh_per_huor" in err
    assert not out.exists()


def test_the_command_line_itself_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[ego]\ndesired_speed_mps = -3\n")
    proc = subprocess.run([sys.executable, "-m", "cosim", "run", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error:") and "Traceback" not in proc.stderr


@pytest.mark.parametrize("where", ["before", "after"])
def test_global_options_work_before_and_after_the_command(tmp_path, where):
    run = ["run", "--set", "scenario.duration_s=0.5", "--out", str(tmp_path / "out")]
    argv = ["-v", *run] if where == "before" else [*run[:1], "-v", *run[1:]]
    proc = subprocess.run([sys.executable, "-m", "cosim", *argv], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "INFO cosim.sim.runner: paper_overtake_abort seed 0" in proc.stderr  # -v: INFO logs
    quiet = subprocess.run([sys.executable, "-m", "cosim", *run], capture_output=True, text=True)
    assert quiet.returncode == 0 and "INFO" not in quiet.stderr
