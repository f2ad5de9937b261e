"""The notebooks of ``notebook_helpers.SECOND_HALF`` run (at toy size) as scripts: a file of
their own, so that ``--dist loadfile`` can give them to the other test worker."""

import pytest
from notebook_helpers import NOTEBOOKS, SECOND_HALF, run_notebook


@pytest.mark.parametrize(
    "path", [p for p in NOTEBOOKS if p.name in SECOND_HALF], ids=lambda p: p.name
)
def test_notebook_runs(path, tmp_path):
    run_notebook(path, tmp_path)
