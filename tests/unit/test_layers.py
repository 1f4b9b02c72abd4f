"""The package's layers (issue 14, docs/architecture.md): who may import whom.

Every module under ``src/grainfall`` is read with :mod:`ast` (nothing is imported) and each of its
imports of a grainfall module is recorded with its line and where it stands: at module level, or
inside a function (a lazy import), and whether under ``if TYPE_CHECKING:``. Imports in every
position count. The layers, lowest first:

===== =====================================================================================
0     ``grainfall._version``, ``grainfall.errors``, ``grainfall.parallel``, ``grainfall.config``,
      ``grainfall.presets`` (the bundled TOML files that ``config`` reads), ``grainfall.stopsignal``
1     ``grainfall.state``, ``grainfall.physics.*``, ``grainfall.fluid.*``
2     ``grainfall.backends.*``
3     ``grainfall.packing``, ``grainfall.blowup``, ``grainfall.io.*``
4     ``grainfall.analysis.*``, ``grainfall.civ.*``, ``grainfall.plotting``,
      ``grainfall.plotting_study``, ``grainfall.plotting_compare``,
      ``grainfall.plotting_validation``, ``grainfall.plotting_panels``
5     ``grainfall.callbacks``, ``grainfall.simulation``
6     ``grainfall.sweep.*``
7     ``grainfall.commands.*``, ``grainfall.cli``, ``grainfall`` (the package),
      ``grainfall.__main__``
===== =====================================================================================

A module may import its own layer or a lower one. On top of that:

- ``grainfall.physics.*`` imports nothing of grainfall but ``grainfall.physics`` (the kernels
  that the CPU and the CUDA engines both bind);
- ``grainfall.fluid.*`` imports ``grainfall.config`` only inside a function or under
  ``TYPE_CHECKING`` (the fluid is built from :class:`grainfall.fluid.FluidParams`, not from the
  configuration);
- ``grainfall.backends.*`` never imports ``grainfall.simulation`` (engines know the state, not the
  driver);
- ``grainfall.civ`` modules other than ``grainfall.civ.check`` never import
  ``grainfall.io.render``, ``grainfall.io.rundir`` or ``grainfall.plotting``; the package's
  ``__init__`` may do so only lazily, inside a function, and the modules that ``import
  grainfall.civ`` runs at import time (the packages on the way included) must not import them.

Also: ``matplotlib`` is imported only by ``grainfall.plotting``, inside its functions (so that
``import grainfall`` never needs a display); no import cycle between modules through any import,
wherever it stands (at module level, inside a function, under ``TYPE_CHECKING``: two modules that
need each other, even only lazily or for a type, are one module, or one of them names the other
through a ``typing.Protocol``); and no module longer than :data:`MAX_LINES` lines.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"
PACKAGE = "grainfall"
MAX_LINES = 600

#: Import ``TYPE_CHECKING``-only (type hints) from a higher layer? They do not run; set to True
#: to let type hints point upwards (the extra rules above still apply to them).
ALLOW_TYPE_CHECKING_UPWARD = False

#: Layer -> module patterns: "a.b" is that module, "a.b.*" the package a.b and all below it.
LAYERS: dict[int, tuple[str, ...]] = {
    0: (
        "grainfall._version",
        "grainfall.errors",
        "grainfall.parallel",
        "grainfall.config",
        "grainfall.presets",
        "grainfall.stopsignal",
    ),
    1: ("grainfall.state", "grainfall.physics.*", "grainfall.fluid.*"),
    2: ("grainfall.backends.*",),
    3: ("grainfall.packing", "grainfall.blowup", "grainfall.io.*"),
    4: (
        "grainfall.analysis.*",
        "grainfall.civ.*",
        "grainfall.plotting",
        "grainfall.plotting_study",
        "grainfall.plotting_compare",
        "grainfall.plotting_validation",
        "grainfall.plotting_panels",
    ),
    5: ("grainfall.callbacks", "grainfall.simulation"),
    6: ("grainfall.sweep.*",),
    7: ("grainfall.commands.*", "grainfall.cli", "grainfall", "grainfall.__main__"),
}

CIV_FORBIDDEN = ("grainfall.io.render", "grainfall.io.rundir", "grainfall.plotting")


@dataclass(frozen=True)
class Import:
    """One import of a grainfall module by a grainfall module."""

    module: str  # the importing module
    target: str  # the grainfall module imported (the longest known name)
    line: int
    lazy: bool  # inside a function
    type_checking: bool  # under `if TYPE_CHECKING:`

    def __str__(self) -> str:
        where = []
        if self.lazy:
            where.append("in a function")
        if self.type_checking:
            where.append("TYPE_CHECKING")
        tail = f" ({', '.join(where)})" if where else ""
        return f"{self.module} -> {self.target} (line {self.line}){tail}"


# ------------------------------------------------------------------------------------------------
# reading the sources
def module_files() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its ``__init__.py``)."""
    out = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = module_files()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _known(name: str) -> str | None:
    """The longest prefix of ``name`` that is a module of the package (None: not grainfall)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in MODULES:
            return cand
        parts.pop()
    return None


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> Iterator[str]:
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name == PACKAGE or alias.name.startswith(PACKAGE + "."):
                t = _known(alias.name)
                if t is not None:
                    yield t
        return
    if node.level:  # relative: from the module's package, up level - 1 more
        pkg = module.split(".")
        if MODULES[module].name != "__init__.py":
            pkg.pop()
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join(pkg + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    if not (base == PACKAGE or base.startswith(PACKAGE + ".")):
        return
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        t = sub if sub in MODULES else _known(base)
        if t is not None:
            yield t


def import_statements(module: str) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool, bool]]:
    """Every import statement of ``module``: (node, inside a function, under TYPE_CHECKING)."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))

    def visit(node: ast.AST, lazy: bool, tc: bool) -> Iterator[tuple]:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, lazy, tc
            return
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            lazy = True
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                yield from visit(child, lazy, True)
            for child in node.orelse:
                yield from visit(child, lazy, tc)
            return
        for child in ast.iter_child_nodes(node):
            yield from visit(child, lazy, tc)

    yield from visit(tree, False, False)


def imports_of(module: str) -> list[Import]:
    """The grainfall imports of ``module``, in every position."""
    found: list[Import] = []
    for node, lazy, tc in import_statements(module):
        for t in dict.fromkeys(_targets(module, node)):  # once per statement
            if t != module:
                found.append(Import(module, t, node.lineno, lazy, tc))
    return found


def external_imports(module: str, package: str) -> list[tuple[int, bool]]:
    """(line, inside a function) of every import of the third-party ``package`` by ``module``."""
    out = []
    for node, lazy, _ in import_statements(module):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            names = [] if node.level else [node.module or ""]
        if any(n == package or n.startswith(package + ".") for n in names):
            out.append((node.lineno, lazy))
    return out


IMPORTS: dict[str, list[Import]] = {m: imports_of(m) for m in MODULES}


# ------------------------------------------------------------------------------------------------
# the layers
def _matches(module: str, pattern: str) -> bool:
    if pattern.endswith(".*"):
        pkg = pattern[:-2]
        return module == pkg or module.startswith(pkg + ".")
    return module == pattern


def layer_of(module: str) -> int | None:
    """The layer of ``module`` (the most specific pattern wins; None: not in the table)."""
    best: tuple[int, int] | None = None  # (specificity, layer)
    for layer, patterns in LAYERS.items():
        for p in patterns:
            if _matches(module, p):
                spec = len(p.rstrip("*")) + (0 if p.endswith(".*") else 1)
                if best is None or spec > best[0]:
                    best = (spec, layer)
    return None if best is None else best[1]


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _report(title: str, lines: list[str]) -> str:
    return f"{title} ({len(lines)}):\n  " + "\n  ".join(lines)


def layer_violations() -> list[str]:
    """Every import that breaks the layer order or an extra rule, as text."""
    bad: list[str] = []
    for imps in IMPORTS.values():
        for imp in imps:
            src, dst = layer_of(imp.module), layer_of(imp.target)
            if src is None or dst is None:
                continue  # test_every_module_has_a_layer reports these
            upward_ok = imp.type_checking and ALLOW_TYPE_CHECKING_UPWARD
            if dst > src and not upward_ok:
                bad.append(f"{imp}: layer {src} imports layer {dst}")
            if _in(imp.module, "grainfall.physics") and not _in(imp.target, "grainfall.physics"):
                bad.append(f"{imp}: physics imports only physics")
            if (
                _in(imp.module, "grainfall.fluid")
                and imp.target == "grainfall.config"
                and not (imp.lazy or imp.type_checking)
            ):
                bad.append(f"{imp}: fluid imports grainfall.config only in a function")
            if _in(imp.module, "grainfall.backends") and imp.target == "grainfall.simulation":
                bad.append(f"{imp}: engines never import the driver")
            if (
                _in(imp.module, "grainfall.civ")
                and imp.module != "grainfall.civ.check"
                and imp.target in CIV_FORBIDDEN
                and not (imp.module == "grainfall.civ" and imp.lazy)
            ):
                bad.append(f"{imp}: CIV outside civ.check does not render, read runs or plot")
    return bad


def import_graph() -> dict[str, set[str]]:
    """Module -> every module it imports, in any position (module level, in a function,
    ``TYPE_CHECKING``): the graph of the cycle check."""
    return {m: {i.target for i in imps} for m, imps in IMPORTS.items()}


def runtime_graph() -> dict[str, set[str]]:
    """Module -> the modules its import runs: module-level imports, not TYPE_CHECKING ones."""
    return {
        m: {i.target for i in imps if not i.lazy and not i.type_checking}
        for m, imps in IMPORTS.items()
    }


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts))]


def import_chain(start: str, forbidden: tuple[str, ...]) -> list[list[str]]:
    """Chains of imports that ``import start`` runs and that reach a forbidden module (the
    packages on the way, whose ``__init__`` Python runs first, included)."""
    graph = runtime_graph()
    chains: list[list[str]] = []
    seen = {start}
    stack: list[list[str]] = [[start]]
    while stack:
        path = stack.pop()
        here = path[-1]
        nxt = set(graph.get(here, ())) | {p for t in graph.get(here, ()) for p in _parents(t)}
        for t in sorted(nxt):
            if t in forbidden:
                chains.append([*path, t])
            elif t not in seen:
                seen.add(t)
                stack.append([*path, t])
    return chains


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one module (each sorted)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0

    def connect(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return sorted(comps)


# ------------------------------------------------------------------------------------------------
# the tests
def test_the_sources_are_found():
    assert "grainfall" in MODULES and "grainfall.simulation" in MODULES, SRC
    assert any(i.target == "grainfall.config" for i in IMPORTS["grainfall"])


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if layer_of(m) is None]
    assert not missing, _report("modules missing from the layer table", missing)


def test_layer_order():
    bad = layer_violations()
    assert not bad, _report("imports against the layer order", bad)


def test_civ_imports_no_rendering_at_import_time():
    civ = [m for m in MODULES if _in(m, "grainfall.civ") and m != "grainfall.civ.check"]
    chains = [" -> ".join(c) for m in civ for c in import_chain(m, CIV_FORBIDDEN)]
    assert not chains, _report("`import` of a civ module runs render/rundir/plotting", chains)


def test_matplotlib_only_in_plotting_and_lazily():
    bad = [
        f"{m} imports matplotlib (line {line}){' in a function' if lazy else ''}"
        for m in MODULES
        for line, lazy in external_imports(m, "matplotlib")
        if m != "grainfall.plotting" or not lazy
    ]
    assert not bad, _report("matplotlib outside grainfall.plotting's functions", bad)


def test_no_import_cycles():
    comps = strongly_connected(import_graph())
    lines = []
    for comp in comps:
        members = set(comp)
        edges = [str(i) for m in comp for i in IMPORTS[m] if i.target in members]
        lines.append(f"{', '.join(comp)}: " + "; ".join(edges))
    assert not comps, _report("import cycles (through any import)", lines)


def test_module_length():
    long = {
        m: n
        for m, p in MODULES.items()
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    lines = [f"{m}: {n} lines" for m, n in sorted(long.items(), key=lambda kv: -kv[1])]
    assert not long, _report(f"modules over {MAX_LINES} lines", lines)


# ------------------------------------------------------------------------------------------------
# the checker itself, on hand-written cases
@pytest.mark.parametrize(
    ("module", "layer"),
    [
        ("grainfall", 7),
        ("grainfall.config", 0),
        ("grainfall.physics", 1),
        ("grainfall.physics.contacts", 1),
        ("grainfall.packing", 3),
        ("grainfall.analysis.packing", 4),
        ("grainfall.io.render", 3),
        ("grainfall.sweep.civ", 6),
        ("grainfall.commands.run", 7),
        ("grainfall.nothing_like_it", None),  # not in the table: reported
    ],
)
def test_layer_of(module, layer):
    assert layer_of(module) == layer


def test_cycles_are_found():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert strongly_connected(g) == [["a", "b", "c"]]


def _fake_package(root: Path, files: dict[str, str], monkeypatch) -> None:
    """A package tree under ``root`` made the one the checker reads."""
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        for parent in path.relative_to(root).parents:
            init = root / parent / "__init__.py"
            if parent != Path(".") and not init.exists():
                init.write_text("")
    this = sys.modules[__name__]
    monkeypatch.setattr(this, "SRC", root)
    monkeypatch.setattr(this, "MODULES", module_files())
    monkeypatch.setattr(this, "IMPORTS", {m: imports_of(m) for m in this.MODULES})


def test_positions_are_recorded(tmp_path, monkeypatch):
    a = (
        "from typing import TYPE_CHECKING\n"
        "from grainfall import config\n"
        "from . import b\n"
        "if TYPE_CHECKING:\n"
        "    from grainfall.sub.b import thing\n"
        "def f():\n"
        "    import grainfall.config\n"
    )
    files = {"grainfall/config.py": "", "grainfall/sub/a.py": a, "grainfall/sub/b.py": ""}
    _fake_package(tmp_path, files, monkeypatch)
    got = {(i.target, i.line, i.lazy, i.type_checking) for i in imports_of("grainfall.sub.a")}
    assert got == {
        ("grainfall.config", 2, False, False),
        ("grainfall.sub.b", 3, False, False),
        ("grainfall.sub.b", 5, False, True),
        ("grainfall.config", 7, True, False),
    }


def test_the_rules_fire(tmp_path, monkeypatch):
    files = {
        "grainfall/config.py": "",
        "grainfall/state.py": "import grainfall.simulation\n",
        "grainfall/simulation.py": "from grainfall.state import State\n",
        "grainfall/physics/a.py": "from grainfall.state import State\n",
        "grainfall/fluid/b.py": "from grainfall.config import Config\n",
        "grainfall/backends/c.py": "def f():\n    from grainfall.simulation import Simulation\n",
        "grainfall/civ/__init__.py": "from grainfall.civ.d import thing\n",
        "grainfall/civ/d.py": "from grainfall.io.render import render_frame\n",
        "grainfall/io/render.py": "import matplotlib.pyplot as plt\n",
    }
    _fake_package(tmp_path, files, monkeypatch)
    bad = layer_violations()
    assert any(b.startswith("grainfall.state -> grainfall.simulation (line 1)") for b in bad)
    assert any("physics imports only physics" in b for b in bad)
    assert any("fluid imports grainfall.config only in a function" in b for b in bad)
    assert any("engines never import the driver" in b and "in a function" in b for b in bad)
    assert any(b.startswith("grainfall.civ.d -> grainfall.io.render") for b in bad)
    chains = import_chain("grainfall.civ", CIV_FORBIDDEN)
    assert ["grainfall.civ", "grainfall.civ.d", "grainfall.io.render"] in chains
    assert strongly_connected(runtime_graph()) == [["grainfall.simulation", "grainfall.state"]]
    assert external_imports("grainfall.io.render", "matplotlib") == [(1, False)]


def test_cycles_through_any_import(tmp_path, monkeypatch):
    """A cycle closed by an import inside a function or under TYPE_CHECKING is a cycle."""
    files = {
        "grainfall/a.py": "import grainfall.b\n",
        "grainfall/b.py": "def f():\n    from grainfall import a\n",
        "grainfall/c.py": "from grainfall.d import thing\n",
        "grainfall/d.py": (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from grainfall.c import C\n"
        ),
        "grainfall/e.py": "import grainfall.a\n",
    }
    _fake_package(tmp_path, files, monkeypatch)
    assert strongly_connected(runtime_graph()) == []
    comps = [["grainfall.a", "grainfall.b"], ["grainfall.c", "grainfall.d"]]
    assert strongly_connected(import_graph()) == comps
