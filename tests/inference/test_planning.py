"""Planning: hand-derived values, a plain-NumPy oracle, limits, gradients, trace counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import MDP, gridworld, random_mdp
from behaviorzoo.inference import planning


def chain_mdp(sparse=False):
    """3-state chain 0 - 1 - 2, actions left/right, deterministic (walls keep the agent)."""
    T = np.zeros((3, 2, 3))
    for s in range(3):
        T[s, 0, max(s - 1, 0)] = 1.0
        T[s, 1, min(s + 1, 2)] = 1.0
    if not sparse:
        return MDP(transitions=T)
    succ = np.argmax(T, axis=-1)[..., None]
    return MDP(successors=succ, probs=np.ones_like(succ, float))


def random_dense(rng, S=7, A=3):
    T = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))
    return MDP(transitions=T)


def numpy_value_iteration(T, R, gamma, n, soft=None):
    """Plain-NumPy oracle: ``n`` backups, R of shape [S, A]."""
    V = np.zeros(T.shape[0])
    for _ in range(n):
        Q = R + gamma * np.einsum("sak,k->sa", T, V)
        if soft is None:
            V = Q.max(1)
        else:
            m = Q.max(1, keepdims=True)
            V = (m + soft * np.log(np.exp((Q - m) / soft).sum(1, keepdims=True)))[:, 0]
    return V, R + gamma * np.einsum("sak,k->sa", T, V)


@pytest.mark.parametrize("sparse", [False, True])
def test_value_iteration_hand_derived_chain(sparse):
    # Reward 1 in state 2 (collected at every visit), γ = 0.5:
    # V(2) = 1 + γ V(2) = 2, V(1) = γ V(2) = 1, V(0) = γ V(1) = 0.5.
    mdp = chain_mdp(sparse)
    V, Q = planning.value_iteration(mdp, jnp.array([0.0, 0.0, 1.0]), 0.5, tol=1e-12)
    np.testing.assert_allclose(V, [0.5, 1.0, 2.0], atol=1e-10)
    np.testing.assert_allclose(Q, [[0.25, 0.5], [0.25, 1.0], [1.5, 2.0]], atol=1e-10)


def test_soft_value_iteration_hand_derived_chain():
    # With τ = 1 and γ = 0.5, V = logsumexp over the two successors' values.  Solve the
    # three fixed-point equations by hand-derived substitution and compare.
    mdp = chain_mdp()
    R = jnp.array([0.0, 0.0, 1.0])
    V, Q = planning.soft_value_iteration(mdp, R, 0.5, temperature=1.0, num_iterations=200)
    V = np.asarray(V)
    lse = np.logaddexp
    np.testing.assert_allclose(V[0], lse(0.5 * V[0], 0.5 * V[1]), atol=1e-10)
    np.testing.assert_allclose(V[1], lse(0.5 * V[0], 0.5 * V[2]), atol=1e-10)
    np.testing.assert_allclose(V[2], 1.0 + lse(0.5 * V[1], 0.5 * V[2]), atol=1e-10)
    # Soft values exceed hard ones by at most τ log A / (1 − γ).
    V_hard, _ = planning.value_iteration(mdp, R, 0.5)
    assert np.all(V >= V_hard - 1e-12)
    assert np.all(V - V_hard <= np.log(2) / 0.5 + 1e-12)


@pytest.mark.parametrize("reward_shape", ["s", "sa"])
def test_against_numpy_oracle_dense_and_sparse(rng, reward_shape):
    S, A, K = 9, 3, 4
    mdp_sparse = random_mdp(jax.random.PRNGKey(3), S, A, K)
    mdp_dense = MDP(transitions=np.asarray(mdp_sparse.to_dense()))
    T = np.asarray(mdp_dense.transitions)
    R = rng.normal(size=(S,) if reward_shape == "s" else (S, A))
    R_sa = R[:, None] * np.ones((1, A)) if R.ndim == 1 else R
    for soft in (None, 0.7):
        want_V, want_Q = numpy_value_iteration(T, R_sa, 0.8, 60, soft)
        for mdp in (mdp_dense, mdp_sparse):
            if soft is None:
                V, Q = planning.value_iteration(mdp, R, 0.8, num_iterations=60)
            else:
                V, Q = planning.soft_value_iteration(
                    mdp, R, 0.8, temperature=soft, num_iterations=60
                )
            np.testing.assert_allclose(V, want_V, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(Q, want_Q, rtol=1e-10, atol=1e-10)


def test_sparse_to_dense_equals_gridworld_dense():
    mdp = gridworld(4, 3, actions=5, slip=0.2)
    dense = MDP(transitions=np.asarray(mdp.to_dense()))
    R = jnp.linspace(-1, 1, 12)
    np.testing.assert_allclose(
        planning.value_iteration(mdp, R, 0.9)[1],
        planning.value_iteration(dense, R, 0.9)[1],
        atol=1e-9,
    )


def test_soft_tends_to_hard_as_temperature_vanishes(rng):
    mdp = random_dense(rng)
    R = rng.normal(size=7)
    V_hard, Q_hard = planning.value_iteration(mdp, R, 0.9, num_iterations=300)
    errors = []
    for tau in (1e-1, 1e-2, 1e-3):
        V, Q = planning.soft_value_iteration(mdp, R, 0.9, temperature=tau, num_iterations=300)
        errors.append(float(jnp.max(jnp.abs(V - V_hard))))
        # The soft maximum exceeds the hard one by at most τ log A per backup.
        assert errors[-1] <= tau * np.log(3) / (1 - 0.9) + 1e-9
    assert errors[-1] < 1e-2 and errors[0] > errors[1] > errors[2]


def test_gradient_of_soft_value_iteration_matches_finite_differences(rng):
    mdp = random_dense(rng, S=6, A=3)
    R = jnp.asarray(rng.normal(size=6))
    w = jnp.asarray(rng.normal(size=6))

    def objective(r):
        V, Q = planning.soft_value_iteration(mdp, r, 0.85, temperature=0.5, num_iterations=150)
        return jnp.dot(w, V) + jnp.sum(jax.nn.log_softmax(Q / 0.5)[:, 0])

    grad = jax.grad(objective)(R)
    eps = 1e-6
    fd = np.array(
        [(objective(R.at[i].add(eps)) - objective(R.at[i].add(-eps))) / (2 * eps) for i in range(6)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)
    # The same for a state-action reward and for the temperature.
    R_sa = jnp.asarray(rng.normal(size=(6, 3)))
    g_sa = jax.grad(
        lambda r: planning.soft_value_iteration(mdp, r, 0.85, num_iterations=100)[0].sum()
    )(R_sa)
    fd_00 = (
        planning.soft_value_iteration(mdp, R_sa.at[0, 0].add(eps), 0.85, num_iterations=100)[
            0
        ].sum()
        - planning.soft_value_iteration(mdp, R_sa.at[0, 0].add(-eps), 0.85, num_iterations=100)[
            0
        ].sum()
    ) / (2 * eps)
    np.testing.assert_allclose(g_sa[0, 0], fd_00, rtol=1e-6)


def test_gradient_path_has_no_while_loop(rng):
    mdp = random_dense(rng)
    jaxpr = jax.make_jaxpr(
        jax.grad(lambda r: planning.soft_value_iteration(mdp, r, 0.9, num_iterations=10)[0].sum())
    )(jnp.zeros(7))
    assert "while" not in str(jaxpr)


def test_normalized_q_range_ties_and_affine_invariance(rng):
    mdp = random_dense(rng, S=8, A=4)
    for _ in range(5):
        R = rng.normal(size=8)
        x, y = rng.uniform(0.1, 10), rng.normal() * 5
        _, Q = planning.value_iteration(mdp, R, 0.9, tol=1e-13)
        _, Q2 = planning.value_iteration(mdp, x * R + y, 0.9, tol=1e-13)
        # Q*(xR + y) = x Q*(R) + y / (1 − γ).
        np.testing.assert_allclose(Q2, x * Q + y / (1 - 0.9), rtol=1e-9, atol=1e-9)
        Qn, Qn2 = planning.normalized_q(Q), planning.normalized_q(Q2)
        assert float(Qn.min()) >= 0.0 and float(Qn.max()) <= 1.0
        np.testing.assert_allclose(Qn.max(-1), 1.0)
        np.testing.assert_allclose(Qn.min(-1), 0.0)
        np.testing.assert_allclose(Qn, Qn2, atol=1e-7)
    tied = jnp.array([[2.0, 2.0, 2.0], [0.0, 1.0, 3.0]])
    out = planning.normalized_q(tied)
    np.testing.assert_allclose(out, [[0, 0, 0], [0, 1 / 3, 1]])
    np.testing.assert_allclose(planning.boltzmann_policy(out, 5.0)[0], [1 / 3] * 3)
    assert np.all(np.isfinite(jax.grad(lambda q: planning.normalized_q(q).sum())(tied)))


def test_policy_evaluation_against_linear_solve(rng):
    mdp = random_dense(rng)
    pi = rng.dirichlet(np.ones(3), size=7)
    R = rng.normal(size=(7, 3))
    T = np.asarray(mdp.transitions)
    T_pi = np.einsum("sa,sak->sk", pi, T)
    want = np.linalg.solve(np.eye(7) - 0.9 * T_pi, (pi * R).sum(1))
    V, _ = planning.policy_evaluation(mdp, jnp.asarray(pi), R, 0.9)
    np.testing.assert_allclose(V, want, rtol=1e-10)
    sparse = random_mdp(jax.random.PRNGKey(0), 7, 3, 2)
    T = np.asarray(sparse.to_dense())
    want = np.linalg.solve(np.eye(7) - 0.9 * np.einsum("sa,sak->sk", pi, T), (pi * R).sum(1))
    V, _ = planning.policy_evaluation(sparse, jnp.asarray(pi), R, 0.9, tol=1e-13)
    np.testing.assert_allclose(V, want, rtol=1e-9)


def test_state_occupancy_against_numpy(rng):
    for mdp in (random_dense(rng), random_mdp(jax.random.PRNGKey(1), 7, 3, 3)):
        T = np.asarray(mdp.to_dense())
        pi = rng.dirichlet(np.ones(3), size=(5, 7))
        d = np.asarray(mdp.initial)
        want = np.zeros(7)
        for t in range(5):
            want += 0.9**t * d
            d = np.einsum("s,sa,sak->k", d, pi[t], T)
        got = planning.state_occupancy(mdp, jnp.asarray(pi), 5, discount=0.9)
        np.testing.assert_allclose(got, want, rtol=1e-10)
        stationary = planning.state_occupancy(mdp, jnp.asarray(pi[0]), 4)
        np.testing.assert_allclose(stationary.sum(), 4.0)


def test_finite_horizon_against_numpy(rng):
    mdp = random_dense(rng)
    T = np.asarray(mdp.transitions)
    R = rng.normal(size=7)
    V_t, Q_t = planning.finite_horizon_value_iteration(mdp, R, 4, 0.95)
    V = np.zeros(7)
    for t in reversed(range(4)):
        Q = R[:, None] + 0.95 * np.einsum("sak,k->sa", T, V)
        np.testing.assert_allclose(Q_t[t], Q, rtol=1e-12)
        V = Q.max(1)
        np.testing.assert_allclose(V_t[t], V, rtol=1e-12)
    np.testing.assert_allclose(V_t[4], 0.0)
    V_soft, _ = planning.finite_horizon_value_iteration(mdp, R, 4, 0.95, temperature=0.3)
    assert np.all(np.asarray(V_soft) >= np.asarray(V_t) - 1e-12)


def test_subgoal_q_values_batched_equals_single_solves():
    mdp = gridworld(4, 3, actions=4, slip=0.1)
    Q_all = planning.subgoal_q_values(mdp, discount=0.9)
    assert Q_all.shape == (12, 12, 4)
    for g in (0, 5, 11):
        _, Q = planning.value_iteration(mdp, jax.nn.one_hot(g, 12), 0.9)
        np.testing.assert_allclose(Q_all[g], Q, atol=1e-7)
    Q_soft = planning.subgoal_q_values(mdp, jnp.array([2, 7]), 0.9, soft=True, temperature=0.5)
    _, Q7 = planning.soft_value_iteration(mdp, jax.nn.one_hot(7, 12), 0.9, temperature=0.5)
    np.testing.assert_allclose(Q_soft[1], Q7, atol=1e-9)


def test_hitting_time_distance_deterministic_grid_is_shortest_path():
    mdp = gridworld(4, 3, actions=4)
    D = np.asarray(planning.hitting_time_distance(mdp, symmetric=False))
    xy = np.asarray(mdp.coords)
    manhattan = np.abs(xy[:, None, :] - xy[None, :, :]).sum(-1)
    np.testing.assert_allclose(D, manhattan, atol=1e-9)


def test_hitting_time_distance_stochastic_and_unreachable():
    # 0 -> 1 with probability p per step (else stay); 1 -> 1 only; 2 isolated (absorbing).
    p = 0.25
    T = np.zeros((3, 1, 3))
    T[0, 0, 0], T[0, 0, 1] = 1 - p, p
    T[1, 0, 1] = 1.0
    T[2, 0, 2] = 1.0
    D = np.asarray(planning.hitting_time_distance(MDP(transitions=T), symmetric=False))
    assert D[0, 1] == pytest.approx(1 / p, rel=1e-5)  # geometric waiting time
    assert np.isinf(D[1, 0]) and np.isinf(D[0, 2]) and np.isinf(D[2, 0])
    assert not np.any(np.isnan(D))
    sym = np.asarray(planning.hitting_time_distance(MDP(transitions=T)))
    assert np.isinf(sym[0, 1]) and sym[0, 0] == 0.0
    # A trap: from 0, the only action reaches 1 w.p. 1/2, else the dead end 2.
    T = np.zeros((3, 1, 3))
    T[0, 0, 1] = T[0, 0, 2] = 0.5
    T[1, 0, 1] = T[2, 0, 2] = 1.0
    D = np.asarray(planning.hitting_time_distance(MDP(transitions=T), symmetric=False))
    assert np.isinf(D[0, 1]) and np.isinf(D[0, 2])


def test_soft_value_iteration_traces_backup_once(monkeypatch):
    mdp = gridworld(13, 1)  # a size no other test uses, so nothing is cached yet
    count = {"n": 0}
    original = planning.q_from_values

    def counting(*args):
        count["n"] += 1
        return original(*args)

    monkeypatch.setattr(planning, "q_from_values", counting)
    planning.soft_value_iteration(mdp, jnp.zeros(13), 0.9, num_iterations=50)
    first = count["n"]
    planning.soft_value_iteration(mdp, jnp.ones(13), 0.9, num_iterations=50)
    # One trace of the loop body plus the final Q backup; a new reward does not retrace.
    assert first == 2 and count["n"] == first


def test_bad_inputs():
    mdp = chain_mdp()
    with pytest.raises(ValueError, match="reward: expected shape"):
        planning.value_iteration(mdp, jnp.zeros(4), 0.9)
    with pytest.raises(ValueError, match="discount"):
        planning.soft_value_iteration(mdp, jnp.zeros(3), 1.0)
    with pytest.raises(ValueError, match="temperature"):
        planning.soft_value_iteration(mdp, jnp.zeros(3), 0.9, temperature=0.0)
    with pytest.raises(ValueError, match="horizon"):
        planning.finite_horizon_value_iteration(mdp, jnp.zeros(3), 0)
