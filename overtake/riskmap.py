"""The risk map's public names, kept importable from here: the paper's math lives in
``overtake.risk.potential``, the fast eq. (13) search in ``overtake.risk.search``."""

from overtake.risk.potential import (
    SafeSet,
    obstacle_clearance_m,
    obstacle_risk,
    risk,
    road_risk,
    safe_reachable_area,
    safe_set,
)
from overtake.risk.search import SafeSetQuery, may_be_near

__all__ = [
    "SafeSet",
    "SafeSetQuery",
    "may_be_near",
    "obstacle_clearance_m",
    "obstacle_risk",
    "risk",
    "road_risk",
    "safe_reachable_area",
    "safe_set",
]
