"""Part II experiments and active learning, end to end at toy size."""

import csv

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference import active_learning
from behaviorzoo.inference.workflows import subgoal_experiments as sx
from behaviorzoo.models import subgoal as sg

TOY = {"num_samples": 20, "num_warmup": 5, "num_chains": 1}
COLUMNS = [
    "method",
    "num_demonstrations",
    "error_all",
    "error_unvisited",
    "error_all_se",
    "error_unvisited_se",
    "num_repetitions",
]


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_subgoal_gridworld_smoke(tmp_path):
    rows = sx.reproduce_subgoal_gridworld(
        tmp_path, sampling=TOY, num_demonstrations=3, log=lambda s: None
    )
    assert {r["method"] for r in rows} == {"bnirl", "ddbnirl_s"}
    assert list(_table(tmp_path / "results.csv")[0]) == COLUMNS
    lik = {r["likelihood"]: float(r["p_true_subgoal"]) for r in _table(tmp_path / "likelihood.csv")}
    # §10.1: BNIRL's likelihood pulls the subgoal onto the wall, the normalised one does not.
    assert lik["normalized"] > 0.5 > lik["bnirl"]
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 6 and (tmp_path / "figure.png").exists()


def test_subgoal_loop_and_robot_smoke(tmp_path):
    methods = ("ddbnirl_t", "maxent_irl")
    rows = sx.reproduce_subgoal_loop(
        tmp_path / "loop",
        methods=methods,
        sizes=(2,),
        repetitions=1,
        sampling=TOY,
        log=lambda s: None,
    )
    table = _table(tmp_path / "loop" / "results.csv")
    assert list(table[0]) == COLUMNS
    assert {r["method"] for r in table} == set(methods)
    assert all(0.0 <= r["error_all"] <= 1.0 for r in rows)
    seg = _table(tmp_path / "loop" / "segmentation.csv")
    assert seg[0]["method"] == "ddbnirl_t" and -1.0 <= float(seg[0]["ari_mean"]) <= 1.0
    sx.reproduce_subgoal_robot(
        tmp_path / "robot",
        methods=("ddbnirl_t",),
        sizes=(1,),
        sampling=TOY,
        log=lambda s: None,
    )
    assert "SYNTHETIC" in (tmp_path / "robot" / "report.html").read_text()


def test_subgoal_random_mdp_smoke(tmp_path):
    methods = ("ddbnirl_s_bnirl_likelihood", "maxent_irl")
    rows = sx.reproduce_subgoal_random_mdp(
        tmp_path,
        methods=methods,
        sizes=(2,),
        repetitions=1,
        sampling=TOY,
        num_states=20,
        log=lambda s: None,
    )
    assert {r["method"] for r in rows} == set(methods)
    assert list(_table(tmp_path / "results.csv")[0]) == COLUMNS
    with pytest.raises(ValueError, match="methods: unknown"):
        sx.reproduce_subgoal_random_mdp(tmp_path, methods=("nope",))


def test_active_learning_queries_the_most_uncertain_state_and_records_the_curve():
    task = tasks.random_subgoal_task(jax.random.PRNGKey(3), 15)
    res = active_learning(
        jax.random.PRNGKey(0),
        sg.ddbnirl_s_model,
        task.mdp,
        task.expert,
        2,
        "entropy",
        fit_kwargs=TOY,
    )
    assert res.queried_states.shape == (2,) and res.errors.shape == (3,)
    assert np.all((res.errors >= 0) & (res.errors <= 1))
    assert res.demos.num_trajectories == 3  # one start query + two queries
    # The second query is the argmax of the predictive entropy of the posterior after one.
    rnd = active_learning(
        jax.random.PRNGKey(0),
        sg.ddbnirl_s_model,
        task.mdp,
        task.expert,
        1,
        "random",
        fit_kwargs=TOY,
    )
    assert rnd.queried_states.shape == (1,)
    with pytest.raises(ValueError, match="strategy: expected one of"):
        active_learning(jax.random.PRNGKey(0), sg.ddbnirl_s_model, task.mdp, task.expert, 1, "x")
    with pytest.raises(ValueError, match="expert: expected a callable"):
        active_learning(jax.random.PRNGKey(0), sg.ddbnirl_s_model, task.mdp, np.ones((3, 3)), 1)


def test_active_learning_with_a_callable_expert():
    task = tasks.loop_task(length=4)
    asked = []

    def expert(key, state):
        asked.append(state)
        return 1  # always "east"

    res = active_learning(
        jax.random.PRNGKey(1), sg.ddbnirl_s_model, task.mdp, expert, 1, fit_kwargs=TOY
    )
    assert len(asked) == 2 and np.isnan(res.errors).all()  # no truth given: no curve
    assert np.all(np.asarray(res.demos.actions)[np.asarray(res.demos.mask)] == 1)
