"""The ``overtake`` command line: a thin layer over ``cosim.scenario`` and ``cosim.runner``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from cosim.scenario import ScenarioError, apply_overrides, default_scenario_path, load_scenario

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="overtake",
        description="Safe, abortable overtaking on a two-lane road, co-simulated with SUMO.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log FSM transitions")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one scenario (default: the paper scenario)")
    run.add_argument("scenario", nargs="?", type=Path, default=None,
                     help="scenario TOML file (default: the embedded paper scenario)")
    run.add_argument("--out", type=Path, default=None,
                     help="output directory (default: runs/<scenario name>)")
    run.add_argument("--seed", type=int, default=None, help="random seed (default: the file's)")
    run.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="SECTION.KEY=VALUE", help="override a scenario key (repeatable)")
    from cosim.sweep import add_sweep_arguments

    add_sweep_arguments(sub.add_parser(
        "sweep", help="seeded batch of runs over a parameter grid, with statistics"))
    from cosim.bench import add_bench_arguments

    add_bench_arguments(sub.add_parser(
        "bench", help="NMPC backends on the same recorded problems; loop cost per stage"))
    return p


def _format_summary(d: dict[str, Any], out_dir: Path) -> str:
    seq = " ".join(m["state"] for m in d["maneuvers"])
    timeline = ", ".join(f"{m['state']} {m['t_start']:.1f}s" for m in d["maneuvers"])

    def num(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"scenario {d['scenario']}  seed {d['seed']}  ended by {d.get('end_reason', '?')}",
        f"manoeuvres  {seq}   ({timeline})",
        f"overtakes   started {d['overtakes_started']}, completed {d['overtakes_completed']}, "
        f"aborts {d['aborts']}",
        f"safety      collisions {d['collisions']} (SUMO: {d['sumo_collisions']}), "
        f"min gap {num(d['min_distance_m'], '.2f')} m, "
        f"min TTC oncoming {num(d['min_ttc_oncoming_s'], '.2f')} s",
        f"lane use    {d['time_in_opposite_lane_s']:.1f} s across the centre line, "
        f"max intrusion {d['max_intrusion_m']:.2f} m",
        f"inputs      max |a| {d['max_abs_accel_mps2']:.2f} m/s^2, "
        f"max |delta| {d['max_abs_steer_rad']:.3f} rad",
        f"nmpc        {d['nmpc']['backend']}: {d['nmpc']['solves']} solves, "
        f"{d['nmpc']['failures']} failures, median {num(d['nmpc']['median_ms'], '.2f')} ms, "
        f"p95 {num(d['nmpc']['p95_ms'], '.2f')} ms",
        f"speed       {d['sim_time_s']:.1f} s simulated in {d['wall_time_s']:.1f} s "
        f"({d['realtime_factor']:.0f}x real time)",
        f"wrote       {out_dir / 'summary.json'}, {out_dir / 'trajectory.csv'}",
    ]
    return "\n".join(lines)


def _cmd_run(args: argparse.Namespace) -> int:
    from cosim.runner import run_scenario  # imports libsumo: only when a run is asked for

    path = args.scenario or default_scenario_path()
    scenario = apply_overrides(load_scenario(path), args.overrides)
    out_dir = args.out or Path("runs") / scenario.scenario.name
    summary = run_scenario(scenario, seed=args.seed, out_dir=out_dir)
    print(_format_summary(summary.to_dict(), out_dir))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "sweep":
            from cosim.sweep import cmd_sweep

            return cmd_sweep(args)
        if args.command == "bench":
            from cosim.bench import cmd_bench

            return cmd_bench(args)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
