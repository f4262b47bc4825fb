"""The planner inside your own TraCI (or libsumo) loop: it drives the vehicle "ego" of
attach_example.sumocfg from its departure on, among the simulation's own traffic.

    python sumo_scenarios/attach_example/attach_example.py [--libsumo] [--out DIR]

``overtake attach attach_example.sumocfg --ego ego`` runs the same through the CLI.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import sumolib

from cosim.sim.attach import OvertakeController

HERE = Path(__file__).resolve().parent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--libsumo", action="store_true", help="libsumo instead of TraCI")
    p.add_argument("--out", type=Path, default=Path("runs/attach_example_py"))
    args = p.parse_args()
    if args.libsumo:
        import libsumo as sim
    else:
        import traci as sim
    sim.start([sumolib.checkBinary("sumo"), "-c", str(HERE / "attach_example.sumocfg"),
               "--no-step-log", "true"])
    # the keys of a scenario file that apply to one vehicle: the sight distance SUMO does not
    # model, the planner's parameters, ego.length_m / desired_speed_mps to override the vType
    ctl = OvertakeController(sim, "ego", {"perception": {"range_m": 300.0}})
    try:
        while sim.simulation.getTime() < sim.simulation.getEndTime() and not ctl.done:
            sim.simulationStep()
            # ... your own per-step code: other vehicles, measurements, ...
            ctl.step()
        summary = ctl.summary()
        ctl.write(args.out)  # summary.json, trajectory.csv, vehicles.csv, ... as overtake run
    finally:
        if ctl.move_pending:  # libsumo: SUMO must carry out the last push before it closes
            sim.simulationStep()
        sim.close()
    d = summary.to_dict()
    print(json.dumps({k: d[k] for k in ("maneuvers", "collisions", "min_ttc_oncoming_s",
                                        "end_reason")}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
