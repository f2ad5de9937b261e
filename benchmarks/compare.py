"""Before/after figures from one command: a benchmark script run against an earlier commit's
package and against the working tree, in one session on one machine.

    python benchmarks/compare.py [--repeat N] REV benchmarks/gibbs.py [script arguments ...]

The package of commit ``REV`` is exported with ``git archive`` into a temporary folder and
assembled as an importable ``behaviorzoo`` folder; the benchmark script (always
the working tree's, so both sides measure the same way) then runs once with that copy first on
``PYTHONPATH`` and once with the working tree's package, alternating ``--repeat`` times
(default 2; the option goes before ``REV``: everything after the script is the script's)
so that a drifting machine load touches both sides alike.  Each side's output is
printed; then every output line whose text (numbers aside) is the same on both sides is
printed again with each number as ``before -> after (after/before)``, taking for each number
the median over the repeats.  A script that needs an API the earlier commit lacks fails on the
"before" side, and the command stops with that side's error output.

As with ``make bench``, run it with ``env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE`` when the
script compares with NumPy.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def export_package(rev: str, dest: Path) -> Path:
    """``dest`` holding commit ``rev``'s package as an importable ``behaviorzoo`` folder.

    Since the ``behaviorzoo/`` folder with links to the code folders, the package is that
    folder with its links followed; earlier commits mapped folders with ``package-dir``."""
    text = subprocess.run(
        ["git", "show", f"{rev}:pyproject.toml"], cwd=ROOT, capture_output=True, check=True
    ).stdout.decode()
    config = tomllib.loads(text)["tool"]["setuptools"]
    mapping = config.get("package-dir") or {"behaviorzoo": "behaviorzoo"}
    sources = sorted(set(mapping.values()) | {"models", "inference", "datasets"})
    archive = dest / "src.tar"
    with archive.open("wb") as f:
        subprocess.run(["git", "archive", rev, *sources], cwd=ROOT, stdout=f, check=True)
    src = dest / "src"
    with tarfile.open(archive) as tar:
        tar.extractall(src, filter="data")
    for package, folder in sorted(mapping.items(), key=lambda kv: kv[0].count(".")):
        target = dest / "site" / Path(*package.split("."))
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            shutil.copytree(src / folder, target, symlinks=False)
    return dest / "site"


def run_python(argv: list[str], pythonpath: str | None, what: str) -> str:
    """Stdout of ``python *argv`` with ``pythonpath`` first on ``PYTHONPATH`` (``None``: the
    working tree's package, as installed), run from a neutral folder so that the working
    tree's checkout is not found first by accident; stops with the error output if it fails."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run(
        [sys.executable, *argv],
        env=env,
        cwd=tempfile.gettempdir(),
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        side = "before" if pythonpath else "after"
        raise SystemExit(f"{what} failed on the {side!r} side:\n{res.stderr[-4000:]}")
    return res.stdout


def _template(line: str) -> str:
    """A line with its numbers replaced by ``#`` and runs of spaces collapsed (padding of
    numbers of different widths must not make two runs' lines differ)."""
    return re.sub(r" +", " ", NUMBER.sub("#", line)).strip()


def paired_lines(before: list[str], after: list[str]) -> list[str]:
    """Lines of equal template in both outputs, numbers paired with ratios; ``before`` and
    ``after`` hold one output per repeat, and each number is the median over the repeats."""

    def parsed(outputs):
        runs = []
        for text in outputs:
            seen, run = {}, {}
            for ln in text.splitlines():
                if NUMBER.search(ln):
                    t = _template(ln)
                    seen[t] = seen.get(t, -1) + 1  # the n-th line of this template
                    run[t, seen[t]] = NUMBER.findall(ln)
            runs.append(run)
        return runs

    b_runs, a_runs = parsed(before), parsed(after)
    out = []
    for template, b_first in b_runs[0].items():
        b_all = [r[template] for r in b_runs if template in r]
        a_all = [r[template] for r in a_runs if template in r]
        if not a_all:
            continue
        pieces = template[0].split("#")
        text = pieces[0]
        for k, rest in enumerate(pieces[1:]):
            b = statistics.median(float(r[k]) for r in b_all)
            a = statistics.median(float(r[k]) for r in a_all)
            if all(r[k] == b_first[k] for r in b_all + a_all):
                text += b_first[k]  # the same text everywhere: printed as it is
            else:
                ratio = f"{a / b:.3g}" if b else "-"
                text += f"[{b:g} -> {a:g} ({ratio})]"
            text += rest
        out.append(text)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rev", help="the earlier commit (any git revision)")
    p.add_argument("script", help="the benchmark script, e.g. benchmarks/gibbs.py")
    p.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the script")
    p.add_argument("--repeat", type=int, default=2, help="runs per side, alternating (2)")
    ns = p.parse_args(argv)
    if ns.repeat < 1:
        p.error(f"--repeat: expected a positive number of runs, got {ns.repeat}")
    if not Path(ns.script).is_file():
        p.error(f"script: expected a benchmark file, got {ns.script!r} (no such file)")
    rev = subprocess.run(
        ["git", "rev-parse", "--short", ns.rev], cwd=ROOT, capture_output=True, text=True
    )
    if rev.returncode != 0:
        p.error(f"rev: expected a git revision of {ROOT}, got {ns.rev!r}")
    with tempfile.TemporaryDirectory(prefix="behaviorzoo-compare-") as tmp:
        site = str(export_package(ns.rev, Path(tmp)))
        code = "import behaviorzoo; print(behaviorzoo.__file__)"
        found = run_python(["-c", code], site, "importing the package").strip()
        if not found.startswith(site):
            raise SystemExit(f"the 'before' side imports {found!r}, not the copy in {site}")
        before, after = [], []
        for k in range(ns.repeat):
            print(f"[run {k + 1}/{ns.repeat}: {rev.stdout.strip()} (before)]", flush=True)
            before.append(run_python([str(Path(ns.script).resolve()), *ns.args], site, ns.script))
            print(before[-1], flush=True)
            print(f"[run {k + 1}/{ns.repeat}: working tree (after)]", flush=True)
            after.append(run_python([str(Path(ns.script).resolve()), *ns.args], None, ns.script))
            print(after[-1], flush=True)
    print(f"[before -> after (after/before), medians of {ns.repeat} runs per side]")
    for line in paired_lines(before, after):
        print(line)


if __name__ == "__main__":
    main()
