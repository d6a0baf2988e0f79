"""Issue 11, item 8: the study's modules form layers -- no import cycle, lazy imports included."""

from __future__ import annotations

import ast
from pathlib import Path

import fgbias.study

STUDY = Path(fgbias.study.__file__).parent


def _imports(path: Path) -> set[str]:
    """Every fgbias.study module ``path`` imports, at module level or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            mod = node.module if not node.level else f"fgbias.study.{node.module}"
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("fgbias.study.")}


def test_no_import_cycle_in_the_study():
    names = {f"fgbias.study.{p.stem}" for p in STUDY.glob("*.py") if p.stem != "__init__"}
    graph = {n: _imports(STUDY / f"{n.rsplit('.', 1)[1]}.py") & (names - {n}) for n in names}
    # depth-first search for a back edge
    state: dict[str, int] = {}

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for m in sorted(graph[n]):
            assert state.get(m) != 1, "import cycle: " + " -> ".join([*path, n, m])
            if m not in state:
                visit(m, [*path, n])
        state[n] = 2

    for n in sorted(names):
        if n not in state:
            visit(n, [])
    # the two cycles of the issue, by name
    assert "fgbias.study.executors" not in graph["fgbias.study.cache"]
    assert "fgbias.study.paper" not in graph["fgbias.study.report"]
