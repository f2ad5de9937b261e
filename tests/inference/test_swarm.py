"""Swarm IRL algorithms: heterogeneous Q-learning, feature expectations, max margin, the loop."""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.inference import swarm as irl
from behaviorzoo.inference import swarm_irl as mm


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
        w, margin = mm.max_margin(mu_e, mus)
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
        wp, tp = mm.max_margin(mu_e, mus, method="projection")
        assert tp >= margin - 1e-9  # the projection's point lies in the hull


def test_max_margin_expert_inside_hull():
    mus = np.array([[1.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]])
    w, margin = mm.max_margin(np.array([0.0, 0.0]), mus)
    assert margin == 0.0 and np.all(w == 0)
    lam, p = mm.min_norm_point(np.array([[2.0, 1.0], [2.0, -1.0], [3.0, 0.0]]))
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
    res = mm.swarm_irl(jax.random.key(3), system, obs, num_iterations=4, discount=GAMMA)
    np.testing.assert_array_equal(res.best_policy[:-1], 2)
    assert res.best_index == int(np.argmin(res.distances))
    assert res.mus.shape == (len(res.margins), system.length)
    assert np.all(np.diff(res.margins) <= 1e-9)  # more policies can only shrink the hull gap
    np.testing.assert_allclose(res.weights_t[0], res.expert_mu / np.linalg.norm(res.expert_mu))
    # stopping rule: the loop ends at the first iteration whose margin has not shrunk for
    # `patience` iterations in a row (or at num_iterations)
    res = mm.swarm_irl(jax.random.key(4), system, obs, num_iterations=8, patience=2)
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
        mm.max_margin(np.zeros(3), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="method"):
        mm.max_margin(np.zeros(2), np.ones((2, 2)), method="svm")
    with pytest.raises(ValueError, match="expert_observations"):
        mm.swarm_irl(key, system, np.zeros((10, 3), int))


@dataclasses.dataclass(frozen=True)
class PushSwarm:
    """N agents on a ring (agent n's neighbours are n − 1 and n + 1 mod N), each in a cell of
    a line of L; an agent sees its own cell; actions left / stay / right.  A move right
    succeeds only when a ring neighbour pushes too (chose right, or sits in the last cell);
    left and stay always succeed.

    With the reward 1 in the last cell only, the symmetric policy "right in every other cell"
    moves every agent right at every step (each has a neighbour pushing), so its value is
    ``γ^(L−1−o) / (1 − γ)``, and no symmetric policy does better (no agent can move faster).
    An agent learns it only from steps in which its neighbours act: alone, "right" is "stay".
    """

    num_agents: int = 40
    length: int = 5
    num_actions: int = 3
    isolated: bool = False  # the broken variant: every agent moves as if it had no neighbours

    @property
    def num_observations(self):
        return self.length

    def init(self, key):
        return jax.random.randint(key, (self.num_agents,), 0, self.length)

    def observe(self, state):
        return state.astype(jnp.int32), jnp.asarray(False)

    def transition(self, key, state, actions):
        del key
        pushes = (actions == 2) | (state == self.length - 1)
        partner = jnp.roll(pushes, 1) | jnp.roll(pushes, -1)
        if self.isolated:
            partner = jnp.zeros_like(partner)
        step = jnp.where((actions == 2) & ~partner, 0, actions - 1)
        return jnp.clip(state + step, 0, self.length - 1)


def test_q_learning_of_interacting_agents_finds_the_known_optimum():
    """Heterogeneous Q-learning where an agent's move succeeds only through its neighbours'
    concurrent actions: the greedy policy is the optimum ("right" below the goal) and the
    greedy values approach ``γ^(L−1−o)/(1−γ)``.  The same learner on agents that ignore their
    neighbours (``isolated``) cannot reach the goal and fails both checks."""
    system = PushSwarm()
    L = system.length
    reward = np.eye(L)[-1]
    target = GAMMA ** (L - 1 - np.arange(L)) / (1 - GAMMA)
    res = irl.heterogeneous_q_learning(
        jax.random.key(0), system, reward, num_iterations=400, initial_learning_rate=0.3
    )
    policy, q = np.asarray(res.policy), np.asarray(res.q)
    np.testing.assert_array_equal(policy[: L - 1], 2)
    np.testing.assert_allclose(q.max(1)[1:], target[1:], rtol=0.1)
    # in every cell below the goal, pushing beats waiting by about (1 − γ) V(o) = γ^(L−1−o)
    gain = q[: L - 1, 2] - q[: L - 1, 1]
    assert np.all(gain > 0.5 * GAMMA ** (L - 1 - np.arange(L - 1)))
    broken = irl.heterogeneous_q_learning(
        jax.random.key(0), PushSwarm(isolated=True), reward, num_iterations=400,
        initial_learning_rate=0.3,
    )  # fmt: skip
    bq = np.asarray(broken.q)
    assert not np.all(bq[: L - 1, 2] - bq[: L - 1, 1] > 0.5 * GAMMA ** (L - 1 - np.arange(L - 1)))
    assert not np.allclose(bq.max(1)[1:], target[1:], rtol=0.1)


def test_episodes_restart_the_swarm():
    """With ``episode_length`` the swarm starts afresh every L steps: under a reward that
    drives every agent to the last cell, the first cells are visited again after each
    restart (without restarts, hardly after the first steps)."""
    system, reward = ChainSwarm(), np.eye(5)[-1]
    kw = {"num_iterations": 300, "initial_explore": 0.0}
    one = irl.heterogeneous_q_learning(jax.random.key(1), system, reward, **kw)
    many = irl.heterogeneous_q_learning(jax.random.key(1), system, reward, episode_length=10, **kw)
    assert int(many.visits[0].sum()) > 5 * int(one.visits[0].sum())
    with pytest.raises(ValueError, match="episode_length"):
        irl.heterogeneous_q_learning(jax.random.key(1), system, reward, episode_length=0)
    with pytest.raises(ValueError, match="q_init"):
        irl.heterogeneous_q_learning(
            jax.random.key(1), system, reward, q_init=np.full((5, 3), np.inf)
        )


def test_irl_records_scores_mixture_and_warm_starts():
    system = ChainSwarm()
    expert = np.full(system.length, 2, dtype=np.int32)
    obs = irl.rollout_observations(jax.random.key(2), system, expert, 30, num_runs=3)
    assert obs.shape == (3, 31, system.num_agents)
    res = mm.swarm_irl(
        jax.random.key(3), system, obs, num_iterations=4, patience=None, num_rollouts=4,
        q_learning={"num_iterations": 50},
    )  # fmt: skip
    J = len(res.margins)
    np.testing.assert_allclose(res.scores, res.weights_t @ res.mus.T, rtol=1e-12)
    assert res.score_se.shape == (J, J) and np.all(np.isfinite(res.score_se))
    lam = res.mixture_weights
    assert lam.shape == (J,) and np.all(lam >= 0) and abs(lam.sum() - 1) < 1e-9
    # the mixture's feature expectations are the hull's point nearest μ_E
    nearest = np.linalg.norm(res.expert_mu - lam @ res.mus)
    for j in range(J):
        assert nearest <= np.linalg.norm(res.expert_mu - res.mus[j]) + 1e-9
    gap, floor = mm.policy_step_margins(res)
    for j in range(1, J):
        assert gap[j - 1] == pytest.approx(res.scores[j, j] - res.scores[j, :j].max())
    assert np.all(floor > 0)
    draws = mm.mixture_draws(jax.random.key(0), np.array([0.25, 0.0, 0.75]), 4000)
    counts = np.bincount(draws, minlength=3)
    assert counts[1] == 0 and abs(counts[0] - 1000) < 4 * np.sqrt(4000 * 0.25 * 0.75)
    with pytest.raises(ValueError, match="mixture_weights"):
        mm.mixture_draws(jax.random.key(0), np.array([0.5, 0.6]), 3)
    # a warm start hands each update the previous Q table
    calls = []
    real = mm.heterogeneous_q_learning  # the name the loop calls (from inference.swarm)

    def spy(key, system, reward, **kw):
        calls.append(kw.get("q_init"))
        return real(key, system, reward, **kw)

    mm.heterogeneous_q_learning = spy
    try:
        warm = mm.swarm_irl(
            jax.random.key(3), system, obs[0], num_iterations=3, patience=None, warm_start=True,
            q_learning={"num_iterations": 50},  # the programs compiled above
        )  # fmt: skip
    finally:
        mm.heterogeneous_q_learning = real
    assert calls[0] is None and all(c is not None for c in calls[1:])
    assert len(calls) == len(warm.margins)


def test_stochastic_tables_roll_out_and_give_successor_features():
    """A probability table ``[O, A]`` runs in the learner's rollouts and in ψ: one-hot rows
    give the deterministic table's rollout, and ψ's expert transition matrix mixes the actions'
    transitions with the table's probabilities."""
    system = ChainSwarm(num_agents=30)
    L = system.length
    det = np.full(L, 2, dtype=np.int32)
    a = irl.rollout_observations(jax.random.key(4), system, det, 8)
    b = irl.rollout_observations(jax.random.key(4), system, np.eye(3)[det], 8)
    np.testing.assert_array_equal(a, b)
    half = np.tile([0.5, 0.0, 0.5], (L, 1))  # left or right, half each
    obs = np.asarray(irl.rollout_observations(jax.random.key(5), system, half, 40))
    moves = np.diff(obs, axis=0)[(obs[:-1] > 0) & (obs[:-1] < L - 1)]
    assert set(np.unique(moves)) == {-1, 1} and abs(np.mean(moves == 1) - 0.5) < 0.1
    psi, counts = irl.successor_features(
        jax.random.key(1), system, half, num_steps=60, explore_fraction=0.3
    )
    trans = counts / np.maximum(counts.sum(-1, keepdims=True), 1)
    p_e = 0.5 * trans[:, 0] + 0.5 * trans[:, 2]
    psi_e = np.linalg.inv(np.eye(L) - GAMMA * p_e)
    # (the table is stored as float32 log-probabilities: ½ to about 1e-7)
    np.testing.assert_allclose(psi, np.eye(L)[:, None] + GAMMA * trans @ psi_e, rtol=1e-6)
