"""EM policy recognition, MaxEnt and max-margin IRL, and the circular EMD."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import MDP, Trajectories, gridworld, sample_trajectories
from behaviorzoo.inference import baselines, planning
from behaviorzoo.inference.metrics import circular_emd, total_variation


def test_circular_emd_hand_values():
    A = 8
    e = np.eye(A)
    assert circular_emd(e[0], e[0]) == pytest.approx(0.0)
    assert circular_emd(e[0], e[1]) == pytest.approx(2 * np.pi / A)
    assert circular_emd(e[0], e[7]) == pytest.approx(2 * np.pi / A)  # wraps around
    assert circular_emd(e[0], e[4]) == pytest.approx(np.pi)
    half = 0.5 * (e[0] + e[2])
    assert circular_emd(half, e[1]) == pytest.approx(2 * np.pi / A)
    rng = np.random.default_rng(0)
    p, q = rng.dirichlet(np.ones(A), 5), rng.dirichlet(np.ones(A), 5)
    np.testing.assert_allclose(circular_emd(p, q), circular_emd(q, p))
    assert total_variation(e[0], e[1]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="equal shapes"):
        circular_emd(e[0], e[0][:4])


def test_expected_transitions_against_brute_force():
    rng = np.random.default_rng(1)
    S, Y, T = 3, 2, 4
    P = rng.dirichlet(np.ones(S), size=S)
    O = rng.dirichlet(np.ones(Y), size=S)
    p0 = rng.dirichlet(np.ones(S))
    y = np.array([0, 1, 1, 0])
    joint = np.zeros((S,) * T)
    for path in itertools.product(range(S), repeat=T):
        p = p0[path[0]] * O[path[0], y[0]]
        for t in range(1, T):
            p *= P[path[t - 1], path[t]] * O[path[t], y[t]]
        joint[path] = p
    want = np.zeros((S, S))
    for path in itertools.product(range(S), repeat=T):
        for t in range(T - 1):
            want[path[t], path[t + 1]] += joint[path]
    want /= joint.sum()
    counts, ll = baselines.expected_transitions(
        jnp.asarray(P), jnp.asarray(O[:, y].T), jnp.asarray(p0), jnp.ones(T, bool)
    )
    np.testing.assert_allclose(counts, want, rtol=1e-9)
    assert float(ll) == pytest.approx(np.log(joint.sum()))
    # A masked tail is ignored.
    counts3, _ = baselines.expected_transitions(
        jnp.asarray(P), jnp.asarray(O[:, y].T), jnp.asarray(p0), jnp.array([1, 1, 1, 0], bool)
    )
    np.testing.assert_allclose(counts3.sum(), 2.0)


def test_ml_em_recovers_a_deterministic_policy():
    mdp = gridworld(4, 4, actions=4, slip=0.2)
    mu = np.random.default_rng(0).integers(0, 4, 16)
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, jax.nn.one_hot(mu, 4), 60, 15)
    res = baselines.em_policy(jax.random.PRNGKey(1), demos.replace(actions=None), mdp)
    visited = np.bincount(np.asarray(demos.states[:, :-1]).ravel(), minlength=16) > 5
    assert np.mean(np.asarray(res.actions)[visited] == mu[visited]) > 0.9
    # EM's log-likelihood never decreases.
    assert np.all(np.diff(np.asarray(res.history), axis=1) > -1e-6)
    # Noisy observations: the identity plus 10% confusion with a random state.
    O = 0.9 * np.eye(16) + 0.1 / 16
    res_noisy = baselines.em_policy(jax.random.PRNGKey(1), demos, mdp, observation=O)
    assert np.mean(np.asarray(res_noisy.actions)[visited] == mu[visited]) > 0.8


def test_map_em_potts_prior_smooths():
    mdp = gridworld(5, 1, actions=4)
    demos = Trajectories(states=[[0, 1, 2]])  # east twice; states 3, 4 unvisited
    nb = np.array([[1, -1], [0, 2], [1, 3], [2, 4], [3, -1]])
    res = baselines.em_policy(jax.random.PRNGKey(0), demos, mdp, coupling=2.0, neighbours=nb)
    assert np.all(np.asarray(res.actions) == 1)  # all east: the prior fills unvisited states
    with pytest.raises(ValueError, match="neighbours"):
        baselines.em_policy(jax.random.PRNGKey(0), demos, mdp, coupling=1.0)


def test_map_em_carries_the_data_into_unvisited_regions_and_ranks_by_posterior():
    """A 6 x 1 corridor walked east at its west end only: the unvisited east half copies the
    data through ICM (visited states first, then outwards) for every restart; before, ICM kept
    the random start there whenever two unvisited neighbours agreed with each other."""
    mdp = gridworld(8, 1, actions=4)
    demos = Trajectories(states=[[0, 1, 2, 3]] * 3)
    nb = np.array([[i - 1 if i > 0 else -1, i + 1 if i < 7 else -1] for i in range(8)])
    for seed in range(5):
        res = baselines.em_policy(
            jax.random.PRNGKey(seed), demos, mdp, coupling=1.0, neighbours=nb, num_restarts=3
        )
        assert np.all(np.asarray(res.actions) == 1), res.actions
    # The best restart is the best by the MAP objective (likelihood + log prior).
    ll = float(res.log_likelihood)
    agree = 7  # all 7 neighbour pairs agree
    assert float(res.log_objective) == pytest.approx(ll + 1.0 * agree, rel=1e-6)


def test_maxent_irl_explains_goal_directed_behaviour():
    mdp = gridworld(5, 5, actions=5, slip=0.1)
    reward = np.zeros(25)
    reward[24] = 1.0
    _, Q = planning.soft_value_iteration(mdp, reward * 5, 0.9, temperature=1.0)
    expert = jax.nn.softmax(Q, -1)
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, expert, 40, 12)
    res = baselines.maxent_irl(demos.replace(actions=None), mdp, num_steps=300)
    assert int(jnp.argmax(res.reward)) == 24
    assert float(res.history[-1]) < float(res.history[0])
    tv = total_variation(np.asarray(res.policy), np.asarray(expert)).mean()
    assert tv < total_variation(np.full((25, 5), 0.2), np.asarray(expert)).mean()


def test_maxent_irl_takes_integer_features_and_reuses_its_program():
    """Integer features give float weights (as float features do), and a second data set of
    the same shapes gives the same result as a fresh fit of it (the compiled loop takes the
    data as arguments, nothing of the first data set stays in it)."""
    mdp = gridworld(3, 3, actions=5, slip=0.1)
    coords = np.stack(np.divmod(np.arange(9), 3), -1).astype(np.int32)
    pi = np.full((9, 5), 0.2)
    d1, d2 = (sample_trajectories(jax.random.PRNGKey(k), mdp, pi, 4, 5) for k in (1, 2))
    r_int = baselines.maxent_irl(d1, mdp, features=coords, num_steps=20)
    r_float = baselines.maxent_irl(d1, mdp, features=coords.astype(np.float32), num_steps=20)
    assert jnp.issubdtype(r_int.weights.dtype, jnp.floating)
    np.testing.assert_allclose(r_int.policy, r_float.policy, rtol=1e-6, atol=1e-7)
    r2 = baselines.maxent_irl(d2, mdp, num_steps=20)
    assert not np.allclose(r2.policy, baselines.maxent_irl(d1, mdp, num_steps=20).policy)
    np.testing.assert_array_equal(r2.policy, baselines.maxent_irl(d2, mdp, num_steps=20).policy)


def test_maxent_irl_scores_observed_actions():
    """With the actions observed the likelihood is that of the actions: on a slippery grid
    (half the moves go astray, so moves say little about the chosen action) the fitted policy
    is closer to the expert than the state-only fit on the same data."""
    mdp = gridworld(4, 4, actions=5, slip=0.5)
    reward = np.zeros(16)
    reward[15] = 1.0
    _, Q = planning.soft_value_iteration(mdp, reward * 5, 0.9, temperature=1.0)
    expert = np.asarray(jax.nn.softmax(Q, -1))

    def error(d, **kw):
        pi = np.asarray(baselines.maxent_irl(d, mdp, num_steps=300, **kw).policy)
        return total_variation(pi, expert).mean()

    with_actions, state_only = [], []
    for seed in range(3):
        demos = sample_trajectories(jax.random.PRNGKey(seed), mdp, expert, 15, 8)
        with_actions.append(error(demos))
        state_only.append(error(demos, use_actions=False))
    assert state_only[-1] == pytest.approx(error(demos.replace(actions=None)), abs=1e-6)
    # measured (float64): 0.130, 0.099, 0.117 with actions; 0.157, 0.166, 0.175 state-only
    assert all(a < s for a, s in zip(with_actions, state_only, strict=True))
    assert np.mean(with_actions) < 0.85 * np.mean(state_only), (with_actions, state_only)


def test_max_margin_irl_matches_expert_features():
    mdp = gridworld(5, 5, actions=5)
    reward = np.zeros(25)
    reward[12] = 1.0
    _, Q = planning.value_iteration(mdp, reward, 0.9)
    expert = jax.nn.one_hot(jnp.argmax(Q, -1), 5)
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, expert, 30, 10)
    res = baselines.max_margin_irl(demos, mdp)
    assert float(res.history[-1]) < float(res.history[0])
    # The learned greedy policy walks to the same goal from the demonstrated starts.
    occ = planning.state_occupancy(mdp, res.policy, 10, initial=jnp.full(25, 1 / 25))
    assert int(jnp.argmax(occ)) == 12


def test_baseline_bad_input():
    mdp = gridworld(2, 2)
    with pytest.raises(ValueError, match="mdp"):
        baselines.maxent_irl(Trajectories(states=[[0, 1]]), "grid")
    with pytest.raises(ValueError, match="demos.states"):
        baselines.max_margin_irl(Trajectories(states=[[0, 9]]), mdp)
    with pytest.raises(ValueError, match="features"):
        baselines.maxent_irl(Trajectories(states=[[0, 1]]), mdp, features=np.ones((3, 2)))
    with pytest.raises(ValueError, match="coupling"):
        baselines.em_policy(
            jax.random.PRNGKey(0), Trajectories(states=[[0, 1]]), mdp, coupling=-1.0
        )
    T = np.full((2, 1, 2), 0.5)
    baselines.em_policy(jax.random.PRNGKey(0), Trajectories(states=[[0, 1]]), MDP(transitions=T))
