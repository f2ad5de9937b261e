"""The partition prior protocol: Pitman-Yor (built only on the protocol), a prior written here
in the test file, and a subclass of a shipped prior, each fitted through ``fit`` with no change
in ``inference`` and checked against enumeration; hyperpriors on any parameter name."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from numpyro.distributions import constraints
from scipy.special import gammaln, logsumexp
from stats_helpers import canon, chi_square_pvalue, set_partitions
from test_policy_models import ALPHA, exact_joint, partition_action_counts, tiny

from behaviorzoo.inference import fit
from behaviorzoo.inference.samplers import partition as part
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import priors

FALSE_ALARM = 1e-3


def py_log_prior(z, theta, d):
    """Pitman-Yor EPPF by the sequential seating rule (plain Python)."""
    sizes, lp = [], 0.0
    for n, k in enumerate(z):
        if k == len(sizes):
            lp += np.log(theta + d * len(sizes)) - np.log(n + theta)
            sizes.append(1)
        else:
            lp += np.log(sizes[k] - d) - np.log(n + theta)
            sizes[k] += 1
    return lp


class SizeBiasedPartition(dist.Distribution):
    """A user's own prior, written against the protocol only: ``p(z) ∝ λ^K Π_k m_k!``.

    Gibbs conditional: join table ``k`` with weight ``m_k + 1`` (the ratio of factorials),
    open a new one with ``λ``.  Unnormalised, so ``λ`` is fixed (no prior on it).
    """

    arg_constraints = {}

    def __init__(self, num_customers, weight):
        self.num_customers, self.num_slots, self.weight = num_customers, num_customers, weight
        super().__init__(batch_shape=(), event_shape=(num_customers,))

    @constraints.dependent_property(is_discrete=True, event_dim=1)
    def support(self):
        return constraints.integer_interval(0, self.num_customers - 1)

    def sampler_sweep(self):
        return part.SWEEP_LABELS

    def sampler_params(self):
        return {"weight": self.weight}

    def with_params(self, params):
        return SizeBiasedPartition(self.num_customers, params.get("weight", self.weight))

    def sampler_data(self):
        return {}

    def table_labels(self, value):
        return value

    def spec(self):
        return {"prior": "SizeBiasedPartition", "weight": self.weight}

    def label_log_weights(self, data, params, i, labels, sizes):
        first_empty = jnp.argmin(sizes > 0)
        w = jnp.where(sizes > 0, jnp.log(sizes + 1.0), -jnp.inf)
        return w.at[first_empty].set(jnp.log(params["weight"]))

    def partition_log_prob(self, data, params, labels, links, sizes):
        occupied = sizes > 0
        return jnp.sum(occupied) * jnp.log(params["weight"]) + jnp.sum(
            jnp.where(occupied, jax.scipy.special.gammaln(sizes + 1.0), 0.0)
        )

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        return jnp.where(sizes > 0, jnp.log(sizes + 1.0), -jnp.inf), jnp.log(params["weight"])

    def log_prob(self, value):
        sizes = jnp.zeros(self.num_customers).at[value].add(1.0)
        return self.partition_log_prob({}, self.sampler_params(), value, value, sizes)

    def sample(self, key, sample_shape=()):
        return jnp.zeros(sample_shape + (self.num_customers,), jnp.int32)


class MyCRP(priors.ChineseRestaurantProcess):
    """A subclass of a shipped prior (the old name-based dispatch rejected it)."""


def _check_fit(prior, log_prior_of, **kwargs):
    mdp, demos = tiny()
    keys, probs = exact_joint(mdp, demos, log_prior_of)
    merged = {}
    for k, p in zip(keys, probs, strict=True):
        kk = (canon(k[0]), k[1])
        merged[kk] = merged.get(kk, 0.0) + p
    keys, probs = list(merged), np.array(list(merged.values()))
    idata = fit(
        pr.partition_model,
        demos,
        mdp=mdp,
        prior=prior,
        alpha=ALPHA,
        num_samples=1,
        num_warmup=25,
        num_chains=4000,
        chain_method="vectorized",
        seed=3,
        progress_bar=False,
        **kwargs,
    )
    assert chi_square_pvalue(partition_action_counts(idata, keys), probs) > FALSE_ALARM
    return idata


def _enumerated(log_prior):
    def gen():
        for z in set_partitions(3):
            yield (z, log_prior(z)), z

    return gen


@pytest.mark.parametrize(
    "prior, log_prior",
    [
        (priors.PitmanYorProcess(3, 0.7, 0.4), lambda z: py_log_prior(z, 0.7, 0.4)),
        (
            SizeBiasedPartition(3, 0.6),
            lambda z: np.sum([np.log(0.6) + gammaln(c + 1) for c in np.bincount(z)]),
        ),
        (
            MyCRP(3, 0.7),
            lambda z: (
                len(np.bincount(z)) * np.log(0.7)
                + gammaln(0.7)
                - gammaln(3.7)
                + gammaln(np.bincount(z)).sum()
            ),
        ),
    ],
    ids=["pitman-yor", "user-defined", "subclass"],
)
def test_prior_through_fit_matches_enumeration(prior, log_prior):
    _check_fit(prior, _enumerated(log_prior))


def test_pitman_yor_log_prob_sampler_and_conditionals():
    M, theta, d = 5, 0.8, 0.35
    py = priors.PitmanYorProcess(M, theta, d)
    parts = set_partitions(M)
    lp = np.array([py_log_prior(z, theta, d) for z in parts])
    np.testing.assert_allclose(logsumexp(lp), 0.0, atol=1e-12)  # a normalised EPPF
    for z, want in zip(parts[:20], lp[:20], strict=True):
        assert float(py.log_prob(jnp.asarray(z))) == pytest.approx(want)
    # d = 0 is the CRP.
    crp = priors.ChineseRestaurantProcess(M, theta)
    z = jnp.asarray(parts[17])
    assert float(priors.PitmanYorProcess(M, theta, 0.0).log_prob(z)) == pytest.approx(
        float(crp.log_prob(z))
    )
    # Its sampler (the seating rule) draws partitions with the EPPF's probabilities.
    draws = np.asarray(py.sample(jax.random.PRNGKey(0), (20_000,)))
    index = {k: i for i, k in enumerate(parts)}
    counts = np.bincount([index[canon(r)] for r in draws], minlength=len(parts))
    assert chi_square_pvalue(counts, np.exp(lp)) > FALSE_ALARM


def test_hyperprior_on_any_parameter_name():
    """Priors on PY's discount and on a decay's scale are sampled by the slice block with no
    name list: the draws stay in the support and the posterior moves off the prior."""
    mdp, demos = tiny()
    idata = fit(
        pr.partition_model,
        demos,
        mdp=mdp,
        prior=priors.PitmanYorProcess(
            3, concentration=dist.Gamma(2.0, 2.0), discount=dist.Beta(1.0, 2.0)
        ),
        num_samples=200,
        num_warmup=20,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    disc = idata.posterior["discount"].values
    assert np.all((disc > 0) & (disc < 1)) and np.all(idata.posterior["concentration"].values > 0)
    idata = fit(
        pr.ddcrp_model,
        demos,
        mdp=mdp,
        decay=priors.ExponentialDecay(dist.Gamma(2.0, 1.0)),
        num_samples=200,
        num_warmup=20,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    scale = idata.posterior["decay_scale"].values
    assert np.all(scale > 0) and np.std(scale) > 0


def test_protocol_errors_name_the_argument():
    mdp, demos = tiny()
    with pytest.raises(ValueError, match="prior: expected a partition prior"):
        fit(pr.partition_model, demos, mdp=mdp, prior="crp")
    with pytest.raises(ValueError, match="prior: expected a prior over the 3 states"):
        fit(pr.partition_model, demos, mdp=mdp, prior=priors.ChineseRestaurantProcess(4))
    with pytest.raises(ValueError, match="discount"):
        priors.PitmanYorProcess(3, 1.0, 1.0)
    with pytest.raises(ValueError, match="coupling"):
        priors.PottsPartition(2, dist.Gamma(1.0, 1.0), np.zeros((3, 1), int))
    with pytest.raises(ValueError, match="width"):
        priors.WindowDecay(dist.Gamma(1.0, 1.0))
    for _ in itertools.repeat(None, 1):
        assert part.is_partition_prior(SizeBiasedPartition(3, 1.0))


class _NaNGamma(dist.Gamma):
    """A prior whose log density is NaN everywhere (a user's broken distribution)."""

    def log_prob(self, value):
        return jnp.full(jnp.shape(value), jnp.nan)


def test_nan_prior_density_is_an_error_naming_the_parameter():
    """The slice block finds no value of finite density: ``fit`` raises naming ``alpha``
    (before, the shrinkage loop never ended)."""
    mdp, demos = tiny()
    with pytest.raises(ValueError, match="alpha: its slice sampler found no value"):
        fit(
            pr.dpmm_model,
            demos,
            mdp=mdp,
            alpha=_NaNGamma(2.0, 2.0),
            num_samples=5,
            num_warmup=2,
            num_chains=1,
            seed=0,
            progress_bar=False,
        )
