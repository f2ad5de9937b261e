"""Every notebook parses as a jupytext notebook and runs (at toy size) as a script; this file
runs the notebooks not in ``notebook_helpers.SECOND_HALF``."""

import pytest
from notebook_helpers import NOTEBOOKS, SECOND_HALF, run_notebook

FIRST_HALF = [p for p in NOTEBOOKS if p.name not in SECOND_HALF]


def test_the_two_halves_cover_every_notebook():
    names = {p.name for p in NOTEBOOKS}
    assert set(SECOND_HALF) <= names and len(FIRST_HALF) + len(SECOND_HALF) == len(names) >= 5


@pytest.mark.parametrize("path", FIRST_HALF, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path):
    run_notebook(path, tmp_path)
