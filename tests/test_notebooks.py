"""Every notebook parses as a jupytext notebook and runs (at toy size) as a script."""

import os
import subprocess
import sys
from pathlib import Path

import jupytext
import pytest

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.py"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path):
    nb = jupytext.read(path)
    assert any(cell.cell_type == "markdown" for cell in nb.cells)
    # Two host devices: fit then runs the chains in parallel (pmap), as the CLI does.
    env = dict(
        os.environ,
        BEHAVIORZOO_TOY="1",
        BEHAVIORZOO_OUT=str(tmp_path),
        MPLBACKEND="Agg",
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
    )
    res = subprocess.run(
        [sys.executable, str(path)], capture_output=True, text=True, env=env, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "report.html").exists()
