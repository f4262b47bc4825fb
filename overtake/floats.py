"""Float comparisons for the bit-identical shortcuts (memoised results, skipped recomputes)."""

from __future__ import annotations

import math


def same_float(a: float, b: float) -> bool:
    """Equal including the sign of zero: 0.0 and -0.0 compare equal, but tan, atan2 and
    friends keep the sign, so a result computed from one is not always the other's."""
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
