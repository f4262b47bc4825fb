"""The layout is the architecture: imports only go down the layers, and the planner and its
tests never touch the simulator."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Lower number = lower layer; a module may import its own layer or any lower one.
LAYERS = {"overtake": 0, "cosim.sim": 1, "cosim.studies": 2, "cosim.figures": 3, "cosim.cli": 4,
          "cosim.__main__": 4, "cosim": 4}
SIMULATOR_MODULES = ("libsumo", "traci", "sumolib")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int | None:
    best = None
    for prefix, layer in LAYERS.items():
        if (module == prefix or module.startswith(prefix + ".")) and (
                best is None or len(prefix) > len(best[0])):
            best = (prefix, layer)
    return None if best is None else best[1]


def _imports(path: Path) -> set[str]:
    """Every module an import statement names, at any depth (function-level ones too)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _sources(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("path", _sources("overtake") + _sources("cosim"),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_a_module_imports_only_its_own_layer_or_lower_ones(path: Path) -> None:
    own = _layer(_module_name(path))
    assert own is not None
    upward = sorted(name for name in _imports(path)
                    if (layer := _layer(name)) is not None and layer > own)
    assert not upward, f"{path.name} (layer {own}) imports {upward}"


def test_the_planner_library_never_imports_the_simulator() -> None:
    for path in _sources("overtake"):
        hits = [n for n in _imports(path) if n.split(".")[0] in (*SIMULATOR_MODULES, "cosim")]
        assert not hits, f"{path} imports {hits}"


def test_the_planner_tests_run_without_the_simulator() -> None:
    for path in sorted((REPO / "tests" / "overtake").rglob("*.py")):
        hits = [n for n in _imports(path) if n.split(".")[0] in (*SIMULATOR_MODULES, "cosim")]
        assert not hits, f"{path} imports {hits}"
