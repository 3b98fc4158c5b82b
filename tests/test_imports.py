"""The layout: no import circles among robotd's modules, and the layers the docs promise.

Every ``import`` of a robotd module counts, at module level or inside a function
(a lazy import still ties the two modules together), so the graph is the design's.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "robotd"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def graph() -> dict[str, set[str]]:
    mods = {module_name(p): p for p in ROOT.rglob("*.py")}
    out: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        package = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            for n in names:
                if n in mods and n != m and not (n == "robotd" and m.startswith("robotd.")):
                    out[m].add(n)
    return out


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in g:
        if v not in index:
            visit(v)
    return found


def test_the_checker_finds_a_circle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_circles_among_robotd_modules() -> None:
    assert cycles(graph()) == []


def test_domain_modules_import_neither_the_command_layer_nor_the_simulator() -> None:
    g = graph()
    domain = [
        m
        for m in g
        if not m.startswith(("robotd.commands", "robotd.laptop", "robotd.study", "robotd.sim"))
        and m not in ("robotd.cli", "robotd.__main__", "robotd.virtual")
    ]
    bad = {
        m: sorted(
            n for n in g[m] if n.startswith(("robotd.commands", "robotd.sim")) or n == "robotd.cli"
        )
        for m in domain
    }
    assert {m: v for m, v in bad.items() if v} == {}


def test_only_the_operator_tools_import_the_laptop_package() -> None:
    """The daemon and its bridges (ros2/, foxglove.py) share `robotd.bus` with the laptop
    tools; none of them reaches into ``robotd.laptop``."""
    g = graph()
    allowed = ("robotd.laptop", "robotd.commands", "robotd.study")
    bad = {
        m: sorted(n for n in g[m] if n.startswith("robotd.laptop"))
        for m in g
        if not m.startswith(allowed)
    }
    assert {m: v for m, v in bad.items() if v} == {}


def test_every_command_line_lives_in_the_commands_package() -> None:
    from robotd.cli import COMMANDS

    assert [m for _, m, _ in COMMANDS if not m.startswith("robotd.commands.")] == []
    outside = []
    for p in ROOT.rglob("*.py"):
        m = module_name(p)
        if m.startswith("robotd.commands") or m == "robotd.cli":
            continue
        names = {
            n.name
            for n in ast.parse(p.read_text(encoding="utf-8")).body
            if isinstance(n, ast.FunctionDef)
        }
        if {"configure", "main"} & names:
            outside.append(m)
    assert outside == []


def test_no_test_module_imports_another() -> None:
    """Shared helpers live in tests/support (and netutil, conftest), not in test files."""
    tests = Path(__file__).resolve().parent
    bad = {}
    for p in tests.rglob("*.py"):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("test_"):
                bad[p.name] = node.module
            elif isinstance(node, ast.Import) and any(
                a.name.startswith("test_") for a in node.names
            ):
                bad[p.name] = [a.name for a in node.names]
    assert bad == {}


def test_no_module_imports_a_private_name_from_another() -> None:
    """A leading underscore means "this module's own": a command (or any module) that needs
    it calls a public name instead (commands/trial once imported laptop.trial's _prompt)."""
    found = []
    for p in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("robotd"):
                found += [
                    f"{p.relative_to(ROOT.parent)}:{node.lineno} {node.module}.{a.name}"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")
                ]
    assert not found, found
