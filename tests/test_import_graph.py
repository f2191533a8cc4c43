"""The shape of ``common/``: no circle between its modules or its packages, hidden or not, and nothing in it
imports the services, the experiments or the test fixtures above it; the cores reach neither zenoh nor the bus.

Every import counts, also one inside a function (the way a circle hides); only ``if TYPE_CHECKING:`` blocks
are left out, since they never run."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ABOVE = ("services", "experiments", "testing", "tests", "bench", "examples")


def _modules(roots: tuple[str, ...] = ("common",)) -> dict[str, Path]:
    out = {}
    for path in sorted(p for root in roots for p in (ROOT / root).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules ``name`` imports: ``from a.b import c`` is ``a.b.c`` where that is a module, else ``a.b``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_lines(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in modules else base)
    return {m for m in found if m}


@functools.lru_cache(maxsize=None)
def graph(roots: tuple[str, ...] = ("common",)) -> dict[str, frozenset[str]]:
    """Each module under ``roots`` → what it imports (parsed once per test process; read-only)."""
    modules = _modules(roots)
    return {name: frozenset(imports_of(name, path, modules)) for name, path in modules.items()}


def reached_from(starts: list[str], g: dict[str, frozenset[str]]) -> set[str]:
    """Every module that importing ``starts`` can run, at any depth: an import of ``a.b.c`` runs the packages
    ``a`` and ``a.b`` first; a module outside ``g`` (zenoh, torch) is reached but not followed."""
    seen: set[str] = set()
    todo = list(starts)
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        if module not in g:
            continue
        for dep in g[module]:
            parts = dep.split(".")
            todo.extend(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return seen


def _circle(edges: dict[str, set[str]]) -> list[str] | None:
    """One circle of ``edges`` (a list of nodes, first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (found := visit(node)):
            return found
    return None


def package_of(module: str) -> str:
    """``common.envs.spec`` → ``common.envs``; a top-level module (``common.config``) is its own."""
    parts = module.split(".")
    return ".".join(parts[:2])


def test_nothing_in_common_imports_what_stands_above_it():
    bad = [f"{m} imports {i}" for m, deps in graph().items() for i in sorted(deps) if i.split(".")[0] in ABOVE]
    assert not bad, "common/ must not import the services, experiments or fixtures:\n" + "\n".join(bad)


def test_no_module_of_common_is_in_a_circle():
    g = graph()
    edges = {m: {d for d in deps if d in g and d != m} for m, deps in g.items()}
    # a package's own __init__ runs before any of its modules: a module that imports its package's
    # __init__ (which imports the module back) is a circle too, and is in these edges
    circle = _circle(edges)
    assert circle is None, "import circle: " + " → ".join(circle)


def test_no_package_of_common_is_in_a_circle():
    g = graph()
    edges: dict[str, set[str]] = {}
    for m, deps in g.items():
        edges.setdefault(package_of(m), set()).update(package_of(d) for d in deps if d in g
                                                      and package_of(d) != package_of(m))
    circle = _circle(edges)
    assert circle is None, "packages in a circle: " + " → ".join(circle)


CORES = ["common.cores.actor", "common.cores.learner", "common.cores.potential", "common.cores.labeler",
         "common.cores.evaluator"]


def test_no_core_imports_zenoh_or_the_transport():
    """The cores are transport-free: nothing they import, at any depth and also inside a function, is zenoh
    or the bus's transport (read from the source, so a function-level import that has not run yet counts)."""
    reached = reached_from(CORES, graph(("common", "configs")))
    bad = sorted(m for m in reached if m.split(".")[0] == "zenoh" or m.startswith("common.bus.transport"))
    assert not bad, "a core reaches " + ", ".join(bad)


def test_the_reach_follows_packages_and_stops_at_outside_modules():
    g = {"common.a": frozenset({"common.p.b"}), "common.p": frozenset(), "common.p.b": frozenset({"zenoh.ext"}),
         "common.c": frozenset({"zenoh"})}
    assert reached_from(["common.a"], g) == {"common.a", "common", "common.p", "common.p.b", "zenoh", "zenoh.ext"}
    assert "zenoh" in reached_from(["common.bus.transport"], graph())      # the real graph: the bus does reach it


@pytest.mark.parametrize("source, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, None),
])
def test_the_circle_finder_finds_a_circle(source, expected):
    assert _circle(source) == expected


def test_a_function_level_import_counts(tmp_path):
    (tmp_path / "m.py").write_text("def f():\n    from common.x import y\n\nif TYPE_CHECKING:\n    import common.z\n")
    assert imports_of("common.m", tmp_path / "m.py", {"common.x.y": tmp_path}) == {"common.x.y"}
