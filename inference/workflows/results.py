"""The files every ``reproduce`` experiment writes: CSV tables, ``figure.png``, ``report.html``.

One writer for all experiments, so their outputs look alike and each file appears whole or not
at all (:func:`behaviorzoo.datasets.io.atomic_path`).
"""

from __future__ import annotations

import csv
import hashlib
import html
import io
from pathlib import Path

import numpy as np

from behaviorzoo.datasets.io import atomic_path
from behaviorzoo.inference.compile_cache import release_compiled_code

from . import report
from .stats import mean_se

__all__ = [
    "ArrayCellStore",
    "CellStore",
    "csv_text",
    "figure_png",
    "html_table",
    "mean_se",  # defined in :mod:`.stats`; kept here for the modules that import it from here
    "read_cells",
    "write_cells",
    "write_results",
]


def _fields(rows: list[dict]) -> list[str]:
    """Every key of ``rows``, in order of first appearance (rows may lack some)."""
    return list(dict.fromkeys(k for r in rows for k in r))


def csv_text(rows: list[dict]) -> str:
    """``rows`` as CSV text with a header line; a key a row lacks is an empty cell."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=_fields(rows), restval="")
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def html_table(rows: list[dict]) -> str:
    """An HTML table of ``rows`` in the reports' one style (:func:`.report.table_html`: human
    headers, ``x_mean``/``x_se`` shown as mean ± s.e., scrolling inside its box)."""
    return report.table_html(rows)


def figure_png(fig) -> bytes:
    """A matplotlib figure (or axes) as PNG bytes; the figure is closed
    (:func:`.report.figure_png`)."""
    return report.figure_png(fig)


def write_results(
    out: str | Path,
    *,
    title: str,
    full: bool,
    table: list[dict],
    csvs: dict[str, list[dict]],
    sections=(),
    intro: str = "",
    settings: dict | None = None,
    animations=(),
    tables=(),
) -> None:
    """Write the CSV files ``csvs`` (name -> rows), ``figure.png`` (the first section's
    figure) and ``report.html`` into the folder ``out``.

    The report (:func:`.report.html_page`, the style of every report) shows ``title``, the
    ``settings`` used (name -> value; the quick/full setting is always among them),
    ``intro`` (HTML), ``table``, every ``(caption, rows)`` of ``tables``, every ``(caption,
    figure)`` of ``sections`` (figures or axes) and every ``(caption, gif)`` of
    ``animations`` (GIF bytes or file)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shown = {"setting": "full" if full else "quick", **(settings or {})}
    blocks = [report.table_html(table)]
    for caption, rows in tables:
        blocks += [f"<h2>{html.escape(caption)}</h2>", report.table_html(list(rows))]
    first_png = None
    for caption, fig in sections:
        png = report.figure_png(fig)
        first_png = first_png or png
        blocks += [f"<h2>{html.escape(caption)}</h2>", report.figure_html(png, alt=caption)]
    for caption, gif in animations:
        blocks += [f"<h2>{html.escape(caption)}</h2>", report.animation_html(gif, caption)]
    for name, rows in csvs.items():
        with atomic_path(out / name) as tmp:
            tmp.write_text(csv_text(rows))
    if first_png is not None:
        with atomic_path(out / "figure.png") as tmp:
            tmp.write_bytes(first_png)
    report.write_page(
        out / "report.html", report.html_page(title, blocks, settings=shown, intro=intro)
    )


def read_cells(path: Path, fields, experiment: str) -> list[dict]:
    """The rows of a resumable experiment's ``cells.csv`` (none if it does not exist); an
    error if the file lacks one of ``fields`` (it belongs to another experiment)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if rows and set(fields) - set(rows[0]):
        raise ValueError(
            f"out: {str(path)!r} is not a {experiment} cell table (columns "
            f"{sorted(set(fields) - set(rows[0]))} missing); choose another folder"
        )
    return rows


def write_cells(path: Path, rows: list[dict]) -> None:
    """Replace ``cells.csv`` whole (written aside and renamed: never half a table)."""
    with atomic_path(path) as tmp:
        tmp.write_text(csv_text(rows))


def _cell_text(value) -> str:
    """A cell key's value as the text ``cells.csv`` stores (floats to 12 significant digits,
    so ``0.2`` and ``0.20000000000000001`` name the same cell)."""
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.12g}"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return str(value)


class CellStore:
    """The resumable record of one experiment run: ``<out>/cells.csv``, one row per result
    cell (say method × data size × repetition).

    A full run calls :meth:`put` after every cell, which rewrites the file whole (never half a
    table), so a run stopped at any moment keeps every finished cell.  A rerun with the same
    ``out`` asks :meth:`get` first and skips the cells it finds.  ``settings`` is a text that
    names everything a cell's result depends on besides its key (seed, sizes, sampler
    settings ...); a row written under other settings is kept in the file but never returned,
    so a quick run and a full run, or two seeds, cannot mix.

    ``key_fields`` are the columns that name a cell; every other column of a row is its
    result.  Values come back as the strings the CSV holds (:meth:`floats` converts).
    """

    def __init__(self, out: str | Path, *, experiment: str, key_fields, settings: str):
        self.path = Path(out) / "cells.csv"
        self.key_fields = tuple(key_fields)
        if not self.key_fields or "settings" in self.key_fields:
            raise ValueError(f"key_fields: expected names other than 'settings', got {key_fields}")
        self.settings = str(settings)
        self._rows = read_cells(self.path, (*self.key_fields, "settings"), experiment)

    def _key(self, values: dict) -> tuple:
        missing = [f for f in self.key_fields if f not in values]
        if missing:
            raise ValueError(
                f"cell: key fields {missing} missing; expected {list(self.key_fields)}"
            )
        return tuple(_cell_text(values[f]) for f in self.key_fields)

    def _mine(self, row: dict, key: tuple) -> bool:
        return row["settings"] == self.settings and self._key(row) == key

    def get(self, **key) -> dict | None:
        """The stored row of the cell ``key`` under this run's settings, or None."""
        k = self._key(key)
        return next((r for r in self._rows if self._mine(r, k)), None)

    def put(self, row: dict) -> None:
        """Record a finished cell (its key fields and results) and rewrite ``cells.csv``."""
        k = self._key(row)
        stored = {f: _cell_text(row[f]) for f in self.key_fields}
        new = {
            **stored,
            "settings": self.settings,
            **{f: v for f, v in row.items() if f not in stored},
        }
        self._rows = [r for r in self._rows if not self._mine(r, k)] + [new]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_cells(self.path, self._rows)
        # between cells: a run of hundreds of cells would exhaust the process's mappings
        release_compiled_code()

    def rows(self) -> list[dict]:
        """Every stored row written under this run's settings, in the order they were put."""
        return [r for r in self._rows if r["settings"] == self.settings]

    @staticmethod
    def floats(row: dict, fields) -> dict:
        """``row``'s ``fields`` as floats (an empty cell is NaN)."""
        return {f: float(row[f]) if row[f] != "" else float("nan") for f in fields}


class ArrayCellStore:
    """A :class:`CellStore` whose cells also carry arrays: each finished cell is a row of
    ``<out>/cells.csv`` naming its file ``<out>/cells/<stem>-<tag>.npz`` (written atomically,
    compressed), where ``tag`` is a hash of the settings text, so the arrays of two settings
    (quick and full, two seeds) in one folder never overwrite or read each other."""

    def __init__(self, out, *, experiment: str, key_fields: tuple[str, ...], settings: str):
        self.tag = hashlib.sha1(settings.encode()).hexdigest()[:10]
        self.out = Path(out)
        self.store = CellStore(out, experiment=experiment, key_fields=key_fields, settings=settings)

    def get_arrays(self, **key) -> dict | None:
        """The arrays of the finished cell ``key`` under this store's settings, or None (also
        when its row is there but its file is not)."""
        row = self.store.get(**key)
        if row is None or not (self.out / row["file"]).exists():
            return None
        with np.load(self.out / row["file"]) as f:
            return {k: f[k] for k in f.files}

    def put_arrays(self, key: dict, stem: str, arrays: dict, seconds: float, extra=None):
        """Write the cell ``key``'s ``arrays`` to ``cells/<stem>-<tag>.npz``, then record its
        row (the key, ``file``, ``seconds`` and the ``extra`` columns)."""
        name = f"cells/{stem}-{self.tag}.npz"
        with atomic_path(self.out / name) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        self.store.put({**key, "file": name, "seconds": f"{seconds:.2f}", **(extra or {})})
