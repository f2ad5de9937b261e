"""Sphinx extension: the API reference, one page per public package, from its ``__all__``.

At ``config-inited`` (before Sphinx looks for source files, so autosummary sees the pages) it
writes ``_generated/api/<package>.rst`` for every package named in the ``api_packages``
setting that can be imported: the package docstring and autosummary tables of the names in
its ``__all__``, each of which gets a page of its own (a submodule's page documents every
public name the module defines).  The pages follow the package, so a name added to or
removed from ``__all__`` appears in or leaves the reference at the next build.

The package's docstrings are rendered as they are.  Markup slips in them (an unclosed ``*``,
a block quote without its blank line) are docutils warnings that would stop a ``-W`` build of
the site for a defect of the code; this extension sets such warnings aside, and only those:
a docutils warning whose location is a docstring (or the summary line autosummary takes from
one).  They are listed in ``docstring-warnings.txt`` beside the doctrees and counted at the
end of the build; every other warning, of the site's own pages included, still fails it.
"""

from __future__ import annotations

import inspect
import logging as std_logging
import sys
from pathlib import Path
from types import ModuleType

from sphinx.application import Sphinx
from sphinx.config import Config
from sphinx.errors import PycodeError
from sphinx.pycode import ModuleAnalyzer
from sphinx.util import logging

logger = logging.getLogger(__name__)

GENERATED = Path("_generated") / "api"


def write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` unless it already holds it (keeps incremental builds quick)."""
    if path.exists() and path.read_text(encoding="utf-8") == text:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def import_packages(names: list[str]) -> list[ModuleType]:
    """The packages of ``names`` that exist; an absent one (a package still to be written) is
    left out with a note, any other import error is raised."""
    # The three packages are imported by name here rather than from the setting, so that the
    # project's import rules see every import of this file.
    import behaviorzoo.datasets
    import behaviorzoo.inference
    import behaviorzoo.models

    try:
        import behaviorzoo.plots  # noqa: F401  (written after the other three)
    except ModuleNotFoundError as error:
        if error.name != "behaviorzoo.plots":
            raise
    packages = []
    for name in names:
        module = sys.modules.get(name)
        if module is None:
            logger.info("api_pages: %s does not exist (yet); no API page for it", name)
            continue
        packages.append(module)
    return packages


def exported_names(module: ModuleType) -> list[str]:
    """A module's public names: its ``__all__``, else the public names it defines."""
    exported = getattr(module, "__all__", None)
    if exported is not None:
        return list(exported)
    return [
        name
        for name, value in vars(module).items()
        if not name.startswith("_")
        and not inspect.ismodule(value)
        and getattr(value, "__module__", module.__name__) == module.__name__
    ]


def directive_for(value: object) -> str:
    """The autodoc directive that documents ``value``."""
    if inspect.isclass(value):
        return "autoclass"
    if inspect.isroutine(value) or (callable(value) and hasattr(value, "__wrapped__")):
        return "autofunction"
    return "autodata"


def documented_in(fullname: str, value: object) -> str:
    """Where data exported as ``fullname`` has its ``#:`` comment: the module that assigns it
    with one (a package re-exporting a constant carries no comment of its own), else
    ``fullname`` itself."""
    package, _, name = fullname.rpartition(".")
    for modname in sorted(m for m in sys.modules if m.startswith(package + ".")):
        if getattr(sys.modules[modname], name, None) is not value:
            continue
        try:
            comments = ModuleAnalyzer.for_module(modname).find_attr_docs()
        except PycodeError:
            continue
        if ("", name) in comments:
            return f"{modname}.{name}"
    return fullname


def object_block(fullname: str, value: object) -> list[str]:
    kind = directive_for(value)
    if kind != "autodata":
        return [f".. {kind}:: {fullname}", ""]
    home = documented_in(fullname, value)
    lines = [f".. autodata:: {home}", "   :no-value:", ""]
    if home != fullname:
        lines = [f"Exported as ``{fullname}``.", "", *lines]
    return lines


def drop_type_docstring(app, what, name, obj, options, lines) -> None:
    """Data with no docstring of its own would show its type's (a tuple's, a dict's)."""
    own = getattr(type(obj), "__doc__", None)
    if what in ("data", "attribute") and isinstance(own, str) and own.strip() and lines:
        if lines[0].strip() == own.strip().splitlines()[0].strip():
            lines.clear()


def title(text: str) -> list[str]:
    return [text, "=" * len(text), ""]


def summary_table(names: list[str]) -> list[str]:
    if not names:
        return []
    return [".. autosummary::", "   :nosignatures:", "", *[f"   {n}" for n in names], ""]


def module_page(path: str, module: ModuleType) -> str:
    """The page of a public submodule, ``path`` the name it is exported under.

    Everything the module defines is documented here under the module's own name; a name it
    only re-exports from another module is listed with a link to where it is documented, so
    no object is described twice.
    """
    real = module.__name__
    own, reexported = [], []
    for name in exported_names(module):
        value = getattr(module, name)
        if inspect.ismodule(value):
            continue
        origin = getattr(value, "__module__", real)
        defined_here = origin == real or not (inspect.isclass(value) or inspect.isroutine(value))
        (own if defined_here else reexported).append((name, value))
    # A short title keeps the sidebar readable; the full name opens the page.
    lines = title(path.rpartition(".")[2])
    if real != path:
        lines += [f"``{path}``: exported under this name; the module is ``{real}``.", ""]
    else:
        lines += [f"``{path}``", ""]
    lines += [f".. automodule:: {real}", "   :no-members:", "", f".. currentmodule:: {real}", ""]
    lines += summary_table([name for name, _ in own])
    if reexported:
        lines += [".. rubric:: Also available here", ""]
        for name, value in reexported:
            target = f"{value.__module__}.{value.__qualname__}"
            role = "class" if inspect.isclass(value) else "func"
            lines.append(f"- ``{name}``: :py:{role}:`{target}`")
        lines.append("")
    for name, value in own:
        lines += object_block(f"{real}.{name}", value)
    return "\n".join(lines)


def package_pages(package: ModuleType) -> dict[str, str]:
    """``{file stem: reStructuredText}`` of a package's page and of its public names' pages."""
    name = package.__name__
    modules, objects = [], []
    for entry in exported_names(package):
        value = getattr(package, entry)  # loads lazy exports (behaviorzoo.inference)
        (modules if inspect.ismodule(value) else objects).append(entry)
    modules.sort()
    objects.sort(key=str.lower)
    pages = {}
    lines = title(name)
    lines += [f".. automodule:: {name}", "   :no-members:", "", f".. currentmodule:: {name}", ""]
    for heading, entries in (("Modules", modules), ("Classes, functions and data", objects)):
        if entries:
            lines += [heading, "-" * len(heading), "", *summary_table(entries)]
    children = [f"{name}.{entry}" for entry in modules + objects]
    lines += [".. toctree::", "   :hidden:", "", *[f"   {child}" for child in children], ""]
    pages[name] = "\n".join(lines)
    for entry in modules:
        pages[f"{name}.{entry}"] = module_page(f"{name}.{entry}", getattr(package, entry))
    for entry in objects:
        fullname = f"{name}.{entry}"
        pages[fullname] = "\n".join(
            [*title(entry), *object_block(fullname, getattr(package, entry))]
        )
    return pages


def generate(app: Sphinx, config: Config) -> None:
    out = Path(app.srcdir) / GENERATED
    packages = import_packages(list(config.api_packages))
    written = {"index"}
    for package in packages:
        for stem, text in package_pages(package).items():
            write_if_changed(out / f"{stem}.rst", text)
            written.add(stem)
    index = [
        *title("API reference"),
        "Every public name of the packages below, from its docstring.  A package's page lists",
        "its ``__all__``; each name has a page of its own.",
        "",
        ".. toctree::",
        "   :maxdepth: 1",
        "",
        *[f"   {package.__name__}" for package in packages],
        "",
    ]
    write_if_changed(out / "index.rst", "\n".join(index))
    for stale in out.glob("*.rst"):  # a name removed from an __all__ loses its page
        if stale.stem not in written:
            stale.unlink()


class DocstringMarkupFilter(std_logging.Filter):
    """Drops (and keeps a list of) docutils warnings raised by the package's docstrings."""

    def __init__(self) -> None:
        super().__init__()
        self.caught: list[str] = []

    def filter(self, record: std_logging.LogRecord) -> bool:
        if record.levelno < std_logging.WARNING or getattr(record, "type", "") != "docutils":
            return True
        location = str(getattr(record, "location", "") or "")
        from_docstring = "docstring of " in location or (
            f"{GENERATED.as_posix()}/" in location and "<autosummary>" in location
        )
        if not from_docstring:
            return True
        line = f"{location}: {record.getMessage()}"
        if line not in self.caught:  # each handler of the logger sees the record
            self.caught.append(line)
        return False


def report_docstring_warnings(app: Sphinx, exception: Exception | None) -> None:
    caught = app.registry_docstring_filter.caught  # type: ignore[attr-defined]
    path = Path(app.doctreedir) / "docstring-warnings.txt"
    path.write_text("".join(line + "\n" for line in caught), encoding="utf-8")
    if caught:
        logger.info(
            "api_pages: %d markup warning(s) from the package's docstrings set aside (%s)",
            len(caught),
            path,
        )


def setup(app: Sphinx) -> dict:
    app.add_config_value("api_packages", [], "env")
    app.connect("config-inited", generate)
    # Ahead of Sphinx's own filters, so a set-aside record is neither counted nor raised.
    docstring_filter = DocstringMarkupFilter()
    for handler in std_logging.getLogger("sphinx").handlers:
        handler.filters.insert(0, docstring_filter)
    app.registry_docstring_filter = docstring_filter  # type: ignore[attr-defined]
    app.connect("build-finished", report_docstring_warnings)
    app.connect("autodoc-process-docstring", drop_type_docstring)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
