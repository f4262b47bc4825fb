"""Each pass the planner starts, as predicted and as driven, and the rule that keeps a failed
prediction from being repeated (docs/design.md, "Pass geometry that scales with speed").

A pass starts with F -> O (sigma_2). It completes when, after sigma_3, the ego's footprint is
back in its own lane, and is aborted by O -> A (sigma_4). Its predicted duration is sigma_2's:
``behaviour.remaining_pass_time_s`` at the start, the time until the footprint is out of the
opposite lane; its actual duration is measured to the same point (completed) or to the abort.

An abort with no oncoming vehicle in view is a prediction failure: sigma_2 judged the pass
abortable against any car still unseen, and sigma_4 still found its point of no return. The
no-repeat rule: the next pass of the same lead must then clear the unseen car by what that
prediction missed, on top of ``unseen_margin_s`` (``PassTracker.extra_margin_s``), until the
conditions change: another lead, the lead's speed changed by ``retry_speed_change_mps``, or
the sight distance grown by ``retry_visibility_change_m``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from overtake.behaviour import Scene, ego_in_own_lane
from overtake.config import BehaviourParams, VehicleParams
from overtake.fsm import Maneuver
from overtake.snapshot import Direction

log = logging.getLogger(__name__)

COMPLETED, ABORTED, UNFINISHED = "completed", "aborted", "unfinished"


@dataclass(frozen=True)
class PassRecord:
    start_time_s: float  # [s] F -> O
    predicted_duration_s: float  # [s] sigma_2's prediction, start to out of the opposite lane
    actual_duration_s: float | None  # [s] start to out of the opposite lane / to the abort
    outcome: str  # "completed" | "aborted" | "unfinished" (the run ended first)
    vehicles_overtaken: int  # same-direction vehicles ahead at the start, behind at the end
    lead_id: str | None  # the vehicle the pass was started on
    # aborts only: an oncoming vehicle was in view (False: a prediction failure)
    conflict_visible: bool | None = None
    # [s] the no-repeat rule's extra margin in force when the pass started
    extra_margin_s: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return {
            "start_time_s": self.start_time_s,
            "predicted_duration_s": self.predicted_duration_s,
            "actual_duration_s": self.actual_duration_s,
            "outcome": self.outcome,
            "vehicles_overtaken": self.vehicles_overtaken,
            "lead_id": self.lead_id,
            "conflict_visible": self.conflict_visible,
            "extra_margin_s": self.extra_margin_s,
        }


@dataclass(frozen=True)
class _Open:
    start_time_s: float
    predicted_s: float
    lead_id: str | None
    ahead_ids: frozenset[str]
    extra_margin_s: float
    merging: bool = False  # sigma_3 has fired: waiting for the footprint to leave the lane


@dataclass(frozen=True)
class _Failure:
    """The conditions of the last pass aborted without a visible conflict."""

    lead_id: str
    lead_speed_mps: float
    visibility_m: float
    extra_margin_s: float  # [s] what the failed predictions missed, summed


class PassTracker:
    def __init__(self, veh_p: VehicleParams, b: BehaviourParams) -> None:
        self.veh_p, self.b = veh_p, b
        self.records: list[PassRecord] = []
        self._open: _Open | None = None
        self._failure: _Failure | None = None

    def reset(self) -> None:
        self.records.clear()
        self._open, self._failure = None, None

    def extra_margin_s(self, scene: Scene) -> float:
        """[s] the no-repeat rule's margin for a pass of ``scene.lead`` now (0: none)."""
        f, lead = self._failure, scene.lead
        if f is None or lead is None:
            return 0.0
        if (lead.vehicle_id != f.lead_id
                or abs(lead.vs_mps - f.lead_speed_mps) > self.b.retry_speed_change_mps
                or scene.visibility_m > f.visibility_m + self.b.retry_visibility_change_m):
            return 0.0
        return f.extra_margin_s

    def update(self, time_s: float, old: Maneuver, new: Maneuver, scene: Scene,
               predicted_s: float | None, missed_s: float | None) -> None:
        """One planner step. ``predicted_s``: sigma_2's predicted duration when this step
        starts a pass; ``missed_s``: when this step aborts one, by how much sigma_4 found the
        unseen car's arrival short of the quicker way out (see ``behaviour.unseen_shortfall_s``)."""
        if old is Maneuver.FOLLOW and new is Maneuver.OVERTAKE:
            if self._open is not None:  # the last one was still merging: done all the same
                self._close(time_s, COMPLETED if self._open.merging else UNFINISHED, scene)
            ego_s = scene.ego.s_m
            ahead = frozenset(v.vehicle_id for v in scene.vehicles
                              if v.direction is Direction.SAME and v.s_m > ego_s)
            lead_id = scene.lead.vehicle_id if scene.lead is not None else None
            self._open = _Open(time_s, math.inf if predicted_s is None else predicted_s,
                               lead_id, ahead, self.extra_margin_s(scene))
            return
        op = self._open
        if op is None:
            return
        if old is Maneuver.OVERTAKE and new is Maneuver.ABORT:
            visible = any(v.direction is Direction.ONCOMING for v in scene.vehicles)
            self._close(time_s, ABORTED, scene, conflict_visible=visible)
            if not visible and not scene.request_abort and scene.lead is not None:
                f = self._failure
                base = f.extra_margin_s if f is not None and self.extra_margin_s(scene) > 0 \
                    else 0.0
                miss = max(missed_s or 0.0, self.b.retry_margin_min_s)
                self._failure = _Failure(scene.lead.vehicle_id, scene.lead.vs_mps,
                                         scene.visibility_m, base + miss)
                log.info("t=%.1f s: abort without an oncoming vehicle in view; the next pass "
                         "of %s needs %.2f s more margin", time_s, scene.lead.vehicle_id,
                         base + miss)
            return
        if old is Maneuver.OVERTAKE and new is Maneuver.LANE_KEEP:
            self._open = op = _Open(op.start_time_s, op.predicted_s, op.lead_id, op.ahead_ids,
                                    op.extra_margin_s, merging=True)
        if op.merging and ego_in_own_lane(scene.ego, self.veh_p, scene.road,
                                          self.b.lane_tolerance_m):
            self._close(time_s, COMPLETED, scene)
            self._failure = None  # a pass completed: the conditions were good again

    def finish(self, time_s: float, scene: Scene | None) -> list[PassRecord]:
        """All records, a pass still open at ``time_s`` closed as unfinished."""
        if self._open is not None:
            self.records.append(PassRecord(
                self._open.start_time_s, self._open.predicted_s, None, UNFINISHED,
                0 if scene is None else self._overtaken(scene), self._open.lead_id,
                extra_margin_s=self._open.extra_margin_s))
            self._open = None
        return list(self.records)

    def _overtaken(self, scene: Scene) -> int:
        assert self._open is not None
        ego_s = scene.ego.s_m
        return sum(1 for v in scene.vehicles
                   if v.vehicle_id in self._open.ahead_ids and v.s_m < ego_s)

    def _close(self, time_s: float, outcome: str, scene: Scene,
               conflict_visible: bool | None = None) -> None:
        op = self._open
        assert op is not None
        self.records.append(PassRecord(
            op.start_time_s, op.predicted_s, time_s - op.start_time_s, outcome,
            self._overtaken(scene) if outcome == COMPLETED else 0, op.lead_id,
            conflict_visible, op.extra_margin_s))
        self._open = None
