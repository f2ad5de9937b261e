"""Environments and simulators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from stats_helpers import chi_square_pvalue

from behaviorzoo.datasets import (
    circular_continuous_expert,
    circular_grid_expert,
    circular_task_continuous,
    circular_task_grid,
    gridworld,
    random_mdp,
    sample_trajectories,
)


def test_gridworld_moves_walls_and_slip():
    T = np.asarray(gridworld(3, 2, actions=4).to_dense())
    # State 0 is (0, 0): N -> (0, 1) = 3, E -> 1, S and W bump into walls.
    assert T[0, 0, 3] == 1 and T[0, 1, 1] == 1 and T[0, 2, 0] == 1 and T[0, 3, 0] == 1
    slip = np.asarray(gridworld(3, 2, actions=8, slip=0.4).to_dense())
    np.testing.assert_allclose(slip.sum(-1), 1.0)
    # From (1, 0), E reaches (2, 0) w.p. 0.6 + 0.4/8; SE, S, SW bump (stay) w.p. 3 * 0.05.
    assert slip[1, 2, 2] == pytest.approx(0.65)
    assert slip[1, 2, 1] == pytest.approx(0.15)
    stay = np.asarray(gridworld(2, 2, actions=5).to_dense())
    assert np.all(stay[np.arange(4), 4, np.arange(4)] == 1)
    with pytest.raises(ValueError, match="actions"):
        gridworld(2, 2, actions=6)
    with pytest.raises(ValueError, match="slip"):
        gridworld(2, 2, slip=1.5)


def test_random_mdp_structure():
    mdp = random_mdp(jax.random.PRNGKey(0), 50, 4, (3, 5))
    succ, probs = np.asarray(mdp.successors), np.asarray(mdp.probs)
    assert succ.shape == (50, 4, 5)
    active = (probs > 0).sum(-1)
    assert active.min() >= 3 and active.max() <= 5
    for s in range(50):
        for a in range(4):
            assert len(set(succ[s, a])) == 5  # distinct successor slots
    # Every state is an equally likely successor: a loose uniformity check.
    hits = np.bincount(succ.ravel(), minlength=50)
    assert chi_square_pvalue(hits, np.full(50, 1 / 50)) > 1e-3
    again = random_mdp(jax.random.PRNGKey(0), 50, 4, (3, 5))
    np.testing.assert_array_equal(again.successors, mdp.successors)


def test_random_mdp_with_locality():
    """Successors within r ring steps, distinct, valid; hitting times grow with ring distance
    (unlike the expander family)."""
    from behaviorzoo.inference.planning import hitting_time_distance

    mdp = random_mdp(jax.random.PRNGKey(0), 60, 4, (3, 5), locality=3)
    succ = np.asarray(mdp.successors)
    ring = (succ - np.arange(60)[:, None, None] + 30) % 60 - 30
    assert np.abs(ring).max() <= 3 and mdp.coords.shape == (60, 2)
    assert all(len(set(succ[s, a])) == 5 for s in range(60) for a in range(4))
    d = np.asarray(hitting_time_distance(mdp))
    near, far = (
        d[np.arange(60), (np.arange(60) + 1) % 60],
        d[np.arange(60), (np.arange(60) + 30) % 60],
    )
    assert np.median(far) > 3 * np.median(near)
    again = random_mdp(jax.random.PRNGKey(0), 60, 4, (3, 5), locality=3)
    np.testing.assert_array_equal(again.successors, mdp.successors)
    for bad in (0, 1, 40, True):  # r = 1 allows only 3 < 5 distinct successors
        with pytest.raises(ValueError, match="locality"):
            random_mdp(jax.random.PRNGKey(0), 60, 4, (3, 5), locality=bad)


def test_circular_task_grid_matches_specification():
    mdp = circular_task_grid()
    assert (mdp.num_states, mdp.num_actions) == (441, 8)
    T = np.asarray(mdp.transitions)
    np.testing.assert_allclose(T.sum(-1), 1.0, atol=1e-12)
    xy = np.asarray(mdp.coords)
    centre = int(np.flatnonzero((xy == 0).all(1))[0])
    # Far from the border the mean displacement of action N is close to the unit vector
    # (the Gaussian is discretised on the grid, so it is not exact).
    disp = np.asarray(mdp.action_displacement())
    np.testing.assert_allclose(disp[centre, 0], [0.0, 1.0], atol=2e-3)
    # In a corner, mass that falls outside is moved to the border, so the corner keeps a lot.
    corner = int(np.flatnonzero((xy == [-10, -10]).all(1))[0])
    assert T[corner, 4, corner] > 0.25  # action S pushes into the corner
    pi = np.asarray(circular_grid_expert(mdp))
    np.testing.assert_allclose(pi.sum(-1), 1.0)
    east = int(np.flatnonzero((xy == [5, 0]).all(1))[0])
    assert pi[east].argmax() == 0  # at (5, 0) the counter-clockwise tangent points north
    np.testing.assert_allclose(pi[centre], 1 / 8)


def test_sample_trajectories_frequencies_follow_policy_and_dynamics():
    mdp = gridworld(3, 3, actions=4, slip=0.2)
    rng = np.random.default_rng(0)
    policy = rng.dirichlet(np.ones(4), size=9)
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, jnp.asarray(policy), 400, 12)
    assert demos.states.shape == (400, 12) and demos.actions.shape == (400, 12)
    states, actions = np.asarray(demos.states), np.asarray(demos.actions)
    s = 4
    counts = np.bincount(actions[states == s], minlength=4)
    assert chi_square_pvalue(counts, policy[s]) > 1e-3
    T = np.asarray(mdp.to_dense())
    sel = (states[:, :-1] == s) & (actions[:, :-1] == 1)
    nxt = np.bincount(states[:, 1:][sel], minlength=9)
    assert chi_square_pvalue(nxt, T[s, 1]) > 1e-3
    same = sample_trajectories(jax.random.PRNGKey(0), mdp, jnp.asarray(policy), 400, 12)
    np.testing.assert_array_equal(same.states, demos.states)
    fixed = sample_trajectories(
        jax.random.PRNGKey(1), mdp, jnp.asarray(policy), 3, 2, initial=jnp.array([0, 4, 8])
    )
    np.testing.assert_array_equal(fixed.states[:, 0], [0, 4, 8])


def test_continuous_circular_task_rollouts():
    env = circular_task_continuous()
    assert env.num_actions == 16
    expert = circular_continuous_expert(env)
    demos = sample_trajectories(jax.random.PRNGKey(0), env, expert, 200, 10)
    assert demos.states.shape == (200, 10, 2) and demos.is_continuous
    x = np.asarray(demos.states)
    # Counter-clockwise: the angular momentum x * dy - y * dx is positive on average.
    d = np.diff(x, axis=1)
    ang = x[:, :-1, 0] * d[..., 1] - x[:, :-1, 1] * d[..., 0]
    assert ang.mean() > 0.5
    # Step noise: residuals from the chosen action's mean have sd σ = 0.3.
    a = np.asarray(demos.actions)[:, :-1]
    resid = d - np.asarray(env.directions)[a]
    assert np.std(resid) == pytest.approx(0.3, rel=0.05)
    lp = env.log_density(jnp.zeros(2), 0, jnp.array([0.0, 1.0]))
    assert float(lp) == pytest.approx(-2 * np.log(0.3) - np.log(2 * np.pi), rel=1e-6)


def test_sample_trajectories_bad_input():
    mdp = gridworld(2, 2)
    with pytest.raises(ValueError, match="policy"):
        sample_trajectories(jax.random.PRNGKey(0), mdp, jnp.ones((4, 3)) / 3, 2, 3)
    with pytest.raises(ValueError, match="num_trajectories"):
        sample_trajectories(jax.random.PRNGKey(0), mdp, jnp.ones((4, 4)) / 4, 0, 3)
    with pytest.raises(ValueError, match="initial"):
        sample_trajectories(
            jax.random.PRNGKey(0), mdp, jnp.ones((4, 4)) / 4, 2, 3, initial=jnp.array([0, 9])
        )
