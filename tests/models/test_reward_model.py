"""Bayesian IRL with a Boltzmann expert (models/reward.py): the likelihood against a plain-NumPy
soft value iteration, the NUTS posterior against a brute-force grid posterior, state-only
against state-action information, and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from numpyro import handlers
from numpyro.infer import MCMC, NUTS
from numpyro.infer.util import log_density
from scipy.stats import norm
from stats_helpers import chi_square_pvalue

from behaviorzoo.datasets import (
    MDP,
    MISSING_ACTION,
    ImpossibleTransitionWarning,
    Trajectories,
    gridworld,
)
from behaviorzoo.models.reward import boltzmann_irl_model, one_hot_state_features

FALSE_ALARM = 1e-3
DISCOUNT = 0.9


# -- a plain NumPy oracle -------------------------------------------------------------------------
def _np_logsumexp(x, axis):
    m = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(m, axis) + np.log(np.sum(np.exp(x - m), axis=axis))


def np_soft_q(T, reward_sa, discount=DISCOUNT, temperature=1.0, num_iterations=300):
    """Soft value iteration for a batch of rewards ``[..., S, A]`` on dense ``T [S, A, S]``."""
    v = np.zeros(reward_sa.shape[:-1])
    for _ in range(num_iterations):
        q = reward_sa + discount * np.einsum("sak,...k->...sa", T, v)
        v = temperature * _np_logsumexp(q / temperature, -1)
    return reward_sa + discount * np.einsum("sak,...k->...sa", T, v)


def np_log_likelihood(T, reward_sa, states, actions, mask, beta=1.0, temperature=1.0):
    """Σ over steps: log π(a_t|s_t) where observed, else log Σ_a π(a|s_t) T(s_{t+1}|s_t, a)."""
    q = np_soft_q(T, reward_sa, temperature=temperature)
    log_pi = beta * q - _np_logsumexp(beta * q, -1)[..., None]  # [..., S, A]
    total = np.zeros(reward_sa.shape[:-2])
    N, L = states.shape
    for n in range(N):
        for t in range(L):
            if not mask[n, t]:
                continue
            s = states[n, t]
            if actions is not None and actions[n, t] != MISSING_ACTION:
                total = total + log_pi[..., s, actions[n, t]]
            elif t + 1 < L and mask[n, t + 1]:
                with np.errstate(divide="ignore"):
                    log_t = np.log(T[s, :, states[n, t + 1]])
                total = total + _np_logsumexp(log_pi[..., s, :] + log_t, -1)
    return total


def _simulate(rng, T, policy, num_trajectories, length):
    S, A = policy.shape
    states = np.zeros((num_trajectories, length), int)
    actions = np.zeros((num_trajectories, length), int)
    for n in range(num_trajectories):
        s = rng.integers(S)
        for t in range(length):
            a = rng.choice(A, p=policy[s])
            states[n, t], actions[n, t] = s, a
            s = rng.choice(S, p=T[s, a])
    return states, actions


@pytest.fixture(scope="module")
def planted():
    """A 5-state, 3-action random MDP with a planted 2-feature reward and its demonstrations."""
    rng = np.random.default_rng(2024)
    S, A = 5, 3
    T = rng.dirichlet(np.ones(S) * 0.6, size=(S, A))
    phi = rng.normal(size=(S, 2))
    w_true = np.array([1.0, -0.7])
    q = np_soft_q(T, (phi @ w_true)[:, None] * np.ones(A))
    policy = np.exp(q - _np_logsumexp(q, -1)[:, None])
    states, actions = _simulate(rng, T, policy, 8, 10)
    return {"T": T, "phi": phi, "mdp": MDP(transitions=T), "states": states, "actions": actions}


# -- the likelihood --------------------------------------------------------------------------------
def _model_log_lik(demos, mdp, w, **kw):
    params = {"w": jnp.asarray(w)}
    lp, tr = log_density(boltzmann_irl_model, (demos,), {"mdp": mdp, **kw}, params)
    return float(lp - tr["w"]["fn"].log_prob(params["w"]))


@pytest.mark.parametrize("features_kind", ["state", "state-action"])
def test_log_likelihood_matches_numpy_with_mask_and_missing_actions(planted, features_kind):
    rng = np.random.default_rng(1)
    T, mdp = planted["T"], planted["mdp"]
    S, A, _ = T.shape
    phi = planted["phi"] if features_kind == "state" else rng.normal(size=(S, A, 3))
    states, actions = planted["states"].copy(), planted["actions"].copy()
    actions[rng.random(actions.shape) < 0.4] = MISSING_ACTION  # mixed demonstrations
    mask = np.ones(states.shape, bool)
    mask[0, 6:] = mask[3, 2:] = False  # ragged
    demos = Trajectories(states=states, actions=actions, mask=mask)
    for _ in range(3):
        w = rng.normal(size=phi.shape[-1])
        r = phi @ w
        r_sa = r[:, None] * np.ones(A) if r.ndim == 1 else r
        for beta, tau in ((1.0, 1.0), (2.5, 0.6)):
            ref = np_log_likelihood(T, r_sa, states, actions, mask, beta, tau)
            got = _model_log_lik(demos, mdp, w, features=phi, beta=beta, temperature=tau)
            np.testing.assert_allclose(got, ref, rtol=1e-9)
    # State-only: every step but the last of each trajectory contributes a transition.
    w = rng.normal(size=phi.shape[-1])
    r = phi @ w
    r_sa = r[:, None] * np.ones(A) if r.ndim == 1 else r
    ref = np_log_likelihood(T, r_sa, states, None, mask)
    got = _model_log_lik(demos.replace(actions=None), mdp, w, features=phi)
    np.testing.assert_allclose(got, ref, rtol=1e-9)


@pytest.mark.parametrize("observed", ["mixed", "state-only"])
def test_model_gradient_implicit_matches_unrolled_and_finite_differences(planted, observed):
    """The gradient of the model's log density in w (prior included) through the planner:
    implicit differentiation at the fixed point = the unrolled loop = central differences of
    the NumPy likelihood, with some actions missing or all of them (the actions summed out)."""
    rng = np.random.default_rng(3)
    T, mdp, phi, states = planted["T"], planted["mdp"], planted["phi"], planted["states"]
    actions = planted["actions"].copy()
    actions[rng.random(actions.shape) < 0.4] = MISSING_ACTION
    if observed == "state-only":
        actions = None
    demos = Trajectories(states=states, actions=actions)
    mask = np.ones(states.shape, bool)
    w, beta = rng.normal(size=2), 1.7

    def grad(mode):
        kw = {"mdp": mdp, "features": phi, "beta": beta, "gradient": mode}
        f = lambda v: log_density(boltzmann_irl_model, (demos,), kw, {"w": v})[0]  # noqa: E731
        return np.asarray(jax.grad(f)(jnp.asarray(w)))

    def np_log_joint(v):
        r_sa = (phi @ v)[:, None] * np.ones(T.shape[1])
        return np_log_likelihood(T, r_sa, states, actions, mask, beta, 1.0) - 0.5 * v @ v

    eps = 1e-5
    fd = [(np_log_joint(w + e) - np_log_joint(w - e)) / (2 * eps) for e in eps * np.eye(2)]
    g_implicit, g_unrolled = grad("implicit"), grad("unrolled")
    np.testing.assert_allclose(g_implicit, g_unrolled, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(g_implicit, fd, rtol=1e-5, atol=1e-7)


def test_sparse_mdp_and_one_hot_default_features():
    mdp = gridworld(3, 2, actions=4, slip=0.2)
    demos = Trajectories(states=[[0, 1, 2, 5], [3, 4, 4, 1]])
    w = np.linspace(-1, 1, 6)
    got = _model_log_lik(demos, mdp, w)
    ref = _model_log_lik(demos, mdp, w, features=one_hot_state_features(6))
    T = np.asarray(mdp.to_dense())
    want = np_log_likelihood(
        T, w[:, None] * np.ones(4), np.asarray(demos.states), None, np.ones((2, 4), bool)
    )
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    named = _model_log_lik(demos, mdp, w, features="one-hot")
    np.testing.assert_allclose(named, got, rtol=1e-12)
    w2 = np.array([0.5, -1.0])
    by_name = _model_log_lik(demos, mdp, w2, features="coords")
    by_array = _model_log_lik(demos, mdp, w2, features=np.asarray(mdp.coords))
    np.testing.assert_allclose(by_name, by_array, rtol=1e-12)


def test_model_returns_policy_and_a_beta_prior_is_sampled(planted):
    demos = Trajectories(states=planted["states"], actions=planted["actions"])
    seeded = handlers.seed(boltzmann_irl_model, rng_seed=0)
    tr = handlers.trace(seeded).get_trace(
        demos, mdp=planted["mdp"], features=planted["phi"], beta=dist.Gamma(2.0, 2.0)
    )
    assert tr["beta"]["type"] == "sample" and not tr["beta"]["is_observed"]
    out = handlers.seed(boltzmann_irl_model, rng_seed=0)(
        demos, mdp=planted["mdp"], features=planted["phi"]
    )
    np.testing.assert_allclose(np.asarray(out["policy"]).sum(-1), 1.0, rtol=1e-12)
    assert out["reward"].shape == (5,)
    assert out["constant"]["features"].shape == (5, 2)


# -- the posterior ---------------------------------------------------------------------------
def _grid_posterior(planted, with_actions, half_width=5.0, num=121):
    T, phi = planted["T"], planted["phi"]
    A = T.shape[1]
    g = np.linspace(-half_width, half_width, num)
    w1, w2 = np.meshgrid(g, g, indexing="ij")
    W = np.stack([w1.ravel(), w2.ravel()], -1)  # [G, 2]
    r_sa = (W @ phi.T)[:, :, None] * np.ones(A)  # [G, S, A]
    actions = planted["actions"] if with_actions else None
    mask = np.ones(planted["states"].shape, bool)
    log_post = np_log_likelihood(T, r_sa, planted["states"], actions, mask)
    log_post = log_post + norm.logpdf(W).sum(-1)
    p = np.exp(log_post - log_post.max())
    p /= p.sum()
    mean = p @ W
    cov = (W - mean).T @ ((W - mean) * p[:, None])
    return mean, cov


def _nuts(planted, with_actions, seed):
    demos = Trajectories(
        states=planted["states"], actions=planted["actions"] if with_actions else None
    )
    mcmc = MCMC(
        NUTS(boltzmann_irl_model),
        num_warmup=300,
        num_samples=1000,
        num_chains=2,
        chain_method="vectorized",
        progress_bar=False,
    )
    mcmc.run(jax.random.PRNGKey(seed), demos, mdp=planted["mdp"], features=planted["phi"])
    return np.asarray(mcmc.get_samples(group_by_chain=True)["w"])


@pytest.fixture(scope="module")
def posteriors(planted):
    return {
        kind: (_nuts(planted, kind == "actions", seed), _grid_posterior(planted, kind == "actions"))
        for seed, kind in enumerate(("actions", "states"))
    }


@pytest.mark.parametrize("kind", ["actions", "states"])
def test_nuts_posterior_matches_grid_posterior(posteriors, kind):
    import arviz as az

    draws, (mean, cov) = posteriors[kind]
    sd = np.sqrt(np.diag(cov))
    z_crit = norm.isf(FALSE_ALARM / (2 * 4))  # two-sided, 2 means + 2 sds
    for f in range(2):
        x = draws[..., f]
        assert float(az.rhat(x)) < 1.01
        mcse_mean = float(az.mcse(x, method="mean"))
        mcse_sd = float(az.mcse(x, method="sd"))
        assert abs(x.mean() - mean[f]) < z_crit * mcse_mean, (kind, f, x.mean(), mean[f])
        assert abs(x.std() - sd[f]) < z_crit * mcse_sd, (kind, f, x.std(), sd[f])


def test_observed_actions_concentrate_the_posterior(posteriors):
    (_, (_, cov_sa)), (_, (_, cov_s)) = posteriors["actions"], posteriors["states"]
    # The same trajectories with their actions carry more information.
    assert np.linalg.det(cov_sa) < np.linalg.det(cov_s)


def test_fisher_information_of_actions_dominates_state_only(planted):
    """Summing the action out loses information: per state, the Fisher information of the
    observed action minus that of the next state alone is positive semi-definite (exact,
    by enumerating actions and next states)."""
    T, phi, mdp = planted["T"], planted["phi"], planted["mdp"]
    S, A, _ = T.shape
    w0 = jnp.array([0.3, -0.4])

    def site_log_prob(w, demos, name):
        model = handlers.substitute(handlers.seed(boltzmann_irl_model, 0), data={"w": w})
        tr = handlers.trace(model).get_trace(demos, mdp=mdp, features=phi)
        site = tr[name]
        return site["fn"].log_prob(site["value"])  # one term per trajectory

    log_prob_fn = jax.jit(site_log_prob, static_argnums=2)
    jac_fn = jax.jit(jax.jacobian(site_log_prob), static_argnums=2)
    # Every (s, a) as a one-step trajectory; every (s, s') as a two-step state-only one.
    s_of, a_of = np.divmod(np.arange(S * A), A)
    pairs = Trajectories(states=s_of[:, None], actions=a_of[:, None])
    jac = np.asarray(jac_fn(w0, pairs, "trajectories")).reshape(S, A, -1)
    probs = np.exp(np.asarray(log_prob_fn(w0, pairs, "trajectories"))).reshape(S, A)
    s_of, s_next = np.divmod(np.arange(S * S), S)
    moves = Trajectories(states=np.stack([s_of, s_next], 1))
    log_p = np.asarray(log_prob_fn(w0, moves, "trajectories")).reshape(S, S)
    jac_s = np.asarray(jac_fn(w0, moves, "trajectories")).reshape(S, S, -1)
    np.testing.assert_allclose(np.exp(log_p).sum(-1), 1.0, rtol=1e-10)
    for s in range(S):
        info_sa = (probs[s][:, None] * jac[s]).T @ jac[s]
        info_s = (np.exp(log_p[s])[:, None] * jac_s[s]).T @ jac_s[s]
        eig = np.linalg.eigvalsh(info_sa - info_s)
        assert eig.min() > -1e-10, (s, eig)
        assert eig.max() > 1e-6  # and the actions do tell more than the next state


# -- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"features": np.ones((4, 2))}, r"features: expected shape \[5, F\]"),
        ({"features": np.ones((5, 2, 2))}, r"features: expected shape .*\[5, 3, F\]"),
        ({"features": np.ones((5, 0))}, "features"),
        ({"features": np.ones(5)}, "features"),
        ({"features": np.array([[1.0, np.nan]] * 5)}, "features: expected finite"),
        ({"features": np.array([[1.0, np.inf]] * 5)}, "features: expected finite"),
        ({"temperature": 0.0}, "temperature"),
        ({"temperature": -1.0}, "temperature"),
        ({"discount": 1.0}, "discount"),
        ({"beta": -1.0}, "beta"),
        ({"beta": dist.Normal(0, 1)}, "beta"),
        ({"weight_prior": dist.Normal(0, 1).expand([3]).to_event(1)}, "weight_prior"),
        ({"weight_prior": "normal"}, "weight_prior"),
        ({"gradient": "exact"}, "gradient"),
        ({"features": "pixels"}, "features: expected an array"),
        ({"features": "coords"}, "features: 'coords' needs an MDP with coords"),
    ],
)
def test_bad_input_names_the_argument(planted, kwargs, match):
    demos = Trajectories(states=planted["states"], actions=planted["actions"])
    kw = {"mdp": planted["mdp"], "features": planted["phi"], **kwargs}
    with pytest.raises(ValueError, match=match):
        handlers.seed(boltzmann_irl_model, rng_seed=0)(demos, **kw)


def test_impossible_state_only_step_is_reported():
    T = np.zeros((3, 1, 3))
    T[0, 0, 1] = T[1, 0, 2] = T[2, 0, 0] = 1.0
    demos = Trajectories(states=[[0, 2]])
    with pytest.raises(ValueError, match="trajectory 0 moves from state 0 at t = 0 to state 2"):
        handlers.seed(boltzmann_irl_model, rng_seed=0)(demos, mdp=MDP(transitions=T))
    # With the action observed the move is not scored (only π(a|s) is): a warning.
    T2 = np.zeros((3, 2, 3))
    T2[:, 0] = T[:, 0]
    T2[:, 1, 0] = 1.0
    observed = Trajectories(states=[[0, 2]], actions=[[1, -1]])
    with pytest.warns(ImpossibleTransitionWarning, match="does not score such moves"):
        handlers.seed(boltzmann_irl_model, rng_seed=0)(observed, mdp=MDP(transitions=T2))


# -- simulation-based calibration -----------------------------------------------------------
def sbc_pvalues(weight_prior=None):
    """Talts et al. (2018): with w ~ prior and data ~ p(· | w), the rank of each true weight
    among (thinned) posterior draws is uniform.  100 datasets of demonstrations with 30% of
    the actions missing.  The 100 posteriors are sampled as one: NUTS on their product (the
    weights of all datasets stacked, the model's own log density vmapped over the datasets),
    which is exact for every factor and costs one batched planner per gradient.  Chi-square
    test of the ranks in 10 bins per weight, at the declared false-alarm rate."""
    rng = np.random.default_rng(99)
    S, A, F, D = 4, 2, 2, 100
    T = rng.dirichlet(np.ones(S), size=(S, A))
    phi = 2.0 * rng.normal(size=(S, F))  # rewards large enough for informative data
    mdp = MDP(transitions=T)
    w_true = rng.normal(size=(D, F))
    states, actions = [], []
    for d in range(D):
        q = np_soft_q(T, (phi @ w_true[d])[:, None] * np.ones(A), discount=0.8)
        policy = np.exp(q - _np_logsumexp(q, -1)[:, None])
        s_d, a_d = _simulate(rng, T, policy, 4, 6)
        a_d[rng.random(a_d.shape) < 0.3] = MISSING_ACTION
        states.append(s_d)
        actions.append(a_d)
    one = Trajectories(states=states[0], actions=actions[0])
    # A batch of datasets: the same pytree with a leading axis [D, N, T] (checked one by one).
    for s_d, a_d in zip(states, actions, strict=True):
        Trajectories(states=s_d, actions=a_d).validate_for(mdp)
    stacked = type(one).tree_unflatten(
        None,
        (jnp.asarray(np.stack(states)), jnp.asarray(np.stack(actions)), jnp.ones((D, 4, 6), bool)),
    )

    def log_joint(w, demos):
        kw = {"mdp": mdp, "features": phi, "discount": 0.8, "weight_prior": weight_prior}
        return log_density(boltzmann_irl_model, (demos,), kw, {"w": w})[0]

    def potential(params):
        return -jnp.sum(jax.vmap(log_joint)(params["w"], stacked))

    num_draws, thin = 49, 8
    mcmc = MCMC(
        NUTS(potential_fn=potential),
        num_warmup=150,
        num_samples=num_draws * thin,
        thinning=thin,
        num_chains=1,
        progress_bar=False,
    )
    mcmc.run(jax.random.PRNGKey(0), init_params={"w": jnp.zeros((D, F))})
    draws = np.asarray(mcmc.get_samples()["w"])  # [L, D, F]
    ranks = (draws < w_true[None]).sum(0)  # [D, F]
    counts = [np.bincount(ranks[:, f] * 10 // (num_draws + 1), minlength=10) for f in range(F)]
    return np.array([chi_square_pvalue(c, np.full(10, 0.1)) for c in counts]), counts


@pytest.mark.slow
def test_simulation_based_calibration():
    """The ranks are uniform for every weight (Bonferroni over the weights)."""
    pvalues, counts = sbc_pvalues()
    assert np.all(pvalues > FALSE_ALARM / len(pvalues)), (pvalues, counts)


@pytest.mark.slow
def test_simulation_based_calibration_fails_for_a_wrong_posterior():
    """The check has power: posteriors computed under a prior half as wide as the one that
    drew the weights (a sampler targeting the wrong posterior) give non-uniform ranks."""
    pvalues, counts = sbc_pvalues(dist.Normal(0.0, 0.5).expand([2]).to_event(1))
    assert np.min(pvalues) < FALSE_ALARM / len(pvalues), (pvalues, counts)


def test_nuts_fit_with_a_move_the_observed_action_cannot_produce():
    """Such a move is not scored (actions are scored by π(a|s) alone), so the model warns at
    set-up; the warning's message must not index the data inside NUTS's trace (it once raised
    ``ConcretizationTypeError`` there)."""
    import warnings

    from behaviorzoo.datasets import Trajectories, gridworld
    from behaviorzoo.inference import fit
    from behaviorzoo.models.reward import boltzmann_irl_model

    mdp = gridworld(3, 1, actions=4)  # deterministic moves
    bad = next(a for a in range(4) if float(mdp.transition_prob(0, a, 1)) == 0)
    demos = Trajectories(
        states=np.array([[0, 1, 2]]), actions=np.array([[bad, 0, 0]]), mask=np.ones((1, 3), bool)
    )
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        idata = fit(
            boltzmann_irl_model,
            demos,
            mdp=mdp,
            num_samples=10,
            num_warmup=10,
            num_chains=1,
            progress_bar=False,
        )
    assert np.all(np.isfinite(idata.posterior["w"].values))
