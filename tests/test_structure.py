"""The structure of the code (docs/design.md section 7, docs/structure.md).

The drawing ``docs/structure.md`` is what ``studies/structure/structure.py`` writes for this
tree (so it cannot go stale), it shows no import that runs back up a layer and no import
cycle, and the size limits the project keeps hold: no source file of ``tuner`` or ``plant``
over 1000 lines, no function over 100 lines and at most 3 over 80 (docstrings included).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCES = sorted(p for root in ("tuner", "plant") for p in (REPO / root).rglob("*.py"))


@pytest.fixture(scope="module")
def structure():
    """The ``studies/structure/structure.py`` module and its analysis of this tree."""
    spec = importlib.util.spec_from_file_location(
        "structure", REPO / "studies" / "structure" / "structure.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, module.analyse()


def test_the_structure_drawing_is_current(structure) -> None:
    module, result = structure
    written = (REPO / "docs" / "structure.md").read_text(encoding="utf-8")
    assert written == module.markdown(result), (
        "docs/structure.md is stale: run python studies/structure/structure.py"
    )


def test_no_import_runs_back_up_and_none_goes_round(structure) -> None:
    _, result = structure
    assert result["upward"] == []
    assert result["cycles"] == []


def test_the_checker_sees_an_upward_import_and_a_cycle(structure) -> None:
    module, _ = structure
    rank = {name: i for i, name in enumerate(module.layers())}
    assert module._runs_up("tuner.sim", "tuner.cli", rank)
    assert not module._runs_up("tuner.cli", "tuner.sim", rank)
    assert module._runs_up("tuner.progress", "plant", rank)
    assert module._runs_up("tuner.controller", "tuner.sim", rank)
    assert module._cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _function_lengths() -> list[tuple[int, str]]:
    found = []
    for path in SOURCES:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                where = f"{path.relative_to(REPO)}:{node.lineno} {node.name}"
                found.append((node.end_lineno - node.lineno + 1, where))
    return sorted(found, reverse=True)


def test_no_source_file_is_over_1000_lines() -> None:
    long = {
        str(p.relative_to(REPO)): n
        for p in SOURCES
        if (n := p.read_text(encoding="utf-8").count("\n")) > 1000
    }
    assert long == {}


def test_functions_stay_short() -> None:
    lengths = _function_lengths()
    assert [f for n, f in lengths if n > 100] == []
    assert len([f for n, f in lengths if n > 80]) <= 3, [f for n, f in lengths if n > 80]
