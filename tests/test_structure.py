"""The shape of the source tree: module sizes, private names, dynamic imports, static tools.

* No private name (``_name`` or ``__name``, not a dunder ``__name__``) of a project module is
  used by another module: not ``from pkg.mod import _name``, not ``mod._name`` nor
  ``pkg.mod._name`` through any name bound to a project module (``import pkg.mod``,
  ``import pkg.mod as m``, ``from pkg import mod``, a package's lazy exports), and not
  ``getattr(mod, "_name")``.  The rule covers the package, the notebooks, the benchmarks and
  the committed scripts under ``docs/results/``; tests may reach into the module they test.
  It is about the project's own modules: private names of third-party packages (numpyro's
  ``MaskedDistribution._mask``, read in ``inference/numpyro/trace.py``) are not followed.
* Every module of the package has at most :data:`MAX_LINES` lines.
* A module named at run time is imported (by name, by path, or through an entry point's
  ``load()``) only where :data:`DYNAMIC_IMPORTS` says why, so ``tests/test_layers.py``'s
  import arrows are the whole dependency graph of the project's own modules.
* A static analyser resolves the package from a plain checkout (no install, no import hooks).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_layers import MODULES, ROOT, _absolute, as_attribute, module_bindings, module_chain

MAX_LINES = 700

#: How a call imports a module named at run time, by the call's qualified name.
DYNAMIC_CALLS = {
    "__import__": "by name",
    "builtins.__import__": "by name",
    "importlib.__import__": "by name",
    "importlib.import_module": "by name",
    "pkgutil.resolve_name": "by name",
    "runpy.run_module": "by name",
    "importlib.util.spec_from_file_location": "by path",
    "importlib.machinery.SourceFileLoader": "by path",
    "runpy.run_path": "by path",
}
#: A call of a function of this name counts whatever it was reached through
#: (``self.loader.import_module(...)``): a false alarm costs a line in DYNAMIC_IMPORTS.
DYNAMIC_NAMES = {name.rpartition(".")[2]: how for name, how in DYNAMIC_CALLS.items()}
#: ``ep.load()`` without arguments: an entry point (``importlib.metadata``) imports the module
#: its distribution names.  ``np.load(path)`` and ``json.load(f)`` take an argument.
ENTRY_POINT = "entry point"

#: Files that may import a module named at run time: how they do it, and why.
DYNAMIC_IMPORTS = {
    # PEP 562 lazy exports: the ``_LAZY`` table is a literal that test_layers.py reads, and
    # the package's submodule fallback is only ever reached as ``inference.<submodule>``,
    # which test_layers.py reads as an import of that submodule; so every arrow they add is
    # checked like a plain import.
    "inference/__init__.py": ({"by name"}, "lazy exports and the submodule fallback"),
    # A saved posterior names its partition prior's class; it is looked up in the registry of
    # prior classes, and only a class that no import has registered yet (a user's prior) is
    # loaded from the module the posterior names.
    "inference/numpyro/predict.py": ({"by name"}, "rebuilding a saved posterior's prior class"),
    # `behaviorzoo fit --model FILE.py:FUNCTION` runs a user's model file, which is no module
    # of the project and has no import name: it is loaded by path
    # (importlib.util.spec_from_file_location), so it adds no arrow to the layer graph.
    "inference/workflows/cli.py": ({"by path"}, "loading a user's model file (fit --model)"),
    # `behaviorzoo fit NAME` finds the model function NAME in the `behaviorzoo.models`
    # entry-point group (pyproject.toml; other distributions may add theirs): a workflow, so
    # the arrows it adds (to behaviorzoo.models) are allowed ones.
    "inference/workflows/registry.py": ({ENTRY_POINT}, "models by short name (entry points)"),
}


def _scripts() -> dict[str, Path]:
    """Non-package Python files that the private-name rule covers, by a pseudo module name."""
    out = {}
    for folder in ("notebooks", "benchmarks", "docs"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            out["script:" + str(path.relative_to(ROOT))] = path
    return out


def is_private(name: str) -> bool:
    """``_name`` and ``__name`` (which Python does not mangle at module level); not a dunder."""
    dunder = name.startswith("__") and name.endswith("__") and len(name) > 4
    return name.startswith("_") and not dunder


def private_crossings(module: str, path: Path) -> list[str]:
    """Uses of another project module's private names in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    if module.startswith("script:"):
        package = ""
    else:
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    bindings = module_bindings(tree, package)  # local name -> project module it is bound to
    found = []
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path

    def crossing(line: int, target: str, name: str) -> None:
        if is_private(name) and target != module:
            found.append(f"{rel}:{line}: {target}.{name}")

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            source = _absolute(node.module or "", node.level, package)
            if source.partition(".")[0] != "behaviorzoo":
                continue  # a third-party package's private names are its own business
            for a in node.names:
                if is_private(a.name) and source != module:
                    found.append(f"{rel}:{node.lineno}: from {source} import {a.name}")
        elif (attribute := as_attribute(node)) is not None:  # m._x, getattr(m, "_x")
            chain = module_chain(attribute, bindings)
            # ``m._x.y`` is reported once, at its ``m._x``.
            if chain is not None and len(chain[1]) == 1:
                crossing(node.lineno, chain[0][-1], chain[1][0])
    return found


def test_private_crossings_are_found(tmp_path):
    """The scanner sees every spelling below, and leaves public names, dunders, third-party
    private names and a module's own private names alone."""
    keys = "behaviorzoo.inference.keys"
    imported = [f"from {keys} import _hidden", f"from {keys} import __double"]
    caught = {
        "keys._other": f"{keys}._other",
        "k._third": f"{keys}._third",
        "keys.__mangled": f"{keys}.__mangled",
        "behaviorzoo.inference.keys._dotted.attribute": f"{keys}._dotted",
        "inference.keys._via_package": f"{keys}._via_package",
        "bz.inference.keys._via_root": f"{keys}._via_root",
        "inference.partition._lazy": "behaviorzoo.inference.samplers.partition._lazy",
        "inference._LAZY": "behaviorzoo.inference._LAZY",
        'getattr(keys, "_by_string")': f"{keys}._by_string",
        'getattr(inference.keys, "_by_string_dotted")': f"{keys}._by_string_dotted",
    }
    allowed = [
        "keys.seed_key",
        "keys.__name__",
        'getattr(keys, "seed_key")',
        "inference.keys.MAX_SEED",
        "nd._private_of_numpyro",
        "masked._mask",
        "obj._spec",
    ]
    header = [
        "import behaviorzoo as bz",
        "import behaviorzoo.inference.keys",
        "import behaviorzoo.inference.keys as k",
        "import numpyro.distributions as nd",
        "from numpyro.distributions import _private_function",
        "from behaviorzoo import inference",
        "from behaviorzoo.inference import keys",
    ]
    body = imported + [f"x = {expr}" for expr in [*caught, *allowed]]
    path = tmp_path / "scratch.py"
    path.write_text("\n".join([*header, *body]) + "\n")
    found = [f.split(": ", 1)[1] for f in private_crossings("script:scratch.py", path)]
    assert sorted(found) == sorted([*imported, *caught.values()])
    # A module's own private names are its own.
    own = tmp_path / "own.py"
    own.write_text("import behaviorzoo.inference.keys\nx = behaviorzoo.inference.keys._mine\n")
    assert private_crossings("behaviorzoo.inference.keys", own) == []


def test_no_private_name_crosses_a_module():
    found = []
    for module, path in {**MODULES, **_scripts()}.items():
        found += private_crossings(module, path)
    assert not found, f"{len(found)} private name(s) used outside their module:\n" + "\n".join(
        found
    )


def test_every_module_is_at_most_700_lines():
    long = {
        str(path.relative_to(ROOT)): n
        for path in MODULES.values()
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def _qualified_names(tree: ast.AST) -> dict[str, str]:
    """Local name -> the dotted name it is bound to by the file's imports (``import a.b``
    binds ``a``; ``import a.b as x`` binds ``x`` to ``a.b``; ``from a import b as y`` binds
    ``y`` to ``a.b``)."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                local = a.asname or a.name.partition(".")[0]
                out[local] = a.name if a.asname else local
        elif isinstance(node, ast.ImportFrom) and not node.level:
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def dynamic_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, how)`` for every call in ``path`` that imports a module named at run time:
    :data:`DYNAMIC_CALLS` reached through any alias, a function of one of their names, or
    an entry point's ``load()``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = _qualified_names(tree)
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        dotted = ast.unparse(node.func)
        head, dot, tail = dotted.partition(".")
        qualified = names.get(head, head) + dot + tail
        last = dotted.rpartition(".")[2]
        how = DYNAMIC_CALLS.get(qualified) or DYNAMIC_NAMES.get(last)
        if how is None and last == "load" and isinstance(node.func, ast.Attribute):
            how = ENTRY_POINT if not node.args and not node.keywords else None
        if how is not None:
            found.append((node.lineno, how))
    return found


def test_dynamic_imports_are_found(tmp_path):
    """Every way below of importing a module named at run time is found, with how it
    imports; ordinary ``load`` calls and a plain import are not."""
    caught = {
        'importlib.import_module("x")': "by name",
        'il.import_module("x")': "by name",
        'im("x")': "by name",
        'importlib.__import__("x")': "by name",
        '__import__("x")': "by name",
        'pkgutil.resolve_name("x:y")': "by name",
        'rn("x:y")': "by name",
        'runpy.run_module("x")': "by name",
        'importlib.util.spec_from_file_location("x", "x.py")': "by path",
        'from_file("x", "x.py")': "by path",
        'SourceFileLoader("x", "x.py")': "by path",
        'runpy.run_path("x.py")': "by path",
        "entry_point.load()": ENTRY_POINT,
        'eps["static"].load()': ENTRY_POINT,
    }
    allowed = ['np.load("x.npz")', "json.load(f)", 'json.loads("1")', "importlib.reload(m)"]
    header = [
        "import importlib",
        "import importlib as il",
        "import importlib.util",
        "import json",
        "import pkgutil",
        "import runpy",
        "from importlib import import_module as im",
        "from importlib.machinery import SourceFileLoader",
        "from importlib.util import spec_from_file_location as from_file",
        "from pkgutil import resolve_name as rn",
        "import numpy as np",
    ]
    path = tmp_path / "scratch.py"
    path.write_text("\n".join([*header, *caught, *allowed]) + "\n")
    found = dynamic_imports(path)
    first = len(header) + 1
    assert found == [(first + i, how) for i, how in enumerate(caught.values())]


def test_modules_are_imported_by_name_only_where_allowed():
    files = [*MODULES.values(), *_scripts().values()]
    bad = []
    for path in files:
        rel = str(path.relative_to(ROOT))
        allowed = DYNAMIC_IMPORTS.get(rel, (set(), ""))[0]
        bad += [
            f"{rel}:{line} ({how})" for line, how in dynamic_imports(path) if how not in allowed
        ]
    assert not bad, "dynamic imports outside DYNAMIC_IMPORTS:\n" + "\n".join(bad)
    for rel, (allowed, why) in DYNAMIC_IMPORTS.items():
        used = {how for _, how in dynamic_imports(ROOT / rel)}
        assert used == allowed, f"{rel} is allowed dynamic imports {allowed} ({why}), has {used}"


def test_static_analysis_resolves_the_package_from_a_plain_checkout():
    """mypy, given only the source tree (no site-packages, so no editable install and no
    import hook), finds ``behaviorzoo.models.priors`` and the types it defines."""
    mypy = shutil.which("mypy", path=str(Path(sys.executable).parent))
    assert mypy, "mypy is a dev dependency (pyproject.toml)"
    code = (
        "from behaviorzoo.models import priors\n"
        "from behaviorzoo.datasets import Trajectories\n"
        "reveal_type(priors.ChineseRestaurantProcess)\n"
        "reveal_type(Trajectories)\n"
    )
    res = subprocess.run(
        [
            mypy,
            "--no-site-packages",
            "--ignore-missing-imports",
            "--follow-imports=silent",
            "--no-incremental",
            "-c",
            code,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    out = res.stdout + res.stderr
    assert "behaviorzoo.models.priors.ChineseRestaurantProcess" in out, out
    assert "behaviorzoo.datasets.core.Trajectories" in out, out


@pytest.mark.parametrize("name", ["models", "inference", "datasets"])
def test_package_folder_links_to_the_code_folders(name):
    link = ROOT / "behaviorzoo" / name
    assert link.is_symlink() and link.resolve() == (ROOT / name).resolve()
