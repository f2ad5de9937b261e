"""The collapsed latent-action kernel against exact posteriors, a Geweke test, and the model."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy.special import gammaln, logsumexp
from scipy.stats import dirichlet
from stats_helpers import chi_square_pvalue

from behaviorzoo.datasets import MDP, MISSING_ACTION, Trajectories
from behaviorzoo.inference.numpyro.trace import action_problem
from behaviorzoo.inference.samplers import actions as gibbs
from behaviorzoo.models.policy_recognition import static_model

FALSE_ALARM = 1e-3


def tiny_mdp(seed=0, S=3, A=2):
    rng = np.random.default_rng(seed)
    return MDP(transitions=rng.dirichlet(np.ones(S), size=(S, A)))


def tiny_demos(actions=None):
    # Two trajectories (lengths 4 and 3): 3 + 2 = 5 steps with a successor.
    states = np.array([[0, 1, 1, 2], [2, 0, 1, 0]])
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0]], bool)
    return Trajectories(states=states, actions=actions, mask=mask)


def exact_posterior(mdp, demos, alpha):
    """Plain-NumPy enumeration of every latent action vector: ``{tuple: probability}``.

    ``p(a | s) ∝ Π_t T(s_{t+1} | s_t, a_t) · Π_s B(α + φ_s) / B(α)`` (θ integrated out).
    """
    T = np.asarray(mdp.transitions)
    S, A = T.shape[:2]
    states, mask = np.asarray(demos.states), np.asarray(demos.mask)
    acts = None if demos.actions is None else np.asarray(demos.actions)
    steps = []  # (state, next_state or None, observed action or None)
    for n in range(states.shape[0]):
        for t in range(states.shape[1]):
            if not mask[n, t]:
                continue
            nxt = states[n, t + 1] if t + 1 < states.shape[1] and mask[n, t + 1] else None
            obs = None if acts is None or acts[n, t] == MISSING_ACTION else acts[n, t]
            if obs is None and nxt is None:
                continue  # uninformative latent action: not a site
            steps.append((states[n, t], nxt, obs))
    latent = [i for i, st in enumerate(steps) if st[2] is None]

    def log_beta(x):
        return gammaln(x).sum(-1) - gammaln(x.sum(-1))

    table = {}
    for combo in itertools.product(range(A), repeat=len(latent)):
        a = [st[2] for st in steps]
        for i, v in zip(latent, combo, strict=True):
            a[i] = v
        counts = np.zeros((S, A))
        logp = 0.0
        for (s, nxt, _), ai in zip(steps, a, strict=True):
            counts[s, ai] += 1
            if nxt is not None:
                logp += np.log(T[s, ai, nxt])
        conc = np.full((S, A), alpha)
        logp += np.sum(log_beta(conc + counts) - log_beta(conc))
        table[combo] = logp
    keys = list(table)
    logps = np.array([table[k] for k in keys])
    probs = np.exp(logps - logps.max())
    return keys, probs / probs.sum()


def run_independent_chains(problem, observed, num_chains, num_sweeps, seed=0):
    def one(key):
        k0, k1 = jax.random.split(key)
        st = gibbs.init(problem, gibbs.initial_actions(k0, problem, observed))

        def body(st, k):
            return gibbs.step(k, st, problem)[0], None

        st, _ = jax.lax.scan(body, st, jax.random.split(k1, num_sweeps))
        return st.actions

    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    return np.asarray(jax.jit(jax.vmap(one))(keys))


@pytest.mark.parametrize("observed", [False, True])
def test_sampler_matches_enumerated_posterior(observed):
    mdp = tiny_mdp()
    acts = None
    if observed:  # partly observed: two known actions, the rest latent
        acts = np.full((2, 4), MISSING_ACTION)
        acts[0, 1], acts[1, 0] = 1, 0
        acts[0, 3] = 1  # an observed final action: counted, no successor
    demos = tiny_demos(acts)
    alpha = 0.7
    problem, info = action_problem(static_model, (demos,), {"mdp": mdp, "alpha": alpha})
    keys, probs = exact_posterior(mdp, demos, alpha)
    latent_idx = np.flatnonzero(np.asarray(problem.latent))
    assert len(latent_idx) == len(keys[0])
    draws = run_independent_chains(problem, info.observed_actions, 6000, 20)
    # Observed steps keep their values.
    obs_idx = np.flatnonzero(np.asarray(info.observed_mask))
    assert np.all(draws[:, obs_idx] == np.asarray(info.observed_actions)[obs_idx])
    index = {k: i for i, k in enumerate(keys)}
    counts = np.zeros(len(keys))
    for row in draws[:, latent_idx]:
        counts[index[tuple(int(v) for v in row)]] += 1
    assert chi_square_pvalue(counts, probs) > FALSE_ALARM
    # The kernel's collapsed log joint equals the enumeration's unnormalised log posterior.
    full = np.asarray(info.observed_actions).copy()
    lj = []
    for k in keys[:5]:
        full[latent_idx] = k
        lj.append(float(gibbs.collapsed_log_joint(problem, jnp.asarray(full))))
    np.testing.assert_allclose(np.diff(lj), np.diff(np.log(probs[:5])), atol=1e-9)


def test_single_long_chain_marginals_within_monte_carlo_error():
    mdp = tiny_mdp(seed=4)
    demos = tiny_demos()
    problem, info = action_problem(static_model, (demos,), {"mdp": mdp, "alpha": 1.0})
    keys, probs = exact_posterior(mdp, demos, 1.0)
    latent_idx = np.flatnonzero(np.asarray(problem.latent))
    exact_marg = np.array(
        [
            sum(p for k, p in zip(keys, probs, strict=True) if k[j] == 1)
            for j in range(len(latent_idx))
        ]
    )
    st = gibbs.init(
        problem, gibbs.initial_actions(jax.random.PRNGKey(1), problem, info.observed_actions)
    )
    step = jax.jit(gibbs.step)

    def body(st, k):
        st = step(k, st, problem)[0]
        return st, st.actions

    _, chain = jax.lax.scan(body, st, jax.random.split(jax.random.PRNGKey(2), 40_000))
    x = np.asarray(chain)[:, latent_idx] == 1
    # Batch means: 100 batches of 400 sweeps give the Monte Carlo standard error.
    batches = x.reshape(100, -1, x.shape[1]).mean(1)
    mcse = batches.std(0, ddof=1) / np.sqrt(100)
    z = (x.mean(0) - exact_marg) / mcse
    # Bonferroni over the latent steps at the declared false-alarm rate (two-sided).
    from scipy.stats import norm

    assert np.all(np.abs(z) < norm.isf(FALSE_ALARM / (2 * len(latent_idx))))


def test_model_log_density_equals_collapsed_log_joint():
    mdp = tiny_mdp(seed=2)
    acts = np.full((2, 4), MISSING_ACTION)
    acts[1, 1] = 1
    demos = tiny_demos(acts)
    kwargs = {"mdp": mdp, "alpha": 0.5}
    problem, info = action_problem(static_model, (demos,), kwargs)
    rng = np.random.default_rng(0)
    for _ in range(3):
        theta = rng.dirichlet(np.ones(2), size=3)
        actions = np.where(
            np.asarray(info.observed_mask),
            np.asarray(info.observed_actions),
            rng.integers(0, 2, size=problem.latent.shape[0]),
        )
        # The model sums the actions out: its density is p(θ, s').  With p(a | θ, s') (each
        # latent action's conditional) it gives p(θ, a, s') = p(a, s') p(θ | a): the collapsed
        # joint is what is left after the Dirichlet conditional of θ.
        joint, _ = log_density(static_model, (demos,), kwargs, {"policy": jnp.asarray(theta)})
        logits = np.log(theta[np.asarray(problem.parent_index)]) + np.asarray(problem.log_lik)
        chosen = np.take_along_axis(logits, actions[:, None], 1)[:, 0]
        latent = np.asarray(problem.latent)
        log_actions = np.sum(np.where(latent, chosen - logsumexp(logits, axis=1), 0.0))
        counts = np.asarray(gibbs.action_counts(problem, jnp.asarray(actions)))
        log_cond = sum(dirichlet.logpdf(theta[s], 0.5 + counts[s]) for s in range(3))
        want = float(gibbs.collapsed_log_joint(problem, jnp.asarray(actions)))
        np.testing.assert_allclose(float(joint) + log_actions - log_cond, want, rtol=1e-9)


def test_jitted_and_unjitted_sweeps_agree_and_trace_once():
    mdp = tiny_mdp()
    problem, info = action_problem(static_model, (tiny_demos(),), {"mdp": mdp})
    st = gibbs.init(
        problem, gibbs.initial_actions(jax.random.PRNGKey(0), problem, info.observed_actions)
    )
    key = jax.random.PRNGKey(5)
    jitted = jax.jit(gibbs.step)
    a, _ = jitted(key, st, problem)
    with jax.disable_jit():
        b, _ = gibbs.step(key, st, problem)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_allclose(a.log_joint, b.log_joint, rtol=1e-12)
    jitted(jax.random.PRNGKey(6), a, problem)
    jitted(jax.random.PRNGKey(7), b, problem)
    assert jitted._cache_size() == 1
    # One lax.scan over the steps per sweep (no Python loop unrolled into the graph).
    jaxpr = str(jax.make_jaxpr(gibbs.step)(key, st, problem))
    assert jaxpr.count("scan[") == 1


def geweke_actions_z(step_fn=gibbs.step, *, n=20_000, rounds=40):
    """Geweke (2004) z-scores for the latent-action sweep ``step_fn``: draws of (a, s') from
    the model against a successive-conditional simulator that alternates ``s' ~ T(· | s, a)``
    and one collapsed sweep over ``a | s'``.

    Steps have fixed states ``s_n``.  Each of ``n`` independent simulator chains starts from
    the all-zero actions (not from the prior: a sweep that never moves cannot pass) and keeps
    its final state.  Two statistics depend on the actions and the data together (the log
    likelihood of the moves, and same action x same successor), so a sweep that ignores the
    moves fails as well.
    """
    mdp = tiny_mdp(seed=7, S=3, A=3)
    T = jnp.asarray(mdp.transitions)
    states = jnp.array([0, 0, 1, 2, 1, 0])
    N, A, alpha = states.shape[0], 3, 0.8
    conc = jnp.full((3, A), alpha)

    def problem_for(next_states):
        return gibbs.ActionProblem(
            parent_index=states,
            log_lik=jnp.log(T[states[:, None], jnp.arange(A)[None, :], next_states[:, None]]),
            latent=jnp.ones(N, bool),
            counted=jnp.ones(N, bool),
            concentration=conc,
        )

    def stats(a, s_next):
        return jnp.stack(
            [
                (a == 0).mean(-1),
                (a[0] == a[1]).astype(float),  # same state: coupled through θ
                (a[2] == a[4]).astype(float),
                (s_next == 0).mean(-1),
                (s_next[0] == s_next[1]).astype(float),
                jnp.sum(jnp.log(T[states, a, s_next])),  # log likelihood of the moves
                ((a[0] == a[5]) & (s_next[0] == s_next[5])).astype(float),
            ]
        )

    def prior_draw(key):
        k1, k2, k3 = jax.random.split(key, 3)
        theta = jax.random.dirichlet(k1, conc)
        a = jax.random.categorical(k2, jnp.log(theta[states])).astype(jnp.int32)
        s_next = jax.random.categorical(k3, jnp.log(T[states, a])).astype(jnp.int32)
        return stats(a, s_next)

    def successive(key):
        def body(carry, k):
            a, _ = carry
            ka, kb = jax.random.split(k)
            s_next = jax.random.categorical(ka, jnp.log(T[states, a])).astype(jnp.int32)
            problem = problem_for(s_next)
            st, _ = step_fn(kb, gibbs.init(problem, a), problem)
            return (st.actions, s_next), None

        start = (jnp.zeros(N, jnp.int32), jnp.zeros(N, jnp.int32))
        (a, s_next), _ = jax.lax.scan(body, start, jax.random.split(key, rounds))
        return stats(a, s_next)

    g_prior = np.asarray(jax.jit(jax.vmap(prior_draw))(jax.random.split(jax.random.PRNGKey(0), n)))
    g_succ = np.asarray(jax.jit(jax.vmap(successive))(jax.random.split(jax.random.PRNGKey(1), n)))
    return (g_succ.mean(0) - g_prior.mean(0)) / np.sqrt(
        g_succ.var(0, ddof=1) / n + g_prior.var(0, ddof=1) / n
    )


@pytest.mark.slow
def test_geweke_joint_distribution():
    """The successive-conditional simulator of :func:`geweke_actions_z` matches the model."""
    from scipy.stats import norm

    z = geweke_actions_z()
    assert np.all(np.abs(z) < norm.isf(FALSE_ALARM / (2 * z.size))), z


def test_geweke_action_statistics_fail_for_broken_sweeps():
    """The harness of :func:`geweke_actions_z` has power: a sweep that never moves and one that
    draws the actions ignoring the observed moves (a flat likelihood) both fail the test's own
    threshold, at a fifth of its draws."""
    from scipy.stats import norm

    def stuck(key, st, problem):
        return st, None

    def ignores_data(key, st, problem):
        flat = problem._replace(log_lik=jnp.zeros_like(problem.log_lik))
        return gibbs.step(key, gibbs.init(flat, st.actions), flat)

    for broken in (stuck, ignores_data):
        z = geweke_actions_z(broken, n=4000)
        assert np.max(np.abs(z)) > norm.isf(FALSE_ALARM / (2 * z.size)), (broken.__name__, z)
