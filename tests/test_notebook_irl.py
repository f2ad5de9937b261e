"""The Bayesian IRL notebook (``notebook_helpers.BAYESIAN_IRL``) runs at toy size as a script:
a file of its own, so that ``--dist loadfile`` can give it to either test worker."""

import pytest
from notebook_helpers import BAYESIAN_IRL, NOTEBOOKS, run_notebook


@pytest.mark.parametrize(
    "path", [p for p in NOTEBOOKS if p.name in BAYESIAN_IRL], ids=lambda p: p.name
)
def test_notebook_runs(path, tmp_path):
    res = run_notebook(path, tmp_path)
    # the PSIS-LOO table of the two feature sets was printed, with both fits in it
    assert "elpd_loo" in res.stdout
    assert "one-hot" in res.stdout and "linear in x, y" in res.stdout
