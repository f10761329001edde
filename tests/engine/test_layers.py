"""The package's import layers: no circle among the engine modules (lazy imports included) and nothing
below the engine imports it."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "monocd"


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
    return names


def test_engine_modules_form_no_circle():
    mods = {p.stem for p in (ROOT / "engine").glob("*.py")}
    graph = {m: {n.split(".")[2] for n in _imports(ROOT / "engine" / f"{m}.py")
                 if n.startswith("monocd.engine.") and n.split(".")[2] in mods} for m in mods}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in graph[m]:
            assert state.get(n) != 1, f"import circle: {' -> '.join(path + [n])}"
            if n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(mods):
        if m not in state:
            visit(m, [m])
    assert graph["build"] <= {"config"}


def test_lower_layers_do_not_import_the_engine():
    for sub in ("models", "data", "geometry", "eval", "viz"):
        for path in (ROOT / sub).rglob("*.py"):
            bad = {n for n in _imports(path) if n.startswith(("monocd.engine", "monocd.commands"))}
            assert not bad, f"{path.relative_to(ROOT.parent)} imports {sorted(bad)}"
