"""NUTS within the collapsed Gibbs sweep (``inference/numpyro/nuts_within_gibbs.py``) against
the slice block.

The parameter given a prior (β of BNIRL; α and the CRP concentration of the DPMM policy
model) is sampled two ways -- NUTS-in-HMCGibbs (one long chain, thinned by its effective
sample size so that the kept draws are close to independent) and the slice block of ``fit``
(many independent short chains, one draw each) -- and the two samples are compared by a
two-sample Kolmogorov-Smirnov test at a declared false-alarm rate (Bonferroni over the
comparisons of a test).  β is also checked against numerical quadrature of its exact marginal.
"""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from numpyro.diagnostics import effective_sample_size
from numpyro.infer import MCMC, HMCGibbs
from scipy.special import gammaln, logsumexp
from scipy.stats import gamma as gamma_dist
from scipy.stats import ks_2samp
from stats_helpers import chi_square_pvalue, set_partitions

from behaviorzoo.datasets import MDP, Trajectories
from behaviorzoo.inference import fit, predictive_policy, summary_table
from behaviorzoo.inference.numpyro import nuts_within_gibbs as nwg
from behaviorzoo.inference.numpyro.kernels import model_table_permutation
from behaviorzoo.inference.numpyro.nuts_within_gibbs import collapsed_gibbs_sites, nuts_within_gibbs
from behaviorzoo.inference.numpyro.trace import trace_model
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import subgoal as sg

FALSE_ALARM = 1e-3
GAMMA = 0.8  # discount of the subgoal MDPs
ETA = 0.8  # CRP concentration of BNIRL
STEPS = [(0, 0), (1, 1), (2, 1), (1, 0), (0, 0)]  # (s, a) of the observed steps, in order


def tiny_subgoal():
    """Three states, two actions, five observed steps (the subgoal models' test problem)."""
    rng = np.random.default_rng(5)
    T = rng.dirichlet(np.ones(3) * 0.6, size=(3, 2))
    mdp = MDP(transitions=T, coords=np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    demos = Trajectories(
        states=np.array([[0, 1, 2], [2, 1, 0]]),
        actions=np.array([[0, 1, 1], [1, 0, 0]]),
        mask=np.array([[True, True, False], [True, True, True]]),
    )
    return mdp, demos


def tiny_policy():
    """Three states, two actions, four latent actions (the policy models' test problem)."""
    rng = np.random.default_rng(11)
    T = rng.dirichlet(np.ones(3) * 0.7, size=(3, 2))
    mdp = MDP(transitions=T, coords=np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    return mdp, Trajectories(states=np.array([[0, 1, 2], [2, 1, 0]]))


def thinned(draws):
    """Every ``ceil(n / ESS)``-th draw of one chain: approximately independent draws."""
    draws = np.asarray(draws)
    ess = float(effective_sample_size(draws[None]))
    return draws[:: max(1, int(np.ceil(len(draws) / ess)))]


def nuts_gibbs_draws(model, demos, mdp, *, seed, num_samples, **kwargs):
    mcmc = MCMC(
        nuts_within_gibbs(model), num_warmup=300, num_samples=num_samples, progress_bar=False
    )
    mcmc.run(jax.random.PRNGKey(seed), demos, mdp=mdp, **kwargs)
    return {k: np.asarray(v) for k, v in mcmc.get_samples().items()}


def slice_draws(model, demos, mdp, *, seed, num_chains, **kwargs):
    idata = fit(
        model,
        demos,
        mdp=mdp,
        num_samples=1,
        num_warmup=40,
        num_chains=num_chains,
        chain_method="vectorized",
        seed=seed,
        progress_bar=False,
        **kwargs,
    )
    return idata.posterior


def numpy_q(T, goal, gamma, iters=2000):
    S, A, _ = T.shape
    R = (np.arange(S) == goal).astype(float)
    V = np.zeros(S)
    for _ in range(iters):
        Q = R[:, None] + gamma * T @ V
        V = Q.max(1)
    return Q


def crp_log_prior(z, eta):
    sizes = np.bincount(z)
    return len(sizes) * np.log(eta) + gammaln(eta) - gammaln(eta + len(z)) + gammaln(sizes).sum()


def beta_posterior_cdf(mdp, grid):
    """CDF of p(β | D) on ``grid`` under BNIRL with β ~ Gamma(2, 1): every partition of the
    five steps enumerated, the table subgoals summed out (plain NumPy)."""
    ll = step_log_lik(mdp, grid)
    terms = [collapsed_log_joint(z, ll) for z in set_partitions(len(STEPS))]
    log_post = gamma_dist.logpdf(grid, 2.0, scale=1.0) + logsumexp(np.stack(terms), axis=0)
    w = np.exp(log_post - log_post.max())
    return np.cumsum(w) / w.sum()


def bnirl_beta_pvalues(seed=0, *, against_slice=True):
    """p-values of β by NUTS-in-Gibbs against the slice block (KS; NaN unless
    ``against_slice``) and quadrature (χ²)."""
    mdp, demos = tiny_subgoal()
    kwargs = {"discount": GAMMA, "beta": dist.Gamma(2.0, 1.0), "concentration": ETA}
    nuts = nuts_gibbs_draws(sg.bnirl_model, demos, mdp, seed=seed, num_samples=2000, **kwargs)
    beta = thinned(nuts["beta"])
    p_slice = np.nan
    if against_slice:
        ref = slice_draws(sg.bnirl_model, demos, mdp, seed=seed + 4, num_chains=2000, **kwargs)
        p_slice = ks_2samp(beta, ref["beta"].values.ravel()).pvalue
    grid = np.linspace(1e-3, 12.0, 1200)
    edges = np.interp(np.linspace(0, 1, 11)[1:-1], beta_posterior_cdf(mdp, grid), grid)
    counts = np.bincount(np.searchsorted(edges, beta), minlength=10)
    return p_slice, chi_square_pvalue(counts, np.full(10, 0.1)), nuts


@pytest.mark.slow
def test_bnirl_beta_by_nuts_in_gibbs_matches_slice_block_and_quadrature():
    p_slice, p_quad, nuts = bnirl_beta_pvalues()
    assert p_slice > FALSE_ALARM / 2, p_slice
    assert p_quad > FALSE_ALARM / 2, p_quad
    # The model's sites hold consistent values: every subgoal is a candidate index and the
    # partition labels are slots of the CRP.
    assert nuts["table_subgoal"].min() >= 0 and nuts["table_subgoal"].max() < 3
    assert nuts["partition"].min() >= 0 and nuts["partition"].max() < len(STEPS)


def ddbnirl_s_beta_pvalue(seed=2):
    """KS p-value of β by NUTS-in-Gibbs against the slice block under ddBNIRL-S, whose
    partition is a ddCRP over the states (the collapsed block sweeps links, not labels)."""
    mdp, demos = tiny_subgoal()
    kwargs = {"discount": GAMMA, "beta": dist.Gamma(2.0, 1.0), "self_weight": ETA}
    kwargs["distances"] = "grid"
    nuts = nuts_gibbs_draws(sg.ddbnirl_s_model, demos, mdp, seed=seed, num_samples=1500, **kwargs)
    ref = slice_draws(sg.ddbnirl_s_model, demos, mdp, seed=seed + 4, num_chains=1500, **kwargs)
    return ks_2samp(thinned(nuts["beta"]), ref["beta"].values.ravel()).pvalue, nuts


@pytest.mark.slow
def test_ddbnirl_s_beta_by_nuts_in_gibbs_matches_slice_block():
    p, nuts = ddbnirl_s_beta_pvalue()
    assert p > FALSE_ALARM, p
    links = nuts["links"]  # every state links to a state (its own index: a table's root)
    assert links.min() >= 0 and links.max() < 3


def test_slot_permutation_maps_sampler_slots_to_the_model_tables():
    """Link sweeps keep tables in free-list slots; the model indexes per-table sites by the
    smallest customer on each cycle.  The permutation must send every customer's slot to its
    model table and be a bijection (empty slots fill the unused indices)."""
    from types import SimpleNamespace

    from behaviorzoo.models.priors import link_components

    links = jnp.array([1, 1, 4, 2, 4, 0])  # tables {0, 1, 5} (cycle 1) and {2, 3, 4} (cycle 4)
    labels = jnp.array([3, 3, 0, 0, 0, 3])  # the sampler's slots: 3 and 0
    pst = SimpleNamespace(links=links, labels=labels, table_sizes=jnp.array([3, 0, 0, 3, 0, 0]))
    perm = np.asarray(model_table_permutation(pst, link_components(links)))
    canon = np.asarray(link_components(links))
    assert sorted(perm) == list(range(6))
    np.testing.assert_array_equal(perm[np.asarray(labels)], canon)
    # Label sweeps: the model reads the sampler's labels themselves, the identity.
    np.testing.assert_array_equal(model_table_permutation(pst, labels), np.arange(6))


def _stale_beta(update):
    """A broken collapsed block: its sweep reads β = 6 whatever NUTS moved it to."""

    def broken(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites):
        hmc_sites = {**hmc_sites, "beta": np.float32(6.0)}
        return update(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites)

    return broken


def _stale_subgoals(update):
    """A broken collapsed block: the partition moves but the table subgoals keep their old
    values (a stale g paired with a new z is not a draw of p(g | z, β, D))."""

    def broken(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites):
        out, new = update(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites)
        site = info["subgoal_infer"]["subgoal"]
        return {**out, site: jnp.asarray(gibbs_sites[site]).astype(out[site].dtype)}, new

    return broken


@pytest.mark.slow
@pytest.mark.parametrize("breakage", [_stale_beta, _stale_subgoals], ids=lambda f: f.__name__)
def test_beta_check_fails_for_a_broken_gibbs_block(breakage, monkeypatch):
    """The quadrature check of the test above has power: it rejects a block that sweeps the
    partition at a stale β, and one that leaves the table subgoals stale."""
    monkeypatch.setattr(nwg, "_update", breakage(nwg._update))
    _, p_quad, _ = bnirl_beta_pvalues(against_slice=False)
    assert p_quad < FALSE_ALARM / 2, p_quad


def dpmm_pvalues(seed=1):
    """KS p-values of α and η by NUTS-in-Gibbs against the slice block (DPMM policy model)."""
    mdp, demos = tiny_policy()
    kwargs = {"alpha": dist.Gamma(2.0, 2.0), "concentration": dist.Gamma(2.0, 2.0)}
    nuts = nuts_gibbs_draws(pr.dpmm_model, demos, mdp, seed=seed, num_samples=1500, **kwargs)
    ref = slice_draws(pr.dpmm_model, demos, mdp, seed=seed + 2, num_chains=1500, **kwargs)
    pvalues = tuple(
        ks_2samp(thinned(nuts[name]), ref[name].values.ravel()).pvalue
        for name in ("alpha", "concentration")
    )
    return pvalues, nuts


@pytest.mark.slow
def test_dpmm_alpha_and_concentration_by_nuts_in_gibbs_match_slice_block():
    """Part I: α (Dirichlet policies) and η (CRP over states) both by NUTS, with the latent
    actions, the partition (labels + split-merge) and the table policies θ in the Gibbs block."""
    (p_alpha, p_eta), nuts = dpmm_pvalues()
    assert p_alpha > FALSE_ALARM / 2, p_alpha
    assert p_eta > FALSE_ALARM / 2, p_eta
    # θ rows are probability vectors (drawn from their Dirichlet conditional each sweep).
    np.testing.assert_allclose(nuts["policy"].sum(-1), 1.0, rtol=1e-5)


def test_gibbs_sites_read_from_the_trace():
    mdp, demos = tiny_subgoal()
    tr = trace_model(sg.bnirl_model, (demos,), {"mdp": mdp, "beta": dist.Gamma(2.0, 1.0)})
    assert set(collapsed_gibbs_sites(tr)) == {"partition", "table_subgoal"}
    mdp, demos = tiny_policy()
    tr = trace_model(pr.ddcrp_model, (demos,), {"mdp": mdp, "alpha": dist.Gamma(2.0, 2.0)})
    assert set(collapsed_gibbs_sites(tr)) == {"links", "policy"}  # the actions: summed out
    assert isinstance(nuts_within_gibbs(pr.ddcrp_model), HMCGibbs)


def test_bad_input():
    mdp, demos = tiny_subgoal()
    tr = trace_model(sg.bnirl_model, (demos,), {"mdp": mdp})  # β fixed: nothing for NUTS
    with pytest.raises(ValueError, match="no site for NUTS"):
        collapsed_gibbs_sites(tr)
    with pytest.raises(ValueError, match="split_merge_moves"):
        nuts_within_gibbs(sg.bnirl_model, split_merge_moves=-1)
    with pytest.raises(ValueError, match="split_merge_moves"):
        nuts_within_gibbs(sg.bnirl_model, split_merge_moves=True)
    with pytest.raises(ValueError, match="model"):
        nuts_within_gibbs("bnirl")


def step_log_lik(mdp, beta):
    """``log p(a_n | s_n, g)`` of the five steps under normalised-Q BNIRL, ``[B, N, G]``."""
    qn = []
    for g in range(3):
        Q = numpy_q(np.asarray(mdp.transitions), g, GAMMA)
        lo, hi = Q.min(1, keepdims=True), Q.max(1, keepdims=True)
        qn.append(np.where(hi - lo > 1e-9, (Q - lo) / np.maximum(hi - lo, 1e-300), 0.0))
    qn = np.stack([[qn[g][s] for g in range(3)] for s, _ in STEPS])  # [N, G, A]
    acts = np.array([a for _, a in STEPS])
    bq = np.asarray(beta)[:, None, None, None] * qn[None]
    return np.take_along_axis(bq, acts[None, :, None, None], -1)[..., 0] - logsumexp(bq, -1)


def collapsed_log_joint(z, ll):
    """``log p(z, D, β)`` with the table subgoals summed out, for log likelihoods ``ll [B, N, G]``
    of the β values and Gamma(2, 1) priors (without β's prior: added by the caller)."""
    oh = np.eye(max(z) + 1)[list(z)]
    stats = np.einsum("nk,bng->bkg", oh, ll)
    return crp_log_prior(np.array(z), ETA) + logsumexp(np.log(1 / 3) + stats, 2).sum(1)


def exact_num_tables(mdp, grid):
    """``P(number of tables = k | D)`` under BNIRL with β ~ Gamma(2, 1), β integrated out on
    ``grid`` (every partition of the five steps enumerated)."""
    ll = step_log_lik(mdp, grid)
    log_prior_beta = gamma_dist.logpdf(grid, 2.0, scale=1.0)
    by_k = {}
    for z in set_partitions(len(STEPS)):
        lp = collapsed_log_joint(z, ll) + log_prior_beta
        by_k.setdefault(max(z) + 1, []).append(logsumexp(lp))
    ks = sorted(by_k)
    logp = np.array([logsumexp(by_k[k]) for k in ks])
    return np.array(ks), np.exp(logp - logsumexp(logp))


@pytest.fixture(scope="module")
def nuts_fit():
    """``fit(..., parameter_sampler="nuts")`` and a short slice-block ``fit`` of tiny BNIRL."""
    mdp, demos = tiny_subgoal()
    kwargs = {"discount": GAMMA, "beta": dist.Gamma(2.0, 1.0), "concentration": ETA}
    common = {"mdp": mdp, "progress_bar": False, "num_chains": 2, **kwargs}
    nuts = fit(
        sg.bnirl_model,
        demos,
        num_samples=1000,
        num_warmup=200,
        chain_method="sequential",
        seed=3,
        parameter_sampler="nuts",
        **common,
    )
    ref = fit(sg.bnirl_model, demos, num_samples=20, num_warmup=5, seed=7, **common)
    return mdp, nuts, ref


def test_fit_with_nuts_parameter_sampler_has_the_slice_layout(nuts_fit):
    mdp, nuts, ref = nuts_fit
    assert set(nuts.posterior.data_vars) == set(ref.posterior.data_vars)
    assert set(nuts.assignments.data_vars) == set(ref.assignments.data_vars)
    assert set(nuts.sample_stats.data_vars) >= {"log_joint", "diverging", "accept_prob"}
    assert nuts.posterior.attrs["kernel"] == "NUTS within collapsed Gibbs"
    assert "hyper beta (NUTS)" in nuts.posterior.attrs["blocks"]
    for group, name in (("assignments", "partition"), ("assignments", "subgoal")):
        assert nuts[group][name].dtype == ref[group][name].dtype, name
    assert nuts.posterior["num_tables"].dtype == ref.posterior["num_tables"].dtype
    # Canonical labels (first appearance order), as the slice kernel reports them.
    z = nuts.assignments["partition"].values.reshape(-1, len(STEPS))
    assert np.all(z[:, 0] == 0) and np.all(np.diff(np.maximum.accumulate(z, 1), axis=1) <= 1)
    # The reported log joint is the collapsed log joint (+ β's log prior) of the reported draw.
    beta = nuts.posterior["beta"].values.ravel()
    lj = nuts.sample_stats["log_joint"].values.ravel()
    pick = np.linspace(0, len(beta) - 1, 25).astype(int)
    exact = [
        collapsed_log_joint(tuple(z[i]), step_log_lik(mdp, beta[i : i + 1]))[0]
        + gamma_dist.logpdf(beta[i], 2.0)
        for i in pick
    ]
    np.testing.assert_allclose(lj[pick], exact, rtol=1e-5, atol=1e-4)
    pi = predictive_policy(nuts)
    np.testing.assert_allclose(pi.sum(-1), 1.0, rtol=1e-5)
    names = [r["name"] for r in summary_table(nuts)]
    assert names[:2] == ["log_joint", "num_tables"] and "beta" in names


def test_fit_with_nuts_parameter_sampler_targets_the_posterior(nuts_fit):
    """β against quadrature and the number of tables against enumeration, from ``fit``."""
    mdp, nuts, _ = nuts_fit
    tests = {}
    beta = np.concatenate([thinned(c) for c in nuts.posterior["beta"].values])
    grid = np.linspace(1e-3, 12.0, 1200)
    edges = np.interp(np.linspace(0, 1, 11)[1:-1], beta_posterior_cdf(mdp, grid), grid)
    counts = np.bincount(np.searchsorted(edges, beta), minlength=10)
    tests["beta vs quadrature"] = chi_square_pvalue(counts, np.full(10, 0.1))
    ks, probs = exact_num_tables(mdp, grid)
    tables = np.concatenate([thinned(c) for c in nuts.posterior["num_tables"].values])
    observed = np.array([np.sum(tables == k) for k in ks])
    assert observed.sum() == len(tables)
    tests["tables vs enumeration"] = chi_square_pvalue(observed, probs)
    print(tests)
    for name, p in tests.items():
        assert p > FALSE_ALARM / len(tests), (name, p, tests)


def test_fit_parameter_sampler_bad_input():
    mdp, demos = tiny_subgoal()
    with pytest.raises(ValueError, match="parameter_sampler: expected 'slice' or 'nuts'"):
        fit(sg.bnirl_model, demos, mdp=mdp, parameter_sampler="hmc")
    with pytest.raises(ValueError, match="parameter_sampler: 'nuts' needs a parameter"):
        fit(sg.bnirl_model, demos, mdp=mdp, parameter_sampler="nuts", num_samples=5)
    with pytest.raises(ValueError, match="chain_method: parameter_sampler='nuts'"):
        fit(
            sg.bnirl_model,
            demos,
            mdp=mdp,
            beta=dist.Gamma(2.0, 1.0),
            parameter_sampler="nuts",
            chain_method="vectorized",
        )
