"""Sphinx extension: one results page per run folder under ``docs/results/``, at build time.

At ``config-inited`` it writes ``_generated/results/<folder>.md`` for every folder of
``docs/results/`` and an index of them, from what is committed there and nothing else:

* the experiment's entry in :data:`behaviorzoo.inference.workflows.experiments.EXPERIMENTS`
  (the part of the thesis it reproduces, what it measures, its run times) and the command that
  runs it;
* the sections of ``docs/results.md`` that cite the folder, where the thesis' numbers are
  discussed beside ours;
* for the folder itself and each sub-folder with a ``RUN.md`` or a ``results.csv`` (``full/``
  and the like): ``results.csv`` as a table, the figures, the ``RUN.md`` (the command,
  settings, seed and commit of that run) and the other files as downloads.

The pages are rebuilt from the files at every build, so they cannot drift from the data.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

from sphinx.application import Sphinx
from sphinx.config import Config

GENERATED = Path("_generated") / "results"
#: Rows of a ``results.csv`` shown on a page; longer files are cut there and offered whole.
MAX_ROWS = 60
FIGURE_SUFFIXES = (".png", ".svg", ".jpg", ".gif")
DOWNLOAD_SUFFIXES = (".csv", ".py", ".log", ".json")
#: Folders that are not experiments of ``behaviorzoo reproduce``, and what they hold.
OTHER_FOLDERS = {
    "benchmarks": (
        "Performance",
        "The measurements behind the performance tables: what `make bench` and the "
        "benchmark scripts of `benchmarks/` printed, with the settings of each run.",
    ),
}


def heading_slug(text: str) -> str:
    """The anchor of a heading: lower case, every run of other characters a single ``-``.

    Set as ``myst_heading_slug_func`` so that the links this extension writes to the
    sections of ``results.md`` are the anchors MyST gives them.
    """
    plain = re.sub(r"[`*_]", "", text).lower()
    return re.sub(r"[^0-9a-z]+", "-", plain).strip("-")


def write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` unless it already holds it (keeps incremental builds quick)."""
    if path.exists() and path.read_text(encoding="utf-8") == text:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def format_cell(value: str) -> str:
    """A CSV cell for a table: floats to four significant digits, ``|`` escaped."""
    try:
        number = float(value)
    except ValueError:
        return value.replace("|", "\\|")
    if re.fullmatch(r"[+-]?\d+", value.strip()):
        return value.strip()
    return f"{number:.4g}"


def csv_table(path: Path) -> tuple[str, int]:
    """A Markdown table of the first :data:`MAX_ROWS` rows of ``path``, and its row count."""
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        return "", 0
    header, body = rows[0], rows[1:]
    lines = ["| " + " | ".join(h.replace("_", " ") for h in header) + " |"]
    lines.append("|" + "---|" * len(header))
    lines += ["| " + " | ".join(format_cell(c) for c in row) + " |" for row in body[:MAX_ROWS]]
    return "\n".join(lines), len(body)


def shift_headings(markdown: str, top: int) -> tuple[str | None, str]:
    """Split off the first level-1 heading of ``markdown`` (its title) and renumber the other
    headings from level ``top`` with no level skipped, so the text nests inside a page."""
    title = None
    out = []
    previous = top - 1
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        match = None if in_code else re.match(r"(#{1,6})\s+(.*)", line)
        if match is None:
            out.append(line)
            continue
        level, text = len(match.group(1)), match.group(2).strip()
        if title is None and level == 1 and not out:
            title = text
            continue
        new = min(top + level - 2 if title else top + level - 1, previous + 1)
        new = max(new, top)
        previous = new
        out.append("#" * min(new, 6) + " " + text)
    return title, "\n".join(out).strip()


@dataclass
class Narrative:
    """A section of ``docs/results.md``."""

    title: str
    anchor: str


def narrative_sections(results_md: Path, folder: str) -> list[Narrative]:
    """The sections of ``results.md`` whose text names ``docs/results/<folder>/``."""
    found: list[Narrative] = []
    current = None
    needle = f"docs/results/{folder}/"
    for line in results_md.read_text(encoding="utf-8").splitlines():
        match = re.match(r"#{2,6}\s+(.*)", line)
        if match:
            current = match.group(1).strip()
            continue
        if needle in line and current and all(n.title != current for n in found):
            found.append(Narrative(current, heading_slug(current)))
    return found


def run_section(folder: Path, srcdir: Path, level: int, default_title: str) -> str:
    """The part of a page for one run folder: table, figures, RUN.md, downloads."""
    run_md = folder / "RUN.md"
    title, body = (None, "")
    if run_md.exists():
        title, body = shift_headings(run_md.read_text(encoding="utf-8"), level + 2)
    hashes = "#" * level
    parts = [f"{hashes} {title or default_title}", ""]
    rel = "/" + folder.relative_to(srcdir).as_posix()
    results = folder / "results.csv"
    if results.exists():
        table, num_rows = csv_table(results)
        parts += [f"{hashes}# Results", ""]
        if num_rows > MAX_ROWS:
            parts += [f"The first {MAX_ROWS} of {num_rows} rows of `results.csv`:", ""]
        parts += [table, ""]
    figures = sorted(p for p in folder.iterdir() if p.suffix in FIGURE_SUFFIXES)
    if figures:
        parts += [f"{hashes}# Figures", ""]
        parts += [f"![{p.stem} of {folder.name}]({rel}/{p.name})\n" for p in figures]
    if body:
        parts += [f"{hashes}# Settings of the run (`RUN.md`)", "", body, ""]
    downloads = sorted(p for p in folder.iterdir() if p.suffix in DOWNLOAD_SUFFIXES)
    if downloads:
        parts += [f"{hashes}# Files", ""]
        parts += [f"- {{download}}`{p.name} <{rel}/{p.name}>`" for p in downloads]
        parts.append("")
    return "\n".join(parts)


def is_run_folder(path: Path) -> bool:
    return path.is_dir() and ((path / "RUN.md").exists() or (path / "results.csv").exists())


def experiment_page(folder: Path, srcdir: Path, experiments: dict) -> str:
    name = folder.name
    spec = experiments.get(name)
    lines = []
    if name in OTHER_FOLDERS:
        title, text = OTHER_FOLDERS[name]
        lines += [f"# {title}", "", text, ""]
    else:
        lines += [f"# {name}", ""]
    if spec is not None:
        full = (
            f"{spec.full_hours:g} h of CPU time" if spec.full_hours is not None else "not measured"
        )
        lines += [
            ":::{admonition} What the thesis claims and how we run it",
            f"**Thesis:** {spec.source} — {spec.summary}.",
            "",
            "**Command:**",
            "",
            "```bash",
            f"behaviorzoo reproduce {name} --out out/{name}         # quick setting",
            f"behaviorzoo reproduce {name} --out out/{name} --full  # the thesis' sizes",
            "```",
            "",
            f"Quick setting: about {spec.quick_minutes:g} min on the 2-core development machine; "
            f"full setting: {full}.",
            ":::",
            "",
        ]
    elif name not in OTHER_FOLDERS:
        lines += [
            f"Not an experiment of `behaviorzoo reproduce`: a study run by the scripts in this "
            f"folder (`docs/results/{name}/`), described in its `RUN.md`.",
            "",
        ]
    sections = narrative_sections(srcdir / "results.md", name)
    if sections:
        links = ", ".join(f"[{s.title}](/results.md#{s.anchor})" for s in sections)
        lines += [f"Our numbers beside the thesis', discussed: {links}.", ""]
    if is_run_folder(folder):
        lines.append(run_section(folder, srcdir, 2, "Quick setting"))
    for sub in sorted(p for p in folder.iterdir() if is_run_folder(p)):
        default = "Full setting" if sub.name == "full" else sub.name
        lines.append(run_section(sub, srcdir, 2, default))
    return "\n".join(lines)


def index_page(folders: list[Path], experiments: dict) -> str:
    lines = [
        "# Results by experiment",
        "",
        "One page per run folder under `docs/results/`, generated from its committed files at",
        "every build: the thesis' claim and the command, the result table, the figures and the",
        "settings of each run. [Status and results](/results.md) tells the story across them;",
        "the benchmark measurements have a page of their own, [Performance](benchmarks.md).",
        "",
        "| experiment | thesis | what it measures | quick (min) | full (CPU h) |",
        "|---|---|---|---|---|",
    ]
    runs = [f for f in folders if f.name not in OTHER_FOLDERS]
    for folder in runs:
        spec = experiments.get(folder.name)
        link = f"[{folder.name}]({folder.name}.md)"
        if spec is None:
            lines.append(f"| {link} | | a study outside `behaviorzoo reproduce` | | |")
            continue
        full = f"{spec.full_hours:g}" if spec.full_hours is not None else "—"
        lines.append(
            f"| {link} | {spec.source} | {spec.summary} | {spec.quick_minutes:g} | {full} |"
        )
    lines += ["", ":::{toctree}", ":hidden:", "", *[f.name for f in runs], ":::", ""]
    return "\n".join(lines)


def generate(app: Sphinx, config: Config) -> None:
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS

    srcdir = Path(app.srcdir)
    out = srcdir / GENERATED
    folders = sorted(p for p in (srcdir / "results").iterdir() if p.is_dir())
    for folder in folders:
        write_if_changed(out / f"{folder.name}.md", experiment_page(folder, srcdir, EXPERIMENTS))
    write_if_changed(out / "index.md", index_page(folders, EXPERIMENTS))
    for stale in out.glob("*.md"):
        if stale.stem != "index" and not (srcdir / "results" / stale.stem).is_dir():
            stale.unlink()


def setup(app: Sphinx) -> dict:
    app.connect("config-inited", generate)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
