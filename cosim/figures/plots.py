"""The paper's figures from a run directory (matplotlib, Agg canvas, PNG files in the directory).

``plot_run(run_dir)`` reads a run directory (``cosim.sim.rundir.read_run``: trajectory.csv,
vehicles.csv, plans.npz, summary.json; sets.npz for the animation) and writes:

- ``topview.png``: ego and lead trajectories in the world frame (W) and in the lead vehicle's
  frame, coloured by manoeuvre (L green, F blue, O yellow, A red), the lead's rectangle at the
  start of each manoeuvre in that manoeuvre's colour, lane boundaries dashed (paper Fig. 5);
- ``commands.png``: applied acceleration and steering against time with the vehicle limits
  dotted, and the speed with each manoeuvre's target speed v_ref dotted (paper Fig. 6);
- ``predictions.png``: the NMPC's predicted trajectories of every step against the actual one,
  the whole run and a zoom on the first overtake (paper Fig. 7);
- ``animation.gif`` (``cosim.figures.animation``), when asked for.

A SUMO-driven run (``ego.driver = "sumo"``) has no manoeuvres and no predictions: its ego is
drawn in grey and predictions.png is skipped. Figures never need a display and never touch
the caller's pyplot state (the object API on FigureCanvasAgg).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from cosim.figures.animation import animate_run, frame_rows
from cosim.figures.style import (
    LEAD_ID,
    MANEUVER_COLOURS,
    NO_MANEUVER_COLOUR,
    colour_of,
    lane_lines,
    maneuver_legend,
    new_figure,
    rectangle,
)
from cosim.sim.rundir import (
    FIGURE_FILES,
    RunDirError,
    RunRecord,
    VehicleTrack,
    read_run,
    step_s,
)
from overtake.files import atomic_write
from overtake.snapshot import Road

__all__ = ["FIGURE_FILES", "RunDirError", "new_figure", "plot_commands", "plot_predictions",
           "plot_run", "plot_topview"]

logger = logging.getLogger(__name__)

_DPI = 120


def _coloured_path(ax: Any, run: RunRecord, x: np.ndarray, y: np.ndarray, lw: float = 2.0
                   ) -> None:
    for m, i0, i1 in run.spans():
        j1 = min(i1 + 1, len(x))  # overlap one point: no gaps between the segments
        ax.plot(x[i0:j1], y[i0:j1], color=colour_of(m), lw=lw, zorder=3)


# --- the figures -------------------------------------------------------------------------------


def plot_topview(run: RunRecord, out: Path) -> Path:
    from matplotlib.lines import Line2D

    road = run.road
    x, y, t = run.trajectory.x_m, run.trajectory.y_m, run.time_s
    fig = new_figure(11.0, 6.0)
    ax_w, ax_l = fig.subplots(2, 1)
    lead = run.tracks.get(LEAD_ID)
    s_ego, d_ego = road.to_road(x, y)
    s_lo, s_hi = float(np.min(s_ego)) - 10.0, float(np.max(s_ego)) + 10.0
    if lead is not None:
        s_lead, _ = road.to_road(lead.x_m, lead.y_m)
        s_hi = max(s_hi, float(np.max(s_lead)) + 10.0)
    lane_lines(ax_w, road, s_lo, s_hi)
    _coloured_path(ax_w, run, x, y)
    extra: list[Any] = []
    if lead is not None:
        ax_w.plot(lead.x_m, lead.y_m, color="0.2", lw=1.0, zorder=2)
        extra.append(Line2D([], [], color="0.2", lw=1.0, label="lead vehicle"))
        for k, (m, i0, _) in enumerate(run.spans()):
            pose = run.vehicle_at(LEAD_ID, float(t[i0]))
            if pose is None:
                continue
            outline = rectangle(pose["x_m"], pose["y_m"], pose["psi_rad"], pose["length_m"],
                                pose["width_m"])
            ax_w.fill(outline[:, 0], outline[:, 1], color=colour_of(m), alpha=0.35, zorder=4)
            ax_w.plot(outline[:, 0], outline[:, 1], color=colour_of(m), lw=1.5, zorder=4)
            ax_w.annotate(f"{float(t[i0]):.1f} s", (pose["x_m"], pose["y_m"] - 0.5 *
                          pose["width_m"]), xytext=(0, -10 - 9 * (k % 2)),
                          textcoords="offset points",
                          ha="center", fontsize=7, color="0.25")
    if not run.has_planner:
        extra.append(Line2D([], [], color=NO_MANEUVER_COLOUR, lw=2.0, label="ego (SUMO driver)"))
    ax_w.set_xlabel("x [m] (world frame)")
    ax_w.set_ylabel("y [m]")
    ax_w.set_title("Ego and lead trajectories, world frame")
    maneuver_legend(ax_w, sorted(set(run.maneuver)), extra)
    _pad_road(ax_w, road)

    if lead is None:
        ax_l.text(0.5, 0.5, "no lead vehicle in this run", ha="center", va="center",
                  transform=ax_l.transAxes)
        ax_l.set_axis_off()
    else:
        rel_x, rel_y, keep = _in_lead_frame(run, lead)
        if np.any(keep):
            d_lead = float(np.median(road.to_road(lead.x_m, lead.y_m)[1]))
            lo = float(np.nanmin(rel_x[keep])) - 10.0
            hi = float(np.nanmax(rel_x[keep])) + 10.0
            lane_lines(ax_l, road, lo, hi, d_offset_m=d_lead, frame="lead")
            xs, ys = np.where(keep, rel_x, np.nan), np.where(keep, rel_y, np.nan)
            _coloured_path(ax_l, run, xs, ys)
            outline = rectangle(0.0, 0.0, 0.0, float(lead.length_m[0]),
                                float(lead.width_m[0]))
            ax_l.fill(outline[:, 0], outline[:, 1], color="0.2", alpha=0.5, zorder=4)
        ax_l.set_xlabel("x [m] relative to the lead vehicle (lead frame)")
        ax_l.set_ylabel("y [m]")
        ax_l.set_title("Ego trajectory in the lead vehicle's frame (lead rectangle at 0)")
        ax_l.set_ylim(road.right_edge_d - 1.0 - float(np.median(
            road.to_road(lead.x_m, lead.y_m)[1])),
            road.left_edge_d + 1.0 - float(np.median(road.to_road(lead.x_m,
                                                                   lead.y_m)[1])))
    fig.suptitle(_title(run), fontsize="medium")
    path = out / "topview.png"
    _save_png(fig, path)
    return path


def _pad_road(ax: Any, road: Road) -> None:
    if abs(math.sin(road.heading_rad)) < 1e-6:  # an x-aligned road: show its width only
        ys = [road.to_world(0.0, d)[1] for d in (road.right_edge_d, road.left_edge_d)]
        ax.set_ylim(min(ys) - 1.5, max(ys) + 1.5)


def _in_lead_frame(run: RunRecord, lead: VehicleTrack
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ego's centre in the lead's frame at each trajectory step (keep: lead present)."""
    t = run.time_s
    idx = np.searchsorted(lead.time_s, t)
    idx = np.clip(idx, 0, len(lead.time_s) - 1)
    keep = np.abs(lead.time_s[idx] - t) < 1e-6 + 0.5 * step_s(t)
    if not run.road.straight:  # along a curved road: the road frame's differences
        s_e, d_e = run.road.to_road(run.trajectory.x_m, run.trajectory.y_m)
        s_l, d_l = run.road.to_road(lead.x_m[idx], lead.y_m[idx])
        return s_e - s_l, d_e - d_l, keep
    dx = run.trajectory.x_m - lead.x_m[idx]
    dy = run.trajectory.y_m - lead.y_m[idx]
    psi = lead.psi_rad[idx]
    c, s = np.cos(psi), np.sin(psi)
    return c * dx + s * dy, -s * dx + c * dy, keep


def _shade_spans(ax: Any, run: RunRecord) -> None:
    t = run.time_s
    dt = step_s(t)
    for m, i0, i1 in run.spans():
        if m in MANEUVER_COLOURS:
            ax.axvspan(float(t[i0]), float(t[i1 - 1]) + dt, color=colour_of(m), alpha=0.12,
                       lw=0)


def plot_commands(run: RunRecord, out: Path) -> Path:
    from matplotlib.lines import Line2D

    t = run.time_s
    fig = new_figure(10.0, 7.5)
    ax_a, ax_d, ax_v = fig.subplots(3, 1, sharex=True)
    for ax in (ax_a, ax_d, ax_v):
        _shade_spans(ax, run)
        ax.grid(True, alpha=0.3)
    ax_a.plot(t, run.trajectory.accel_mps2, color="k", lw=1.2)
    for lim in (run.limits.a_min_mps2, run.limits.a_max_mps2):
        ax_a.axhline(lim, ls=":", color="0.3")
    ax_a.set_ylabel("a [m/s²]")
    ax_a.set_title("Acceleration (applied); dotted: vehicle limits")
    ax_d.plot(t, np.degrees(run.trajectory.steer_rad), color="k", lw=1.2)
    for lim in (-run.limits.delta_max_rad, run.limits.delta_max_rad):
        ax_d.axhline(math.degrees(lim), ls=":", color="0.3")
    ax_d.set_ylabel("δ [deg]")
    ax_d.set_title("Steering angle (applied)" + ("" if run.has_planner else
                   ", SUMO driver: bicycle angle of its yaw rate") + "; dotted: limits")
    ax_v.plot(t, run.trajectory.v_mps, color="k", lw=1.5, label="v")
    v_ref = run.trajectory.v_ref_mps
    if np.any(np.isfinite(v_ref)):
        for m, i0, i1 in run.spans():
            ax_v.plot(t[i0:i1], v_ref[i0:i1], ls=":", lw=2.0, color=colour_of(m))
    ax_v.set_ylabel("v [m/s]")
    ax_v.set_xlabel("t [s]")
    ax_v.set_title("Speed; dotted: each manoeuvre's target speed v_ref")
    maneuver_legend(ax_v, sorted(set(run.maneuver)),
                     [Line2D([], [], color="k", lw=1.5, label="v")], loc="lower right")
    fig.suptitle(_title(run), fontsize="medium")
    path = out / "commands.png"
    _save_png(fig, path)
    return path


def _first_overtake_window(run: RunRecord) -> tuple[float, float] | None:
    """Time window from the first O to the end of what follows it (A and F, or L)."""
    spans = run.spans()
    t = run.time_s
    for k, (m, i0, i1) in enumerate(spans):
        if m == "O":
            end = i1
            if k + 1 < len(spans) and spans[k + 1][0] == "A":
                end = spans[k + 1][2]
            t0 = float(t[i0]) - 1.0
            return t0, min(float(t[min(end, len(t) - 1)]) + 1.0, t0 + 12.0)
    return None


def plot_predictions(run: RunRecord, out: Path) -> Path | None:
    from matplotlib.lines import Line2D

    xy = run.plans.predicted_xy
    if xy.ndim != 3 or xy.shape[1] == 0 or not np.any(np.isfinite(xy)):
        logger.info("%s: no NMPC predictions (no planner): predictions.png skipped", run.path)
        return None
    road = run.road
    x, y, t = run.trajectory.x_m, run.trajectory.y_m, run.time_s
    window = _first_overtake_window(run)
    fig = new_figure(11.0, 6.5 if window else 3.5)
    axes = fig.subplots(2, 1) if window else [fig.subplots(1, 1)]
    for n_ax, ax in enumerate(axes):
        if n_ax == 0:
            rows = np.arange(len(t))
            title = "NMPC predicted trajectories (colour: manoeuvre) vs actual (black)"
        else:
            assert window is not None
            rows = np.flatnonzero((t >= window[0]) & (t <= window[1]))
            title = f"Zoom: first overtake, t = {window[0]:.1f} to {window[1]:.1f} s"
        s_vals, _ = road.to_road(x[rows], y[rows])
        lane_lines(ax, road, float(np.min(s_vals)) - 5.0, float(np.max(s_vals)) + 15.0)
        for i in rows:
            p = xy[i]
            ok = np.all(np.isfinite(p), axis=1)
            if np.count_nonzero(ok) > 1:
                ax.plot(p[ok, 0], p[ok, 1], color=colour_of(str(run.maneuver[i])),
                        lw=0.8 if n_ax else 0.5, alpha=0.9, zorder=2)
        ax.plot(x[rows], y[rows], color="k", lw=1.0 if n_ax == 0 else 1.4, zorder=3)
        if n_ax:
            ax.plot(x[rows], y[rows], "k.", ms=2.5, zorder=3)
            p_int = run.plans.p_interim_xy
            ax.plot(p_int[rows, 0], p_int[rows, 1], "x", color="purple", ms=3, lw=0.6,
                    zorder=4, label="p_interim")
        ax.set_title(title)
        ax.set_xlabel("x [m] (world frame)")
        ax.set_ylabel("y [m]")
        _pad_road(ax, road)
        extra = [Line2D([], [], color="purple", marker="x", ls="", label="p_interim")] \
            if n_ax else []
        maneuver_legend(ax, sorted(set(run.maneuver)), extra)
    fig.suptitle(_title(run), fontsize="medium")
    path = out / "predictions.png"
    _save_png(fig, path)
    return path


def _save_png(fig: Any, path: Path) -> None:
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=_DPI), binary=True)


def _title(run: RunRecord) -> str:
    s = run.summary
    seq = " ".join(m["state"] for m in s.get("maneuvers", [])) or "SUMO driver"
    return f"{s.get('scenario', '?')}, seed {s.get('seed', '?')}: {seq}"


def plot_run(run_dir: str | Path, animation: bool = False, out_dir: str | Path | None = None,
             **animation_options: Any) -> list[Path]:
    """Write the figures of a run directory (into it, or ``out_dir``); return their paths.

    The animation's options are checked first (``AnimationError``, e.g. no steps between
    ``t_start_s`` and ``t_end_s``), so that a bad option writes no figure at all.
    """
    run = read_run(run_dir)
    if animation:
        frame_rows(run, animation_options.get("every"), animation_options.get("t_start_s"),
                    animation_options.get("t_end_s"))
    out = Path(out_dir if out_dir is not None else run_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_topview(run, out), plot_commands(run, out)]
    pred = plot_predictions(run, out)
    if pred is not None:
        paths.append(pred)
    if animation:
        paths.append(animate_run(run, out, **animation_options))
    return paths
