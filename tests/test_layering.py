"""wag_plan's internal imports point one way: down the documented layers, with no cycle.

A static scan (ast, nothing is imported): every module under wag_plan/, its imports at any
depth (inside functions too, since a lazy import is still a dependency), relative imports
resolved, and the dotted module names that a registry hands to ``importlib.import_module``
(cli.py's command tuples). Each import becomes an edge between the two *units* it joins: a
subpackage (wag_plan/model/...) or a top-level module (wag_plan/expert.py).

Run ``python tests/test_layering.py`` to print the graph.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = "wag_plan"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

# Lowest first; a unit may import only from units in a lower layer (one layer may hold several
# units that do not import each other). "wag_plan" is the package's own __init__.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("wag_plan",),
    ("atomic_io", "device", "expert"),
    ("data",),
    ("encoders",),
    ("model",),
    ("training",),
    ("proposal",),
    ("evaluation",),
    ("harvest",),
    ("reproduce",),
    ("lab",),
    ("cli",),
    ("__main__",),
)
RANK = {unit: rank for rank, layer in enumerate(LAYERS) for unit in layer}


def module_names(root: Path = ROOT) -> dict[str, Path]:
    """Dotted name -> file of every module under ``root`` (a package's name maps to its __init__.py)."""
    names = {}
    for path in sorted(root.rglob("*.py")):
        parts = [PACKAGE, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    return names


def unit_of(module: str) -> str:
    """wag_plan.model.wag -> model; wag_plan.expert -> expert; wag_plan -> wag_plan."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def imported_modules(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The wag_plan modules ``module`` (at ``path``) imports, at any depth of its code."""
    tree = ast.parse(path.read_text(), filename=str(path))
    # The package a relative import is resolved against: the module's own for an __init__.py.
    here = module.split(".") if _is_package(path) else module.split(".")[:-1]
    found: set[str] = set()

    def add(name: str) -> None:
        # The longest known prefix: `from wag_plan.model import x` names wag_plan.model (or .x).
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name:
            found.add(name)

    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                  and node.body and isinstance(node.body[0], ast.Expr)
                  and isinstance(node.body[0].value, ast.Constant)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == PACKAGE:
                    add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != PACKAGE:
                continue
            for alias in node.names:
                # `from wag_plan import expert` imports the module wag_plan.expert.
                submodule = f"{target}.{alias.name}"
                add(submodule if submodule in known else target)
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
              and node.value in known and node.value.startswith(PACKAGE + ".")):
            add(node.value)  # a module named by a registry (cli.py) and imported with importlib
    found.discard(module)
    return found


def import_edges(root: Path = ROOT) -> dict[tuple[str, str], list[str]]:
    """(importing unit, imported unit) -> the files (relative to wag_plan/) whose imports make that edge."""
    known = module_names(root)
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for module, path in known.items():
        for target in sorted(imported_modules(module, path, known)):
            a, b = unit_of(module), unit_of(target)
            if a != b:
                edges[(a, b)].append(f"{path.relative_to(root)} -> {target}")
    return dict(edges)


def find_cycle(edges: dict[tuple[str, str], list[str]]) -> list[str] | None:
    """One cycle of units [u0, u1, ..., u0] in the graph, or None (depth-first search)."""
    graph: dict[str, list[str]] = defaultdict(list)
    for a, b in sorted(edges):
        graph[a].append(b)
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(unit: str) -> list[str] | None:
        state[unit] = 1
        path.append(unit)
        for nxt in graph[unit]:
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[unit] = 2
        return None

    for unit in sorted(graph):
        if unit not in state and (cycle := visit(unit)):
            return cycle
    return None


def describe(edges: dict[tuple[str, str], list[str]], pairs: list[tuple[str, str]]) -> str:
    return "\n".join(f"  {a} -> {b}: " + "; ".join(edges[(a, b)]) for a, b in pairs)


def test_the_scan_sees_every_kind_of_import(tmp_path):
    """Top-level, function-level, relative and `from package import module` imports, and a registry's
    dotted name, each give their edge; a docstring naming a module gives none."""
    pkg = tmp_path / PACKAGE
    for sub in ("low", "mid", "top"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "expert.py").write_text("")
    (pkg / "low" / "a.py").write_text('"""wag_plan.top.c is not imported here."""\n')
    (pkg / "mid" / "b.py").write_text("def f():\n    from ..low import a\n    from wag_plan import expert\n")
    (pkg / "top" / "c.py").write_text("import wag_plan.mid.b\nfrom . import d\n")
    (pkg / "top" / "d.py").write_text("NAMES = ('wag_plan.low.a',)\n")
    edges = import_edges(pkg)
    assert sorted(edges) == [("mid", "expert"), ("mid", "low"), ("top", "low"), ("top", "mid")]
    assert edges[("mid", "low")] == ["mid/b.py -> wag_plan.low.a"]
    assert find_cycle(edges) is None
    (pkg / "low" / "a.py").write_text("from wag_plan.top.c import X\n")
    edges = import_edges(pkg)
    cycle = find_cycle(edges)
    assert cycle is not None and cycle[0] == cycle[-1] and "low" in cycle
    assert all(pair in edges for pair in zip(cycle, cycle[1:]))


def test_no_import_cycle_between_subpackages():
    edges = import_edges()
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle " + " -> ".join(cycle) + ":\n" + describe(edges, list(zip(cycle, cycle[1:])))


def test_every_unit_has_a_layer():
    units = {unit_of(m) for m in module_names()}
    assert units - set(RANK) == set(), "add the new subpackage or module to LAYERS (and to the README's layering)"


def test_imports_point_down_the_layers():
    """A unit imports only from lower layers, so an upward import fails here before it closes a cycle."""
    edges = import_edges()
    upward = sorted((a, b) for a, b in edges if RANK.get(b, -1) >= RANK.get(a, len(RANK)))
    assert not upward, "imports that do not point down the layers " + " < ".join(
        "/".join(layer) for layer in LAYERS) + ":\n" + describe(edges, upward)


if __name__ == "__main__":
    graph = import_edges()
    for unit in sorted({a for a, _ in graph}, key=lambda u: (RANK.get(u, -1), u)):
        targets = sorted({b for a, b in graph if a == unit}, key=lambda u: (RANK.get(u, -1), u))
        print(f"{unit:>10} -> {', '.join(targets)}")
