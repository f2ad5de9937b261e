"""The shape of the source tree: module sizes, private names, dynamic imports, static tools.

* No private name (``_name``, not a dunder) of a project module is used by another module:
  neither ``from pkg.mod import _name`` nor ``mod._name`` on an imported project module.  The
  rule covers the package, the notebooks, the benchmarks and the committed scripts under
  ``docs/results/``; tests may reach into the module they test.
* Every module of the package has at most :data:`MAX_LINES` lines.
* ``importlib.import_module`` (and ``__import__``, and loading a file by path with
  ``importlib.util.spec_from_file_location``) appear only where
  :data:`DYNAMIC_IMPORTS` says why, so ``tests/test_layers.py``'s import arrows are the whole
  dependency graph.
* A static analyser resolves the package from a plain checkout (no install, no import hooks).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_layers import MODULES, ROOT, _absolute

MAX_LINES = 700

#: Files that may import a module named at run time, and why.
DYNAMIC_IMPORTS = {
    # PEP 562 lazy exports: the ``_LAZY`` table is a literal that test_layers.py reads, so
    # every arrow it adds is checked like a plain import.
    "inference/__init__.py": "lazy exports (the _LAZY table)",
    # A saved posterior names its partition prior's class; a user's prior class that no
    # import has registered yet is loaded from the module the posterior names.
    "inference/numpyro/predict.py": "rebuilding a saved posterior's prior class",
    # `behaviorzoo fit --model FILE.py:FUNCTION` runs a user's model file, which is no module
    # of the project and has no import name: it is loaded by path
    # (importlib.util.spec_from_file_location), so it adds no arrow to the layer graph.
    "inference/workflows/cli.py": "loading a user's model file by path (fit --model)",
}


def _scripts() -> dict[str, Path]:
    """Non-package Python files that the private-name rule covers, by a pseudo module name."""
    out = {}
    for folder in ("notebooks", "benchmarks", "docs"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            out["script:" + str(path.relative_to(ROOT))] = path
    return out


def private_crossings(module: str, path: Path) -> list[str]:
    """Uses of another project module's private names in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    if module.startswith("script:"):
        package = ""
    else:
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    aliases: dict[str, str] = {}  # local name -> project module it is bound to
    found = []
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.partition(".")[0] == "behaviorzoo":
                    aliases[a.asname or a.name] = a.name
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node.module or "", node.level, package)
            if source.partition(".")[0] != "behaviorzoo":
                continue
            for a in node.names:
                private = a.name.startswith("_") and not a.name.startswith("__")
                if private and source != module:
                    found.append(f"{rel}:{node.lineno}: from {source} import {a.name}")
                if f"{source}.{a.name}" in MODULES:
                    aliases[a.asname or a.name] = f"{source}.{a.name}"
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        attr = node.attr
        if not attr.startswith("_") or attr.startswith("__"):
            continue
        target = aliases.get(node.value.id) if isinstance(node.value, ast.Name) else None
        if target is not None and target != module:
            found.append(f"{rel}:{node.lineno}: {target}.{attr}")
    return found


def test_private_crossings_are_found(tmp_path):
    """The scanner sees both spellings, and leaves public names and dunders alone."""
    path = tmp_path / "scratch.py"
    path.write_text(
        "from behaviorzoo.inference import keys\n"
        "from behaviorzoo.inference.keys import _hidden\n"
        "import behaviorzoo.inference.keys as k\n"
        "x = keys._other + k._third + keys.seed_key + keys.__name__\n"
    )
    found = private_crossings("script:scratch.py", path)
    assert [f.split(": ", 1)[1] for f in found] == [
        "from behaviorzoo.inference.keys import _hidden",
        "behaviorzoo.inference.keys._other",
        "behaviorzoo.inference.keys._third",
    ]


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


def _dynamic_imports(path: Path) -> list[int]:
    lines = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
        if name in ("import_module", "__import__", "spec_from_file_location"):
            lines.append(node.lineno)
    return lines


def test_modules_are_imported_by_name_only_where_allowed():
    files = [*MODULES.values(), *_scripts().values()]
    bad = []
    for path in files:
        rel = str(path.relative_to(ROOT))
        if rel in DYNAMIC_IMPORTS:
            continue
        bad += [f"{rel}:{line}" for line in _dynamic_imports(path)]
    assert not bad, "dynamic imports outside DYNAMIC_IMPORTS:\n" + "\n".join(bad)
    for rel in DYNAMIC_IMPORTS:
        assert _dynamic_imports(ROOT / rel), f"{rel} is allowed a dynamic import it no longer has"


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
