"""What every figure shares: the manoeuvre colours, an Agg figure, footprints, lane lines.

The bottom of ``cosim.figures``: the plots, the animation and the report import it, it imports
none of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from overtake.geometry import rectangle as footprint_corners
from overtake.snapshot import Road

MANEUVER_COLOURS = {"L": "tab:green", "F": "tab:blue", "O": "gold", "A": "tab:red"}
MANEUVER_NAMES = {"L": "lane keep", "F": "follow", "O": "overtake", "A": "abort"}
NO_MANEUVER_COLOUR = "0.45"  # a SUMO-driven ego has no manoeuvre
LEAD_ID = "lead"  # the vehicle the figures single out


Layout = Literal["constrained", "compressed", "tight"] | None  # matplotlib's layout engines


def new_figure(width_in: float, height_in: float, layout: Layout = "constrained") -> Any:
    """A figure on its own Agg canvas: no display needed, pyplot's state left alone."""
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
    # a curved road's lines follow its bends (a point every 2 m)
    s = (np.array([s_lo_m, s_hi_m]) if road.straight or frame != "world"
         else np.linspace(s_lo_m, s_hi_m, max(2, int((s_hi_m - s_lo_m) / 2.0) + 1)))
    for d in (road.right_edge_d, road.centre_line_d, road.left_edge_d):
        if frame == "world":
            x, y = road.to_world(s, np.full(s.size, d))
        else:  # a frame moving along the road (s relative, d relative)
            x, y = s, np.full(s.size, d - d_offset_m)
        ax.plot(x, y, "--", color="0.35", lw=0.8, zorder=1)


def colour_of(maneuver: str) -> str:
    return MANEUVER_COLOURS.get(maneuver, NO_MANEUVER_COLOUR)


def maneuver_legend(ax: Any, states: Sequence[str], extra: Sequence[Any] = (),
                    loc: str = "upper left") -> None:
    """One legend entry per manoeuvre present (in L F O A order), then ``extra``."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=MANEUVER_COLOURS[m], lw=2.5,
                      label=f"{m} ({MANEUVER_NAMES[m]})") for m in "LFOA" if m in states]
    handles += list(extra)
    if handles:
        ax.legend(handles=handles, fontsize="small", ncols=min(len(handles), 6),
                  loc=loc)
