"""The code's structural rules (issue 13), checked on the source with ``ast`` (nothing is imported):

* no function in powersvc/ or sim/ over MAX_FUNCTION_LINES lines (def line to last line) or with more than
  MAX_PARAMETERS parameters (self/cls not counted, *args and **kwargs one each);
* no import cycle among the modules of powersvc/ and sim/, also not through imports inside functions;
* every module of powersvc/ and sim/ declares ``__all__``;
* no test file imports another test file (shared helpers live in tests/support/), and test file basenames
  are unique (pytest imports them by basename, see pyproject.toml).

Each rule has a short exception table. An entry that no longer offends fails the test as stale, so the tables
can only shrink: delete the entry when the code it names is fixed.
"""
from __future__ import annotations

import ast
from collections import defaultdict
from dataclasses import dataclass
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("powersvc", "sim")
TESTS = REPO / "tests"
MAX_FUNCTION_LINES = 80
MAX_PARAMETERS = 8

#: Functions over MAX_FUNCTION_LINES lines: qualified name -> reason.
LONG_FUNCTIONS: dict[str, str] = {
}

#: Functions with more than MAX_PARAMETERS parameters: qualified name -> reason.
MANY_PARAMETERS: dict[str, str] = {
}

#: Import cycles (strongly connected components, their modules sorted and joined by " <-> ") -> reason.
IMPORT_CYCLES: dict[str, str] = {
}

#: Modules without ``__all__`` -> reason.
MISSING_ALL: dict[str, str] = {}


# ------------------------------------------------------------------------------------------ the source
@dataclass(frozen=True)
class Module:
    name: str           # dotted, e.g. powersvc.core.battery (a package is its __init__)
    path: Path
    tree: ast.Module

    @property
    def is_package(self) -> bool:
        return self.path.name == "__init__.py"


@cache
def modules() -> dict[str, Module]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = Module(name, path, ast.parse(path.read_text(encoding="utf-8"), str(path)))
    return out


@dataclass(frozen=True)
class Function:
    qualname: str       # module.Class.method, module.outer.inner
    where: str          # path:line
    n_lines: int
    n_parameters: int


def _functions(mod: Module) -> list[Function]:
    out = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = child.args
                named = [x for x in a.posonlyargs + a.args + a.kwonlyargs if x.arg not in ("self", "cls")]
                n_params = len(named) + (a.vararg is not None) + (a.kwarg is not None)
                out.append(Function(f"{prefix}.{child.name}", f"{mod.path.relative_to(REPO)}:{child.lineno}",
                                    child.end_lineno - child.lineno + 1, n_params))
                visit(child, f"{prefix}.{child.name}")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}.{child.name}")
            else:
                visit(child, prefix)

    visit(mod.tree, mod.name)
    return out


@cache
def functions() -> tuple[Function, ...]:
    return tuple(f for mod in modules().values() for f in _functions(mod))


def _check(offenders: dict[str, str], exceptions: dict[str, str], rule: str) -> None:
    """Offenders (key -> what) against the exception table: new offenders and stale entries both fail."""
    new = {k: v for k, v in offenders.items() if k not in exceptions}
    stale = sorted(k for k in exceptions if k not in offenders)
    problems = [f"{rule}: {k} ({v})" for k, v in sorted(new.items())]
    problems += [f"stale exception (no longer offends, delete its entry): {k}" for k in stale]
    assert not problems, "\n".join(problems)


# ------------------------------------------------------------------------------------------ functions
def test_no_function_is_over_80_lines():
    offenders = {f.qualname: f"{f.n_lines} lines at {f.where}" for f in functions() if f.n_lines > MAX_FUNCTION_LINES}
    _check(offenders, LONG_FUNCTIONS, f"over {MAX_FUNCTION_LINES} lines")


def test_no_function_has_more_than_8_parameters():
    offenders = {f.qualname: f"{f.n_parameters} parameters at {f.where}" for f in functions()
                 if f.n_parameters > MAX_PARAMETERS}
    _check(offenders, MANY_PARAMETERS, f"more than {MAX_PARAMETERS} parameters")


# ------------------------------------------------------------------------------------------ imports
def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _runtime_imports(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth (functions included), except under ``if TYPE_CHECKING:``."""
    out = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.orelse:
                    visit_stmt(stmt)
                continue
            visit_stmt(child)

    def visit_stmt(node: ast.AST) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        visit(node)

    visit(tree)
    return out


def _imported_modules(mod: Module) -> set[str]:
    """The project modules ``mod`` imports. ``from pkg import name`` is an edge to pkg.name when that is a
    module, else to pkg (where the name is defined); ``import a.b`` is an edge to a.b."""
    known = modules()
    here = mod.name if mod.is_package else mod.name.rpartition(".")[0]
    out = set()
    for node in _runtime_imports(mod.tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = here.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        out.update(t for t in targets if t in known and t != mod.name)
    return out


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module (or a module importing itself)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph[v]:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return out


def test_no_import_cycles():
    graph = {name: _imported_modules(mod) for name, mod in modules().items()}
    cycles = _strongly_connected(graph)
    offenders = {" <-> ".join(c): "; ".join(f"{a} -> {b}" for a in c for b in sorted(graph[a]) if b in c)
                 for c in cycles}
    _check(offenders, IMPORT_CYCLES, "import cycle")


def test_the_import_graph_sees_function_level_and_relative_imports():
    """The cycle check's own reading of imports, on a small source."""
    src = ("from . import units\nfrom .profile import Profile\nimport powersvc.core.battery\n"
           "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from powersvc.engine import VehicleEngine\n"
           "def f():\n    from powersvc.core import rotor_model\n")
    mod = Module("powersvc.core.effects", REPO / "powersvc/core/effects.py", ast.parse(src))
    assert _imported_modules(mod) == {"powersvc.core.units", "powersvc.core.profile", "powersvc.core.battery",
                                      "powersvc.core.rotor_model"}
    assert _strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


# ------------------------------------------------------------------------------------------ __all__
def _declares_all(tree: ast.Module) -> bool:
    for node in tree.body:
        targets = (node.targets if isinstance(node, ast.Assign)
                   else [node.target] if isinstance(node, (ast.AnnAssign, ast.AugAssign)) else [])
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            return True
    return False


def _is_empty(tree: ast.Module) -> bool:
    """Nothing but a docstring: a package marker with no public names of its own."""
    return all(isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant) for n in tree.body)


def test_every_module_declares_all():
    offenders = {m.name: str(m.path.relative_to(REPO)) for m in modules().values()
                 if m.path.name != "__main__.py" and not (m.is_package and _is_empty(m.tree))
                 and not _declares_all(m.tree)}
    _check(offenders, MISSING_ALL, "no __all__")


# ------------------------------------------------------------------------------------------ the tests
def _test_files() -> list[Path]:
    return sorted(TESTS.rglob("test_*.py"))


def test_no_test_file_imports_another_test_file():
    test_modules = {p.stem for p in _test_files()}
    problems = []
    for path in sorted(TESTS.rglob("*.py")):
        for node in _runtime_imports(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                names = [node.module or ""] + [f"{node.module or ''}.{a.name}" for a in node.names]
            for name in names:
                hit = test_modules.intersection(name.split("."))
                if hit:
                    problems.append(f"{path.relative_to(REPO)}:{node.lineno} imports {', '.join(sorted(hit))} "
                                    "(move the helper to tests/support/)")
    assert not problems, "\n".join(problems)


def test_test_file_basenames_are_unique():
    by_name = defaultdict(list)
    for p in _test_files():
        by_name[p.name].append(str(p.relative_to(REPO)))
    assert not {k: v for k, v in by_name.items() if len(v) > 1}


def test_test_files_live_in_a_subject_folder():
    """tests/<subject>/test_*.py (core, estimation, prediction, service, adapters, cli, sim, discrepancy,
    benchmarks); only this file, about the whole repository, sits at the top."""
    top = sorted(p.name for p in TESTS.glob("test_*.py") if p != Path(__file__).resolve())
    assert not top, f"move into the subfolder of their subject: {top}"
    assert not sorted(str(p.relative_to(REPO)) for p in (TESTS / "support").rglob("test_*.py"))
