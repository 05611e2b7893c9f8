"""The shape of the code: no import cycles, one team-structure interface, doctests that run."""

from __future__ import annotations

import ast
import doctest
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "broker", "consensus", "common", "scenarios")
# The scenario parser and the model modules are the only ones that know which kind of team a
# scenario declares; everything else goes through deepteams.common.structures.
MODEL_MODULES = {f"common/model/{m}.py"
                 for m in ("scenario", "tables", "populations", "features", "structural")}
MODEL_BRANCH = re.compile(r"\.tables\.(populations|features|structural)\b|\b(sc|scp|scenario)\.kind\b"
                          r"""|\.kind\s*[!=]=\s*["'](base|populations|features)["']|\.extensions\b""")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for f in (ROOT / package).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(("deepteams", *parts))
            out[name.removesuffix(".__init__")] = f
    return out


def _imports(f: Path, modules: dict[str, Path]) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found |= {n for n in names if n in modules}
    return found


def test_no_import_cycles_not_even_through_function_local_imports() -> None:
    modules = _modules()
    graph = {name: _imports(f, modules) - {name} for name, f in modules.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(v: str, path: list[str]) -> None:
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                cycle = path[path.index(w):] + [w]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if w not in state:
                visit(w, [*path, w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])


def test_no_model_branches_outside_the_model_modules() -> None:
    offenders = []
    for f in _modules().values():
        rel = f.relative_to(ROOT).as_posix()
        if rel in MODEL_MODULES or rel.startswith("common/structures/"):
            continue
        for no, line in enumerate(f.read_text().splitlines(), 1):
            if MODEL_BRANCH.search(line) and "SampleKind" not in line and ".extensions.get_" not in line:
                offenders.append(f"{rel}:{no}: {line.strip()}")
    assert offenders == []


def _with_doctests() -> list[str]:
    return sorted(name for name, f in _modules().items() if ">>> " in f.read_text())


@pytest.mark.parametrize("name", _with_doctests())
def test_doctests(name: str) -> None:
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
    examples = sum(len(t.examples) for t in doctest.DocTestFinder().find(module))
    assert examples > 0 and result.attempted <= examples
