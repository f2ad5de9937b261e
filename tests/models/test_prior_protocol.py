"""The partition prior protocol: Pitman-Yor (built only on the protocol), a prior written here
in the test file, and a subclass of a shipped prior, each fitted through ``fit`` with no change
in ``inference`` and checked against enumeration; hyperpriors on any parameter name; the
conformance helper ``check_prior`` on every shipped prior and on broken ones; the registry of
prior classes that saved posteriors' predictions rebuild their prior from."""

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
from behaviorzoo.models import PriorContractError, check_prior, priors
from behaviorzoo.models import policy_recognition as pr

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


@part.register_prior_class
class SizeBiasedPartition(dist.Distribution):
    """A user's own prior, written against the protocol only: ``p(z) ∝ λ^K Π_k m_k!``.

    Gibbs conditional: join table ``k`` with weight ``m_k + 1`` (the ratio of factorials),
    open a new one with ``λ``.  Unnormalised, so ``λ`` is fixed (no prior on it).  Not a
    ``PartitionPrior``, so it registers itself for saved posteriors' predictions.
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
        return {
            "prior": "SizeBiasedPartition",
            "class": part.prior_class_key(type(self)),
            "num_customers": self.num_customers,
            "num_slots": self.num_slots,
            "weight": self.weight,
        }

    @classmethod
    def for_prediction(cls, spec):
        return cls(int(spec["num_customers"]), spec["weight"])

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
        def one(v):
            sizes = jnp.zeros(self.num_customers).at[v].add(1.0)
            return self.partition_log_prob({}, self.sampler_params(), v, v, sizes)

        value = jnp.asarray(value)
        if value.ndim == 1:
            return one(value)
        flat = value.reshape((-1, self.num_customers))
        return jax.vmap(one)(flat).reshape(value.shape[:-1])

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


# -- the contract, whole: check_prior ----------------------------------------------------------
LINE = np.stack([np.arange(5.0), np.zeros(5)], 1)  # five customers on a line
LINE_DISTANCES = np.abs(LINE[:, None, 0] - LINE[None, :, 0])
RULE = "predictive_log_weights = the joint's conditional"


def shipped_priors():
    return {
        "finite": priors.FiniteDirichletPartition(5, 3, 0.7),
        "crp": priors.ChineseRestaurantProcess(5, 0.8),
        "crp-gamma-prior": priors.ChineseRestaurantProcess(5, dist.Gamma(2.0, 1.0)),
        "pitman-yor": priors.PitmanYorProcess(5, 0.8, 0.3),
        "pitman-yor-beta-prior": priors.PitmanYorProcess(5, 1.2, dist.Beta(1.0, 3.0)),
        "potts": priors.PottsPartition(3, 0.5, priors.grid_neighbours(LINE)),
        "singleton": priors.SingletonPartition(5),
        "ddcrp": priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(1.5), LINE_DISTANCES),
        "ddcrp-relative": priors.DistanceDependentCRP(
            0.7,
            priors.ExponentialDecay(dist.Gamma(2.0, 1.0)),
            LINE_DISTANCES,
            relative_self_weight=True,
        ),
        "ddcrp-window": priors.DistanceDependentCRP(1.0, priors.WindowDecay(1.5), LINE_DISTANCES),
        "ddcrp-knn": priors.DistanceDependentCRP(
            1.0, priors.NearestNeighbourDecay(2), LINE_DISTANCES
        ),
        "ddcrp-logistic": priors.DistanceDependentCRP(
            dist.Gamma(1.0, 1.0), priors.LogisticDecay(2.0, 0.5), LINE_DISTANCES
        ),
        "subclass": MyCRP(5, 0.7),
        "user-defined": SizeBiasedPartition(5, 0.6),
    }


@pytest.mark.parametrize("name", list(shipped_priors()))
def test_every_shipped_prior_passes_check_prior(name):
    prior = shipped_priors()[name]
    report = check_prior(prior)
    assert "spec() -> JSON -> for_prediction" in report
    # A prior without a rule for a new customer (Potts, the singleton partition) skips the
    # rule's checks; every other prior has them run.
    assert any(r.startswith(RULE) for r in report) == (name not in ("potts", "singleton"))
    sweep_check = (
        "link_log_weights" if getattr(prior, "link_valued", False) else "label_log_weights"
    )
    assert any(r.startswith(sweep_check) for r in report) or name == "singleton"


def test_protocol_lists_what_fit_and_predictions_call():
    """The runtime-checkable protocol holds every method and attribute (``spec`` and
    ``for_prediction`` included), and ``is_partition_prior`` needs all of them."""
    import typing

    members = typing._get_protocol_attrs(part.PartitionPriorProtocol)
    assert set(members) == set(part.PROTOCOL_MEMBERS)
    assert {"spec", "for_prediction", "table_labels", "with_params"} <= members
    for missing in ("spec", "for_prediction"):

        class Partial(SizeBiasedPartition):
            pass

        setattr(Partial, missing, None)
        assert part.is_partition_prior(SizeBiasedPartition(3, 1.0))
        assert not part.is_partition_prior(Partial(3, 1.0)), missing


class WrongRule(priors.ChineseRestaurantProcess):
    """Predicts a new table with 2η while its sampler (and density) use η."""

    def label_log_weights(self, data, params, i, labels, sizes):
        log_w, log_new = super().predictive_log_weights(params, sizes=sizes)
        return self.slot_log_weights(log_w, log_new, sizes)

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        log_w, log_new = super().predictive_log_weights(params, sizes=sizes)
        return log_w, log_new + jnp.log(2.0)


class WrongConditional(priors.ChineseRestaurantProcess):
    """A sampler conditional that favours large tables more than the density says."""

    def label_log_weights(self, data, params, i, labels, sizes):
        w = super().label_log_weights(data, params, i, labels, sizes)
        return jnp.where(sizes > 1, w + 0.5, w)


class ReadsSelf(priors.ChineseRestaurantProcess):
    """Reads η from the object, not from ``params``: a sampler moving η would not move it."""

    def partition_log_prob(self, data, params, labels, links, sizes):
        return super().partition_log_prob(
            data, {"concentration": self.concentration}, labels, links, sizes
        )


class LosesParameter(priors.ChineseRestaurantProcess):
    def spec(self):
        out = super().spec()
        del out["concentration"]
        return out


class RebuildsWrongly(priors.ChineseRestaurantProcess):
    """Rebuilt for predictions as a finite mixture: another rule for a new customer."""

    @classmethod
    def for_prediction(cls, spec):
        return priors.FiniteDirichletPartition.for_prediction(spec)


class Undeclared(priors.ExchangeableLabelPrior):
    """A CRP whose η is an attribute but not a declared parameter."""

    def __init__(self, num_customers, strength):
        self.strength = float(strength)
        super().__init__(num_customers)

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        return jnp.where(sizes > 0, jnp.log(jnp.maximum(sizes, 1)), -jnp.inf), jnp.log(
            self.strength
        )

    def partition_log_prob(self, data, params, labels, links, sizes):
        return priors.ChineseRestaurantProcess(
            self.num_customers, self.strength
        ).partition_log_prob(data, {"concentration": self.strength}, labels, links, sizes)


class SelfLinkTooStrong(priors.DistanceDependentCRP):
    """A ddCRP whose rule for a new customer doubles the self-link weight."""

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        lw, log_self = super().predictive_log_weights(params, distances=distances)
        return lw, log_self + jnp.log(2.0)


class Unregistered(SizeBiasedPartition):
    """Implements the protocol (as its base does) but never joins the registry of prior
    classes: only the decorated base did."""


@pytest.mark.parametrize(
    "prior, method",
    [
        (WrongRule(5, 0.8), "predictive_log_weights"),
        (WrongConditional(5, 0.8), "label_log_weights"),
        (ReadsSelf(5, 0.8), "partition_log_prob"),
        (LosesParameter(5, 0.8), "spec"),
        (RebuildsWrongly(5, 0.8), "for_prediction"),
        (Undeclared(5, 0.8), "sampler_params"),
        (
            SelfLinkTooStrong(1.0, priors.ExponentialDecay(1.5), LINE_DISTANCES),
            "predictive_log_weights",
        ),
        (Unregistered(5, 0.6), "spec"),
    ],
    ids=lambda x: type(x).__name__ if not isinstance(x, str) else x,
)
def test_check_prior_names_the_method_a_broken_prior_breaks(prior, method):
    with pytest.raises(PriorContractError, match=rf"^{type(prior).__name__}\.{method}: "):
        check_prior(prior)


def test_check_prior_asks_a_link_prior_for_distances():
    prior = priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(1.5), LINE_DISTANCES)
    assert check_prior(prior, distances=LINE_DISTANCES) == check_prior(prior)
    with pytest.raises(ValueError, match=r"distances: .*\[5, 5\] matrix"):
        check_prior(prior, distances=np.ones((3, 3)))


def test_missing_protocol_member_is_named():
    class NoSpec(SizeBiasedPartition):
        spec = None  # a method set to None is not implemented (as for typing.Protocol)

    with pytest.raises(PriorContractError, match=r"^NoSpec\.spec: missing"):
        check_prior(NoSpec(4, 1.0))


# -- the registry of prior classes -------------------------------------------------------------
def test_prior_classes_join_the_registry_when_defined():
    from behaviorzoo.inference.numpyro.predict import prior_from_spec

    for cls in (priors.ChineseRestaurantProcess, priors.DistanceDependentCRP, MyCRP, WrongRule):
        assert part.registered_prior_class(part.prior_class_key(cls)) is cls

    class Local(priors.PitmanYorProcess):
        pass

    rebuilt = prior_from_spec(Local(4, 1.0, 0.2).spec())
    assert type(rebuilt) is Local and rebuilt.discount == 0.2
    # A posterior saved before the ddCRP moved to models/ddcrp.py names it in models.priors,
    # which still exports it.
    spec = priors.DistanceDependentCRP(0.5, priors.WindowDecay(2.0), LINE_DISTANCES).spec()
    old = {**spec, "class": "behaviorzoo.models.priors:DistanceDependentCRP"}
    rebuilt = prior_from_spec(old)
    assert type(rebuilt) is priors.DistanceDependentCRP and rebuilt.decay.support == 2.0
    with pytest.raises(ValueError, match="not a registered partition prior class"):
        prior_from_spec({**spec, "class": "behaviorzoo.models.priors:check_distances"})


def test_a_users_prior_not_yet_imported_is_loaded_from_its_module(tmp_path, monkeypatch):
    """The one fallback: a posterior names a module no code has imported; rebuilding the prior
    imports it, which registers the class."""
    import sys

    from behaviorzoo.inference.numpyro.predict import prior_from_spec

    (tmp_path / "my_prior_module.py").write_text(
        "from behaviorzoo.models import priors\n\n\n"
        "class MyUrn(priors.ChineseRestaurantProcess):\n"
        "    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "my_prior_module", raising=False)
    spec = {
        **priors.ChineseRestaurantProcess(4, 0.9).spec(),
        "prior": "MyUrn",
        "class": "my_prior_module:MyUrn",
    }
    assert part.registered_prior_class(spec["class"]) is None
    rebuilt = prior_from_spec(spec)
    assert type(rebuilt).__name__ == "MyUrn" and "my_prior_module" in sys.modules
    log_w, log_new = rebuilt.predictive_log_weights({"concentration": 0.9}, sizes=jnp.ones(4))
    assert float(log_new) == pytest.approx(np.log(0.9))


def test_a_protocol_only_prior_fits_and_predicts_at_new_points():
    """A prior written against the protocol alone (not a PartitionPrior subclass) is fitted on
    a continuous space through a factory and predicts at new points through the registry."""
    from behaviorzoo.datasets import circular_continuous_expert as expert
    from behaviorzoo.datasets import circular_task_continuous, sample_trajectories
    from behaviorzoo.inference import predictive_policy

    env = circular_task_continuous()
    demos = sample_trajectories(jax.random.PRNGKey(1), env, expert(env), 3, 4)
    seen = []

    def factory(num_customers, points):
        seen.append((num_customers, np.shape(points)))
        return SizeBiasedPartition(num_customers, 0.6)

    idata = fit(
        pr.partition_model,
        demos,
        mdp=env,
        prior=factory,
        num_samples=20,
        num_warmup=5,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    M = idata.assignments["partition"].shape[-1]
    assert seen[0] == (M, (M, 2))
    policy = predictive_policy(idata, query_points=np.array([[0.0, 1.0], [2.0, -3.0]]))
    assert policy.shape == (2, env.num_actions)
    np.testing.assert_allclose(policy.sum(1), 1.0, rtol=1e-5)
