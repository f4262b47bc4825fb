"""One loop step (cosim.sim.step) for ``overtake run`` and an attached vehicle: neither
module has a copy of it, and the attach module uses only public names of the others."""

from __future__ import annotations

import ast
from pathlib import Path

import cosim.sim.attach as attach
import cosim.sim.runner as runner


def _tree(module: object) -> ast.Module:
    path = Path(str(getattr(module, "__file__", "")))
    return ast.parse(path.read_text(encoding="utf-8"))


def test_attach_imports_no_private_name() -> None:
    tree = _tree(attach)
    private = [f"{node.module}.{alias.name}" for node in ast.walk(tree)
               if isinstance(node, ast.ImportFrom)
               for alias in node.names if alias.name.startswith("_")]
    assert not private, private
    modules = {alias.asname or alias.name for node in ast.walk(tree)
               if isinstance(node, ast.Import) for alias in node.names}
    reached = [f"{node.value.id}.{node.attr}" for node in ast.walk(tree)
               if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
               and node.value.id in modules and node.attr.startswith("_")]
    assert not reached, reached


def _calls(tree: ast.Module) -> set[str]:
    """Dotted names of the called functions: "Snapshot", "self._monitor.update", ..."""
    def dotted(node: ast.expr) -> str:
        if isinstance(node, ast.Attribute):
            return f"{dotted(node.value)}.{node.attr}"
        return node.id if isinstance(node, ast.Name) else "?"
    return {dotted(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}


def test_run_and_attach_step_through_the_shared_step() -> None:
    for module in (runner, attach):
        calls = _calls(_tree(module))
        assert "PlannerStep" in calls, module.__name__
        # no snapshot, perception, planner step or safety scoring of their own
        own = {c for c in calls if c.split(".")[-1] in ("Snapshot", "perceive")
               or (c.endswith(".step") and "planner" in c)
               or (c.endswith(".update") and "monitor" in c)}
        assert not own, (module.__name__, own)
