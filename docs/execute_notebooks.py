"""Execute the notebooks of ``notebooks/`` into the copies that the documentation renders.

The documentation site never runs a notebook: it renders ``docs/notebooks/NN_name.ipynb``, an
executed copy of the jupytext percent file ``notebooks/NN_name.py`` that this script writes
and that is committed beside the docs.  Each copy records in its metadata the source it was
made from (path and SHA-256 of the ``.py`` file), the size it ran at and its wall time, so
``--check`` can tell when a notebook changed without its copy being executed again.

Usage (from the repository root; ``make docs-notebooks`` runs the first form)::

    python docs/execute_notebooks.py                 # every notebook, toy size
    python docs/execute_notebooks.py 02_subgoal_irl  # only the notebooks named
    python docs/execute_notebooks.py --full          # the notebooks' default sizes
    python docs/execute_notebooks.py --check         # exit 1 if a copy is missing or stale

Toy size sets ``BEHAVIORZOO_TOY=1``, the switch every notebook reads (the test suite runs them
that way); ``--full`` leaves it unset.  Each notebook writes its run folder (``BEHAVIORZOO_OUT``)
into a temporary directory, and runs with two host devices, as the tests run it.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ROOT / "notebooks"
EXECUTED = ROOT / "docs" / "notebooks"
#: Key of the notebook metadata entry that records where an executed copy came from.
METADATA_KEY = "behaviorzoo"


def source_digest(path: Path) -> str:
    """SHA-256 of a notebook source file, as recorded in its executed copy."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def executed_path(source: Path) -> Path:
    """Where the executed copy of ``notebooks/NAME.py`` lives: ``docs/notebooks/NAME.ipynb``."""
    return EXECUTED / (source.stem + ".ipynb")


def stale_copies(sources: list[Path]) -> list[str]:
    """One line for every source whose executed copy is missing or was made from other text,
    and for every executed copy whose source is gone."""
    import nbformat

    problems = []
    for source in sources:
        target = executed_path(source)
        if not target.exists():
            problems.append(f"{target.relative_to(ROOT)}: missing")
            continue
        meta = nbformat.read(target, as_version=4).metadata.get(METADATA_KEY, {})
        if meta.get("source_sha256") != source_digest(source):
            problems.append(
                f"{target.relative_to(ROOT)}: made from another version of {source.name}"
            )
    names = {s.stem for s in sources}
    for target in sorted(EXECUTED.glob("*.ipynb")):
        if target.stem not in names:
            problems.append(
                f"{target.relative_to(ROOT)}: its source notebooks/{target.stem}.py is gone"
            )
    return problems


def execute(source: Path, *, toy: bool, timeout: int) -> Path:
    """Run ``source`` in a fresh Python kernel and write its executed copy; return its path.

    Raises ``nbclient.exceptions.CellExecutionError`` (naming the cell) when a cell fails; the
    previous copy is then left as it was.
    """
    import jupytext
    import nbformat
    from nbclient import NotebookClient

    nb = jupytext.read(source)
    env_before = os.environ.copy()
    with tempfile.TemporaryDirectory(prefix=f"bz-{source.stem}-") as out:
        os.environ["BEHAVIORZOO_OUT"] = out
        os.environ["XLA_FLAGS"] = " ".join(
            filter(
                None, [env_before.get("XLA_FLAGS", ""), "--xla_force_host_platform_device_count=2"]
            )
        )
        if toy:
            os.environ["BEHAVIORZOO_TOY"] = "1"
        else:
            os.environ.pop("BEHAVIORZOO_TOY", None)
        # The kernel inherits this process's environment; matplotlib's inline backend is the
        # kernel's default, so figures become image outputs of their cells.
        os.environ.pop("MPLBACKEND", None)
        try:
            start = time.perf_counter()
            client = NotebookClient(
                nb,
                timeout=timeout,
                kernel_name="python3",
                resources={"metadata": {"path": str(ROOT)}},
                record_timing=False,
            )
            client.execute()
            wall = time.perf_counter() - start
        finally:
            os.environ.clear()
            os.environ.update(env_before)
    nb.metadata[METADATA_KEY] = {
        "source": str(source.relative_to(ROOT)),
        "source_sha256": source_digest(source),
        "size": "toy" if toy else "default",
        "wall_seconds": round(wall, 1),
    }
    # The executing interpreter's path says nothing to a reader and changes between machines.
    nb.metadata.get("kernelspec", {}).pop("env", None)
    target = executed_path(source)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".ipynb.tmp")
    nbformat.write(nb, tmp)
    tmp.replace(target)
    return target


def _last_lines(text: str, num_lines: int = 15) -> str:
    """The end of an error report, without the terminal colour codes of a traceback."""
    plain = re.sub(r"\x1b\[[0-9;]*m", "", text)
    return "\n".join("    " + line for line in plain.strip().splitlines()[-num_lines:])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "names", nargs="*", help="notebook names (default: all), e.g. 00_quickstart"
    )
    parser.add_argument("--full", action="store_true", help="run at the notebooks' default sizes")
    parser.add_argument(
        "--check", action="store_true", help="only check that the copies are current"
    )
    parser.add_argument("--timeout", type=int, default=1800, help="seconds per cell (default 1800)")
    args = parser.parse_args(argv)
    from nbclient.exceptions import CellExecutionError

    sources = sorted(SOURCES.glob("[0-9]*.py"))
    if args.check:
        problems = stale_copies(sources)
        for line in problems:
            print(line)
        if problems:
            print("run `make docs-notebooks` to execute the notebooks again")
        return 1 if problems else 0
    if args.names:
        known = {s.stem: s for s in sources}
        unknown = [n for n in args.names if n.removesuffix(".py") not in known]
        if unknown:
            parser.error(
                f"no notebook {', '.join(unknown)} in notebooks/ (have: {', '.join(known)})"
            )
        sources = [known[n.removesuffix(".py")] for n in args.names]
    failed = []
    for source in sources:
        start = time.perf_counter()
        print(f"executing {source.relative_to(ROOT)} ...", flush=True)
        try:
            target = execute(source, toy=not args.full, timeout=args.timeout)
        except CellExecutionError as error:
            # Keep going: one broken notebook should not hold back the others' copies.
            failed.append(source.name)
            print(f"  FAILED, its copy is left as it was:\n{_last_lines(str(error))}", flush=True)
            continue
        seconds = time.perf_counter() - start
        print(f"  wrote {target.relative_to(ROOT)} in {seconds:.0f} s", flush=True)
    if failed:
        print(f"{len(failed)} notebook(s) failed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
