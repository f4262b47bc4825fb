"""The studies' figures: a sweep's rate plots, a comparison's plot per metric, the passing
sight distance study's ratio plot.

The studies (``cosim.studies``) draw nothing themselves; ``run_sweep`` and ``run_compare`` take
these functions as their ``plot`` callbacks, which the command line and the report pass.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from cosim.figures.style import new_figure
from cosim.studies.compare import METRICS
from cosim.studies.psd import PSD_TARGET_RATIO, SpeedRow
from cosim.studies.sweep import DENSITY_KEY, SweepSpec


def plot_sweep(spec: SweepSpec, stat_rows: Sequence[Mapping[str, Any]], out_dir: Path
               ) -> tuple[Path, ...]:
    """The sweep's abort_rate.png and success_collision.png (``run_sweep(plot=...)``): x = the
    oncoming density if it is a grid key, else the first grid key; one line per other key."""
    keys = list(spec.grid_keys)
    if spec.is_batch:
        keys = ["scenario", *keys]
    if spec.grid_keys:
        x_key = DENSITY_KEY if DENSITY_KEY in keys else spec.grid_keys[0]
        others = [k for k in keys if k != x_key]
    else:
        x_key, others = None, keys
    return plot_rates(stat_rows, x_key, others, out_dir)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _label(key: str, value: Any) -> str:
    if isinstance(value, bool):  # as the user wrote it in the spec (TOML)
        value = "true" if value else "false"
    return f"{key}={value}"


def _series(
    stats: Sequence[Mapping[str, Any]], x_key: str | None, other_keys: Sequence[str]
) -> dict[str, list[Mapping[str, Any]]]:
    out: dict[str, list[Mapping[str, Any]]] = {}
    for row in stats:
        name = ", ".join(_label(k, row.get(k)) for k in other_keys) or "all runs"
        out.setdefault(name, []).append(row)
    if x_key is not None and all(_is_number(r.get(x_key)) for r in stats):
        for rows in out.values():
            rows.sort(key=lambda r: r[x_key])
    return out


def plot_rates(
    stats: Sequence[Mapping[str, Any]],
    x_key: str | None,
    other_keys: Sequence[str],
    out_dir: Path,
) -> tuple[Path, ...]:
    """Write abort_rate.png and success_collision.png; one line per combination of
    ``other_keys``, error bars = Wilson 95 % intervals. ``x_key`` None: x = other keys."""
    if not stats:
        return ()
    if x_key is None:  # no grid: one point per scenario, categorical
        x_key, other_keys = other_keys[0] if other_keys else "scenario", []
    series = _series(stats, x_key, other_keys)
    numeric = all(_is_number(r.get(x_key)) for r in stats)
    categories: list[str] = []
    if not numeric:
        for r in stats:
            if str(r.get(x_key)) not in categories:
                categories.append(str(r.get(x_key)))
    xs_all = [float(r[x_key]) for r in stats] if numeric else list(range(len(categories)))
    span = (max(xs_all) - min(xs_all)) or 1.0
    # Nudge the series apart sideways so overlapping error bars stay readable.
    nudge = 0.008 * span

    def xs_of(rows: list[Mapping[str, Any]], i: int) -> list[float]:
        base = [float(r[x_key]) if numeric else categories.index(str(r.get(x_key)))
                for r in rows]
        return [x + (i - (len(series) - 1) / 2.0) * nudge for x in base]

    def draw(ax: Any, rate: str, marker: str, extra_label: str = "") -> None:
        for i, (name, rows) in enumerate(series.items()):
            ys = [float(r[rate]) for r in rows]
            lo = [max(0.0, y - float(r[f"{rate}_lo"])) if not math.isnan(y) else 0.0
                  for y, r in zip(ys, rows)]
            hi = [max(0.0, float(r[f"{rate}_hi"]) - y) if not math.isnan(y) else 0.0
                  for y, r in zip(ys, rows)]
            label = f"{extra_label}{name}" if len(series) > 1 or extra_label else None
            ax.errorbar(xs_of(rows, i), ys, yerr=[lo, hi], marker=marker, capsize=3,
                        label=label)
        ax.set_xlabel(x_key)
        ax.set_ylim(-0.03, 1.03)
        ax.grid(True, alpha=0.3)
        if not numeric:
            ax.set_xticks(range(len(categories)), categories, rotation=20)
        if len(series) > 1:
            ax.legend(fontsize="small")

    paths = []
    fig = new_figure(7.0, 4.5)
    ax = fig.add_subplot()
    draw(ax, "abort_rate", "o")
    ax.set_ylabel("aborts per overtake started")
    ax.set_title("Abort rate (95 % Wilson intervals)")
    paths.append(out_dir / "abort_rate.png")
    fig.savefig(paths[-1], dpi=120)

    fig = new_figure(11.0, 4.5)
    left, right = fig.subplots(1, 2, sharex=True)
    draw(left, "success_rate", "o")
    left.set_ylabel("fraction of runs")
    left.set_title("Success: overtake completed, no collision")
    draw(right, "collision_rate", "s")
    right.set_ylabel("fraction of runs")
    right.set_title("Runs with a collision")
    fig.suptitle("95 % Wilson intervals")
    paths.append(out_dir / "success_collision.png")
    fig.savefig(paths[-1], dpi=120)
    return tuple(paths)


def plot_compare(rows: Sequence[Mapping[str, Any]], grid_keys: Sequence[str], out_dir: Path
                 ) -> tuple[Path, ...]:
    """One PNG per metric: x = the density (or first grid key), one line per variant."""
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


def plot_psd(rows: Sequence[SpeedRow], out_dir: Path) -> tuple[Path, ...]:
    """psd.png for ``run_psd(plot=...)``: the required sight over the AASHTO PSD against the
    design speed, with the 1.1 x PSD target; a speed with no pass up to the longest tested
    sight is drawn as an open triangle at that sight (the ratio is above it)."""
    if not rows:
        return ()
    fig = new_figure(7.0, 4.2)
    ax = fig.add_subplot()
    found = [(r.speed_mph, r.required_sight_m / r.psd_m) for r in rows
             if r.required_sight_m is not None]
    missing = [r for r in rows if r.required_sight_m is None]
    if found:
        ax.plot(*zip(*found), "o-", color="tab:blue", label="required sight / PSD")
    if missing:
        ax.plot([r.speed_mph for r in missing], [r.longest_tested_m / r.psd_m for r in missing],
                "^", color="tab:red", mfc="none", ms=9,
                label="no pass up to this sight / PSD")
    speeds = [r.speed_mph for r in rows]
    ax.axhline(PSD_TARGET_RATIO, color="tab:green", ls="--",
               label=f"target: {PSD_TARGET_RATIO:g} x PSD")
    ax.axhline(1.0, color="0.5", lw=0.8, label="AASHTO PSD")
    ax.set_xticks(speeds)
    ax.set_xlabel("design speed V [mph] (lead at V - 12 mph, unseen oncoming car at V)")
    ax.set_ylabel("sight distance / AASHTO PSD")
    drawn = [y for _, y in found] + [r.longest_tested_m / r.psd_m for r in missing]
    ax.set_ylim(0.0, 1.15 * max([1.4, *drawn]))
    ax.set_title("Shortest sight at which the pass completes without abort")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper left")
    path = out_dir / "psd.png"
    fig.savefig(path, dpi=110)
    return (path,)
