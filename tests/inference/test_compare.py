"""``behaviorzoo compare``: az.compare's table of fitted runs, and its refusals."""

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import Trajectories, gridworld, sample_trajectories
from behaviorzoo.inference import fit, save_posterior
from behaviorzoo.inference.workflows.compare import compare_runs, format_table
from behaviorzoo.models import policy_recognition as pr

MDP = gridworld(3, 3, slip=0.1)
DEMOS = sample_trajectories(jax.random.PRNGKey(5), MDP, np.tile([0.7, 0.1, 0.1, 0.1], (9, 1)), 4, 5)
STATES = Trajectories(states=DEMOS.states, mask=DEMOS.mask)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, model in (("static", pr.static_model), ("dpmm", pr.dpmm_model)):
        idata = fit(model, STATES, mdp=MDP, num_samples=60, num_warmup=20, progress_bar=False)
        (root / name).mkdir()
        save_posterior(idata, root / name / "posterior.nc")
        out[name] = root / name
    other = Trajectories(states=STATES.states[:3], mask=STATES.mask[:3])
    idata = fit(pr.static_model, other, mdp=MDP, num_samples=60, num_warmup=20, progress_bar=False)
    (root / "other").mkdir()
    save_posterior(idata, root / "other" / "posterior.nc")
    out["other"] = root / "other"
    return out


def test_compare_ranks_the_runs_by_elpd(runs):
    table = compare_runs([runs["static"], runs["dpmm"]])
    assert set(table.index) == {"static", "dpmm"}
    assert table["rank"].min() == 0 and np.all(np.isfinite(table["elpd_loo"]))
    assert table["elpd_loo"].iloc[0] >= table["elpd_loo"].iloc[1]
    text = format_table(table)
    assert text.splitlines()[0].split()[:3] == ["model", "rank", "elpd_loo"]
    assert "left-out trajectory" in text


def test_compare_refuses_runs_of_other_data_and_single_runs(runs, tmp_path):
    with pytest.raises(ValueError, match="different demonstrations"):
        compare_runs([runs["static"], runs["other"]])
    with pytest.raises(ValueError, match="at least two"):
        compare_runs([runs["static"]])
    with pytest.raises(ValueError, match="no posterior"):
        compare_runs([runs["static"], tmp_path / "missing"])


def test_cli_compare_prints_the_table_and_refuses_bad_runs(runs, capsys):
    from behaviorzoo.inference.workflows.cli import main

    assert main(["compare", str(runs["static"]), str(runs["dpmm"])]) == 0
    out = capsys.readouterr().out
    assert "elpd_loo" in out and "static" in out and "dpmm" in out
    assert main(["compare", str(runs["static"]), str(runs["other"])]) == 2
    assert "different demonstrations" in capsys.readouterr().err
