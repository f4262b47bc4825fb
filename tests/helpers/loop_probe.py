"""What the garbage collector's frozen set holds at each loop step (``PlannerStep.finish``),
for the tests that the loops run with the set-up frozen (``cosim.sim.runner.heap_frozen``)."""

from __future__ import annotations

import gc
from typing import Any

import pytest

from cosim.sim import step as step_module


def frozen_counts_per_step(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """A list that gets ``gc.get_freeze_count()`` appended at every loop step from now on."""
    counts: list[int] = []
    finish = step_module.PlannerStep.finish

    def counting_finish(self: Any, *args: Any, **kwargs: Any) -> Any:
        counts.append(gc.get_freeze_count())
        return finish(self, *args, **kwargs)

    monkeypatch.setattr(step_module.PlannerStep, "finish", counting_finish)
    return counts
