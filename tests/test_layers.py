"""The package's layers (``docs/design.md``), checked on the source with ``ast``.

* datasets    -- ``behaviorzoo.datasets``: environments and data; may use the planning
  algorithms to build experts.
* algorithms  -- ``inference/planning.py``, ``baselines.py``, ``metrics.py``, ``swarm.py``,
  ``swarm_irl.py``, ``continuum.py`` and ``inference/samplers/``: jax/numpy/scipy/optax and
  the standard library only (and the core types and argument checks of ``datasets``).
* glue        -- ``inference/numpyro/`` and every other module directly in ``inference/``
  (diagnostics, keys, the compile cache, the package ``__init__``): never imports ``models``
  or the workflows.
* models      -- ``behaviorzoo.models``: the stories and the priors; may use datasets, numpyro
  and the algorithms, never the glue or the workflows.
* workflows   -- ``inference/workflows/``, and ``behaviorzoo/plots.py`` (a short name for
  the workflows' plotting functions): may import anything.

Imports inside functions count (a lazy import is still a dependency); relative imports are
resolved against the importing module.  So does reaching a module through an attribute of a
package: ``inference.keys.seed_key`` after ``from behaviorzoo import inference`` imports
``behaviorzoo.inference.keys`` (the package's ``__getattr__`` loads it on that access), and
``inference.fit`` imports the module its ``_LAZY`` table names.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]

ALGORITHM_MODULES = {
    "behaviorzoo.inference.planning",
    "behaviorzoo.inference.baselines",
    "behaviorzoo.inference.metrics",
    "behaviorzoo.inference.swarm",
    "behaviorzoo.inference.swarm_irl",
    "behaviorzoo.inference.continuum",
}
ALGORITHM_PACKAGES = ("behaviorzoo.inference.samplers",)
WORKFLOW_PACKAGE = "behaviorzoo.inference.workflows"
#: Third-party packages an algorithm may use (besides the standard library).
ALGORITHM_EXTERNALS = {"jax", "jaxlib", "numpy", "scipy", "optax"}
#: What the algorithms may import from ``datasets`` (the core types and the argument checks).
ALGORITHMS_MAY_USE = {"behaviorzoo.datasets.core", "behaviorzoo.datasets.checks"}
#: What ``datasets`` may import from ``behaviorzoo`` besides itself.
DATASETS_MAY_USE = {"behaviorzoo.inference.planning"}
#: Imported at module level by neither ``models`` nor ``inference`` (checked in a subprocess).
HEAVY = ("matplotlib", "arviz")
#: Modules in ``behaviorzoo/`` itself (beside the links to the code folders), and their layer.
TOP_LEVEL_MODULES = {"behaviorzoo.plots": "workflows"}
#: Optional extras (``pip install behaviorzoo[gym]``): imported only inside the functions that
#: need them, never when a module of the package is imported.
OPTIONAL = ("gymnasium",)


class Import(NamedTuple):
    target: str  # the module it loads: ``pkg.sub`` for ``from pkg import sub`` (a submodule or
    #              a lazily exported name, see ``_lazy_table``), else ``pkg``
    line: int
    module_level: bool  # executed when the importing module is imported
    source: str  # ``pkg`` of ``from pkg import name``; the module of ``import module``
    name: str | None  # ``name`` of ``from pkg import name``


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def layer_of(module: str) -> str:
    """``datasets``, ``algorithms``, ``glue``, ``models``, ``workflows``, ``root`` or
    ``external``."""
    if not _within(module, "behaviorzoo"):
        return "external"
    if module == "behaviorzoo":
        return "root"
    if module in TOP_LEVEL_MODULES:
        return TOP_LEVEL_MODULES[module]
    if _within(module, "behaviorzoo.datasets"):
        return "datasets"
    if _within(module, "behaviorzoo.models"):
        return "models"
    if _within(module, WORKFLOW_PACKAGE):
        return "workflows"
    if module in ALGORITHM_MODULES or any(_within(module, p) for p in ALGORITHM_PACKAGES):
        return "algorithms"
    if _within(module, "behaviorzoo.inference"):
        return "glue"
    return "unknown"


def _source_modules() -> dict[str, Path]:
    """Every module of the package: the files under ``behaviorzoo/``, whose links lead to the
    three code folders at the repository root (paths are given in those folders), and the
    modules that sit in ``behaviorzoo/`` itself (``plots.py``)."""
    base = ROOT / "behaviorzoo"
    out = {}
    for link in sorted(base.iterdir()):
        folder = link.resolve()
        if folder.is_file() and folder.suffix == ".py" and link.stem != "__init__":
            if link.stem.isidentifier():
                out[f"behaviorzoo.{link.stem}"] = link
            continue
        if not folder.is_dir():
            continue
        for path in sorted(folder.rglob("*.py")):
            rel = (link.name, *path.relative_to(folder).with_suffix("").parts)
            if rel[-1] == "__init__":
                rel = rel[:-1]
            if all(part.isidentifier() for part in rel):
                out[".".join(("behaviorzoo", *rel))] = path
    out["behaviorzoo"] = base / "__init__.py"
    return out


MODULES = _source_modules()


def _absolute(name: str, level: int, package: str) -> str:
    if not level:
        return name
    parts = package.split(".")
    base = ".".join(parts[: len(parts) - (level - 1)])
    return f"{base}.{name}" if name else base


def _lazy_table(module: str, path: Path, *, modules_only: bool = False) -> dict[str, str]:
    """A package's PEP 562 table ``_LAZY = {name: "module[:attr]"}``: name -> its module
    (with ``modules_only``, only the names that are modules, the entries without ``:attr``)."""
    if path.name != "__init__.py":
        return {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        if any(isinstance(t, ast.Name) and t.id == "_LAZY" for t in targets):
            table = ast.literal_eval(node.value)
            out = {}
            for name, spec in table.items():
                target, _, attr = spec.partition(":")
                if modules_only and attr:
                    continue
                level = len(target) - len(target.lstrip("."))
                out[name] = _absolute(target.lstrip("."), level, module)
            return out
    return {}


LAZY = {m: _lazy_table(m, p) for m, p in MODULES.items()}
#: Lazily exported names that are modules (``behaviorzoo.inference.partition``).
LAZY_MODULES = {m: _lazy_table(m, p, modules_only=True) for m, p in MODULES.items()}


def submodule(module: str, name: str) -> str | None:
    """The module that the attribute ``name`` of the module ``module`` is, if it is one: a
    submodule, or a lazily exported module."""
    sub = f"{module}.{name}"
    return sub if sub in MODULES else LAZY_MODULES.get(module, {}).get(name)


def module_bindings(tree: ast.AST, package: str) -> dict[str, str]:
    """The names a file binds to modules of the package, wherever it binds them (module
    level or in a function): ``import a.b`` binds ``a``, ``import a.b as x`` binds ``x`` to
    ``a.b``, and ``from a import b`` binds ``b`` to ``a.b`` when that is a module.  Names bound
    to anything else (third-party modules, objects) are not followed.  ``package`` resolves
    relative imports."""
    out: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name in MODULES:
                    out[a.asname] = a.name
                elif not a.asname and (top := a.name.partition(".")[0]) in MODULES:
                    out[top] = top
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node.module or "", node.level, package)
            for a in node.names:
                sub = submodule(source, a.name)
                if sub is not None:
                    out[a.asname or a.name] = sub
    return out


def as_attribute(node: ast.AST) -> ast.Attribute | None:
    """``getattr(x, "name")`` (a string constant) as the attribute ``x.name`` it reads; an
    attribute as itself; ``None`` for anything else."""
    if isinstance(node, ast.Attribute):
        return node
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id == "getattr"
        and len(node.args) >= 2
        and isinstance(node.args[1], ast.Constant)
        and isinstance(node.args[1].value, str)
    ):
        return ast.copy_location(ast.Attribute(node.args[0], node.args[1].value, ast.Load()), node)
    return None


def module_chain(node: ast.expr, bindings: dict[str, str]) -> tuple[list[str], list[str]] | None:
    """For ``name.a.b.c`` (an ``ast.Name`` or ``ast.Attribute``) whose ``name`` is bound to a
    module of the package: the modules the chain walks through (the bound one first, then one
    per attribute that is a module) and the attributes left after the last module.  ``None``
    for any other expression."""
    attrs = []
    while isinstance(node, ast.Attribute):
        attrs.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name) or node.id not in bindings:
        return None
    attrs.reverse()
    modules = [bindings[node.id]]
    while attrs and (sub := submodule(modules[-1], attrs[0])) is not None:
        modules.append(sub)
        attrs.pop(0)
    return modules, attrs


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports_of(module: str, path: Path) -> list[Import]:
    """All imports of a module (also inside functions), relative ones resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    bindings = module_bindings(tree, package)
    found: list[Import] = []
    seen: set[tuple] = set()

    def via_attribute(node: ast.Attribute, module_level: bool) -> None:
        chain = module_chain(node, bindings)
        if chain is None:
            return
        modules, rest = chain
        if rest and rest[0] in LAZY.get(modules[-1], {}):
            source, name, target = modules[-1], rest[0], LAZY[modules[-1]][rest[0]]
        elif len(modules) > 1:
            steps = ast.unparse(node).split(".")[1:]  # the attributes after the bound name
            source, name, target = modules[-2], steps[len(modules) - 2], modules[-1]
        else:
            return  # an attribute of the module the import statement already loads
        key = (target, node.lineno, module_level)
        if key not in seen:
            seen.add(key)
            found.append(Import(target, node.lineno, module_level, source, name))

    def visit(node: ast.AST, module_level: bool) -> None:
        if (attribute := as_attribute(node)) is not None:
            via_attribute(attribute, module_level)
        if isinstance(node, ast.Import):
            found.extend(
                Import(a.name, node.lineno, module_level, a.name, None) for a in node.names
            )
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node.module or "", node.level, package)
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                target = sub if sub in MODULES else LAZY.get(source, {}).get(alias.name, source)
                found.append(Import(target, node.lineno, module_level, source, alias.name))
        # Function bodies run later; ``if TYPE_CHECKING:`` bodies never run.
        lazy = isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        for child in ast.iter_child_nodes(node):
            skip = isinstance(node, ast.If) and _is_type_checking(node.test) and child in node.body
            visit(child, module_level and not lazy and not skip)

    visit(tree, True)
    return found


IMPORTS = {m: imports_of(m, p) for m, p in MODULES.items()}


def _top(name: str) -> str:
    return name.partition(".")[0]


def _forbidden(importer_layer: str, target: str) -> str | None:
    """Why ``target`` may not be imported by a module of ``importer_layer`` (None: allowed)."""
    layer = layer_of(target)
    if layer == "root" or _top(target) == "__future__":
        return None
    if importer_layer == "algorithms":
        if layer == "external":
            ok = _top(target) in ALGORITHM_EXTERNALS or _top(target) in sys.stdlib_module_names
            return None if ok else "algorithms use jax/numpy/scipy/optax and the stdlib only"
        if layer == "algorithms" or target in ALGORITHMS_MAY_USE:
            return None
        return f"algorithms may import only algorithms and {sorted(ALGORITHMS_MAY_USE)}"
    if importer_layer == "glue":
        if layer in ("models", "workflows"):
            return f"the numpyro glue may not import {layer}"
        return None
    if importer_layer == "models":
        if layer in ("glue", "workflows"):
            return f"models may not import the inference {layer} (only algorithms)"
        if _top(target) in HEAVY:
            return f"models may not import {_top(target)}"
        return None
    if importer_layer == "datasets":
        if layer == "external":
            bad = _top(target) in (*HEAVY, "numpyro")
            return f"datasets may not import {_top(target)}" if bad else None
        if layer == "datasets" or target in DATASETS_MAY_USE:
            return None
        return f"datasets may import only datasets and {sorted(DATASETS_MAY_USE)}"
    return None  # workflows may import anything


def violations(layer: str) -> list[str]:
    out = []
    for module, imports in IMPORTS.items():
        if layer_of(module) != layer:
            continue
        for imp in imports:
            why = _forbidden(layer, imp.target)
            if why:
                rel = MODULES[module].relative_to(ROOT)
                out.append(f"{module} ({rel}:{imp.line}) imports {imp.target}: {why}")
    return out


def test_every_layer_is_scanned():
    layers = {layer_of(m) for m in MODULES}
    assert {"datasets", "algorithms", "glue", "models", "workflows"} <= layers, layers
    for name in (
        "behaviorzoo.inference",
        "behaviorzoo.inference.planning",
        "behaviorzoo.inference.workflows.cli",
        "behaviorzoo.models.subgoal",
        "behaviorzoo.datasets.core",
        "behaviorzoo.plots",
    ):
        assert name in MODULES, f"{name} not found among {sorted(MODULES)}"
    assert "unknown" not in layers


@pytest.mark.parametrize("layer", ["algorithms", "glue", "models", "datasets"])
def test_layer_imports(layer):
    found = violations(layer)
    assert not found, f"{len(found)} forbidden import(s):\n" + "\n".join(found)


def _top_level_names(path: Path) -> set[str]:
    """Names a module binds when it runs (defs, classes, assignments, imports)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.alias):
            names.add((node.asname or node.name).partition(".")[0])
    return names


def test_a_module_reached_through_a_package_attribute_is_an_import(tmp_path):
    """``behaviorzoo.inference.keys`` used as an attribute (the package's ``__getattr__``
    imports the submodule on that access) is an import of it, and so is
    ``getattr(inf, "diagnostics")``; ``inf.fit`` imports the module the package's ``_LAZY``
    table names; a model doing so is caught."""
    path = tmp_path / "scratch.py"
    path.write_text(
        "import behaviorzoo.inference.planning\n"
        "from behaviorzoo import inference as inf\n"
        "seed_key = behaviorzoo.inference.keys.seed_key\n"
        "def f():\n"
        "    return inf.fit, inf.partition.PartitionPrior, inf.planning.value_iteration\n"
        'diagnostics = getattr(inf, "diagnostics")\n'
    )
    imports = imports_of("behaviorzoo.models.scratch", path)
    by_attribute = {(i.target, i.line, i.module_level) for i in imports if i.line > 2}
    assert by_attribute == {
        ("behaviorzoo.inference", 3, True),
        ("behaviorzoo.inference.keys", 3, True),
        ("behaviorzoo.inference.numpyro.fit", 5, False),
        ("behaviorzoo.inference.samplers.partition", 5, False),
        ("behaviorzoo.inference.planning", 5, False),
        ("behaviorzoo.inference.diagnostics", 6, True),
    }
    assert _forbidden("models", "behaviorzoo.inference.keys")
    assert _forbidden("models", "behaviorzoo.inference.numpyro.fit")


def test_imports_of_the_package_resolve():
    """Every ``behaviorzoo.*`` import names a module of the package, or a name one defines
    (or exports lazily): a moved module leaves no stale import behind."""
    bad = []
    for module, imports in IMPORTS.items():
        rel = MODULES[module].relative_to(ROOT)
        for imp in imports:
            if not _within(imp.target, "behaviorzoo"):
                continue
            if imp.target not in MODULES:
                bad.append(f"{module} ({rel}:{imp.line}) imports missing module {imp.target}")
            elif imp.name and imp.target == imp.source:
                if imp.name != "*" and imp.name not in _top_level_names(MODULES[imp.source]):
                    bad.append(
                        f"{module} ({rel}:{imp.line}) imports {imp.name!r} from {imp.source}, "
                        "which defines no such name"
                    )
    assert not bad, "\n".join(bad)


def test_inference_package_imports_nothing_eagerly():
    """``models`` imports ``behaviorzoo.inference.planning``, which runs the package's
    ``__init__`` first: that must not pull in the glue (numpyro, ArviZ) or the workflows."""
    eager = [
        f"{imp.target} (line {imp.line})"
        for imp in IMPORTS["behaviorzoo.inference"]
        if imp.module_level and _within(imp.target, "behaviorzoo")
    ]
    assert not eager, "behaviorzoo.inference imports at module level: " + ", ".join(eager)


def test_lazy_exports_resolve():
    """Every name a package exports through its ``_LAZY`` table loads (the table is edited by
    hand when a module moves)."""
    import importlib

    for package, table in LAZY.items():
        if not table:
            continue
        mod = importlib.import_module(package)
        missing = []
        for name in table:
            try:
                getattr(mod, name)
            except (AttributeError, ImportError) as err:
                missing.append(f"{name}: {type(err).__name__}: {err}")
        assert not missing, f"{package} lazy exports that do not load:\n" + "\n".join(missing)


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def import_graph() -> dict[str, set[str]]:
    """Module-level imports between the package's modules.

    Importing ``a.b.c`` also runs the ``__init__`` of ``a.b``; that edge is kept unless the
    importer lives inside ``a.b`` itself (a package's own ``__init__`` is already running).
    """
    graph = {m: set() for m in MODULES}
    for module, imports in IMPORTS.items():
        own = set(_ancestors(module))
        for imp in imports:
            if not imp.module_level or imp.target not in MODULES:
                continue
            targets = [imp.target] + [a for a in _ancestors(imp.target) if a not in own]
            graph[module].update(t for t in targets if t in MODULES and t != module)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def dfs(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state:
                cycle = dfs(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = dfs(node)
            if cycle:
                return cycle
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "module-level import cycle: " + " -> ".join(cycle)


def test_optional_extras_are_imported_lazily():
    eager = [
        f"{module} ({MODULES[module].relative_to(ROOT)}:{imp.line}) imports {imp.target}"
        for module, imports in IMPORTS.items()
        for imp in imports
        if imp.module_level and _top(imp.target) in OPTIONAL
    ]
    assert not eager, "optional extras imported at module level:\n" + "\n".join(eager)


def test_importing_models_and_inference_loads_no_plotting_or_arviz():
    code = (
        "import sys\n"
        "import behaviorzoo.models, behaviorzoo.inference, behaviorzoo.datasets\n"
        f"heavy = {HEAVY + OPTIONAL!r}\n"
        "print(sorted({m.partition('.')[0] for m in sys.modules} & set(heavy)))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert res.returncode == 0, res.stderr[-3000:]
    loaded = res.stdout.strip().splitlines()[-1]
    assert loaded == "[]", f"importing models/inference/datasets loaded {loaded}"
