"""The planner against its ablations and SUMO's own driver, on the same traffic.

``overtake compare SPEC.toml --out DIR`` takes a sweep spec (``cosim.studies.sweep``) and runs every
variant on each of its grid points and seeds. A variant is a fixed set of scenario overrides:

==========================  ========================================  ===========================
variant                     overrides                                 what it tests
==========================  ========================================  ===========================
planner                     (none)                                    the method as configured
planner_no_abort            planner.abort = false                     sigma_4 never fires
planner_no_interim          planner.intermediate_reference = false    NMPC tracks p_ref directly
planner_full_lane_change    planner.full_lane_change = true           O targets the lane centre
sumo_driver                 ego.driver = "sumo"                       SUMO LC2013, lcOpposite 1
==========================  ========================================  ===========================

Each variant is one ``run_sweep`` of a derived spec, ``DIR/variants/<variant>.toml``: the
spec's bases (absolute), seeds, timeout and grid, plus the variant's overrides as one-value
grid keys. Its runs go to ``DIR/variants/<variant>/`` (journal, runs.csv, stats.csv, plots),
so ``--resume`` continues any of them. Seeds are the same in every variant, and so is the
traffic: a run's Poisson arrivals depend only on the seed (the ego's behaviour can still change
how SUMO's cars react to it).

Outputs: ``DIR/compare.csv`` (one row per variant and grid point, ``variant`` first),
``DIR/compare.md`` (the same as a Markdown table), ``DIR/compare_<metric>.png`` (one plot per
metric; x = the oncoming density if it is a grid key, else the first grid key; one line per
variant) and ``DIR/compare.json`` (what ran).

Metrics per variant and grid point (over the runs without an error):
success / abort / collision rate with 95 % Wilson intervals (``cosim.studies.stats``; for the SUMO
driver the overtakes are counted from its lane, see ``cosim.sim.runner``), mean time in the
opposite lane, mean and max of the runs' max intrusion, mean intrusion integral, 5th
percentile of the runs' min TTC to oncoming traffic, mean and max of the runs' max |jerk| and
max lateral acceleration.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cosim.sim.scenario import ScenarioError
from cosim.studies import stats as sweep_stats
from cosim.studies.sweep import (
    DENSITY_KEY,
    JOURNAL,
    SweepError,
    SweepResult,
    SweepSpec,
    load_sweep_spec,
    plan_runs,
    read_journal,
    run_row,
    run_sweep,
    toml_literal,
    write_csv_atomic,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: tuple[tuple[str, Any], ...]  # (--set key, value)
    description: str


VARIANTS: tuple[Variant, ...] = (
    Variant("planner", (), "the planner as configured"),
    Variant("planner_no_abort", (("planner.abort", False),), "never aborts"),
    Variant("planner_no_interim", (("planner.intermediate_reference", False),),
            "NMPC gets p_ref directly"),
    Variant("planner_full_lane_change", (("planner.full_lane_change", True),),
            "overtakes on the opposite lane centre"),
    Variant("sumo_driver", (("ego.driver", "sumo"),), "SUMO's LC2013 driver, lcOpposite 1"),
)
VARIANT_NAMES = tuple(v.name for v in VARIANTS)
COMPARE_CSV = "compare.csv"
COMPARE_MD = "compare.md"
COMPARE_JSON = "compare.json"
VARIANTS_DIR = "variants"

# (column, label, unit, has a Wilson interval)
METRICS: tuple[tuple[str, str, str, bool], ...] = (
    ("success_rate", "success rate", "", True),
    ("abort_rate", "abort rate (per overtake started)", "", True),
    ("collision_rate", "collision rate", "", True),
    ("time_in_opposite_lane_mean_s", "time in the opposite lane, mean", "s", False),
    ("max_intrusion_mean_m", "max intrusion, mean", "m", False),
    ("intrusion_integral_mean_m_s", "intrusion integral, mean", "m·s", False),
    ("min_ttc_oncoming_p5_s", "min TTC to oncoming traffic, p5", "s", False),
    ("max_abs_jerk_mean_mps3", "max |jerk|, mean", "m/s³", False),
    ("max_lat_accel_mean_mps2", "max lateral acceleration, mean", "m/s²", False),
)


class CompareError(SweepError):
    """Bad compare input. One line, naming the key or file."""


@dataclass(frozen=True)
class CompareResult:
    out_dir: Path
    compare_csv: Path
    compare_md: Path
    plots: tuple[Path, ...]
    rows: tuple[dict[str, Any], ...]
    sweeps: tuple[tuple[str, SweepResult], ...]
    wall_time_s: float

    @property
    def n_errors(self) -> int:
        return sum(r.n_errors for _, r in self.sweeps)


def select_variants(names: Sequence[str] | None) -> tuple[Variant, ...]:
    if not names:
        return VARIANTS
    out = []
    for name in names:
        match = [v for v in VARIANTS if v.name == name]
        if not match:
            raise CompareError(f"--variants: unknown variant {name!r}; expected some of "
                               f"{', '.join(VARIANT_NAMES)}")
        if match[0] in out:
            raise CompareError(f"--variants: {name!r} given twice")
        out.append(match[0])
    return tuple(out)


def derived_spec_text(spec: SweepSpec, variant: Variant) -> str:
    """The sweep spec of one variant: the spec's grid plus the variant's overrides."""
    for key, _ in variant.overrides:
        if key in spec.grid_keys:
            raise CompareError(f"{spec.path}: grid.{json.dumps(key)}: also set by variant "
                               f"{variant.name}; drop it from the grid or the variant "
                               f"(--variants)")
    bases = [str(b) for b in spec.bases]
    lines = [
        f"# Derived by overtake compare from {spec.path} for variant {variant.name!r}",
        f"# ({variant.description}). Regenerated on every compare; edit the original spec.",
        f"base = {toml_literal(bases if len(bases) > 1 else bases[0])}",
        f"seeds = {spec.seeds}",
    ]
    if spec.timeout_s is not None:
        lines.append(f"timeout_s = {toml_literal(spec.timeout_s)}")
    if spec.save_runs:
        lines.append("save_runs = true")
    lines.append("")
    lines.append("[grid]")
    for key, values in spec.grid:
        lines.append(f"{json.dumps(key)} = {toml_literal(list(values))}")
    for key, value in variant.overrides:
        lines.append(f"{json.dumps(key)} = {toml_literal([value])}")
    return "\n".join(lines) + "\n"


def _prepare(spec_path: Path, out_dir: Path, variants: tuple[Variant, ...], resume: bool
             ) -> tuple[SweepSpec, dict[str, str]]:
    """Validate everything (spec, every derived spec, the out dir) before writing anything."""
    spec = load_sweep_spec(spec_path)
    if out_dir.exists() and not out_dir.is_dir():
        raise CompareError(f"--out {out_dir}: exists and is not a directory")
    texts = {v.name: derived_spec_text(spec, v) for v in variants}
    with tempfile.TemporaryDirectory(prefix="overtake-compare-") as tmp:
        for name, text in texts.items():
            path = Path(tmp) / f"{name}.toml"
            path.write_text(text, encoding="utf-8")
            try:
                load_sweep_spec(path)
            except ScenarioError as exc:
                message = str(exc).replace(str(path), f"{spec.path} (variant {name})")
                raise CompareError(message) from None
    for name in texts:
        journal = out_dir / VARIANTS_DIR / name / JOURNAL
        if journal.exists() and not resume:
            raise CompareError(f"--out {out_dir}: already holds a comparison ({journal}); "
                               f"use --resume to continue it or choose another directory")
    return spec, texts


def run_compare(
    spec_path: str | Path,
    out_dir: str | Path,
    variants: Sequence[str] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: bool = True,
    **sweep_options: Any,
) -> CompareResult:
    """Run every variant on the spec's grid and seeds; write compare.csv/.md and the plots.

    ``sweep_options`` go to ``run_sweep`` (``run_fn``, ``isolate``: tests inject runs).
    Raises ``CompareError`` / ``SweepError`` (``ScenarioError``s) before writing anything if
    the input is invalid.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    chosen = select_variants(variants)
    spec, texts = _prepare(Path(spec_path), out_dir, chosen, resume)
    variants_dir = out_dir / VARIANTS_DIR
    variants_dir.mkdir(parents=True, exist_ok=True)
    sweeps: list[tuple[str, SweepResult]] = []
    rows: list[dict[str, Any]] = []
    for variant in chosen:
        derived = variants_dir / f"{variant.name}.toml"
        derived.write_text(texts[variant.name], encoding="utf-8")
        logger.info("variant %s: %s", variant.name, variant.description)
        if progress:
            print(f"variant     {variant.name} ({variant.description})", file=sys.stderr)
        result = run_sweep(derived, variants_dir / variant.name, workers=workers,
                           scheduler=scheduler, resume=resume, progress=progress,
                           **sweep_options)
        sweeps.append((variant.name, result))
        rows.extend(variant_rows(variant.name, derived, variants_dir / variant.name,
                                 spec.grid_keys))

    table = compare_rows(rows, ["scenario", *spec.grid_keys] if spec.is_batch
                         else list(spec.grid_keys))
    compare_csv = out_dir / COMPARE_CSV
    write_csv_atomic(compare_csv, table)
    compare_md = out_dir / COMPARE_MD
    compare_md.write_text(markdown_table(table, spec.grid_keys, spec.is_batch), encoding="utf-8")
    try:
        plots = plot_compare(table, spec.grid_keys, out_dir)
    except Exception:  # a plot must never cost the user the tables
        logger.exception("could not write the comparison plots")
        plots = ()
    wall = time.perf_counter() - t0
    info = {
        "spec": str(spec.path), "variants": [v.name for v in chosen],
        "overrides": {v.name: {k: val for k, val in v.overrides} for v in chosen},
        "seeds": spec.seeds, "grid": {k: list(v) for k, v in spec.grid},
        "runs": sum(r.n_planned for _, r in sweeps),
        "errors": sum(r.n_errors for _, r in sweeps), "wall_time_s": wall,
    }
    (out_dir / COMPARE_JSON).write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    return CompareResult(out_dir, compare_csv, compare_md, plots, tuple(table), tuple(sweeps),
                         wall)


def variant_rows(variant: str, derived_spec: Path, sweep_dir: Path,
                 grid_keys: Sequence[str]) -> list[dict[str, Any]]:
    """The variant's runs as typed rows (as in its runs.csv), with a ``variant`` column and
    only the original grid keys (the variant's own override keys are dropped)."""
    spec = load_sweep_spec(derived_spec)
    records = read_journal(sweep_dir / JOURNAL)
    out = []
    for task in plan_runs(spec, sweep_dir):
        record = records.get(task.run_id)
        if record is None:
            continue
        row = run_row(task, record, spec.grid_keys)
        for key in spec.grid_keys:
            if key not in grid_keys:
                row.pop(key, None)
        out.append({"variant": variant, **row})
    return out


def _values(rows: Sequence[Mapping[str, Any]], key: str) -> list[float]:
    out = []
    for r in rows:
        if r.get("status") != "ok":
            continue
        v = r.get(key)
        if v is None or v == "":
            continue
        f = float(v)
        if math.isfinite(f):
            out.append(f)
    return out


def _mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values) if values else math.nan


def compare_rows(rows: Sequence[Mapping[str, Any]], group_keys: Sequence[str]
                 ) -> list[dict[str, Any]]:
    """One row per variant and grid point, in run order."""
    stats = sweep_stats.aggregate(rows, ["variant", *group_keys])
    groups: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
    for row in rows:
        key = tuple(repr(row.get(k)) for k in ["variant", *group_keys])
        groups.setdefault(key, []).append(row)
    out = []
    for st in stats:
        key = tuple(repr(st.get(k)) for k in ["variant", *group_keys])
        members = groups[key]
        row: dict[str, Any] = {k: st[k] for k in ["variant", *group_keys]}
        for name in ("n", "n_ok", "n_errors"):
            row[name] = st[name]
        for rate in sweep_stats.RATE_NAMES:
            row.update({rate: st[rate], f"{rate}_lo": st[f"{rate}_lo"],
                        f"{rate}_hi": st[f"{rate}_hi"]})
        row["overtakes_started"] = st["overtakes_started"]
        row["aborts"] = st["aborts"]
        row["n_collision"] = st["n_collision"]
        row["time_in_opposite_lane_mean_s"] = st["time_in_opposite_lane_mean_s"]
        intrusion = _values(members, "max_intrusion_m")
        row["max_intrusion_mean_m"] = _mean(intrusion)
        row["max_intrusion_max_m"] = max(intrusion, default=math.nan)
        row["intrusion_integral_mean_m_s"] = _mean(_values(members, "intrusion_integral_m_s"))
        row["min_ttc_oncoming_p5_s"] = st["min_ttc_oncoming_p5_s"]
        row["runs_with_oncoming_ttc"] = st["runs_with_oncoming_ttc"]
        jerk = _values(members, "max_abs_jerk_mps3")
        row["max_abs_jerk_mean_mps3"] = _mean(jerk)
        row["max_abs_jerk_max_mps3"] = max(jerk, default=math.nan)
        lat = _values(members, "max_lat_accel_mps2")
        row["max_lat_accel_mean_mps2"] = _mean(lat)
        row["max_lat_accel_max_mps2"] = max(lat, default=math.nan)
        out.append(row)
    return out


# --- rendering -----------------------------------------------------------------------------


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _rate_cell(row: Mapping[str, Any], rate: str) -> str:
    v = row.get(rate)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.2f} [{row[f'{rate}_lo']:.2f}, {row[f'{rate}_hi']:.2f}]"


def markdown_table(rows: Sequence[Mapping[str, Any]], grid_keys: Sequence[str],
                   is_batch: bool = False) -> str:
    """compare.csv as a Markdown table (rates with their 95 % Wilson intervals)."""
    keys = (["scenario"] if is_batch else []) + list(grid_keys)
    head = ["variant", *keys, "runs", "success", "aborts / started", "collision",
            "opp. lane [s]", "max intrusion [m]", "intrusion ∫ [m·s]", "TTC p5 [s]",
            "max \\|jerk\\| [m/s³]", "max a_lat [m/s²]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        abort = _rate_cell(r, "abort_rate")
        cells = [
            str(r["variant"]), *(_fmt(r.get(k)) for k in keys),
            f"{r['n_ok']}" + (f" ({r['n_errors']} failed)" if r["n_errors"] else ""),
            _rate_cell(r, "success_rate"),
            f"{abort} ({r['aborts']}/{r['overtakes_started']})",
            _rate_cell(r, "collision_rate"),
            _fmt(r["time_in_opposite_lane_mean_s"], 1),
            f"{_fmt(r['max_intrusion_mean_m'])} (max {_fmt(r['max_intrusion_max_m'])})",
            _fmt(r["intrusion_integral_mean_m_s"]),
            _fmt(r["min_ttc_oncoming_p5_s"]),
            f"{_fmt(r['max_abs_jerk_mean_mps3'], 0)} (max {_fmt(r['max_abs_jerk_max_mps3'], 0)})",
            f"{_fmt(r['max_lat_accel_mean_mps2'], 1)} "
            f"(max {_fmt(r['max_lat_accel_max_mps2'], 1)})",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    notes = (
        "\nRates: value [95 % Wilson interval]; success = at least one overtake completed and "
        "no footprint collision; the abort rate is per overtake started. Other columns: mean "
        "over the runs (max over the runs in brackets); TTC p5 = 5th percentile of the runs' "
        "minimum TTC to oncoming traffic (– when no run had an oncoming car in its path). "
        "sumo_driver overtakes are counted from its lane (cosim.sim.runner).\n"
    )
    return "\n".join(lines) + "\n" + notes


def plot_compare(rows: Sequence[Mapping[str, Any]], grid_keys: Sequence[str], out_dir: Path
                 ) -> tuple[Path, ...]:
    """One PNG per metric: x = the density (or first grid key), one line per variant."""
    from cosim.figures.plots import new_figure

    if not rows:
        return ()
    x_key = DENSITY_KEY if DENSITY_KEY in grid_keys else (grid_keys[0] if grid_keys else None)
    others = [k for k in grid_keys if k != x_key]
    numeric = x_key is not None and all(
        isinstance(r.get(x_key), (int, float)) and not isinstance(r.get(x_key), bool)
        for r in rows)
    categories: list[str] = []
    if x_key is not None and not numeric:
        for r in rows:
            if str(r.get(x_key)) not in categories:
                categories.append(str(r.get(x_key)))
    series: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        name = ", ".join([str(r["variant"]), *(f"{k}={r.get(k)}" for k in others)])
        series.setdefault(name, []).append(r)
    paths = []
    for column, label, unit, has_ci in METRICS:
        fig = new_figure(7.5, 4.5)
        ax = fig.add_subplot()
        if x_key is None:  # no grid: one bar per variant
            names = list(series)
            ys = [float(series[n][0][column]) for n in names]
            ax.bar(range(len(names)), ys, color=[f"C{i}" for i in range(len(names))])
            if has_ci:
                lo = [max(0.0, y - float(series[n][0][f"{column}_lo"])) for y, n in
                      zip(ys, names)]
                hi = [max(0.0, float(series[n][0][f"{column}_hi"]) - y) for y, n in
                      zip(ys, names)]
                ax.errorbar(range(len(names)), ys, yerr=[lo, hi], fmt="none", ecolor="k",
                            capsize=3)
            ax.set_xticks(range(len(names)), names, rotation=20, fontsize="small")
        else:
            n_series = len(series)
            xs_all = [float(r[x_key]) for r in rows] if numeric else \
                list(range(len(categories)))
            nudge = 0.01 * ((max(xs_all) - min(xs_all)) or 1.0)
            for i, (name, members) in enumerate(series.items()):
                xs = [(float(r[x_key]) if numeric else categories.index(str(r[x_key])))
                      + (i - (n_series - 1) / 2.0) * nudge for r in members]
                ys = [float(r[column]) for r in members]
                if has_ci:
                    lo = [0.0 if math.isnan(y) else max(0.0, y - float(r[f"{column}_lo"]))
                          for y, r in zip(ys, members)]
                    hi = [0.0 if math.isnan(y) else max(0.0, float(r[f"{column}_hi"]) - y)
                          for y, r in zip(ys, members)]
                    ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=name)
                else:
                    ax.plot(xs, ys, marker="o", label=name)
            ax.set_xlabel(x_key)
            if not numeric:
                ax.set_xticks(range(len(categories)), categories)
            ax.legend(fontsize="small")
        if has_ci:
            ax.set_ylim(-0.03, 1.03)
        if column == "min_ttc_oncoming_p5_s":  # field studies: a pass ending below is unsafe
            ax.axhline(3.0, ls="--", color="0.5", lw=1.0)
        ax.set_ylabel(f"{label} [{unit}]" if unit else label)
        ax.set_title(label + (" (95 % Wilson intervals)" if has_ci else ""))
        ax.grid(True, alpha=0.3)
        path = out_dir / f"compare_{column}.png"
        fig.savefig(path, dpi=110)
        paths.append(path)
    return tuple(paths)


# --- CLI layer -----------------------------------------------------------------------------


def add_compare_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", type=Path, metavar="SPEC.toml",
                   help="a sweep spec (base scenario(s), [grid], seeds), e.g. "
                        "sumo_scenarios/compare_density.toml")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (compare.csv, compare.md, compare_*.png, "
                        "variants/)")
    p.add_argument("--variants", default=None, metavar="A,B,...",
                   help=f"only these variants (default: all of {', '.join(VARIANT_NAMES)})")
    p.add_argument("--workers", type=int, default=None, metavar="K",
                   help="local worker processes (default: the CPUs available)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster (see overtake sweep)")
    p.add_argument("--resume", action="store_true",
                   help="continue the comparison in DIR: skip runs that finished ok")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bars on stderr")


def cmd_compare(args: argparse.Namespace) -> int:
    """0 = all runs ok, 1 = some runs failed (recorded), 2 = bad input."""
    names = [n.strip() for n in args.variants.split(",") if n.strip()] if args.variants \
        else None
    try:
        result = run_compare(args.spec, args.out, variants=names, workers=args.workers,
                             scheduler=args.scheduler, resume=args.resume,
                             progress=args.progress)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    runs = sum(r.n_planned for _, r in result.sweeps)
    print(f"compare     {len(result.sweeps)} variants, {runs} runs in {result.wall_time_s:.0f} s")
    for row in result.rows:
        cols = list(row)
        keys = cols[1:cols.index("n")]  # the grid keys sit between variant and n
        point = ", ".join(f"{k}={row[k]}" for k in keys[:3]) or "all runs"
        print(f"  {row['variant']:<26} {point:<32} success {_fmt(row['success_rate'])}, "
              f"aborts {row['aborts']}/{row['overtakes_started']}, "
              f"collisions {row['n_collision']}/{row['n_ok']}")
    print(f"wrote       {result.compare_csv}, {result.compare_md}, {len(result.plots)} plots")
    if result.n_errors:
        print(f"warning: {result.n_errors} runs failed, see {result.out_dir / VARIANTS_DIR}/*/"
              f"runs.csv", file=sys.stderr)
        return 1
    return 0

