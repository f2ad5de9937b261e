"""Every notebook parses as a jupytext notebook, says at its top how long it runs, meets a
researcher with ArviZ and ``behaviorzoo.plots``, and runs (at toy size) as a script; this file
runs the notebooks in neither ``notebook_helpers.SECOND_HALF`` nor ``BAYESIAN_IRL``."""

import re

import jupytext
import pytest
from notebook_helpers import BAYESIAN_IRL, NOTEBOOKS, SECOND_HALF, run_notebook

FIRST_HALF = [p for p in NOTEBOOKS if p.name not in SECOND_HALF + BAYESIAN_IRL]

#: "**Run time:** about 3 min ... about 40 s with `BEHAVIORZOO_TOY=1`": two measured times.
RUN_TIME = re.compile(r"\*\*Run time:\*\*.*?\d+(\.\d+)? (s|min)\b.*?\d+(\.\d+)? (s|min)\b", re.S)


def test_the_files_cover_every_notebook_once():
    names = {p.name for p in NOTEBOOKS}
    others = set(SECOND_HALF) | set(BAYESIAN_IRL)
    assert others <= names and not set(SECOND_HALF) & set(BAYESIAN_IRL)
    assert len(FIRST_HALF) + len(others) == len(names) >= 6


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_states_its_run_time_and_shows_the_posterior(path):
    nb = jupytext.read(path)
    top = next(cell.source for cell in nb.cells if cell.cell_type == "markdown")
    assert RUN_TIME.search(top), f"{path.name}: no measured run time in its first cell"
    code = "\n".join(cell.source for cell in nb.cells if cell.cell_type == "code")
    assert "import arviz as az" in code and "from behaviorzoo import plots" in code
    assert "progress_bar=True" in code


@pytest.mark.parametrize("path", FIRST_HALF, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path):
    run_notebook(path, tmp_path)
