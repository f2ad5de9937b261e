"""The package's module dependency graph in numbers: modules and lines per layer, import
arrows between layers, the largest modules (the design page quotes its output).

    python docs/depgraph.py

Modules, layers and imports are read exactly as ``tests/test_layers.py`` reads them: every
module of the package (``behaviorzoo/plots.py`` beside the three linked folders), module-level
and lazy imports alike, relative imports resolved, and a module reached as an attribute of a
package (``inference.keys``) counted as imported.
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_layers as layers  # noqa: E402


def main() -> None:
    modules = layers.MODULES
    lines = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in modules.items()}
    layer = {m: layers.layer_of(m) for m in modules}
    edges = {
        (m, imp.target)
        for m, imports in layers.IMPORTS.items()
        for imp in imports
        if imp.target in modules and imp.target != m
    }
    print(f"modules: {len(modules)}; lines: {sum(lines.values())}; import arrows: {len(edges)}")
    print(f"{'layer':<11} {'modules':>7} {'lines':>6}")
    for name in sorted(set(layer.values())):
        members = [m for m in modules if layer[m] == name]
        print(f"{name:<11} {len(members):>7} {sum(lines[m] for m in members):>6}")
    print("arrows between layers (importer -> imported: count)")
    counts = collections.Counter((layer[a], layer[b]) for a, b in edges)
    for (a, b), n in sorted(counts.items()):
        print(f"  {a:<10} -> {b:<10} {n:>3}")
    print("largest modules")
    for m, n in sorted(lines.items(), key=lambda kv: -kv[1])[:6]:
        print(f"  {n:>5} {m}")
    print(f"modules over 700 lines: {sum(n > 700 for n in lines.values())}")


if __name__ == "__main__":
    main()
