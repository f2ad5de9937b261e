"""MDP and Trajectories: construction, validation, pytree behaviour."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import MDP, MISSING_ACTION, Trajectories, gridworld


def test_mdp_dense_and_sparse_agree():
    sparse = gridworld(3, 2, actions=5, slip=0.3)
    dense = MDP(transitions=np.asarray(sparse.to_dense()), coords=sparse.coords)
    assert (
        (dense.num_states, dense.num_actions) == (sparse.num_states, sparse.num_actions) == (6, 5)
    )
    assert sparse.is_sparse and not dense.is_sparse
    s, a, n = jnp.array([0, 4, 5]), jnp.array([1, 2, 4]), jnp.array([1, 1, 5])
    np.testing.assert_allclose(sparse.transition_prob(s, a, n), dense.transition_prob(s, a, n))
    v = jnp.arange(6.0)
    np.testing.assert_allclose(sparse.expected_next(v), dense.expected_next(v), atol=1e-12)
    np.testing.assert_allclose(
        sparse.action_displacement(), dense.action_displacement(), atol=1e-12
    )


def test_mdp_is_a_pytree_and_unflattening_skips_validation():
    mdp = gridworld(2, 2)
    leaves = jax.tree_util.tree_leaves(mdp)
    assert len(leaves) == 4  # successors, probs, initial, coords
    out = jax.jit(lambda m: m.expected_next(jnp.ones(4)))(mdp)
    np.testing.assert_allclose(out, 1.0)
    doubled = jax.tree_util.tree_map(lambda x: x * 2, mdp)  # would fail validation
    assert float(doubled.probs.sum(-1).max()) == pytest.approx(2.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({}, "either `transitions`"),
        ({"transitions": np.ones((2, 1, 3)) / 3}, r"shape \[S, A, S\]"),
        ({"transitions": np.array([[[0.5, 0.4]], [[0.0, 1.0]]])}, "sum to 1"),
        ({"transitions": np.array([[[1.5, -0.5]], [[0.0, 1.0]]])}, "non-negative"),
        ({"transitions": np.array([[[np.nan, 1.0]], [[0.0, 1.0]]])}, "NaN"),
        (
            {"successors": np.array([[[0, 2]], [[1, 1]]]), "probs": np.full((2, 1, 2), 0.5)},
            r"\[0, 2\)",
        ),
        ({"successors": np.zeros((2, 1, 2), int), "probs": np.ones((2, 1, 3))}, "equal shapes"),
        ({"successors": np.zeros((2, 1, 1), int)}, "both"),
        ({"transitions": np.eye(2)[:, None, :], "initial": [0.2, 0.2]}, "initial"),
        ({"transitions": np.eye(2)[:, None, :], "coords": [[0.0], [np.nan]]}, "coords"),
    ],
)
def test_mdp_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MDP(**kwargs)


def test_trajectories_basic_and_ragged():
    demos = Trajectories.from_sequences([[0, 1, 2], [3]], actions=[[1, 0, 1], [2]])
    assert demos.num_trajectories == 2 and demos.max_length == 3
    np.testing.assert_array_equal(demos.mask, [[1, 1, 1], [1, 0, 0]])
    np.testing.assert_array_equal(demos.actions[1], [2, MISSING_ACTION, MISSING_ACTION])
    assert demos.num_steps == 4 and not demos.is_continuous
    cont = Trajectories(states=np.zeros((2, 3, 2)))
    assert cont.is_continuous
    leaves = jax.tree_util.tree_leaves(demos)
    assert len(leaves) == 3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"states": [[0, 1, 2], [0, 1]]}, "different lengths"),
        ({"states": [[0.5, 1.0]]}, r"expected integer state indices, found 0.5 at step"),
        ({"states": np.array([[[0.0, np.nan]]])}, "NaN"),
        ({"states": np.zeros((0, 3), int)}, "at least one step"),
        ({"states": [[0, 1]], "mask": [[False, False]]}, "empty"),
        ({"states": [[0, 1]], "mask": [[False, True]]}, "prefix"),
        ({"states": [[0, -1]]}, ">= 0"),
        ({"states": [[0, 1]], "actions": [[0]]}, r"actions: expected shape"),
        ({"states": [[0, 1]], "actions": [[0, -3]]}, r"actions: expected action indices >= 0"),
        ({"states": [[0, 1]], "mask": [[1, 1, 1]]}, "mask: expected shape"),
    ],
)
def test_trajectories_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Trajectories(**kwargs)


def test_validate_for_mdp():
    mdp = gridworld(2, 2)
    Trajectories(states=[[0, 3]]).validate_for(mdp)
    with pytest.raises(ValueError, match=r"demos.states: expected indices in \[0, 4\), found 4"):
        Trajectories(states=[[0, 4]]).validate_for(mdp)
    with pytest.raises(ValueError, match=r"demos.actions: expected indices in \[0, 4\), found 7"):
        Trajectories(states=[[0, 1]], actions=[[7, 0]]).validate_for(mdp)
    with pytest.raises(ValueError, match="continuous-state"):
        Trajectories(states=np.zeros((1, 2, 2))).validate_for(mdp)


def _ragged_demos():
    """Five trajectories of lengths 3, 1, 2, 3, 1 with some actions missing."""
    states = [[0, 1, 2], [3], [2, 1], [1, 1, 0], [2]]
    actions = [[1, 0, MISSING_ACTION], [2], [3, 0], [0, 1, 2], [MISSING_ACTION]]
    return Trajectories.from_sequences(states, actions=actions)


@pytest.mark.parametrize(
    "index, rows",
    [
        (1, [1]),
        (-1, [4]),
        (np.int64(3), [3]),
        (slice(2, 5), [2, 3, 4]),
        (slice(None, None, -2), [4, 2, 0]),
        ([0, 3], [0, 3]),
        ([3, 3, 0], [3, 3, 0]),
        (np.array([4, -5]), [4, 0]),
        ([True, False, True, False, True], [0, 2, 4]),
        (np.array([False, True, False, True, False]), [1, 3]),
    ],
)
def test_trajectories_index_by_trajectory(index, rows):
    """Every field follows the selected rows, exactly as NumPy indexes the first axis."""
    demos = _ragged_demos()
    assert len(demos) == 5
    picked = demos[index]
    assert isinstance(picked, Trajectories) and len(picked) == len(rows)
    assert picked.max_length == demos.max_length
    for field in ("states", "actions", "mask"):
        got, full = getattr(picked, field), getattr(demos, field)
        np.testing.assert_array_equal(got, np.asarray(full)[rows], err_msg=field)
        assert got.dtype == full.dtype and isinstance(got, jax.Array), field
    expected_steps = int(np.asarray(demos.lengths)[rows].sum())
    assert picked.num_steps == expected_steps


def test_trajectories_index_keeps_continuous_states_and_absent_actions():
    states = np.arange(3 * 2 * 2, dtype=float).reshape(3, 2, 2)
    demos = Trajectories(states=states, mask=[[1, 1], [1, 0], [1, 1]])
    one = demos[1]
    assert one.is_continuous and one.actions is None and len(one) == 1
    np.testing.assert_array_equal(one.states, [[[4.0, 5.0], [0.0, 0.0]]])
    np.testing.assert_array_equal(one.mask, [[True, False]])
    # the sequence protocol: iteration gives one-trajectory batches and stops at the end
    assert [t.num_steps for t in demos] == [2, 1, 2]
    # a selection is an ordinary pytree that jit accepts
    total = jax.jit(lambda d: d.states.sum())(demos[[0, 2]])
    assert float(total) == states[[0, 2]].sum()


@pytest.mark.parametrize(
    "index, error, match",
    [
        (5, IndexError, "index: trajectory 5 is out of range for 5 trajectories"),
        (-6, IndexError, "trajectory -6 is out of range"),
        ([0, 9], IndexError, "trajectory 9 is out of range"),
        ([True, False], IndexError, r"boolean mask must have shape \(5,\).*got shape \(2,\)"),
        (slice(3, 3), ValueError, "selects no trajectory of the 5"),
        ([], ValueError, "selects no trajectory"),
        ([False] * 5, ValueError, "selects no trajectory"),
        ((0, 1), TypeError, "selected by row only"),
        (1.5, TypeError, "got 1.5"),
        ([[0, 1]], TypeError, "expected an integer, a slice"),
        ("a", TypeError, "index: expected"),
    ],
)
def test_trajectories_bad_index(index, error, match):
    with pytest.raises(error, match=match):
        _ragged_demos()[index]


def test_trajectories_index_refuses_a_selection_without_steps():
    demos = Trajectories(states=[[0, 1], [2, 3]], mask=[[True, True], [False, False]])
    assert demos[0].num_steps == 2
    with pytest.raises(ValueError, match=r"index: the trajectories \[1\] have no valid step"):
        demos[1]
