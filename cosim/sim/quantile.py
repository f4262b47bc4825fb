"""The linear-interpolation percentile the run summaries and the study statistics share."""

from __future__ import annotations

import math
from collections.abc import Iterable


def percentile(values: Iterable[float], q: float) -> float:
    """Linear-interpolation percentile (numpy's default method); nan for no values.

    Written out because numpy returns nan when interpolating between two infinities
    (an infinite TTC is a legitimate "never closing" value).
    """
    xs = sorted(float(v) for v in values)
    if not xs:
        return math.nan
    pos = (len(xs) - 1) * q / 100.0
    lo_i, hi_i = math.floor(pos), math.ceil(pos)
    lo, hi = xs[lo_i], xs[hi_i]
    if lo == hi or lo_i == hi_i:
        return lo
    return lo + (hi - lo) * (pos - lo_i)
