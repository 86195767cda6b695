"""The package's layering, read from its source with ``ast`` (nothing is imported).

Layers, low to high (an import may only run downward, stay inside its subpackage, or reach
one of the base modules):

    0  base modules errors, compat, logs, profiling, weights; kernels (no petsc4py, no mpi4py)
    1  grid, inputs (not each other)
    2  model
    3  output
    4  solvers, post (not each other)
    5  cli, options, __main__, __init__

Every ``import`` and ``from ... import`` counts, at module level or inside a function.  The
import graph between the package's modules must have no cycle.  No module of kernels, grid,
model or inputs reads the options database (``PETSc.Options``) or imports ``petscavg.options``,
and no module outside kernels is longer than 500 lines.
"""

from __future__ import annotations

import ast
import functools
import os
from dataclasses import dataclass

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE_DIR = os.path.join(REPO, "petscavg")
PACKAGE = "petscavg"

BASE_MODULES = {f"{PACKAGE}.{name}" for name in ("errors", "compat", "logs", "profiling",
                                                  "weights")}
TOP_MODULES = {f"{PACKAGE}.{name}" for name in ("cli", "options", "optionnames",
                                                 "__main__")} | {PACKAGE}
SUBPACKAGE_RANK = {"kernels": 0, "grid": 1, "inputs": 1, "model": 2, "output": 3,
                   "solvers": 4, "post": 4}
NO_OPTIONS = ("kernels", "grid", "model", "inputs")
NO_PETSC = ("kernels",)
MAX_LINES = 500


def module_files() -> dict[str, str]:
    """Module name -> file, for every .py file of the package (``pkg/__init__.py`` is ``pkg``)."""
    out = {}
    for folder, dirs, files in os.walk(PACKAGE_DIR):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(files):
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            parts = os.path.relpath(path, REPO)[:-3].split(os.sep)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = module_files()


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported name, absolute (a module of the package or a third-party name)
    line: int


def _is_package(module: str) -> bool:
    return MODULES.get(module, "").endswith("__init__.py")


def _resolve(module: str, level: int, name: str | None) -> str:
    """Absolute name of ``from <level dots><name> import ...`` written in ``module``."""
    if level == 0:
        return name or ""
    base = module.split(".")
    if not _is_package(module):
        base = base[:-1]  # a plain module's relative imports start at its package
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


@functools.lru_cache(maxsize=None)
def imports_of(module: str) -> tuple[list[Import], ast.Module]:
    """Every import in a module's source (module level and inside functions)."""
    with open(MODULES[module], encoding="utf-8") as f:
        tree = ast.parse(f.read(), MODULES[module])
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [Import(module, alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node.level, node.module)
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                # "from pkg import mod" imports the module pkg.mod; "from mod import name" mod
                found.append(Import(module, sub if sub in MODULES else target, node.lineno))
    return found, tree


def internal_target(name: str) -> str | None:
    """The package module an imported name refers to (its longest module prefix), or None."""
    if name != PACKAGE and not name.startswith(PACKAGE + "."):
        return None
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in MODULES:
            return candidate
    return None


def group(module: str) -> str:
    """'base', 'top' or the subpackage a module belongs to."""
    if module in BASE_MODULES:
        return "base"
    if module in TOP_MODULES:
        return "top"
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in SUBPACKAGE_RANK:
        return parts[1]
    raise AssertionError(f"{module}: not in any layer of the layout (add it to test_layout)")


def rank(module: str) -> int:
    g = group(module)
    return {"base": 0, "top": 5}.get(g, SUBPACKAGE_RANK.get(g, -1))


@functools.lru_cache(maxsize=None)
def graph() -> dict[str, list[Import]]:
    """Module -> its imports of other package modules (read once; do not modify)."""
    out = {}
    for module in MODULES:
        found, _ = imports_of(module)
        edges = []
        for imp in found:
            target = internal_target(imp.target)
            if target is not None and target != module:
                edges.append(Import(module, target, imp.line))
        out[module] = edges
    return out


def allowed(source: str, target: str) -> bool:
    a, b = group(source), group(target)
    return rank(target) < rank(source) or a == b or b == "base"


def where(imp: Import) -> str:
    return f"{os.path.relpath(MODULES[imp.source], REPO)}:{imp.line}"


# ---------------------------------------------------------------------------------------------


def test_the_graph_sees_relative_absolute_and_local_imports():
    """The parser itself: known imports of the package are found (one of each kind)."""
    edges = {(i.source, i.target) for imps in graph().values() for i in imps}
    assert ("petscavg.grid.level", "petscavg.kernels.quadrature") in edges  # from ..x import
    assert ("petscavg.inputs.readers", "petscavg.inputs.placement") in edges  # from . import x
    assert ("petscavg.cli", "petscavg.solvers.multilevel") in edges  # inside a function
    assert ("petscavg.__main__", "petscavg.cli") in edges
    found, _ = imports_of("petscavg.grid.level")
    assert any(i.target == "petsc4py" for i in found)
    assert _resolve("petscavg.model", 1, "phasefields") == "petscavg.model.phasefields"
    assert _resolve("petscavg.model.energy", 2, "grid.level") == "petscavg.grid.level"
    assert internal_target("petscavg.kernels.assembly.shape_energy") == "petscavg.kernels.assembly"


def test_every_module_has_a_layer():
    for module in MODULES:
        assert rank(module) >= 0, module


def test_no_import_cycles():
    edges = graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        path.append(node)
        for imp in edges[node]:
            nxt = imp.target
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path)
        path.pop()
        state[node] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module, [])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_imports_run_downward():
    bad = []
    for imps in graph().values():
        for imp in imps:
            if not allowed(imp.source, imp.target):
                bad.append(f"{where(imp)}: {imp.source} ({group(imp.source)}, layer "
                           f"{rank(imp.source)}) imports {imp.target} ({group(imp.target)}, "
                           f"layer {rank(imp.target)})")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_layer_rule_itself():
    """The rule rejects what the layout forbids (so that the test above can fail)."""
    assert not allowed("petscavg.grid.level", "petscavg.inputs.shapes")  # same layer
    assert not allowed("petscavg.inputs.shapes", "petscavg.grid.level")
    assert not allowed("petscavg.solvers.riesz", "petscavg.post.result")
    assert not allowed("petscavg.post.result", "petscavg.solvers.riesz")
    assert not allowed("petscavg.kernels.fem", "petscavg.grid.level")  # upward
    assert not allowed("petscavg.model.energy", "petscavg.options")
    assert not allowed("petscavg.errors", "petscavg.kernels.fem")  # base: only each other
    assert allowed("petscavg.kernels.fem", "petscavg.errors")
    assert allowed("petscavg.solvers.riesz", "petscavg.grid.level")
    assert allowed("petscavg.cli", "petscavg.options")


def _third_party_roots(module: str) -> set[str]:
    found, _ = imports_of(module)
    return {i.target.split(".")[0] for i in found if internal_target(i.target) is None}


def test_kernels_do_not_import_petsc_or_mpi():
    bad = {}
    for module in MODULES:
        if group(module) in NO_PETSC:
            roots = _third_party_roots(module) & {"petsc4py", "mpi4py"}
            if roots:
                bad[module] = sorted(roots)
    assert not bad, bad


def _reads_options(tree: ast.Module) -> list[int]:
    """Lines that use PETSc.Options (attribute access or a direct import of Options)."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr == "Options":
            lines.append(node.lineno)
        elif isinstance(node, ast.ImportFrom) and node.module in ("petsc4py.PETSc",):
            if any(alias.name == "Options" for alias in node.names):
                lines.append(node.lineno)
    return lines


def test_lower_layers_do_not_read_options():
    bad = []
    for module in MODULES:
        if group(module) not in NO_OPTIONS:
            continue
        found, tree = imports_of(module)
        for imp in found:
            if internal_target(imp.target) == f"{PACKAGE}.options":
                bad.append(f"{where(imp)}: imports {PACKAGE}.options")
        for line in _reads_options(tree):
            bad.append(f"{os.path.relpath(MODULES[module], REPO)}:{line}: uses PETSc.Options")
    assert not bad, "\n".join(bad)


def test_options_detector_finds_a_use():
    tree = ast.parse("from petsc4py import PETSc\n\ndef f():\n    return PETSc.Options()\n")
    assert _reads_options(tree) == [4]


def _line_count(path: str) -> int:
    with open(path, encoding="utf-8") as f:
        return sum(1 for _ in f)


# modules known to be too long: the maintainers' to split (a strict xfail turns into a failure
# once the module is short enough, so that the mark is removed with the fix)
TOO_LONG: dict = {}


def _length_cases():
    cases = []
    for module in sorted(MODULES):
        if group(module) == "kernels":
            continue
        marks = ()
        if module in TOO_LONG:
            marks = pytest.mark.xfail(strict=True, reason=TOO_LONG[module])
        cases.append(pytest.param(module, marks=marks, id=module))
    return cases


@pytest.mark.parametrize("module", _length_cases())
def test_module_length(module):
    lines = _line_count(MODULES[module])
    assert lines <= MAX_LINES, f"{os.path.relpath(MODULES[module], REPO)}: {lines} lines"
