"""Animation of a run: a top view following the ego (GIF via Pillow, or MP4 via ffmpeg).

Each frame shows every vehicle's footprint (ego in its manoeuvre's colour, same-direction
traffic grey, oncoming traffic dark red), the lane boundaries (dashed), the reachable set R
(outline), the safe-and-reachable set S_SR (green points, snapped to the 0.5 m lattice the
runner recorded), the intermediate reference p_interim (purple star), the manoeuvre target
p_ref (purple cross), the NMPC's predicted trajectory and the ego's path so far.

R and S_SR need the run to have been recorded with sets (``overtake run --plot`` or
``run_scenario(..., record_sets=True)``); without sets.npz the frames show the rest.
"""

from __future__ import annotations

import logging
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from cosim.figures.style import (
    LEAD_ID,
    MANEUVER_NAMES,
    colour_of,
    lane_lines,
    new_figure,
    rectangle,
)
from cosim.sim.rundir import RunRecord
from overtake.files import atomic_write

logger = logging.getLogger(__name__)

MAX_FRAMES = 150  # default frame budget: keeps a 40 s run's GIF near 1 MB
ANIMATION_FORMATS = ("gif", "mp4")


class AnimationError(ValueError):
    """An animation option cannot be honoured (e.g. mp4 without ffmpeg)."""


def frame_rows(run: RunRecord, every: int | None, t_start_s: float | None,
                t_end_s: float | None) -> np.ndarray:
    """The rows the animation draws; AnimationError if the time range holds no step."""
    t = run.time_s
    keep = np.ones(len(t), dtype=bool)
    if t_start_s is not None:
        keep &= t >= t_start_s - 1e-9
    if t_end_s is not None:
        keep &= t <= t_end_s + 1e-9
    rows = np.flatnonzero(keep)
    if len(rows) == 0:
        raise AnimationError(f"no steps between t = {t_start_s} and {t_end_s} s")
    stride = every if every else max(1, math.ceil(len(rows) / MAX_FRAMES))
    return rows[::stride]


def animate_run(
    run: RunRecord,
    out_dir: Path,
    every: int | None = None,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    fmt: str = "gif",
    speedup: float = 2.0,
    window_m: tuple[float, float] = (-20.0, 60.0),
    width_in: float = 8.0,
    dpi: int = 90,
) -> Path:
    """Write ``animation.gif`` (or .mp4) into ``out_dir``; returns its path.

    The view is the road frame relative to the ego: along the road from the ego's centre
    (``window_m``) and across it (d, left positive), so the road stays put and only the
    vehicles and sets move (the static background is drawn once). ``every``: one frame per
    this many steps (default: at most MAX_FRAMES frames); ``speedup``: playback speed
    relative to simulated time.
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Polygon
    from PIL import Image

    if fmt not in ANIMATION_FORMATS:
        raise AnimationError(f"format must be one of {list(ANIMATION_FORMATS)}, got {fmt!r}")
    if fmt == "mp4" and shutil.which("ffmpeg") is None:
        raise AnimationError("mp4 needs ffmpeg on PATH; use the gif format")
    rows = frame_rows(run, every, t_start_s, t_end_s)
    road = run.road
    t = run.time_s
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    stride = int(rows[1] - rows[0]) if len(rows) > 1 else 1
    fps = max(1.0, speedup / (stride * dt))

    span_m = window_m[1] - window_m[0]
    d_lo, d_hi = road.right_edge_d - 1.0, road.left_edge_d + 1.0
    plot_h_in = width_in * 0.9 * (d_hi - d_lo) / span_m
    height_in = plot_h_in + 1.25
    # A fixed layout: a layout engine would be re-run for every frame (slow).
    fig = new_figure(width_in, height_in, layout=None)
    fig.subplots_adjust(left=0.1, right=0.98, top=1.0 - 0.35 / height_in,
                        bottom=0.85 / height_in)
    ax = fig.add_subplot()
    ax.set_aspect("equal")
    ax.set_xlim(*window_m)
    ax.set_ylim(d_lo, d_hi)
    lane_lines(ax, road, window_m[0] - 5.0, window_m[1] + 5.0, frame="lead")
    ax.set_xlabel("along the road from the ego's centre [m]", fontsize="small")
    ax.set_ylabel("d [m]", fontsize="small")
    ax.tick_params(labelsize="small")

    reach = Polygon(np.zeros((3, 2)), closed=True, fill=True, facecolor="tab:blue",
                    alpha=0.12, edgecolor="tab:blue", lw=0.8, zorder=2, label="R")
    ax.add_patch(reach)
    safe = ax.scatter([], [], s=3, color="tab:green", alpha=0.8, zorder=3, label="S_SR")
    cars = PolyCollection([], zorder=5, edgecolors="k", linewidths=0.6)
    ax.add_collection(cars)
    (trail,) = ax.plot([], [], color="0.3", lw=1.0, zorder=4)
    (pred,) = ax.plot([], [], color="purple", lw=1.4, zorder=6, label="NMPC prediction")
    (p_int,) = ax.plot([], [], "*", color="purple", ms=9, zorder=7, label="p_interim")
    (p_ref,) = ax.plot([], [], "x", color="purple", ms=7, mew=1.5, zorder=7, label="p_ref")
    title = ax.set_title("", fontsize="small")
    fig.legend(loc="lower center", fontsize="x-small", ncols=5, frameon=False)
    dynamic = (reach, safe, cars, trail, pred, p_int, p_ref, title)
    for artist in dynamic:
        artist.set_animated(True)  # left out of the background
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)

    ego_s, ego_d = (np.asarray(a) for a in road.to_road(run.trajectory.x_m, run.trajectory.y_m))
    sets = run.sets
    sets_t = sets.time_s if sets is not None else np.zeros(0)
    plans_xy = run.plans.predicted_xy
    has_pred = plans_xy.ndim == 3 and plans_xy.shape[1] > 0
    traj = run.trajectory
    refs = {"p_ref": (traj.p_ref_x_m, traj.p_ref_y_m),
            "p_interim": (traj.p_interim_x_m, traj.p_interim_y_m)}

    def rel(x: Any, y: Any, s0: float) -> np.ndarray:
        s, d = road.to_road(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        return np.column_stack([np.atleast_1d(s) - s0, np.atleast_1d(d)])

    def footprints(i: int, s0: float) -> tuple[list[np.ndarray], list[str]]:
        now = float(t[i])
        verts, colours = [], []
        for vid, v in run.tracks.items():
            j = int(np.searchsorted(v.time_s, now - 1e-6))
            if j >= len(v.time_s) or abs(v.time_s[j] - now) > 1e-3:
                continue
            corners = rectangle(v.x_m[j], v.y_m[j], v.psi_rad[j], v.length_m[j],
                                v.width_m[j])[:4]
            local = rel(corners[:, 0], corners[:, 1], s0)
            if local[:, 0].max() < window_m[0] - 5.0 or local[:, 0].min() > window_m[1] + 5.0:
                continue
            verts.append(local)
            if vid == "ego":
                colours.append(colour_of(str(run.maneuver[i])))
            elif vid == LEAD_ID:
                colours.append("0.55")
            elif v.direction[j] == "oncoming":
                colours.append("#a33")
            else:
                colours.append("0.75")
        return verts, colours

    def draw(i: int) -> None:
        now, s0 = float(t[i]), float(ego_s[i])
        verts, colours = footprints(i, s0)
        cars.set_verts(verts)
        cars.set_facecolor(colours)
        lo = max(0, i - int(round(-window_m[0] / max(dt, 1e-3))) - 50)
        trail.set_data(ego_s[lo: i + 1] - s0, ego_d[lo: i + 1])
        k = int(np.searchsorted(sets_t, now - 1e-6)) if len(sets_t) else -1
        if sets is not None and 0 <= k < len(sets_t) and abs(sets_t[k] - now) < 1e-6:
            ring = sets.reach_ring(k)
            reach.set_xy(rel(ring[:, 0], ring[:, 1], s0) if len(ring) >= 3
                         else np.zeros((3, 2)))
            pts = sets.safe_points(k)
            safe.set_offsets(rel(pts[:, 0], pts[:, 1], s0) if len(pts) else np.zeros((0, 2)))
        else:
            reach.set_xy(np.zeros((3, 2)))
            safe.set_offsets(np.zeros((0, 2)))
        if has_pred and i < len(plans_xy):
            p = plans_xy[i]
            ok = np.all(np.isfinite(p), axis=1)
            q = rel(p[ok, 0], p[ok, 1], s0) if np.any(ok) else np.zeros((0, 2))
            pred.set_data(q[:, 0], q[:, 1])
        for marker, key in ((p_int, "p_interim"), (p_ref, "p_ref")):
            xs, ys = refs[key]
            if np.isfinite(xs[i]):
                q = rel(xs[i], ys[i], s0)
                marker.set_data(q[:, 0], q[:, 1])
            else:
                marker.set_data([], [])
        m = str(run.maneuver[i])
        name = MANEUVER_NAMES.get(m, "SUMO driver")
        title.set_text(f"t = {now:5.1f} s   {m} ({name})   v = {traj.v_mps[i]:4.1f} m/s"
                       f"   s = {s0:6.1f} m")
        canvas.restore_region(background)
        for artist in dynamic[:-1]:
            ax.draw_artist(artist)
        fig.draw_artist(title)

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"animation.{fmt}"
    if fmt == "gif":
        frames = []
        for i in rows:
            draw(int(i))
            rgba = np.asarray(canvas.buffer_rgba())
            # an adaptive 64-colour palette per frame keeps the file small
            frames.append(Image.fromarray(rgba[..., :3]).convert(
                "P", palette=Image.Palette.ADAPTIVE, colors=64))
        atomic_write(path, lambda f: frames[0].save(
            f, format="GIF", save_all=True, append_images=frames[1:],
            duration=int(round(1000.0 / fps)), loop=0, optimize=False), binary=True)
    else:  # ffmpeg writes to a path of its own: a temporary one beside, renamed into place
        tmp = path.with_name(f".{path.name}.tmp.{fmt}")
        from matplotlib.animation import FFMpegWriter

        writer = FFMpegWriter(fps=fps)  # type: ignore[arg-type]  # a float rate works
        with writer.saving(fig, str(tmp), dpi=fig.dpi):
            for i in rows:
                draw(int(i))
                writer.grab_frame()
        tmp.replace(path)
    logger.info("wrote %s (%d frames, %.1f fps)", path, len(rows), fps)
    return path
