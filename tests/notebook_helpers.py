"""Running a notebook of ``notebooks/`` as a script at toy size (shared by the notebook test
files, which split the notebooks so that the test workers of ``--dist loadfile`` share them)."""

import os
import subprocess
import sys
from pathlib import Path

import jupytext

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.py"))
#: The notebooks run by ``test_notebooks_subgoal_swarm.py``.
SECOND_HALF = ("02_subgoal_irl.py", "03_swarm_irl.py")
#: The notebooks run by ``test_notebook_irl.py``; ``test_notebooks.py`` runs the rest.
BAYESIAN_IRL = ("05_bayesian_irl.py",)


def run_notebook(path, tmp_path):
    """Check that ``path`` is a jupytext notebook with prose, run it and check its report."""
    nb = jupytext.read(path)
    assert any(cell.cell_type == "markdown" for cell in nb.cells)
    # Two host devices: fit then runs the chains in parallel (pmap), as the CLI does.  The
    # caller's XLA flags (e.g. single-threaded Eigen on a shared machine) are kept.
    xla_flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(
        os.environ,
        BEHAVIORZOO_TOY="1",
        BEHAVIORZOO_OUT=str(tmp_path),
        MPLBACKEND="Agg",
        XLA_FLAGS=xla_flags.strip(),
    )
    res = subprocess.run(
        [sys.executable, str(path)], capture_output=True, text=True, env=env, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "report.html").exists()
    return res
