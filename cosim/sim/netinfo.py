"""The road geometry as SUMO built it, read from the .net.xml with sumolib.

The planner's ``Road`` (origin on the centre line, heading, lane width, length) is derived
from the lane shapes netconvert wrote, not assumed: the shipped net has the eastbound lane
centre at y = -1.75 m and the westbound one at y = +1.75 m (centre line y = 0, x from 0 to
3000 m), and this module checks that the two lanes really are straight, parallel, adjacent
and opposite before anything relies on it.
"""

from __future__ import annotations

import functools
import math
import xml.sax
from dataclasses import dataclass
from pathlib import Path

import sumolib

from overtake.snapshot import Road

_TOL_M = 0.01  # [m] geometric tolerance for "straight" and "adjacent"


class NetError(ValueError):
    """The net is not a straight two-lane bidirectional road this package can use."""


@dataclass(frozen=True)
class NetInfo:
    net_file: Path
    road: Road
    ego_edge_id: str
    ego_lane_id: str
    opposite_edge_id: str
    opposite_lane_id: str
    opposite_start_s_m: float  # [m] road station of the opposite lane's start point

    def ego_lane_pos_m(self, s_m: float) -> float:
        """Road station -> lane position on the ego lane (SUMO's s along that lane)."""
        return s_m  # the road origin is the ego lane's start, both measured along s

    def opposite_lane_pos_m(self, s_m: float) -> float:
        """Road station -> lane position on the opposite lane (it runs towards smaller s)."""
        return self.opposite_start_s_m - s_m


@functools.lru_cache(maxsize=8)
def _load(net_file: Path, mtime_ns: int, ego_edge_id: str) -> NetInfo:
    try:
        net = sumolib.net.readNet(str(net_file), withInternal=False)
    except (xml.sax.SAXException, OSError, ValueError, KeyError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise NetError(f"{net_file}: not a readable SUMO network ({reason})") from exc
    if not net.hasEdge(ego_edge_id):
        edges = sorted(e.getID() for e in net.getEdges())
        raise NetError(f"{net_file}: no edge {ego_edge_id!r} (edges: {', '.join(edges)})")
    ego_edge = net.getEdge(ego_edge_id)
    if ego_edge.getLaneNumber() != 1:
        raise NetError(f"{net_file}: edge {ego_edge_id!r} must have exactly one lane")
    ego_lane = ego_edge.getLane(0)
    opp_lane_id = ego_lane.getNeigh()
    if not opp_lane_id:
        raise NetError(
            f"{net_file}: lane {ego_lane.getID()!r} has no opposite neighbour "
            "(build the net with netconvert --opposites.guess)"
        )
    opp_lane = net.getLane(opp_lane_id if isinstance(opp_lane_id, str) else opp_lane_id.getID())

    shape = ego_lane.getShape()
    (x0, y0), (x1, y1) = shape[0], shape[-1]
    heading = math.atan2(y1 - y0, x1 - x0)
    width = ego_lane.getWidth()
    if abs(opp_lane.getWidth() - width) > _TOL_M:
        raise NetError(f"{net_file}: the two lanes have different widths")
    # The centre line is half a lane to the left of the ego lane centre.
    half = 0.5 * width
    road = Road(
        origin_x_m=x0 - half * math.sin(heading),
        origin_y_m=y0 + half * math.cos(heading),
        heading_rad=heading,
        lane_width_m=width,
        length_m=ego_lane.getLength(),
        speed_limit_mps=opp_lane.getSpeed(),
    )
    for label, lane, d_expected in (
        ("ego", ego_lane, road.ego_lane_center_d),
        ("opposite", opp_lane, road.opposite_lane_center_d),
    ):
        for px, py in lane.getShape():
            _, d = road.to_road(px, py)
            if abs(float(d) - d_expected) > _TOL_M:
                raise NetError(
                    f"{net_file}: {label} lane {lane.getID()!r} is not straight and parallel "
                    f"at d = {d_expected:+.2f} m (point {px:.2f},{py:.2f} is at d = {d:+.3f} m)"
                )
    opp_start_s, _ = road.to_road(*opp_lane.getShape()[0])
    return NetInfo(
        net_file=net_file,
        road=road,
        ego_edge_id=ego_edge_id,
        ego_lane_id=ego_lane.getID(),
        opposite_edge_id=opp_lane.getEdge().getID(),
        opposite_lane_id=opp_lane.getID(),
        opposite_start_s_m=float(opp_start_s),
    )


def load_net_info(net_file: str | Path, ego_edge_id: str = "eastbound") -> NetInfo:
    """Read and check the net (cached per file and modification time)."""
    path = Path(net_file).resolve()
    try:
        mtime_ns = path.stat().st_mtime_ns
    except OSError as exc:
        raise NetError(f"{path}: cannot read net file ({exc.strerror})") from exc
    return _load(path, mtime_ns, ego_edge_id)
