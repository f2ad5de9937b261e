"""Swarm IRL algorithms: heterogeneous Q-learning, feature expectations, max margin, the loop."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.inference import swarm as irl


@dataclasses.dataclass(frozen=True)
class ChainSwarm:
    """N agents on a line of L cells; each sees its own cell; actions left/stay/right.

    With the reward 1 in the last cell only, the optimal local policy is "right" in every
    other cell (value ``γ^(L−1−o) / (1 − γ)``), whatever the other agents do.
    """

    num_agents: int = 40
    length: int = 5
    num_actions: int = 3

    @property
    def num_observations(self):
        return self.length

    def init(self, key):
        return jax.random.randint(key, (self.num_agents,), 0, self.length)

    def observe(self, state):
        return state.astype(jnp.int32), jnp.asarray(False)

    def transition(self, key, state, actions):
        del key
        return jnp.clip(state + actions - 1, 0, self.length - 1)


GAMMA = 0.9


def test_sequential_update_matches_a_plain_loop(rng):
    O, A, N = 4, 3, 30
    q = rng.normal(size=(O, A))
    obs, act, nxt = rng.integers(0, O, N), rng.integers(0, A, N), rng.integers(0, O, N)
    rew = rng.normal(size=N)
    out = irl._sequential_update(jnp.asarray(q), obs, act, jnp.asarray(rew), nxt, 0.3, GAMMA)
    ref = q.copy()
    for o, a, r, o2 in zip(obs, act, rew, nxt, strict=True):
        ref[o, a] = 0.7 * ref[o, a] + 0.3 * (r + GAMMA * ref[o2].max())
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-12)


@pytest.fixture(scope="module")
def chain_q():
    system = ChainSwarm()
    reward = np.eye(system.length)[-1]
    return system, irl.heterogeneous_q_learning(jax.random.key(0), system, reward)


def test_q_learning_finds_the_known_optimal_policy(chain_q):
    system, res = chain_q
    L = system.length
    policy, q = np.asarray(res.policy), np.asarray(res.q)
    np.testing.assert_array_equal(policy[: L - 1], 2)  # always right
    assert q[L - 1, 0] < q[L - 1, 1]  # in the goal, leaving is worse than staying
    # the greedy action's value approaches γ^(L−1−o)/(1−γ) (α decays to 0: close, not exact)
    v = q.max(1)
    target = GAMMA ** (L - 1 - np.arange(L)) / (1 - GAMMA)
    np.testing.assert_allclose(v[1:], target[1:], rtol=0.1)


def test_explorers_persist_and_shrink_quadratically(chain_q):
    system, res = chain_q
    K, N = 200, system.num_agents
    k = np.arange(K)
    np.testing.assert_array_equal(
        np.asarray(res.num_explorers_t), np.floor(0.5 * (1 - k / K) ** 2 * N).astype(int)
    )
    ex = np.asarray(res.explorer_t)
    assert ex[0].sum() == N // 2 and not ex[-1].any()
    assert np.all(ex[1:] <= ex[:-1])  # persistent: nobody joins, agents only leave
    redrawn = irl.heterogeneous_q_learning(
        jax.random.key(0), system, np.eye(5)[-1], redraw=True, num_iterations=50
    )
    ex = np.asarray(redrawn.explorer_t)
    np.testing.assert_array_equal(ex.sum(1), np.floor(0.5 * (1 - np.arange(50) / 50) ** 2 * N))
    assert np.any(ex[1:] > ex[:-1])  # the ablation draws new explorers


@dataclasses.dataclass(frozen=True)
class OneStateSwarm:
    """N agents that always see observation 0 and have one action: Q-learning's updates are
    then fixed by the learning-rate schedule alone, whatever explores."""

    num_agents: int = 3
    num_actions: int = 1
    num_observations: int = 1

    def init(self, key):
        return jnp.zeros(self.num_agents, jnp.int32)

    def observe(self, state):
        return state, jnp.asarray(False)

    def transition(self, key, state, actions):
        return state


@pytest.mark.parametrize("rate0", [0.5, 0.2])
def test_learning_rate_decays_quadratically(rate0):
    system, K = OneStateSwarm(), 20
    res = irl.heterogeneous_q_learning(
        jax.random.key(0), system, np.array([1.0]), num_iterations=K, initial_learning_rate=rate0
    )
    q = 0.0  # a plain loop: N sequential updates per step with alpha_k = rate0 (1 - k/K)^2
    for k in range(K):
        alpha = rate0 * (1 - k / K) ** 2
        for _ in range(system.num_agents):
            q += alpha * (1.0 + GAMMA * q - q)
    np.testing.assert_allclose(float(res.q[0, 0]), q, rtol=1e-5)
    linear = 0.0  # a linear decay ends elsewhere (by > 1), so the test can fail
    for k in range(K):
        for _ in range(system.num_agents):
            linear += rate0 * (1 - k / K) * (1.0 + GAMMA * linear - linear)
    assert abs(linear - q) > 1.0


def test_feature_expectations_by_hand():
    obs = jnp.array([[0, 1, 1], [2, 2, 1]])  # T = 2 steps, N = 3 agents
    swarm = irl.feature_expectations(obs, 3, 0.5)
    np.testing.assert_allclose(np.asarray(swarm), [1 / 3, 2 / 3 + 0.5 / 3, 1.0 / 3])
    single = irl.feature_expectations(obs, 3, 0.5, estimator="single", agent=2)
    np.testing.assert_allclose(np.asarray(single), [0.0, 1.5, 0.0])
    batched = irl.feature_expectations(jnp.stack([obs, obs]), 3, 0.5)
    assert batched.shape == (2, 3)
    with pytest.raises(ValueError, match="estimator"):
        irl.feature_expectations(obs, 3, 0.5, estimator="pooled")


def _brute_min_norm(P):
    """Min over every subset of the affine minimiser that lies in the simplex (exact)."""
    best = np.inf
    for k in range(1, len(P) + 1):
        for sub in itertools.combinations(range(len(P)), k):
            S = P[list(sub)]
            kkt = np.block([[S @ S.T, np.ones((k, 1))], [np.ones((1, k)), np.zeros((1, 1))]])
            sol = np.linalg.lstsq(kkt, np.r_[np.zeros(k), 1.0], rcond=None)[0][:k]
            if np.all(sol >= -1e-12):
                best = min(best, float(np.linalg.norm(sol @ S)))
    return best


@pytest.mark.parametrize("dim", [2, 3])
def test_max_margin_against_brute_force(dim):
    rng = np.random.default_rng(dim)
    if dim == 2:
        angles = np.linspace(0, 2 * np.pi, 721)[:-1]
        grid = np.stack([np.cos(angles), np.sin(angles)], 1)
    else:
        z = rng.normal(size=(40000, 3))
        grid = z / np.linalg.norm(z, axis=1, keepdims=True)
    for _ in range(25):
        J = int(rng.integers(1, 6))
        mu_e = rng.normal(size=dim) + 1.5 * (rng.uniform() < 0.7)
        mus = rng.normal(size=(J, dim))
        w, margin = irl.max_margin(mu_e, mus)
        D = mu_e[None] - mus
        exact = _brute_min_norm(D)
        assert margin == pytest.approx(exact, abs=1e-9)
        if margin > 0:
            assert np.linalg.norm(w) == pytest.approx(1.0)
            assert np.min(D @ w) == pytest.approx(margin, abs=1e-9)  # w attains it
            # no direction on a fine grid beats it (grid resolution: a small deficit only)
            assert np.max(np.min(grid @ D.T, axis=1)) <= margin + 1e-12
            assert np.max(np.min(grid @ D.T, axis=1)) >= margin - (0.02 if dim == 2 else 0.1)
        else:
            assert np.all(w == 0)
        wp, tp = irl.max_margin(mu_e, mus, method="projection")
        assert tp >= margin - 1e-9  # the projection's point lies in the hull


def test_max_margin_expert_inside_hull():
    mus = np.array([[1.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]])
    w, margin = irl.max_margin(np.array([0.0, 0.0]), mus)
    assert margin == 0.0 and np.all(w == 0)
    lam, p = irl.min_norm_point(np.array([[2.0, 1.0], [2.0, -1.0], [3.0, 0.0]]))
    np.testing.assert_allclose(p, [2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(lam, [0.5, 0.5, 0.0], atol=1e-12)


def test_successor_features_match_policy_evaluation():
    system = ChainSwarm(num_agents=30)
    L = system.length
    expert = np.full(L, 2, dtype=np.int32)
    psi, counts = irl.successor_features(
        jax.random.key(1), system, expert, num_steps=60, explore_fraction=0.5
    )
    assert psi.shape == (L, 3, L) and np.all(counts.sum(-1) > 0)
    w = np.random.default_rng(0).normal(size=L)
    # deterministic chain: V_E(o) = Σ_t γ^t w(min(o + t, L − 1)), Q(o, a) = w(o) + γ V_E(o')
    v = np.array([sum(GAMMA**t * w[min(o + t, L - 1)] for t in range(400)) for o in range(L)])
    q = np.array(
        [[w[o] + GAMMA * v[min(max(o + a - 1, 0), L - 1)] for a in range(3)] for o in range(L)]
    )
    np.testing.assert_allclose(psi @ w, q, rtol=1e-9)


def test_irl_loop_recovers_the_chain_expert():
    system = ChainSwarm()
    expert = np.full(system.length, 2, dtype=np.int32)
    obs = irl.rollout_observations(jax.random.key(2), system, expert, 30)
    res = irl.swarm_irl(jax.random.key(3), system, obs, num_iterations=4, discount=GAMMA)
    np.testing.assert_array_equal(res.best_policy[:-1], 2)
    assert res.best_index == int(np.argmin(res.distances))
    assert res.mus.shape == (len(res.margins), system.length)
    assert np.all(np.diff(res.margins) <= 1e-9)  # more policies can only shrink the hull gap
    np.testing.assert_allclose(res.weights_t[0], res.expert_mu / np.linalg.norm(res.expert_mu))
    # stopping rule: the loop ends at the first iteration whose margin has not shrunk for
    # `patience` iterations in a row (or at num_iterations)
    res = irl.swarm_irl(jax.random.key(4), system, obs, num_iterations=8, patience=2)
    m, stale, stop = res.margins, 0, None
    for j in range(len(m)):
        stale = 0 if j == 0 or m[j] < m[:j].min() * (1 - 1e-9) else stale + 1
        if stale >= 2:
            stop = j
            break
    assert len(m) == (8 if stop is None else stop + 1)


def test_bad_inputs():
    system = ChainSwarm()
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"reward: expected shape \(5,\)"):
        irl.heterogeneous_q_learning(key, system, np.zeros(4))
    with pytest.raises(ValueError, match="reward: expected finite"):
        irl.heterogeneous_q_learning(key, system, np.full(5, np.nan))
    with pytest.raises(ValueError, match="discount"):
        irl.heterogeneous_q_learning(key, system, np.zeros(5), discount=1.0)
    with pytest.raises(ValueError, match="initial_explore"):
        irl.heterogeneous_q_learning(key, system, np.zeros(5), initial_explore=1.5)
    with pytest.raises(ValueError, match="policy"):
        irl.rollout_observations(key, system, np.zeros(4, int), 3)
    with pytest.raises(ValueError, match="mus"):
        irl.max_margin(np.zeros(3), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="method"):
        irl.max_margin(np.zeros(2), np.ones((2, 2)), method="svm")
    with pytest.raises(ValueError, match="expert_observations"):
        irl.swarm_irl(key, system, np.zeros((10, 3), int))
