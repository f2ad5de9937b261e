"""Sphinx configuration of the behaviorzoo documentation site (``make docs``).

The site is built offline and without running code: notebooks are rendered from the executed
copies under ``docs/notebooks/`` (``make docs-notebooks`` writes them), the API pages and the
results pages are generated at build time into ``docs/_generated/`` by the two local
extensions in ``docs/_ext/``, and intersphinx is not used.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS / "_ext"))

import behaviorzoo  # noqa: E402  (after the path set-up of the local extensions)

project = "behaviorzoo"
author = "the behaviorzoo developers"
copyright = "2026, the behaviorzoo developers"
release = behaviorzoo.__version__
version = release

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "api_pages",
    "results_pages",
    "notebook_pages",
]

source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
root_doc = "index"
exclude_patterns = [
    "_build",
    "results/**",  # the committed run folders: read by results_pages, not pages themselves
    "**/.ipynb_checkpoints",
    "**/*.ipynb.tmp",
]
html_static_path = ["_static"]
html_css_files = ["behaviorzoo.css"]

# --- HTML -----------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"behaviorzoo {release}"
html_favicon = "_static/favicon.svg"
html_theme_options = {
    "source_repository": "",
    "navigation_with_keys": True,
}
# No web fonts, no external assets: the pages load nothing from outside the site.
html_show_sourcelink = False

# --- MyST and notebooks ---------------------------------------------------------------------
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3
myst_heading_slug_func = "results_pages.heading_slug"  # the anchors results pages link to
nb_execution_mode = "off"  # outputs come from docs/notebooks/*.ipynb, executed beforehand
nb_merge_streams = True
# Progress bars and library warnings go to stderr; the pages show what the notebook prints.
nb_output_stderr = "remove"

# --- API reference --------------------------------------------------------------------------
autosummary_generate = False  # the pages are written by docs/_ext/api_pages.py
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_format = "short"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = True  # "Attributes:" sections as fields, not duplicate attribute entries
# Names the package exports publicly, by package (read by docs/_ext/api_pages.py).
api_packages = [
    "behaviorzoo.models",
    "behaviorzoo.datasets",
    "behaviorzoo.inference",
    "behaviorzoo.plots",  # skipped while the module does not exist
]

# Docstrings are rendered as they are; the entries below silence build warnings that come
# from the package's docstrings rather than from the site.
suppress_warnings: list[str] = []
nitpick_ignore: list[tuple[str, str]] = []
