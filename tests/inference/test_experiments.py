"""Experiments run end to end at toy size and write their files."""

import csv

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import circular_grid_expert, circular_task_grid
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import circular_emd
from behaviorzoo.inference.workflows import cli, experiments
from behaviorzoo.inference.workflows.experiments import (
    reproduce_circular_continuous,
    reproduce_circular_grid,
)


def test_reproduce_circular_grid_smoke(tmp_path):
    rows = reproduce_circular_grid(
        tmp_path,
        methods=("static", "ddcrp", "map_em", "max_margin_irl"),
        sizes=(3,),
        repetitions=2,
        sampling={"num_samples": 20, "num_warmup": 5, "num_chains": 1},
        log=lambda s: None,
    )
    with open(tmp_path / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == ["method", "num_trajectories", "emd_mean", "emd_se", "num_repetitions"]
    assert {r["method"] for r in table} == {"static", "ddcrp", "map_em", "max_margin_irl"}
    for r in rows:
        assert 0.0 <= r["emd_mean"] <= 3.1416
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and (tmp_path / "emd.png").exists()


def test_circular_grid_bayesian_irl_row(tmp_path, monkeypatch):
    """The Bayesian IRL row (NUTS, the default coordinate features, state-only
    demonstrations), on the circular task shrunk to a 5 × 5 grid.  No state reward explains
    circling (the thesis' point): with one-hot features on the 7 × 7 grid its EMD was 0.95 /
    0.92 against the uniform policy's 0.92, so the bound is "not much worse than uniform",
    not "better".  The fit seed is the data set's ``k_fit``, the key every method of the
    experiment gets."""
    small = circular_task_grid(radius=2)
    monkeypatch.setattr(experiments, "circular_task_grid", lambda: small)
    rows = reproduce_circular_grid(
        tmp_path,
        methods=("bayesian_irl",),
        sizes=(4,),
        repetitions=1,
        nuts_sampling={"num_samples": 20, "num_warmup": 20, "num_chains": 2},
        log=lambda s: None,
    )
    expert = np.asarray(circular_grid_expert(small))
    uniform = float(circular_emd(np.full(expert.shape, 1 / 8), expert).mean())
    (row,) = rows
    assert row["method"] == "bayesian_irl" and np.isfinite(row["emd_mean"])
    assert 0.0 <= row["emd_mean"] < uniform + 0.1
    with open(tmp_path / "nuts_diagnostics.csv") as f:
        (nuts,) = list(csv.DictReader(f))
    assert int(nuts["num_weights"]) == 2 and int(nuts["num_chains"]) == 2  # (x, y)
    assert np.isfinite(float(nuts["w_rhat_max"])) and np.isfinite(float(nuts["log_joint_rhat"]))
    _, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(seed_key(0), 4), 0))
    assert int(nuts["seed"]) == int(jax.random.randint(k_fit, (), 0, 2**30))
    assert "NUTS fits" in (tmp_path / "report.html").read_text()


def test_reproduce_circular_continuous_smoke(tmp_path):
    rows = reproduce_circular_continuous(
        tmp_path,
        sizes=(2,),
        repetitions=2,
        sampling={"num_samples": 20, "num_warmup": 5, "num_chains": 1},
        log=lambda s: None,
    )
    assert {r["method"] for r in rows} == {"static", "clustering", "dpmm", "ddcrp"}
    assert all(0.0 <= r["emd_mean"] <= 3.1416 for r in rows)
    assert (tmp_path / "results.csv").exists() and (tmp_path / "report.html").exists()


def test_reproduce_bad_arguments(tmp_path, capsys):
    with pytest.raises(ValueError, match="methods"):
        reproduce_circular_grid(tmp_path, methods=("nope",))
    assert cli.main(["reproduce", "nope", "--out", str(tmp_path / "o")]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
