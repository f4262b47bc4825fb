"""The ``overtake`` command line: a thin layer over ``cosim.sim.scenario`` and ``cosim.sim.runner``.

Commands: ``run`` (one scenario; ``--plot`` figures, ``--fcd`` SUMO FCD output, ``--gui``
live in sumo-gui), ``plot`` (figures of a run directory), ``sweep`` (seeded batch over a
grid), ``compare`` (the planner, its ablations and SUMO's own driver on a sweep spec),
``report`` (regenerate docs/results.md), ``bench`` (NMPC backends), ``campaign``
(randomized safety campaign).
Bad input: one ``error:`` line on stderr, exit code 2, nothing written.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from cosim.sim.scenario import ScenarioError, apply_overrides, default_scenario_path, load_scenario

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
    run.add_argument("--plot", action="store_true",
                     help="record the sets and write the figures and animation.gif to --out")
    run.add_argument("--fcd", action="store_true",
                     help="write SUMO FCD output to OUT/fcd.xml and OUT/replay.sumocfg "
                          "(replay it: sumo-gui -c OUT/replay.sumocfg)")
    run.add_argument("--gui", action="store_true",
                     help="run live in sumo-gui through TraCI (needs a display)")
    plot = sub.add_parser("plot", help="the paper's figures (PNG) and an animation of a run")
    plot.add_argument("run_dir", type=Path, metavar="DIR", help="a run directory (overtake run)")
    _add_animation_arguments(plot)
    from cosim.studies.compare import add_compare_arguments

    add_compare_arguments(sub.add_parser(
        "compare", help="planner, ablations and SUMO's driver on every point of a sweep spec"))
    from cosim.figures.report import add_report_arguments

    add_report_arguments(sub.add_parser(
        "report", help="regenerate docs/results.md and its figures (takes minutes)"))
    from cosim.studies.sweep import add_sweep_arguments

    add_sweep_arguments(sub.add_parser(
        "sweep", help="seeded batch of runs over a parameter grid, with statistics"))
    from cosim.studies.bench import add_bench_arguments

    add_bench_arguments(sub.add_parser(
        "bench", help="NMPC backends on the same recorded problems; loop cost per stage"))
    from cosim.studies.campaign import add_campaign_arguments

    add_campaign_arguments(sub.add_parser(
        "campaign", help="randomized safety campaign: variants over random scenarios"))
    return p


def _add_animation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-animation", dest="animation", action="store_false",
                   help="only the PNG figures")
    p.add_argument("--every", type=int, default=None, metavar="N",
                   help="animation: one frame every N steps (default: at most 150 frames)")
    p.add_argument("--from", dest="t_start_s", type=float, default=None, metavar="T",
                   help="animation: start at T seconds")
    p.add_argument("--to", dest="t_end_s", type=float, default=None, metavar="T",
                   help="animation: end at T seconds")
    p.add_argument("--format", dest="fmt", choices=("gif", "mp4"), default="gif",
                   help="animation file format (mp4 needs ffmpeg)")


def _format_summary(d: dict[str, Any], out_dir: Path) -> str:
    seq = " ".join(m["state"] for m in d["maneuvers"])
    timeline = ", ".join(f"{m['state']} {m['t_start']:.1f}s" for m in d["maneuvers"])
    sumo_driven = d.get("driver") == "sumo"
    if sumo_driven:
        seq, timeline = "-", "SUMO drives the ego; passes counted from its lane"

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
        f"ride        max |jerk| {num(d.get('max_abs_jerk_mps3'), '.1f')} m/s^3, "
        f"max |lateral accel| {num(d.get('max_lat_accel_mps2'), '.2f')} m/s^2",
        "nmpc        none (SUMO's driver)" if sumo_driven else
        f"nmpc        {d['nmpc']['backend']}: {d['nmpc']['solves']} solves, "
        f"{d['nmpc']['failures']} failures, median {num(d['nmpc']['median_ms'], '.2f')} ms, "
        f"p95 {num(d['nmpc']['p95_ms'], '.2f')} ms",
        f"speed       {d['sim_time_s']:.1f} s simulated in {d['wall_time_s']:.1f} s "
        f"({d['realtime_factor']:.0f}x real time)",
        f"wrote       {out_dir / 'summary.json'}, {out_dir / 'trajectory.csv'}",
    ]
    faults = d.get("faults") or {}
    if any(faults.values()):
        lines.insert(-2, "faults      " + ", ".join(f"{k} {v}" for k, v in faults.items()))
    return "\n".join(lines)


def _cmd_run(args: argparse.Namespace) -> int:
    from cosim.sim.runner import run_scenario  # imports libsumo: only when a run is asked for
    from cosim.sim.sumo_world import has_display

    path = args.scenario or default_scenario_path()
    scenario = apply_overrides(load_scenario(path), args.overrides)
    if args.gui and not has_display():
        raise ScenarioError("--gui: no display (DISPLAY is not set); run with --fcd and "
                            "replay it where there is one: sumo-gui -c OUT/replay.sumocfg")
    out_dir = args.out or Path("runs") / scenario.scenario.name
    if out_dir.exists() and not out_dir.is_dir():
        raise ScenarioError(f"--out {out_dir}: exists and is not a directory")
    summary = run_scenario(scenario, seed=args.seed, out_dir=out_dir, record_sets=args.plot,
                           fcd=args.fcd, gui=args.gui)
    print(_format_summary(summary.to_dict(), out_dir))
    if args.fcd:
        print(f"fcd         {out_dir / 'fcd.xml'}; replay: sumo-gui -c "
              f"{out_dir / 'replay.sumocfg'}")
    if args.plot:
        from cosim.figures.plots import plot_run

        paths = plot_run(out_dir, animation=True)
        print(f"figures     {', '.join(str(p) for p in paths)}")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    import shutil

    from cosim.figures.animation import AnimationError
    from cosim.figures.plots import RunDirError, plot_run

    if args.every is not None and args.every < 1:
        raise ScenarioError(f"--every: must be >= 1, got {args.every}")
    if args.animation and args.fmt == "mp4" and shutil.which("ffmpeg") is None:
        raise ScenarioError("--format mp4: needs ffmpeg on PATH; use --format gif")
    try:
        paths = plot_run(args.run_dir, animation=args.animation, every=args.every,
                         t_start_s=args.t_start_s, t_end_s=args.t_end_s, fmt=args.fmt)
    except (RunDirError, AnimationError) as exc:
        raise ScenarioError(str(exc)) from None
    print(f"wrote       {', '.join(str(p) for p in paths)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "plot":
            return _cmd_plot(args)
        if args.command == "sweep":
            from cosim.studies.sweep import cmd_sweep

            return cmd_sweep(args)
        if args.command == "compare":
            from cosim.studies.compare import cmd_compare

            return cmd_compare(args)
        if args.command == "report":
            from cosim.figures.report import cmd_report

            return cmd_report(args)
        if args.command == "bench":
            from cosim.studies.bench import cmd_bench

            return cmd_bench(args)
        if args.command == "campaign":
            from cosim.studies.campaign import cmd_campaign

            return cmd_campaign(args)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
