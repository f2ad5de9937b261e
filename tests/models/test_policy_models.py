"""Part I models through `fit`: joint exactness over (partition, latent actions), the model's
log density against the kernel's collapsed joint, predictions, and bad input."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy.special import gammaln, logsumexp
from scipy.stats import dirichlet
from stats_helpers import canon, chi_square_pvalue, set_partitions

from behaviorzoo.datasets import MDP, Trajectories, circular_task_continuous, sample_trajectories
from behaviorzoo.datasets import circular_continuous_expert as cont_expert
from behaviorzoo.inference import coclustering, fit, predictive_policy
from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs, kernel_for
from behaviorzoo.inference.numpyro.trace import read_model
from behaviorzoo.inference.samplers import actions as gibbs
from behaviorzoo.inference.samplers import partition
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import priors

FALSE_ALARM = 1e-3
ALPHA = 0.8


def tiny():
    rng = np.random.default_rng(11)
    T = rng.dirichlet(np.ones(3) * 0.7, size=(3, 2))
    mdp = MDP(transitions=T, coords=np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    demos = Trajectories(states=np.array([[0, 1, 2], [2, 1, 0]]))  # 4 latent actions
    return mdp, demos


def exact_joint(mdp, demos, log_prior_of):
    """Plain NumPy: p(partition, a | s) over every partition key and latent action vector."""
    T = np.asarray(mdp.transitions)
    steps = [(0, 1), (1, 2), (2, 1), (1, 0)]  # (s_t, s_{t+1}) in (trajectory, t) order

    def lb(x):
        return gammaln(x).sum(-1) - gammaln(x.sum(-1))

    out = {}
    for key, z in log_prior_of():
        for acts in itertools.product(range(2), repeat=4):
            lp = key[1]
            counts = {}
            for (s, n), a in zip(steps, acts, strict=True):
                lp += np.log(T[s, a, n])
                counts.setdefault(z[s], np.zeros(2))[a] += 1
            lp += sum(lb(ALPHA + c) - lb(np.full(2, ALPHA)) for c in counts.values())
            k = (key[0], acts)
            out[k] = np.logaddexp(out.get(k, -np.inf), lp)
    keys = list(out)
    v = np.array([out[k] for k in keys])
    return keys, np.exp(v - logsumexp(v))


def partition_action_counts(idata, keys):
    """Counts of the one-draw-per-chain ``(canonical partition, latent actions)`` over keys."""
    z = idata.assignments["partition"].values[:, 0]
    a = idata.assignments["actions"].values[:, 0]
    latent = np.asarray(idata.constant_data["latent_mask"].values).astype(bool)
    index = {k: i for i, k in enumerate(keys)}
    counts = np.zeros(len(keys))
    for zi, ai in zip(z, a[:, latent], strict=True):
        counts[index[(canon(zi), tuple(int(v) for v in ai))]] += 1
    return counts


def crp_prior(eta):
    for z in set_partitions(3):
        sizes = np.bincount(z)
        lp = len(sizes) * np.log(eta) + gammaln(eta) - gammaln(eta + 3) + gammaln(sizes).sum()
        yield (z, lp), z


def finite_prior(K, g):
    for z in itertools.product(range(K), repeat=3):
        m = np.bincount(z, minlength=K)
        lp = gammaln(g) - gammaln(g + 3) + np.sum(gammaln(m + g / K) - gammaln(g / K))
        yield (z, lp), z


def _find(parent, a):
    while parent[a] != a:
        a = parent[a]
    return a


def ddcrp_prior(mdp, eta, decay):
    d = np.asarray(priors.euclidean_distances(mdp.coords))
    lw = np.array(decay.log_weight(d))
    np.fill_diagonal(lw, np.log(eta))
    norm = logsumexp(lw, axis=1).sum()
    for links in itertools.product(range(3), repeat=3):
        lp = sum(lw[i, j] for i, j in enumerate(links)) - norm
        parent = list(range(3))
        for i, j in enumerate(links):
            parent[_find(parent, i)] = _find(parent, j)
        z = canon([_find(parent, i) for i in range(3)])
        yield (z, lp), z


CASES = {
    "dpmm": (pr.dpmm_model, {"concentration": 0.7}, lambda mdp: crp_prior(0.7), True),
    "finite": (
        pr.clustering_model,
        {"num_clusters": 2, "concentration": 1.3},
        lambda mdp: finite_prior(2, 1.3),
        False,
    ),
    "ddcrp": (
        pr.ddcrp_model,
        {"self_weight": 0.9, "decay": priors.ExponentialDecay(1.2)},
        lambda mdp: ddcrp_prior(mdp, 0.9, priors.ExponentialDecay(1.2)),
        True,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_joint_posterior_over_partition_and_actions_matches_enumeration(name):
    model, kwargs, prior_fn, canonical = CASES[name]
    mdp, demos = tiny()
    keys, probs = exact_joint(mdp, demos, lambda: prior_fn(mdp))
    if canonical:  # CRP-type posteriors are over partitions, so merge label vectors
        merged = {}
        for k, p in zip(keys, probs, strict=True):
            kk = (canon(k[0]), k[1])
            merged[kk] = merged.get(kk, 0.0) + p
        keys, probs = list(merged), np.array(list(merged.values()))
    idata = fit(
        model,
        demos,
        mdp=mdp,
        alpha=ALPHA,
        num_samples=1,
        num_warmup=25,
        num_chains=4000,
        chain_method="vectorized",
        seed=1,
        progress_bar=False,
        **kwargs,
    )
    z = idata.assignments["partition"].values[:, 0]
    a = idata.assignments["actions"].values[:, 0]
    latent = np.asarray(idata.constant_data["latent_mask"].values).astype(bool)
    index = {k: i for i, k in enumerate(keys)}
    counts = np.zeros(len(keys))
    for zi, ai in zip(z, a[:, latent], strict=True):
        label = canon(zi) if canonical else tuple(int(v) for v in zi)
        if not canonical:
            # Finite labels are stored canonically; map back by trying both labellings.
            label = None
            for perm in itertools.permutations(range(2)):
                cand = tuple(perm[v] for v in zi)
                if (cand, tuple(int(v) for v in ai)) in index:
                    label = cand
                    break
        counts[index[(label, tuple(int(v) for v in ai))]] += 1
    if not canonical:
        # Canonical storage identifies label vectors up to a permutation: compare classes.
        cls = {}
        for k, p in zip(keys, probs, strict=True):
            cls.setdefault((canon(k[0]), k[1]), 0.0)
            cls[(canon(k[0]), k[1])] += p
        ck = list(cls)
        cidx = {k: i for i, k in enumerate(ck)}
        ccounts = np.zeros(len(ck))
        for zi, ai in zip(z, a[:, latent], strict=True):
            ccounts[cidx[(canon(zi), tuple(int(v) for v in ai))]] += 1
        counts, probs = ccounts, np.array([cls[k] for k in ck])
    assert chi_square_pvalue(counts, probs) > FALSE_ALARM


@pytest.mark.parametrize("name", ["dpmm", "finite", "ddcrp"])
def test_model_log_density_equals_kernel_collapsed_joint(name):
    model, kwargs, _, _ = CASES[name]
    mdp, demos = tiny()
    kw = {"mdp": mdp, "alpha": ALPHA, **kwargs}
    kernel, _ = kernel_for(model, (demos,), kw)
    assert isinstance(kernel, CollapsedGibbs)
    problem = read_model(model, (demos,), kw)
    comp = problem.data.component
    customer = comp["customer"]
    T = problem.spec.num_slots
    base = gibbs.ActionProblem(
        customer, comp["log_lik"], comp["latent"], comp["counted"], jnp.full((T, 2), ALPHA)
    )
    state = kernel.init(jax.random.PRNGKey(0), 0, None, (demos,), kw)
    rng = np.random.default_rng(0)
    for _ in range(5):
        state = kernel.sample(state, (demos,), kw)
        pst = state.inner.partition
        site = "links" if name == "ddcrp" else "partition"
        value = pst.links if name == "ddcrp" else pst.labels
        theta = rng.dirichlet(np.ones(2), size=T)
        actions = state.z["actions"]
        # The model sums the actions out: its density is p(z, θ, D).  With the kernel's
        # augmented actions a, p(z, θ, D) p(a | z, θ, D) = p(z, a, D) p(θ | z, a): the
        # collapsed joint times the Dirichlet conditional of θ.
        joint, _ = log_density(model, (demos,), kw, {site: value, "policy": jnp.asarray(theta)})
        problem_k = base._replace(parent_index=pst.labels[customer])
        # The model labels ddCRP tables by link_components, the kernel by slots: the joint is
        # label-invariant, the conditional of θ must use the model's labels.
        model_labels = priors.link_components(value) if name == "ddcrp" else value
        model_problem = base._replace(parent_index=model_labels[customer])
        counts = np.asarray(gibbs.action_counts(model_problem, actions))
        log_cond = sum(dirichlet.logpdf(theta[k], ALPHA + counts[k]) for k in range(T))
        logits = np.log(theta[np.asarray(model_labels)[np.asarray(customer)]]) + np.asarray(
            comp["log_lik"]
        )
        chosen = np.take_along_axis(logits, np.asarray(actions)[:, None], 1)[:, 0]
        log_actions = np.sum(
            np.where(np.asarray(comp["latent"]), chosen - logsumexp(logits, axis=1), 0.0)
        )
        want = float(gibbs.collapsed_log_joint(problem_k, actions)) + float(
            partition.log_prior(problem.spec.prior, pst, problem.data.prior)
        )
        np.testing.assert_allclose(float(joint) + log_actions - log_cond, want, rtol=1e-7)
        np.testing.assert_allclose(float(state.log_joint), want, rtol=1e-9)


def test_ddcrp_generalises_to_unvisited_states_and_reports_partition():
    mdp, demos = tiny()
    idata = fit(
        pr.ddcrp_model,
        demos,
        mdp=mdp,
        num_samples=200,
        num_warmup=50,
        num_chains=2,
        seed=0,
        progress_bar=False,
    )
    assert idata.assignments["partition"].shape == (2, 200, 3)
    assert idata.assignments["links"].shape == (2, 200, 3)
    assert idata.posterior["num_tables"].shape == (2, 200)
    pi = predictive_policy(idata)
    np.testing.assert_allclose(pi.sum(-1), 1.0, rtol=1e-6)
    co = coclustering(idata)
    np.testing.assert_allclose(np.diag(co), 1.0)
    np.testing.assert_allclose(co, co.T)


def test_continuous_ddcrp_fit_and_query_predictions():
    env = circular_task_continuous()
    demos = sample_trajectories(jax.random.PRNGKey(0), env, cont_expert(env), 3, 5)
    demos = demos.replace(actions=None)
    idata = fit(
        pr.ddcrp_model,
        demos,
        mdp=env,
        decay=priors.ExponentialDecay(2.0),
        num_samples=40,
        num_warmup=10,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    assert idata.assignments["partition"].shape == (1, 40, 12)  # 3 x 4 points with a successor
    per_point = predictive_policy(idata)
    assert per_point.shape == (12, 16)
    query = np.array([[0.0, 5.0], [100.0, 100.0]])
    pred, sd = predictive_policy(idata, query_points=query, return_sd=True)
    assert pred.shape == (2, 16) and np.all(sd >= 0)
    np.testing.assert_allclose(pred.sum(-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(pred[1], 1 / 16, atol=1e-6)  # far away: only the self-link
    with pytest.raises(ValueError, match="query_points: expected shape"):
        predictive_policy(idata, query_points=np.zeros((2, 3)))


def test_bad_input():
    mdp, demos = tiny()
    with pytest.raises(ValueError, match="num_clusters"):
        fit(pr.clustering_model, demos, mdp=mdp, num_clusters=0)
    with pytest.raises(ValueError, match="scale"):
        fit(pr.ddcrp_model, demos, mdp=mdp, decay=priors.ExponentialDecay(-1.0))
    with pytest.raises(ValueError, match=r"distances: expected a \[3, 3\] matrix"):
        fit(pr.ddcrp_model, demos, mdp=mdp, distances=np.ones((2, 2)))
    with pytest.raises(ValueError, match="non-negative"):
        fit(pr.ddcrp_model, demos, mdp=mdp, distances=-np.ones((3, 3)))
    with pytest.raises(ValueError, match="continuous-state"):
        fit(pr.dpmm_model, Trajectories(states=np.zeros((1, 3, 2))), mdp=mdp)
    with pytest.raises(ValueError, match="coordinate trajectories"):
        fit(pr.ddcrp_model, demos, mdp=circular_task_continuous())
    import numpyro.distributions as dist

    with pytest.raises(ValueError, match=r"self_weight: expected a prior on \(0, inf\)"):
        fit(pr.ddcrp_model, demos, mdp=mdp, self_weight=dist.Normal(0.0, 1.0))
    with pytest.raises(ValueError, match="partition_prior"):
        fit(
            pr.clustering_model,
            demos,
            mdp=mdp,
            num_clusters=2,
            partition_prior=priors.ChineseRestaurantProcess(3),
        )


@pytest.mark.parametrize("hyper", ["self_weight", "alpha"])
def test_hyperprior_blocks_match_quadrature(hyper):
    """Gamma priors on η or α: the joint of (partition, actions) and E[hyper] against
    enumeration with the hyperparameter integrated out by quadrature."""
    import numpyro.distributions as dist
    from scipy.stats import gamma as gamma_dist
    from scipy.stats import norm

    mdp, demos = tiny()
    decay = priors.ExponentialDecay(1.2)
    grid = np.exp(np.linspace(np.log(1e-3), np.log(60.0), 600))
    dlog = np.log(grid[1]) - np.log(grid[0])
    log_prior_h = gamma_dist.logpdf(grid, 2.0, scale=0.5) + np.log(grid) + np.log(dlog)
    joint, hyper_mean = {}, {}
    for h, lph in zip(grid, log_prior_h, strict=True):
        eta, alpha = (h, ALPHA) if hyper == "self_weight" else (0.9, h)
        keys, probs_h = _exact_with(mdp, demos, eta, alpha, decay)
        for k, lp in keys.items():
            joint[k] = np.logaddexp(joint.get(k, -np.inf), lp + lph)
            hyper_mean[k] = np.logaddexp(hyper_mean.get(k, -np.inf), lp + lph + np.log(h))
    ks = list(joint)
    lz = logsumexp([joint[k] for k in ks])
    probs = np.array([np.exp(joint[k] - lz) for k in ks])
    mean_h = np.exp(logsumexp([hyper_mean[k] for k in ks]) - lz)
    kwargs = {"decay": decay}
    if hyper == "self_weight":
        kwargs.update(self_weight=dist.Gamma(2.0, 2.0), alpha=ALPHA)
    else:
        kwargs.update(self_weight=0.9, alpha=dist.Gamma(2.0, 2.0))
    idata = fit(
        pr.ddcrp_model,
        demos,
        mdp=mdp,
        num_samples=1,
        num_warmup=40,
        num_chains=4000,
        chain_method="vectorized",
        seed=2,
        progress_bar=False,
        **kwargs,
    )
    assert chi_square_pvalue(partition_action_counts(idata, ks), probs) > FALSE_ALARM
    h = idata.posterior[hyper].values.ravel()
    zscore = (h.mean() - mean_h) / (h.std() / np.sqrt(len(h)))
    assert abs(zscore) < norm.isf(FALSE_ALARM / 2), (h.mean(), mean_h)


def _exact_with(mdp, demos, eta, alpha, decay):
    """Unnormalised log p(partition, actions | η, α) for every (canonical partition, actions)."""
    T = np.asarray(mdp.transitions)
    steps = [(0, 1), (1, 2), (2, 1), (1, 0)]
    d = np.asarray(priors.euclidean_distances(mdp.coords))
    lw = np.array(decay.log_weight(d))
    np.fill_diagonal(lw, np.log(eta))
    norm_ = logsumexp(lw, axis=1).sum()

    def lb(x):
        return gammaln(x).sum(-1) - gammaln(x.sum(-1))

    prior = {}
    for links in itertools.product(range(3), repeat=3):
        parent = list(range(3))
        for i, j in enumerate(links):
            parent[_find(parent, i)] = _find(parent, j)
        z = canon([_find(parent, i) for i in range(3)])
        lp = sum(lw[i, j] for i, j in enumerate(links)) - norm_
        prior[z] = np.logaddexp(prior.get(z, -np.inf), lp)
    out = {}
    for z, lpz in prior.items():
        for acts in itertools.product(range(2), repeat=4):
            lp = lpz
            counts = {}
            for (s, n), a in zip(steps, acts, strict=True):
                lp += np.log(T[s, a, n])
                counts.setdefault(z[s], np.zeros(2))[a] += 1
            lp += sum(lb(alpha + c) - lb(np.full(2, alpha)) for c in counts.values())
            out[(z, acts)] = lp
    return out, None


def test_prior_factory_and_prior_options():
    """``partition_model`` calls a prior factory as ``prior(num_customers, points)`` on a finite
    MDP too (``points``: its coords), the call the subgoal models make; ``clustering_model``
    refuses a ``partition_prior`` together with the concentration of the prior it replaces."""
    from numpyro import handlers

    mdp, demos = tiny()
    seen = []

    def factory(num_customers, points):
        seen.append((num_customers, np.asarray(points)))
        return priors.ChineseRestaurantProcess(num_customers, 0.7)

    handlers.trace(handlers.seed(pr.partition_model, 0)).get_trace(demos, mdp=mdp, prior=factory)
    assert seen[0][0] == 3 and np.array_equal(seen[0][1], np.asarray(mdp.coords))
    potts = priors.PottsPartition(2, 0.5, priors.grid_neighbours(mdp.coords))
    with pytest.raises(ValueError, match="partition_prior: given together with concentration"):
        fit(
            pr.clustering_model,
            demos,
            mdp=mdp,
            num_clusters=2,
            partition_prior=potts,
            concentration=2.0,
        )
