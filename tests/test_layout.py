"""The package layout: the import graph of qfc/ and sitl/, read from the source with ast (nothing is imported).

Edges: every ``import`` and ``from ... import`` of a qfc or sitl module, at module level and inside functions
(a lazy import is still a dependency: cli <-> demo was a circle of two lazy imports), relative imports resolved;
``from pkg import name`` is an edge to the submodule pkg.name where there is one, else to pkg. Left out: imports
under ``if TYPE_CHECKING:`` (never run), and importlib's by-name imports (qfc.registry loading the built-in
module packages: a plug-in mechanism, not a dependency of the registry).

- No circles at module level (an import-order failure waiting to happen), nor with the lazy imports (a design
  circle), but for KNOWN_LAZY_CYCLES.
- The CLI is a leaf: nothing in qfc/ or sitl/ imports qfc.cli but ``python -m qfc`` (qfc.__main__).
- qfc and sitl: sitl is the plant and imports qfc's foundations (model, config, jit, wire); what it imports, at
  any depth, never imports sitl. Only the harnesses that fly the plant in-process import sitl (HARNESSES: the
  CLI, the demo, the in-process flights and the studies), so that the package circle qfc <-> sitl is a layering
  (qfc foundations <- sitl <- qfc harnesses) and no module circle.
- The per-tick loop never imports the ground station (qfc.ground): telemetry and the GCS view tap it from outside.
"""

from __future__ import annotations

import ast
import importlib.util
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("qfc", "sitl")

# Lazy-import circles still there, each with why. Remove an entry when its circle is gone.
KNOWN_LAZY_CYCLES: list[set[str]] = []
# Modules (or packages: every module under them) that may import sitl: they fly the plant in-process.
HARNESSES = ("qfc.cli", "qfc.demo", "qfc.sim", "qfc.studies")
# The per-tick packages: the modules the loop runs every tick. They never import a study, a flight or the CLI.
PER_TICK = ("qfc.observers", "qfc.diagnosers", "qfc.supervisor", "qfc.controllers", "qfc.allocation", "qfc.loop")
ENTRY_POINTS = {"qfc.__main__"}  # may import qfc.cli


def module_files() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imports_of(module: str, path: Path, files: dict[str, Path]) -> list[tuple[str, bool, int]]:
    """(imported module, lazy, line) for every import of a qfc/sitl module in one file."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found: list[tuple[str, bool, int]] = []

    def known(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                visit(ast.Module(body=child.orelse, type_ignores=[]), lazy)  # only the else branch runs
                continue
            if isinstance(child, ast.Import):
                targets = [known(a.name) for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    head = package[: len(package) - child.level + 1]
                    base = ".".join(head + ([child.module] if child.module else []))
                targets = [known(f"{base}.{a.name}") if f"{base}.{a.name}" in files else known(base)
                           for a in child.names]
            else:
                targets = []
            found.extend((t, lazy, child.lineno) for t in targets if t is not None and t != module)
            visit(child, lazy or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))

    visit(ast.parse(path.read_text(), str(path)), False)
    return found


@cache
def imports() -> dict[str, list[tuple[str, bool, int]]]:
    """Per module of qfc/ and sitl/: its imports of qfc/sitl modules."""
    files = module_files()
    return {module: imports_of(module, path, files) for module, path in files.items()}


def graph(lazy: bool) -> dict[str, set[str]]:
    return {m: {t for t, is_lazy, _ in edges if lazy or not is_lazy} for m, edges in imports().items()}


def cycles(g: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[set[str]] = []
    for root in sorted(g):
        if root in index:
            continue
        work = [(root, iter(sorted(g[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(g[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.add(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        out.append(component)
    return out


def reachable(g: dict[str, set[str]], start: set[str]) -> set[str]:
    seen, todo = set(start), list(start)
    while todo:
        for w in g[todo.pop()] - seen:
            seen.add(w)
            todo.append(w)
    return seen


def under(module: str, prefixes: tuple[str, ...] | set[str]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def where(module: str, target_prefixes: tuple[str, ...]) -> list[str]:
    return [f"{module} line {line}: imports {t}{' (lazy)' if lazy else ''}"
            for t, lazy, line in imports()[module] if under(t, target_prefixes)]


def test_the_graph_is_read() -> None:
    g = graph(lazy=True)
    assert {"qfc.loop", "qfc.cli", "sitl.plant", "qfc.ground.publisher"} <= set(g)
    assert "qfc.model" in g["sitl.plant"] and "qfc.ground.session" in g["qfc.ground.publisher"]
    assert "qfc.ground.keys" in g["qfc.ground.record"]  # from qfc.ground import keys: the submodule
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_no_import_cycles_at_module_level() -> None:
    assert cycles(graph(lazy=False)) == []


def test_no_import_cycles_with_lazy_imports() -> None:
    found = cycles(graph(lazy=True))
    new = [c for c in found if c not in KNOWN_LAZY_CYCLES]
    gone = [c for c in KNOWN_LAZY_CYCLES if c not in found]
    assert not new, f"import circles (lazy imports included): {new}"
    assert not gone, f"no longer circles: remove them from KNOWN_LAZY_CYCLES: {gone}"


def test_nothing_imports_the_cli() -> None:
    importers = [line for m in imports() if m not in ENTRY_POINTS for line in where(m, ("qfc.cli",))]
    assert importers == []


def test_only_the_harnesses_import_sitl() -> None:
    offenders = [line for m in imports() if m.startswith("qfc") and not under(m, HARNESSES)
                 for line in where(m, ("sitl",))]
    assert offenders == []


def test_what_sitl_imports_never_imports_sitl() -> None:
    g = graph(lazy=True)
    sitl = {m for m in g if m.startswith("sitl")}
    used = {m for m in reachable(g, sitl) if m.startswith("qfc")}
    assert used, "sitl imports qfc's foundations"
    assert not [m for m in used if under(m, HARNESSES)]
    assert [line for m in sorted(used) for line in where(m, ("sitl",))] == []


def test_per_tick_modules_never_import_the_studies() -> None:
    """controllers/ holds control laws, diagnosers/ diagnosers: flights, campaigns, scoring and reports live in
    qfc.studies, which imports them and never the other way round."""
    offenders = [line for m in imports() if under(m, PER_TICK)
                 for line in where(m, ("qfc.studies", "qfc.sim", "qfc.demo", "qfc.cli"))]
    assert offenders == []


def test_the_loop_never_imports_the_ground_station() -> None:
    g = graph(lazy=True)
    assert not {m for m in reachable(g, {"qfc.loop"}) if under(m, ("qfc.ground",))}


def test_module_paths_named_in_strings_exist() -> None:
    """Modules started by name (``python -m``), which no import edge covers."""
    from qfc.ground.process import WORKER_MODULE

    assert importlib.util.find_spec(WORKER_MODULE) is not None
