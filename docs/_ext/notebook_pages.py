"""Sphinx extension: say on every notebook page how its outputs were made.

The user guide renders the executed copies ``docs/notebooks/*.ipynb`` that
``docs/execute_notebooks.py`` writes; each copy records its source file, the SHA-256 of that
file, the size it ran at and its wall time.  When Sphinx reads a copy this extension inserts,
after the notebook's title, a note with those facts and the commands that run the notebook,
and a warning box on the page (not a build warning) when the source has changed since the
copy was made.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from sphinx.application import Sphinx

METADATA_KEY = "behaviorzoo"  # the key docs/execute_notebooks.py writes


def provenance_cell(meta: dict, repo_root: Path) -> dict:
    """A Markdown cell that says where the page's outputs come from."""
    source = meta.get("source", "")
    size = meta.get("size", "toy")
    seconds = meta.get("wall_seconds")
    took = f"{seconds:.0f} s" if isinstance(seconds, int | float) else "not recorded"
    if size == "toy":
        how = (
            "at **toy size** (`BEHAVIORZOO_TOY=1`, the switch the test suite uses), so its "
            "numbers and figures come from a small run, not from the notebook's default size"
        )
    else:
        how = "at the notebook's default size"
    lines = [
        ":::{note}",
        f"This page is the notebook `{source}`, executed {how} (wall time {took}) by "
        "`make docs-notebooks` (`docs/execute_notebooks.py`). Run it yourself from the "
        f"repository root with `python {source}` or open it with "
        f"`jupytext --to notebook {source}`.",
        ":::",
    ]
    path = repo_root / source
    current = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    if current != meta.get("source_sha256"):
        lines += [
            "",
            ":::{warning}",
            f"`{source}` has changed since this copy was executed; the outputs below may not "
            "match its code. `make docs-notebooks` executes it again.",
            ":::",
        ]
    return {
        "cell_type": "markdown",
        "id": "behaviorzoo-provenance",
        "metadata": {},
        "source": "\n".join(lines),
    }


def add_provenance(app: Sphinx, docname: str, source: list[str]) -> None:
    if not docname.startswith("notebooks/"):
        return
    nb = json.loads(source[0])
    meta = nb.get("metadata", {}).get(METADATA_KEY)
    if meta is None:
        return
    cells = nb.get("cells", [])
    first = cells[0] if cells else None
    has_title = (
        first is not None
        and first.get("cell_type") == "markdown"
        and "".join(first.get("source", "")).lstrip().startswith("# ")
    )
    cells.insert(1 if has_title else 0, provenance_cell(meta, Path(app.srcdir).parent))
    source[0] = json.dumps(nb)


def setup(app: Sphinx) -> dict:
    app.connect("source-read", add_provenance)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
