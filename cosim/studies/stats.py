"""Statistics of a sweep: per-grid-point rates with Wilson intervals.

Pure functions over run rows (the dicts ``cosim.studies.sweep`` writes to runs.csv, with typed
values); their plots are ``cosim.figures.study_plots``.

Definitions (rates are over the runs that finished without an error, ``n_ok``):

- success: at least one overtake completed and no collision (``collisions == 0``).
- collision: ``collisions > 0`` (the toolkit's footprint check; SUMO's own list is only
  reported as the count ``runs_with_sumo_collision``, from ``sumo_collisions.ego``; and
  ``runs_with_collision_at_fault`` once summary.json carries ``collisions_at_fault``).
- abort_rate: aborts per overtake started, pooled over the grid point's runs; each started
  overtake is one Bernoulli trial (aborted or not), so its Wilson interval uses the number of
  overtakes started as n. Overtakes within one run share its traffic, so they are not quite
  independent trials: read the interval as a lower bound on the uncertainty.
- overtake duration: per run, the first completed overtake, from entering O to the O -> L
  transition (``overtake_duration_s`` in runs.csv).
- min_ttc_oncoming_p5_s: 5th percentile over runs that had an oncoming TTC at all.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from cosim.sim.quantile import percentile as percentile  # re-exported: stats' API

Z_95 = 1.959963984540054  # two-sided 95 % standard normal quantile

RATE_NAMES = ("success_rate", "abort_rate", "collision_rate")


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; (nan, nan) when trials == 0."""
    if trials <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    z2n = z * z / trials
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / trials + z2n / (4.0 * trials))
    # Clamp float noise: the exact interval always lies in [0, 1] and contains 0 / 1 at k = 0 / n.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return (lo, hi)


def _mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values) if values else math.nan


def _number(value: Any) -> float | None:
    """A metric as float, None when absent (error rows, runs without oncoming traffic)."""
    if value is None or value == "":
        return None
    return float(value)


def _count(value: Any) -> int:
    v = _number(value)
    return 0 if v is None else int(v)


def _rate(prefix: str, k: int, n: int) -> dict[str, float]:
    lo, hi = wilson_interval(k, n)
    return {prefix: k / n if n else math.nan, f"{prefix}_lo": lo, f"{prefix}_hi": hi}


def aggregate(
    rows: Iterable[Mapping[str, Any]], group_keys: Sequence[str]
) -> list[dict[str, Any]]:
    """One stats row per distinct combination of ``group_keys``, in first-seen order."""
    groups: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
    firsts: dict[tuple[str, ...], Mapping[str, Any]] = {}
    for row in rows:
        # repr keeps 1 and 1.0 and "1" apart while giving a hashable key for any TOML value
        key = tuple(repr(row.get(k)) for k in group_keys)
        groups.setdefault(key, []).append(row)
        firsts.setdefault(key, row)
    return [_group_stats(members, {k: firsts[key].get(k) for k in group_keys})
            for key, members in groups.items()]


def _group_stats(members: list[Mapping[str, Any]], head: dict[str, Any]) -> dict[str, Any]:
    ok = [r for r in members if r.get("status") == "ok"]
    n_ok = len(ok)
    collided = [r for r in ok if _count(r.get("collisions")) > 0]
    success = [r for r in ok if _count(r.get("overtakes_completed")) > 0
               and _count(r.get("collisions")) == 0]
    started = sum(_count(r.get("overtakes_started")) for r in ok)
    # An abort ends a started overtake, so aborts <= started; min() guards a runner bug from
    # turning into a ValueError in the interval.
    aborts = min(sum(_count(r.get("aborts")) for r in ok), started)
    durations = [d for r in ok if (d := _number(r.get("overtake_duration_s"))) is not None]
    opposite = [t for r in ok if (t := _number(r.get("time_in_opposite_lane_s"))) is not None]
    ttcs = [t for r in ok if (t := _number(r.get("min_ttc_oncoming_s"))) is not None]
    out: dict[str, Any] = dict(head)
    out.update(n=len(members), n_errors=len(members) - n_ok, n_ok=n_ok)
    out.update(_rate("success_rate", len(success), n_ok), n_success=len(success))
    out.update(_rate("abort_rate", aborts, started), overtakes_started=started, aborts=aborts)
    out["runs_with_abort"] = sum(1 for r in ok if _count(r.get("aborts")) > 0)
    out.update(_rate("collision_rate", len(collided), n_ok), n_collision=len(collided))
    # summary.json has sumo_collisions = {ego, total}: flattened, the ego's count is the one.
    if any("collisions_at_fault" in r for r in ok):  # once summary.json carries it
        out["runs_with_collision_at_fault"] = sum(
            1 for r in ok if _count(r.get("collisions_at_fault")) > 0)
    out["runs_with_sumo_collision"] = sum(
        1 for r in ok if _count(r.get("sumo_collisions.ego", r.get("sumo_collisions"))) > 0)
    out["overtake_duration_mean_s"] = _mean(durations)
    out["overtake_duration_p95_s"] = percentile(durations, 95.0)
    out["time_in_opposite_lane_mean_s"] = _mean(opposite)
    out["min_ttc_oncoming_p5_s"] = percentile(ttcs, 5.0)
    out["runs_with_oncoming_ttc"] = len(ttcs)
    return out
