"""Active learning: no state asked twice, paired random numbers across strategies, trajectory
answers that the MDP can produce, and argument errors that name the argument."""

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference import active_learning
from behaviorzoo.inference.workflows.active import STRATEGIES
from behaviorzoo.inference.workflows.experiments import subgoal_active as sx
from behaviorzoo.models import subgoal as sg

TOY = {"num_samples": 20, "num_warmup": 5, "num_chains": 1}
POOL = (1, 4, 7, 9)  # the first query and three more use up every candidate
LENGTH = 3


@pytest.fixture(scope="module")
def task():
    return tasks.random_subgoal_task(jax.random.PRNGKey(3), 15, locality=3)


@pytest.fixture(scope="module")
def runs(task):
    """Every strategy with one key.  Round q has the same data size in each, so with fit's
    process compilation cache only the first one compiles."""
    out = {}
    for s in STRATEGIES:
        out[s] = active_learning(
            jax.random.PRNGKey(0),
            sg.ddbnirl_s_model,
            task.mdp,
            task.expert,
            len(POOL) - 1,
            s,
            candidates_to_query=POOL,
            answer_length=LENGTH,
            fit_kwargs=TOY,
        )
    asked = []

    def expert(key, state):
        asked.append(state)
        return 1

    out["callable"] = active_learning(
        jax.random.PRNGKey(1),
        sg.ddbnirl_s_model,
        task.mdp,
        expert,
        1,
        "random",
        candidates_to_query=POOL,
        answer_length=LENGTH,
        fit_kwargs=TOY,
    )
    out["asked"] = asked
    return out


def _first_state(res):
    return int(np.asarray(res.demos.states)[0, 0])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_no_state_is_queried_twice(runs, strategy):
    res = runs[strategy]
    asked = [_first_state(res), *res.queried_states.tolist()]
    assert sorted(asked) == sorted(POOL)  # every candidate once: none twice
    assert np.isnan(res.max_entropy[-1])  # no candidate left after the last query
    assert np.all(np.isfinite(res.max_entropy[:-1]))


def test_strategies_share_the_start_the_fit_seeds_and_the_answers(runs):
    ref = runs["entropy"]
    ref_answers = {
        int(state): (ref.answer_states[q], ref.answer_actions[q])
        for q, state in enumerate(ref.queried_states)
    }
    first = ref.demos.num_trajectories
    for s in ("information", "random"):
        res = runs[s]
        # The same first query and answer, and the same seed for the first fit.
        np.testing.assert_array_equal(res.demos.states[0], ref.demos.states[0])
        np.testing.assert_array_equal(res.demos.actions[0], ref.demos.actions[0])
        assert res.errors[0] == ref.errors[0] and res.errors_unvisited[0] == ref.errors_unvisited[0]
        # The expert's answer at a state does not depend on when (or by whom) it was asked.
        assert res.demos.num_trajectories == first
        for q, state in enumerate(res.queried_states.tolist()):
            states, actions = ref_answers[state]
            np.testing.assert_array_equal(res.answer_states[q], states)
            np.testing.assert_array_equal(res.answer_actions[q], actions)
    # The strategies did not all ask in the same order (else the pairing test is empty).
    orders = {tuple(runs[s].queried_states.tolist()) for s in STRATEGIES}
    assert len(orders) > 1


def test_trajectory_answers_have_the_requested_length_and_are_moves_of_the_mdp(runs, task):
    T = np.asarray(task.mdp.to_dense())
    Q = len(POOL) - 1
    for s in STRATEGIES:
        res = runs[s]
        assert res.answer_states.shape == res.answer_actions.shape == (Q, LENGTH)
        np.testing.assert_array_equal(res.answer_states[:, 0], res.queried_states)
        np.testing.assert_array_equal(res.answer_actions[:, 0], res.answers)
        for st, at in zip(res.answer_states, res.answer_actions, strict=True):
            assert np.all(T[st[:-1], at[:-1], st[1:]] > 0)  # each move is possible
        # The demonstrations: the first query's answer, then one trajectory per query.
        assert res.demos.num_trajectories == Q + 1
        assert np.all(np.asarray(res.demos.lengths) == LENGTH)
        np.testing.assert_array_equal(np.asarray(res.demos.states)[1:], res.answer_states)
        assert res.errors.shape == res.errors_unvisited.shape == (Q + 1,)
        assert np.all((res.errors >= 0) & (res.errors <= 1))


def test_a_callable_expert_is_asked_along_the_answer_trajectory(runs):
    res, asked = runs["callable"], runs["asked"]
    assert len(asked) == 2 * LENGTH and asked[0] == _first_state(res)
    assert np.all(np.asarray(res.demos.actions)[np.asarray(res.demos.mask)] == 1)
    assert np.isnan(res.errors).all() and np.isnan(res.errors_unvisited).all()  # no truth


def test_a_round_0_posterior_from_a_paired_run_replaces_that_fit_and_no_other_is_taken(runs, task):
    """Paired strategies share round 0: a run given another strategy's round-0 posterior
    skips that fit and ends exactly where it would have; a posterior of another run (other
    key: other seed and data) or of other settings is refused before it is used."""
    first = runs["entropy"].initial_posterior
    ref = runs["random"]
    np.testing.assert_array_equal(
        ref.initial_posterior.assignments["partition"].values, first.assignments["partition"].values
    )

    def run(fit_kwargs=TOY, **kw):
        return active_learning(
            jax.random.PRNGKey(0),
            sg.ddbnirl_s_model,
            task.mdp,
            task.expert,
            len(POOL) - 1,
            "random",
            candidates_to_query=POOL,
            answer_length=LENGTH,
            fit_kwargs=fit_kwargs,
            **kw,
        )

    again = run(initial_posterior=first)
    assert again.initial_posterior is first
    for field in ("errors", "errors_unvisited", "max_entropy", "queried_states", "answers"):
        np.testing.assert_array_equal(getattr(again, field), getattr(ref, field))
    np.testing.assert_array_equal(
        again.idata.assignments["partition"].values, ref.idata.assignments["partition"].values
    )
    foreign = runs["callable"].initial_posterior  # key 1
    with pytest.raises(ValueError, match="initial_posterior: not the round-0 fit.*seed"):
        run(initial_posterior=foreign)
    with pytest.raises(ValueError, match="initial_posterior: .*chains x draws"):
        run(fit_kwargs={**TOY, "num_samples": 10}, initial_posterior=first)
    with pytest.raises(ValueError, match="initial_posterior: .*model_kwargs"):
        run(initial_posterior=first, self_weight=0.5)


def test_bad_arguments_name_the_argument(task):
    def run(*args, **kw):
        defaults = dict(candidates_to_query=None, fit_kwargs=TOY)
        args = args or (task.expert, 1)
        return active_learning(
            jax.random.PRNGKey(0), sg.ddbnirl_s_model, task.mdp, *args, **{**defaults, **kw}
        )

    with pytest.raises(ValueError, match="strategy: expected one of"):
        run(task.expert, 1, "x")
    with pytest.raises(ValueError, match="expert: expected a callable"):
        run(np.ones((3, 3)), 1)
    with pytest.raises(ValueError, match="num_queries: 3 queries and the first one need 4"):
        run(task.expert, 3, candidates_to_query=[0, 1, 2])
    with pytest.raises(ValueError, match="num_queries: expected an integer"):
        run(task.expert, 0)
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="answer_length: expected an integer >= 1"):
            run(answer_length=bad)
    for bad in ([0, 0, 1], [0, 15], [], [0.5]):
        with pytest.raises(ValueError, match="candidates_to_query: expected distinct"):
            run(candidates_to_query=bad)
    with pytest.raises(ValueError, match="initial: expected Trajectories"):
        run(initial=np.zeros((1, 3), int))
    for kw, match in (
        ({"environments": ("grid", "maze")}, "environments: unknown"),
        ({"answer_lengths": (1, 0)}, "answer_lengths: expected integers"),
        ({"num_queries": -2}, "num_queries: expected an integer"),
        ({"repetitions": 1.5}, "repetitions: expected an integer"),
    ):
        with pytest.raises(ValueError, match=match):
            sx.reproduce_subgoal_active("unused", **kw)
