"""Experiments run end to end at toy size and write their files."""

import csv

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import circular_grid_expert, circular_task_grid, sample_trajectories
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import circular_emd
from behaviorzoo.inference.numpyro.fit import fit
from behaviorzoo.inference.numpyro.predict import coclustering, predictive_policy
from behaviorzoo.inference.workflows import cli
from behaviorzoo.inference.workflows.experiments import policy_recognition as pr
from behaviorzoo.inference.workflows.experiments.policy_recognition import (
    reproduce_circular_continuous,
    reproduce_circular_grid,
)
from behaviorzoo.models import policy_recognition, priors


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
    monkeypatch.setattr(pr, "circular_task_grid", lambda: small)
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


def test_circular_grid_potts_row(tmp_path, monkeypatch):
    """The ``potts`` row is the finite clustering model with the Potts prior of GRID_POTTS on
    the grid's 4-neighbourhood graph, fitted with the data set's ``k_fit`` seed: a direct fit
    of that model scores exactly the row's EMD.  Its coupling smooths: neighbouring states
    share a cluster much more often than under the same model with J = 0 (on the 5 × 5 grid,
    40 draws, K = 16, J = 4: edge agreement 0.999 against 0.069)."""
    small = circular_task_grid(radius=2)
    monkeypatch.setattr(pr, "circular_task_grid", lambda: small)
    sampling = {"num_samples": 40, "num_warmup": 10, "num_chains": 1}
    (row,) = reproduce_circular_grid(
        tmp_path,
        methods=("potts",),
        sizes=(4,),
        repetitions=1,
        sampling=sampling,
        log=lambda s: None,
    )
    assert row["method"] == "potts" and row["num_trajectories"] == 4
    expert = np.asarray(circular_grid_expert(small))
    k_data, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(seed_key(0), 4), 0))
    demos = sample_trajectories(k_data, small, expert, 4, 10).replace(actions=None)
    nb = priors.grid_neighbours(small.coords)
    K = pr.GRID_POTTS["num_clusters"]

    def potts_fit(coupling):
        return fit(
            policy_recognition.clustering_model,
            demos,
            mdp=small,
            num_clusters=K,
            partition_prior=priors.PottsPartition(K, coupling, nb),
            seed=int(jax.random.randint(k_fit, (), 0, 2**30)),
            progress_bar=False,
            **sampling,
        )

    coupled = potts_fit(pr.GRID_POTTS["coupling"])
    emd = float(circular_emd(predictive_policy(coupled), expert).mean())
    assert emd == pytest.approx(row["emd_mean"], abs=1e-9)
    edges = np.array([(i, j) for i in range(len(nb)) for j in nb[i] if j > i])

    def agreement(idata):
        return float(coclustering(idata)[edges[:, 0], edges[:, 1]].mean())

    smooth, free = agreement(coupled), agreement(potts_fit(0.0))
    print(f"edge agreement: J = {pr.GRID_POTTS['coupling']}: {smooth:.3f}, 0: {free:.3f}")
    assert smooth > free + 0.15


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
    with pytest.raises(ValueError, match="potts: unknown"):
        reproduce_circular_grid(tmp_path, methods=("potts",), potts={"coupling": 1.0, "K": 3})
    assert cli.main(["reproduce", "nope", "--out", str(tmp_path / "o")]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
