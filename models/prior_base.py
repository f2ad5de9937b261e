"""The public bases of the partition priors and their parameter helpers.

A partition prior is a NumPyro distribution over one integer vector with an entry per
*customer* (cluster or table labels, or ddCRP customer links) that also implements
:class:`~behaviorzoo.inference.samplers.partition.PartitionPriorProtocol`: the maths its
sampler, ``fit`` and the predictions need.  :class:`PartitionPrior` holds the plumbing every
prior shares (support, parameters, ``log_prob``, ``spec`` / ``for_prediction``);
:class:`ExchangeableLabelPrior` adds what the Pólya-urn priors share (the conditional is the
predictive rule).  A prior of your own subclasses one of them, implements its formulas and is
fitted with no change in ``inference``; :func:`behaviorzoo.models.check_prior` checks it
against the contract on a tiny problem.  Example (the CRP in five lines)::

    class MyCRP(ExchangeableLabelPrior):
        param_names = ("concentration",)

        def __init__(self, num_customers, concentration=1.0):
            self.concentration = scalar_parameter("concentration", concentration)
            super().__init__(num_customers)

        def predictive_log_weights(self, params, *, sizes=None, distances=None):
            log_w = jnp.where(sizes > 0, jnp.log(jnp.maximum(sizes, 1)), -jnp.inf)
            return log_w, jnp.log(params["concentration"])

        def partition_log_prob(self, data, params, labels, links, sizes):
            ...  # η^K Γ(η) / Γ(η + M) Π_k Γ(m_k), in logs

Any positive scalar parameter (``concentration``, ``discount``, ``self_weight``, a decay's
``scale`` ...) may be given as a NumPyro distribution: the model then samples it
(:func:`sample_parameters`) and the kernel updates it with a slice-sampling block.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from jax import lax
from numpyro.distributions import Distribution, constraints

from behaviorzoo.datasets.checks import positive_parameter
from behaviorzoo.inference.samplers.partition import (
    SWEEP_LABELS,
    is_partition_prior,
    prior_class_key,
    register_prior_class,
)

__all__ = [
    "HYPER",
    "NO_NEIGHBOUR",
    "ExchangeableLabelPrior",
    "PartitionPrior",
    "check_no_prior_options",
    "check_parameter_prior",
    "num_tables",
    "resolve_prior",
    "sample_parameter",
    "sample_parameters",
    "scalar_parameter",
]

#: Padding entry of a neighbour list (Potts neighbours, ddCRP candidate lists).
NO_NEIGHBOUR = -1
#: The ``infer`` key that marks a sample site as a parameter of another site.
HYPER = "hyper"


def num_tables(z: jax.Array, num_slots: int | None = None) -> jax.Array:
    """The number of distinct labels in ``z [M]`` (labels in ``[0, num_slots)``, default M)."""
    T = z.shape[0] if num_slots is None else int(num_slots)
    return jnp.sum(jnp.zeros(T, bool).at[z].set(True))


# -- parameters that may carry a prior -------------------------------------------------------
def check_parameter_prior(name: str, value) -> bool:
    """True if ``value`` is a valid prior on a positive scalar parameter (else False for a
    plain value); a distribution of the wrong shape or support is an error naming ``name``."""
    if not isinstance(value, Distribution):
        return False
    if value.batch_shape != () or value.event_shape != ():
        raise ValueError(f"{name}: expected a scalar prior distribution, got {value}")
    support = value.support
    ok = support is constraints.positive
    if isinstance(support, constraints.interval | constraints.greater_than):
        ok = float(support.lower_bound) >= 0
    if not ok:
        raise ValueError(
            f"{name}: expected a prior on (0, inf) or on an interval of it, such as "
            f"dist.Gamma(1, 1), got support {support}"
        )
    return True


def scalar_parameter(name: str, value):
    """A positive scalar parameter of a prior: a number, a traced value, or a prior on it."""
    if isinstance(value, Distribution):
        check_parameter_prior(name, value)
        return value
    return positive_parameter(name, value)


def sample_parameter(name: str, value, *, site: str):
    """``value`` itself, or -- if it is a distribution -- a sample site ``name`` marked as a
    parameter of the site ``site`` (``infer={"hyper": {"site": site, "param": name}}``).

    The collapsed kernel slice-samples every such site from its conditional given the rest
    (the collapsed joint), whatever the parameter is called.
    """
    if check_parameter_prior(name, value):
        return numpyro.sample(name, value, infer={HYPER: {"site": site, "param": name}})
    return value


def sample_parameters(site: str, prior):
    """Sample every parameter of ``prior`` that was given as a distribution (sites named after
    the parameters, marked as belonging to ``site``); returns the prior at those values."""
    params = prior.sampler_params()
    drawn = {
        name: sample_parameter(name, value, site=site)
        for name, value in params.items()
        if isinstance(value, Distribution)
    }
    return prior.with_params(drawn) if drawn else prior


# -- the bases ---------------------------------------------------------------------------------
class PartitionPrior(Distribution):
    """Shared plumbing: a distribution over one vector of ``M`` customers' labels or links.

    Subclasses name their scalar parameters in ``param_names`` (attributes of the same name)
    and implement ``partition_log_prob``, ``predictive_log_weights`` and their sweep's method
    (``label_log_weights``; a link prior overrides ``sampler_sweep``, ``table_labels`` and
    implements ``link_log_weights``); ``log_prob`` is ``partition_log_prob`` itself, so the
    model's density and the sampler's prior are one formula.  Every subclass joins the registry
    of prior classes when it is defined, so a saved posterior's predictions find it again.
    """

    arg_constraints = {}
    param_names: tuple[str, ...] = ()
    #: Values are customer links (ddCRP-type; tables = link components), not table labels.
    link_valued = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        register_prior_class(cls)

    def __init__(self, num_customers: int):
        if not isinstance(num_customers, int | np.integer) or num_customers < 1:
            raise ValueError(f"num_customers: expected an integer >= 1, got {num_customers!r}")
        self.num_customers = int(num_customers)
        super().__init__(batch_shape=(), event_shape=(self.num_customers,))

    @property
    def num_slots(self) -> int:
        """Table capacity of the label vector."""
        return self.num_customers

    @constraints.dependent_property(is_discrete=True, event_dim=1)
    def support(self):
        return constraints.integer_interval(0, self.num_slots - 1)

    # -- the protocol ---------------------------------------------------------------------
    def sampler_sweep(self) -> str:
        return SWEEP_LABELS

    def sampler_params(self) -> dict:
        return {name: getattr(self, name) for name in self.param_names}

    def with_params(self, params: dict):
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.__dict__.update({k: v for k, v in params.items() if k in self.param_names})
        return new

    def sampler_data(self):
        return {}

    def table_labels(self, value):
        """Table labels ``[M]`` of a value of this prior (labels are their own tables)."""
        return value

    def spec(self) -> dict:
        """Plain data describing the prior (stored with a posterior; see :meth:`for_prediction`)."""
        out = {
            "prior": type(self).__name__,
            "class": prior_class_key(type(self)),
            "num_customers": self.num_customers,
            "num_slots": self.num_slots,
        }
        for k, v in self.sampler_params().items():
            out[k] = None if isinstance(v, Distribution) else v
        return out

    @classmethod
    def for_prediction(cls, spec: dict):
        """The prior rebuilt from :meth:`spec` far enough to evaluate
        ``predictive_log_weights`` (its scalar parameters and sizes; no data arrays).

        The constructor is bypassed: a sampled parameter is ``None`` in the spec (its draws
        come with the posterior), which no constructor accepts.  A subclass whose rule needs
        more than ``num_customers`` and its parameters extends this.
        """
        new = object.__new__(cls)
        new.num_customers = int(spec["num_customers"])
        for k in cls.param_names:
            setattr(new, k, spec.get(k))
        return new

    def fixed_params(self) -> dict:
        """:meth:`sampler_params`, all of them plain values (an error while one has a prior:
        a model samples it first with :func:`sample_parameters`)."""
        params = self.sampler_params()
        sampled = [k for k, v in params.items() if isinstance(v, Distribution)]
        if sampled:
            raise ValueError(
                f"{type(self).__name__}: the parameters {sampled} have priors; a model samples "
                "them first with priors.sample_parameters(site, prior)"
            )
        return params

    def table_sizes(self, labels) -> jax.Array:
        """``[T]`` customers per slot of a label vector."""
        return jnp.zeros(self.num_slots, jnp.result_type(float)).at[labels].add(1.0)

    def log_prob_data(self):
        """The ``data`` argument of ``partition_log_prob`` inside ``log_prob``: the sampler's
        own (:meth:`sampler_data`) unless a prior keeps a reduced copy for the sampler."""
        return self.sampler_data()

    def log_prob(self, value):
        value = jnp.asarray(value)
        params = self.fixed_params()
        data = self.log_prob_data()

        def one(v):
            labels = v if self.sampler_sweep() == SWEEP_LABELS else self.table_labels(v)
            return self.partition_log_prob(data, params, labels, v, self.table_sizes(labels))

        if value.ndim == 1:
            return one(value)
        flat = value.reshape((-1, self.num_customers))
        return jax.vmap(one)(flat).reshape(value.shape[:-1])


class ExchangeableLabelPrior(PartitionPrior):
    """Label priors whose conditional is their predictive rule (Pólya urns: finite, CRP, PY).

    ``label_log_weights`` is ``predictive_log_weights`` at the sizes without customer ``i``,
    the new-table weight going to the first empty slot; sampling seats the customers one by one
    with the same rule.  Subclasses implement ``predictive_log_weights`` and
    ``partition_log_prob``; the two must agree (``partition_log_prob`` is the product of the
    sequential rule's probabilities, which :func:`~behaviorzoo.models.check_prior` checks).
    """

    @staticmethod
    def slot_log_weights(log_w, log_new, sizes):
        """``log_w [T]`` with the new-table weight ``log_new`` added at the first empty slot."""
        first_empty = jnp.argmin(sizes > 0)
        return log_w.at[first_empty].set(jnp.logaddexp(log_w[first_empty], log_new))

    def label_log_weights(self, data, params, i, labels, sizes):
        log_w, log_new = self.predictive_log_weights(params, sizes=sizes)
        return self.slot_log_weights(log_w, log_new, sizes)

    def sample(self, key, sample_shape=()):
        params = self.fixed_params()
        M, T = self.num_customers, self.num_slots

        def one(key):
            def seat(sizes, k):
                log_w, log_new = self.predictive_log_weights(params, sizes=sizes)
                t = jax.random.categorical(k, self.slot_log_weights(log_w, log_new, sizes))
                return sizes.at[t].add(1.0), t

            return lax.scan(seat, jnp.zeros(T), jax.random.split(key, M))[1].astype(jnp.int32)

        if not sample_shape:  # the common case (a model trace): no batching
            return one(key)
        n = int(np.prod(sample_shape))
        return jax.vmap(one)(jax.random.split(key, n)).reshape(sample_shape + (M,))


# -- a model's prior argument ----------------------------------------------------------------
def resolve_prior(prior, num_customers: int, points, what: str):
    """A model's ``prior`` argument as a prior over its ``num_customers`` customers.

    ``prior`` is a partition prior, or a factory called as ``prior(num_customers, points)``
    with the customers' coordinates ``points [M, d]`` (``None`` where the customers have
    none) -- the same call in every model that takes a ``prior``.  ``what`` names the
    customers in the error messages (``"states"``, ``"observations"`` ...).
    """
    if callable(prior) and not is_partition_prior(prior):
        prior = prior(num_customers, points)
    if not is_partition_prior(prior):
        raise ValueError(
            "prior: expected a partition prior (e.g. priors.ChineseRestaurantProcess, "
            "priors.DistanceDependentCRP, a subclass of behaviorzoo.models.PartitionPrior) or "
            f"a factory (num_customers, points) -> prior, got {type(prior).__name__}"
        )
    if prior.num_customers != num_customers:
        raise ValueError(
            f"prior: expected a prior over the {num_customers} {what}, got one over "
            f"{prior.num_customers} customers"
        )
    return prior


def check_no_prior_options(prior, *, name: str = "prior", **options) -> None:
    """A model's ``prior`` argument replaces its default prior with all of that prior's
    options: an option also given (not ``None``) is an error that says which to keep, instead
    of being ignored.  ``name``: the model's argument (``"prior"``, ``"partition_prior"``)."""
    if prior is None:
        return
    given = [k for k, value in options.items() if value is not None]
    if given:
        names = ", ".join(given)
        raise ValueError(
            f"{name}: given together with {names}, which only shape the default prior and "
            f"would be ignored; keep {name}= (and build that prior with the {names} you want) "
            f"or drop {name}= and keep {names}"
        )
