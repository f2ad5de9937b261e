"""Thesis ch. 3.3: EM on noisy state observations (the experiment and its bundled dataset)."""

import csv

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import load_dataset
from behaviorzoo.datasets import registry as reg
from behaviorzoo.inference import baselines
from behaviorzoo.inference.workflows.experiments import em as ex


@pytest.fixture(scope="module")
def bundled():
    """The ``noisy-grid`` dataset, its task and its true trajectories (re-simulated in the
    single precision the shipped file was made in)."""
    ds = load_dataset("noisy-grid")
    task = reg.noisy_grid_task(reg.NOISY_GRID["epsilon"])
    with jax.enable_x64(False):
        truth, (observed,) = reg.noisy_observations(
            jax.random.PRNGKey(reg.NOISY_GRID["seed"]),
            task,
            reg.NOISY_GRID["num_trajectories"],
            reg.NOISY_GRID["length"],
        )
    return ds, task, truth, observed


def test_bundled_dataset_is_the_channel_applied_to_the_expert(bundled):
    ds, task, truth, observed = bundled
    y, s = np.asarray(ds.demos.states), np.asarray(truth.states)
    np.testing.assert_array_equal(y, np.asarray(observed.states))
    assert ds.demos.actions is None
    np.testing.assert_array_equal(np.argmax(ds.expert_policy, 1), task.expert)
    np.testing.assert_array_equal(np.asarray(truth.actions), task.expert[s])  # deterministic
    np.testing.assert_allclose(task.observation.sum(1), 1.0)
    flipped = y != s
    # Every corrupted step reports a 4-neighbour, and about ε of the steps are corrupted.
    assert np.all(np.abs(ds.mdp.coords[y] - ds.mdp.coords[s]).sum(-1)[flipped] == 1)
    assert 0.15 < flipped.mean() < 0.25


def test_em_with_the_true_channel_beats_the_naive_fit_on_the_bundled_data(bundled):
    ds, task, truth, _ = bundled
    key = jax.random.PRNGKey(0)
    visited = ex._left_states(truth, ds.mdp.num_states)

    def accuracy(**kw):
        mu = baselines.em_policy(key, ds.demos, ds.mdp, num_restarts=3, **kw).actions
        return ex._accuracies(mu, task.expert, visited)["accuracy_visited"]

    true_channel = accuracy(observation=task.observation)
    naive = accuracy()
    # Measured (float64): 0.97 against 0.84; 21 % of the steps are misreported.
    assert true_channel > 0.93
    assert true_channel > naive + 0.1


def test_ml_em_without_noise_is_the_counting_estimate(bundled):
    """With ε = 0 (O = I) the E-step is exact counting: ML-EM must return, at every state
    with a transition, ``argmax_a Σ_j n(i, j) log T(j | i, a)`` of the true transitions."""
    ds, task, truth, _ = bundled
    mdp = ds.mdp
    states = truth.replace(actions=None)
    mu = np.asarray(baselines.em_policy(jax.random.PRNGKey(1), states, mdp).actions)
    S = mdp.num_states
    s, m = np.asarray(truth.states), np.asarray(truth.mask)
    counts = np.zeros((S, S))
    np.add.at(counts, (s[:, :-1][m[:, 1:]], s[:, 1:][m[:, 1:]]), 1.0)
    T = np.asarray(mdp.to_dense())
    score = np.einsum("ij,iaj->ia", counts, np.log(np.maximum(T, np.finfo(float).tiny)))
    top2 = np.sort(score, 1)[:, -2:]
    clear = ex._left_states(truth, S) & (top2[:, 1] - top2[:, 0] > 1e-6)
    assert clear.sum() > 50
    np.testing.assert_array_equal(mu[clear], np.argmax(score, 1)[clear])
    # Most of those states show the expert's action (the others saw only slips).
    assert (mu[clear] == task.expert[clear]).mean() > 0.9


def test_experiment_writes_its_outputs_and_resumes(tmp_path):
    logs = []
    kw = {
        "methods": ("ml_em", "naive_ml_em"),
        "epsilons": (0.0, 0.4),
        "sizes": (4,),
        "repetitions": 2,
        "num_restarts": 2,
        "length": 12,
    }
    rows = ex.reproduce_em_noisy_observations(tmp_path, log=logs.append, **kw)
    assert {p.name for p in tmp_path.iterdir()} == {
        "cells.csv",
        "results.csv",
        "figure.png",
        "report.html",
    }
    with open(tmp_path / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows) == 4
    assert list(table[0])[:5] == [
        "method",
        "epsilon",
        "num_trajectories",
        "accuracy_visited_mean",
        "accuracy_visited_se",
    ]
    with open(tmp_path / "cells.csv") as f:
        cells = list(csv.DictReader(f))
    assert len(cells) == 8
    by = {(r["method"], r["epsilon"]): r for r in rows}
    # ε = 0: the channel is the identity, so the naive fit is the true-channel fit.
    assert by[("ml_em", 0.0)] == {**by[("naive_ml_em", 0.0)], "method": "ml_em"}
    for r in rows:
        assert 0 <= r["accuracy_visited_mean"] <= 1
    logs.clear()
    again = ex.reproduce_em_noisy_observations(tmp_path, log=logs.append, **kw)
    assert again == rows
    assert len(logs) == 8 and all("kept from cells.csv" in line for line in logs)
    with pytest.raises(ValueError, match="unknown"):
        ex.reproduce_em_noisy_observations(tmp_path, methods=("em",))
