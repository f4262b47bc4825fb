"""The paper's figures from a run directory (matplotlib, Agg canvas, PNG files in the directory).

``plot_run(run_dir)`` reads what ``cosim.sim.runner`` wrote (trajectory.csv, vehicles.csv,
plans.npz, summary.json; sets.npz for the animation) and writes:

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

import csv
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from overtake.geometry import rectangle as footprint_corners
from overtake.snapshot import Road

logger = logging.getLogger(__name__)

MANEUVER_COLOURS = {"L": "tab:green", "F": "tab:blue", "O": "gold", "A": "tab:red"}
MANEUVER_NAMES = {"L": "lane keep", "F": "follow", "O": "overtake", "A": "abort"}
NO_MANEUVER_COLOUR = "0.45"
LEAD_ID = "lead"
FIGURE_FILES = ("topview.png", "commands.png", "predictions.png")
_DPI = 120


class RunDirError(ValueError):
    """The directory is not a (complete) run directory. One line naming the file."""


@dataclass(frozen=True)
class RunData:
    """One run directory, loaded."""

    path: Path
    summary: dict[str, Any]
    traj: dict[str, np.ndarray]  # trajectory.csv columns (floats; "maneuver" as str)
    vehicles: dict[str, dict[str, np.ndarray]]  # id -> columns of vehicles.csv
    plans: dict[str, np.ndarray]  # plans.npz
    sets: dict[str, np.ndarray] | None  # sets.npz, if recorded
    road: Road
    a_min_mps2: float
    a_max_mps2: float
    delta_max_rad: float
    ego_length_m: float
    ego_width_m: float

    @property
    def time_s(self) -> np.ndarray:
        return self.traj["time_s"]

    @property
    def maneuver(self) -> np.ndarray:
        return self.traj["maneuver"]

    @property
    def has_planner(self) -> bool:
        return self.summary.get("driver", "planner") == "planner"

    def spans(self) -> list[tuple[str, int, int]]:
        """Contiguous (manoeuvre, first row, last row + 1) runs of the trajectory."""
        out: list[tuple[str, int, int]] = []
        m = self.maneuver
        start = 0
        for i in range(1, len(m) + 1):
            if i == len(m) or m[i] != m[start]:
                out.append((str(m[start]), start, i))
                start = i
        return out

    def vehicle_at(self, vehicle_id: str, time_s: float) -> dict[str, float] | None:
        v = self.vehicles.get(vehicle_id)
        if v is None:
            return None
        i = int(np.argmin(np.abs(v["time_s"] - time_s)))
        if abs(v["time_s"][i] - time_s) > 1e-6 + 0.5 * _step(self.time_s):
            return None
        return {k: float(col[i]) for k, col in v.items() if k != "direction"}


def _step(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else 0.1


def _read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with path.open(encoding="utf-8", newline="") as f:
            return list(csv.DictReader(f))
    except OSError as exc:
        raise RunDirError(f"{path}: cannot read ({exc.strerror})") from None


def _floats(rows: Sequence[dict[str, str]], key: str) -> np.ndarray:
    return np.array([float(r[key]) if r.get(key) not in (None, "") else math.nan
                     for r in rows], dtype=float)


def load_run(run_dir: str | Path) -> RunData:
    """Load a run directory; ``RunDirError`` (one line) if a needed file is missing."""
    path = Path(run_dir)
    if not path.is_dir():
        raise RunDirError(f"{path}: no such run directory")
    for name in ("summary.json", "trajectory.csv", "vehicles.csv", "plans.npz"):
        if not (path / name).is_file():
            raise RunDirError(f"{path}: not a run directory ({name} missing; "
                              f"write one with overtake run --out {path})")
    try:
        summary = json.loads((path / "summary.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise RunDirError(f"{path / 'summary.json'}: unreadable ({exc})") from None
    rows = _read_csv(path / "trajectory.csv")
    if not rows:
        raise RunDirError(f"{path / 'trajectory.csv'}: no steps")
    traj = {k: _floats(rows, k) for k in rows[0] if k not in ("maneuver", "control_source")}
    traj["maneuver"] = np.array([r["maneuver"] for r in rows], dtype=str)
    vrows = _read_csv(path / "vehicles.csv")
    vehicles: dict[str, dict[str, np.ndarray]] = {}
    by_id: dict[str, list[dict[str, str]]] = {}
    for r in vrows:
        by_id.setdefault(r["id"], []).append(r)
    for vid, rs in by_id.items():
        cols = {k: _floats(rs, k) for k in ("time_s", "x_m", "y_m", "psi_rad", "v_mps",
                                               "length_m", "width_m")}
        cols["direction"] = np.array([r["direction"] for r in rs], dtype=str)
        vehicles[vid] = cols
    with np.load(path / "plans.npz") as npz:
        plans = {k: npz[k] for k in npz.files}
    sets = None
    if (path / "sets.npz").is_file():
        with np.load(path / "sets.npz") as npz:
            sets = {k: npz[k] for k in npz.files}
    if "road" not in plans or plans["road"].size != 5:
        raise RunDirError(f"{path / 'plans.npz'}: no road geometry (written by an older "
                          f"version; run it again)")
    ox, oy, heading, lane_w, length = (float(v) for v in plans["road"])
    limits = plans["limits"]
    return RunData(
        path=path, summary=summary, traj=traj, vehicles=vehicles, plans=plans, sets=sets,
        road=Road(ox, oy, heading, lane_w, length),
        a_min_mps2=float(limits[0]), a_max_mps2=float(limits[1]),
        delta_max_rad=float(limits[2]), ego_length_m=float(limits[4]),
        ego_width_m=float(limits[5]),
    )


# --- drawing helpers ---------------------------------------------------------------------------


def new_figure(width_in: float, height_in: float, layout: str | None = "constrained") -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def rectangle(x_m: float, y_m: float, psi_rad: float, length_m: float, width_m: float
              ) -> np.ndarray:
    """(5, 2) closed outline of a footprint."""
    corners = footprint_corners(x_m, y_m, psi_rad, length_m, width_m)
    return np.vstack([corners, corners[:1]])


def lane_lines(ax: Any, road: Road, s_lo_m: float, s_hi_m: float, d_offset_m: float = 0.0,
               frame: str = "world") -> None:
    """Road edges and centre line, dashed, between stations s_lo and s_hi."""
    s = np.array([s_lo_m, s_hi_m])
    for d in (road.right_edge_d, road.centre_line_d, road.left_edge_d):
        if frame == "world":
            x, y = road.to_world(s, np.full(2, d))
        else:  # a frame moving along the road (s relative, d relative)
            x, y = s, np.full(2, d - d_offset_m)
        ax.plot(x, y, "--", color="0.35", lw=0.8, zorder=1)


def _maneuver_legend(ax: Any, states: Sequence[str], extra: Sequence[Any] = (),
                     loc: str = "upper left") -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=MANEUVER_COLOURS[m], lw=2.5,
                      label=f"{m} ({MANEUVER_NAMES[m]})") for m in "LFOA" if m in states]
    handles += list(extra)
    if handles:
        ax.legend(handles=handles, fontsize="small", ncols=min(len(handles), 6),
                  loc=loc)


def colour_of(maneuver: str) -> str:
    return MANEUVER_COLOURS.get(maneuver, NO_MANEUVER_COLOUR)


def _coloured_path(ax: Any, run: RunData, x: np.ndarray, y: np.ndarray, lw: float = 2.0
                   ) -> None:
    for m, i0, i1 in run.spans():
        j1 = min(i1 + 1, len(x))  # overlap one point: no gaps between the segments
        ax.plot(x[i0:j1], y[i0:j1], color=colour_of(m), lw=lw, zorder=3)


# --- the figures -------------------------------------------------------------------------------


def plot_topview(run: RunData, out: Path) -> Path:
    from matplotlib.lines import Line2D

    road = run.road
    x, y, t = run.traj["x_m"], run.traj["y_m"], run.time_s
    fig = new_figure(11.0, 6.0)
    ax_w, ax_l = fig.subplots(2, 1)
    lead = run.vehicles.get(LEAD_ID)
    s_ego, d_ego = road.to_road(x, y)
    s_lo, s_hi = float(np.min(s_ego)) - 10.0, float(np.max(s_ego)) + 10.0
    if lead is not None:
        s_lead, _ = road.to_road(lead["x_m"], lead["y_m"])
        s_hi = max(s_hi, float(np.max(s_lead)) + 10.0)
    lane_lines(ax_w, road, s_lo, s_hi)
    _coloured_path(ax_w, run, x, y)
    extra: list[Any] = []
    if lead is not None:
        ax_w.plot(lead["x_m"], lead["y_m"], color="0.2", lw=1.0, zorder=2)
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
    _maneuver_legend(ax_w, sorted(set(run.maneuver)), extra)
    _pad_road(ax_w, road)

    if lead is None:
        ax_l.text(0.5, 0.5, "no lead vehicle in this run", ha="center", va="center",
                  transform=ax_l.transAxes)
        ax_l.set_axis_off()
    else:
        rel_x, rel_y, keep = _in_lead_frame(run, lead)
        if np.any(keep):
            d_lead = float(np.median(road.to_road(lead["x_m"], lead["y_m"])[1]))
            lo = float(np.nanmin(rel_x[keep])) - 10.0
            hi = float(np.nanmax(rel_x[keep])) + 10.0
            lane_lines(ax_l, road, lo, hi, d_offset_m=d_lead, frame="lead")
            xs, ys = np.where(keep, rel_x, np.nan), np.where(keep, rel_y, np.nan)
            _coloured_path(ax_l, run, xs, ys)
            outline = rectangle(0.0, 0.0, 0.0, float(lead["length_m"][0]),
                                float(lead["width_m"][0]))
            ax_l.fill(outline[:, 0], outline[:, 1], color="0.2", alpha=0.5, zorder=4)
        ax_l.set_xlabel("x [m] relative to the lead vehicle (lead frame)")
        ax_l.set_ylabel("y [m]")
        ax_l.set_title("Ego trajectory in the lead vehicle's frame (lead rectangle at 0)")
        ax_l.set_ylim(road.right_edge_d - 1.0 - float(np.median(
            road.to_road(lead["x_m"], lead["y_m"])[1])),
            road.left_edge_d + 1.0 - float(np.median(road.to_road(lead["x_m"],
                                                                   lead["y_m"])[1])))
    fig.suptitle(_title(run), fontsize="medium")
    path = out / "topview.png"
    fig.savefig(path, dpi=_DPI)
    return path


def _pad_road(ax: Any, road: Road) -> None:
    if abs(math.sin(road.heading_rad)) < 1e-6:  # an x-aligned road: show its width only
        ys = [road.to_world(0.0, d)[1] for d in (road.right_edge_d, road.left_edge_d)]
        ax.set_ylim(min(ys) - 1.5, max(ys) + 1.5)


def _in_lead_frame(run: RunData, lead: dict[str, np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ego's centre in the lead's frame at each trajectory step (keep: lead present)."""
    t = run.time_s
    idx = np.searchsorted(lead["time_s"], t)
    idx = np.clip(idx, 0, len(lead["time_s"]) - 1)
    keep = np.abs(lead["time_s"][idx] - t) < 1e-6 + 0.5 * _step(t)
    dx = run.traj["x_m"] - lead["x_m"][idx]
    dy = run.traj["y_m"] - lead["y_m"][idx]
    psi = lead["psi_rad"][idx]
    c, s = np.cos(psi), np.sin(psi)
    return c * dx + s * dy, -s * dx + c * dy, keep


def _shade_spans(ax: Any, run: RunData) -> None:
    t = run.time_s
    dt = _step(t)
    for m, i0, i1 in run.spans():
        if m in MANEUVER_COLOURS:
            ax.axvspan(float(t[i0]), float(t[i1 - 1]) + dt, color=colour_of(m), alpha=0.12,
                       lw=0)


def plot_commands(run: RunData, out: Path) -> Path:
    from matplotlib.lines import Line2D

    t = run.time_s
    fig = new_figure(10.0, 7.5)
    ax_a, ax_d, ax_v = fig.subplots(3, 1, sharex=True)
    for ax in (ax_a, ax_d, ax_v):
        _shade_spans(ax, run)
        ax.grid(True, alpha=0.3)
    ax_a.plot(t, run.traj["accel_mps2"], color="k", lw=1.2)
    for lim in (run.a_min_mps2, run.a_max_mps2):
        ax_a.axhline(lim, ls=":", color="0.3")
    ax_a.set_ylabel("a [m/s²]")
    ax_a.set_title("Acceleration (applied); dotted: vehicle limits")
    ax_d.plot(t, np.degrees(run.traj["steer_rad"]), color="k", lw=1.2)
    for lim in (-run.delta_max_rad, run.delta_max_rad):
        ax_d.axhline(math.degrees(lim), ls=":", color="0.3")
    ax_d.set_ylabel("δ [deg]")
    ax_d.set_title("Steering angle (applied)" + ("" if run.has_planner else
                   ", SUMO driver: bicycle angle of its yaw rate") + "; dotted: limits")
    ax_v.plot(t, run.traj["v_mps"], color="k", lw=1.5, label="v")
    v_ref = run.traj.get("v_ref_mps")
    if v_ref is not None and np.any(np.isfinite(v_ref)):
        for m, i0, i1 in run.spans():
            ax_v.plot(t[i0:i1], v_ref[i0:i1], ls=":", lw=2.0, color=colour_of(m))
    ax_v.set_ylabel("v [m/s]")
    ax_v.set_xlabel("t [s]")
    ax_v.set_title("Speed; dotted: each manoeuvre's target speed v_ref")
    _maneuver_legend(ax_v, sorted(set(run.maneuver)),
                     [Line2D([], [], color="k", lw=1.5, label="v")], loc="lower right")
    fig.suptitle(_title(run), fontsize="medium")
    path = out / "commands.png"
    fig.savefig(path, dpi=_DPI)
    return path


def _first_overtake_window(run: RunData) -> tuple[float, float] | None:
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


def plot_predictions(run: RunData, out: Path) -> Path | None:
    from matplotlib.lines import Line2D

    xy = run.plans.get("predicted_xy")
    if xy is None or xy.ndim != 3 or xy.shape[1] == 0 or not np.any(np.isfinite(xy)):
        logger.info("%s: no NMPC predictions (no planner): predictions.png skipped", run.path)
        return None
    road = run.road
    x, y, t = run.traj["x_m"], run.traj["y_m"], run.time_s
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
            p_int = run.plans.get("p_interim_xy")
            if p_int is not None:
                ax.plot(p_int[rows, 0], p_int[rows, 1], "x", color="purple", ms=3, lw=0.6,
                        zorder=4, label="p_interim")
        ax.set_title(title)
        ax.set_xlabel("x [m] (world frame)")
        ax.set_ylabel("y [m]")
        _pad_road(ax, road)
        extra = [Line2D([], [], color="purple", marker="x", ls="", label="p_interim")] \
            if n_ax else []
        _maneuver_legend(ax, sorted(set(run.maneuver)), extra)
    fig.suptitle(_title(run), fontsize="medium")
    path = out / "predictions.png"
    fig.savefig(path, dpi=_DPI)
    return path


def _title(run: RunData) -> str:
    s = run.summary
    seq = " ".join(m["state"] for m in s.get("maneuvers", [])) or "SUMO driver"
    return f"{s.get('scenario', '?')}, seed {s.get('seed', '?')}: {seq}"


def plot_run(run_dir: str | Path, animation: bool = False, out_dir: str | Path | None = None,
             **animation_options: Any) -> list[Path]:
    """Write the figures of a run directory (into it, or ``out_dir``); return their paths."""
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else run.path
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_topview(run, out), plot_commands(run, out)]
    pred = plot_predictions(run, out)
    if pred is not None:
        paths.append(pred)
    if animation:
        from cosim.figures.animation import animate_run

        paths.append(animate_run(run, out, **animation_options))
    return paths
