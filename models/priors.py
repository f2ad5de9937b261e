"""Partition priors and ddCRP decay functions, as NumPyro distributions a model file can swap.

Every prior here is a distribution over an integer vector with one entry per *customer*:

* :class:`FiniteDirichletPartition` and :class:`PottsPartition` -- cluster labels
  ``z [M]`` in ``{0..K-1}``;
* :class:`ChineseRestaurantProcess` -- table labels ``z [M]`` (any labelling of the same
  partition has the same probability);
* :class:`PitmanYorProcess` -- table labels under the two-parameter CRP (built only on the
  sampler protocol: nothing in ``inference`` knows it);
* :class:`DistanceDependentCRP` -- customer links ``c [M]``; the tables are the connected
  components of the link graph (:func:`link_components`);
* :class:`SingletonPartition` -- every customer alone (the static model).

Each implements :class:`~behaviorzoo.inference.samplers.partition.PartitionPriorProtocol`:
it carries the maths its sampler needs (the conditional weights a customer sees, the log
prior, the rule for a new customer, its scalar parameters).  The collapsed kernel reads the
prior object from the model's trace and calls those methods, so a prior of your own -- in your
own file, implementing the protocol -- is fitted with no change in ``inference``.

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
from jax.scipy.special import gammaln
from numpyro.distributions import Distribution, constraints

from behaviorzoo.datasets.checks import is_concrete, positive_parameter
from behaviorzoo.inference.decay import (
    DECAY_KINDS,
    Decay,
    ExponentialDecay,
    LogisticDecay,
    NearestNeighbourDecay,
    WindowDecay,
    decay_from_spec,
)
from behaviorzoo.inference.samplers.partition import (
    SWEEP_FIXED,
    SWEEP_LABELS,
    SWEEP_LINKS,
    SWEEP_LINKS_LOCAL,
    PartitionPriorProtocol,
    canonical_labels,
    is_partition_prior,
)

__all__ = [
    "NO_NEIGHBOUR",
    "ChineseRestaurantProcess",
    "PartitionPriorProtocol",
    "SWEEP_FIXED",
    "SWEEP_LABELS",
    "SWEEP_LINKS",
    "SWEEP_LINKS_LOCAL",
    "is_partition_prior",
    "PitmanYorProcess",
    "SingletonPartition",
    "check_parameter_prior",
    "sample_parameter",
    "sample_parameters",
    "Decay",
    "DistanceDependentCRP",
    "ExponentialDecay",
    "FiniteDirichletPartition",
    "LogisticDecay",
    "NearestNeighbourDecay",
    "PottsPartition",
    "WindowDecay",
    "canonical_labels",
    "check_distances",
    "decay_from_spec",
    "euclidean_distances",
    "grid_neighbours",
    "link_components",
    "num_tables",
]

#: Padding entry of a neighbour list.
NO_NEIGHBOUR = -1


def check_distances(distances, num_customers: int, name: str = "distances") -> jax.Array:
    d = jnp.asarray(distances)
    if d.shape != (num_customers, num_customers):
        raise ValueError(
            f"{name}: expected a [{num_customers}, {num_customers}] matrix, got shape {d.shape}"
        )
    if is_concrete(d):
        dn = np.asarray(d)
        if np.any(np.isnan(dn)):
            raise ValueError(f"{name}: expected no NaN entries")
        if np.any(dn < 0):
            raise ValueError(f"{name}: expected non-negative distances, found {dn.min():.3g}")
    return d


def euclidean_distances(coords: jax.Array) -> jax.Array:
    """``[M, M]`` Euclidean distances between the rows of ``coords [M, d]``."""
    diff = coords[:, None, :] - coords[None, :, :]
    return jnp.sqrt(jnp.sum(diff**2, -1))


# -- table labels of a link vector -----------------------------------------------------------
def link_components(links: jax.Array) -> jax.Array:
    """Tables of a ddCRP link vector: ``z [M]``, labelled by the smallest customer on the cycle.

    The link graph ``i → c_i`` has one out-edge per node, so every component holds exactly
    one cycle and every orbit ends in it; two customers share a table iff their orbits reach
    the same cycle.  Pointer doubling (``log2 M`` steps) brings every node onto its cycle;
    the cycle's smallest node then labels the table, and a second doubling pass spreads the
    minimum over the whole component.
    """
    M = links.shape[0]
    steps = max(1, int(np.ceil(np.log2(max(M, 2)))) + 1)
    ptr = links

    def double(_, p):
        return p[p]

    on_cycle = lax.fori_loop(0, steps, double, ptr)  # a node on the orbit's cycle
    # Minimum along the cycle: propagate min of (node) along links for M steps by doubling.
    idx = jnp.arange(M)
    cyc_min = idx
    p = links

    def body(_, carry):
        m, p = carry
        return jnp.minimum(m, m[p]), p[p]

    cyc_min, _ = lax.fori_loop(0, steps, body, (cyc_min, p))
    # cyc_min[v] is the minimum over v's forward orbit (which for a cycle node is its cycle).
    return cyc_min[on_cycle]


def num_tables(z: jax.Array, num_slots: int | None = None) -> jax.Array:
    T = z.shape[0] if num_slots is None else int(num_slots)
    return jnp.sum(jnp.zeros(T, bool).at[z].set(True))


# -- parameters that may carry a prior -------------------------------------------------------
HYPER = "hyper"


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


def _param(name: str, value):
    """A positive scalar parameter: a number, a traced value, or a prior on it."""
    if isinstance(value, Distribution):
        check_parameter_prior(name, value)
        return value
    return positive_parameter(name, value)


# -- partition priors ----------------------------------------------------------------------
class _PartitionPrior(Distribution):
    """Shared plumbing: a distribution over one vector of ``M`` customers' labels or links.

    Subclasses name their scalar parameters in ``param_names`` (attributes of the same name)
    and implement the protocol methods; ``log_prob`` is ``partition_log_prob`` itself, so the
    model's density and the sampler's prior are one formula.
    """

    arg_constraints = {}
    param_names: tuple[str, ...] = ()
    #: Values are customer links (ddCRP-type; tables = link components), not table labels.
    link_valued = False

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
            "class": f"{type(self).__module__}:{type(self).__qualname__}",
            "num_customers": self.num_customers,
            "num_slots": self.num_slots,
        }
        for k, v in self.sampler_params().items():
            out[k] = None if isinstance(v, Distribution) else v
        return out

    @classmethod
    def for_prediction(cls, spec: dict):
        """The prior rebuilt from :meth:`spec` far enough to evaluate
        ``predictive_log_weights`` (its scalar parameters and sizes; no data arrays)."""
        new = object.__new__(cls)
        new.num_customers = int(spec["num_customers"])
        for k in cls.param_names:
            setattr(new, k, spec.get(k))
        return new

    def _params_or_error(self):
        params = self.sampler_params()
        sampled = [k for k, v in params.items() if isinstance(v, Distribution)]
        if sampled:
            raise ValueError(
                f"{type(self).__name__}: the parameters {sampled} have priors; a model samples "
                "them first with priors.sample_parameters(site, prior)"
            )
        return params

    def _sizes(self, labels):
        return jnp.zeros(self.num_slots, jnp.result_type(float)).at[labels].add(1.0)

    def log_prob(self, value):
        value = jnp.asarray(value)
        params = self._params_or_error()
        data = self._density_data()

        def one(v):
            labels = v if self.sampler_sweep() == SWEEP_LABELS else link_components(v)
            return self.partition_log_prob(data, params, labels, v, self._sizes(labels))

        if value.ndim == 1:
            return one(value)
        flat = value.reshape((-1, self.num_customers))
        return jax.vmap(one)(flat).reshape(value.shape[:-1])

    def _density_data(self):
        return self.sampler_data()


class _ExchangeableLabelPrior(_PartitionPrior):
    """Label priors whose conditional is their predictive rule (Pólya urns: finite, CRP, PY).

    ``label_log_weights`` is ``predictive_log_weights`` at the sizes without customer ``i``,
    the new-table weight going to the first empty slot; sampling seats the customers one by one
    with the same rule.  Subclasses implement ``predictive_log_weights`` and
    ``partition_log_prob``.
    """

    @staticmethod
    def _slot_log_weights(log_w, log_new, sizes):
        first_empty = jnp.argmin(sizes > 0)
        return log_w.at[first_empty].set(jnp.logaddexp(log_w[first_empty], log_new))

    def label_log_weights(self, data, params, i, labels, sizes):
        log_w, log_new = self.predictive_log_weights(params, sizes=sizes)
        return self._slot_log_weights(log_w, log_new, sizes)

    def sample(self, key, sample_shape=()):
        params = self._params_or_error()
        M, T = self.num_customers, self.num_slots

        def one(key):
            def seat(sizes, k):
                log_w, log_new = self.predictive_log_weights(params, sizes=sizes)
                t = jax.random.categorical(k, self._slot_log_weights(log_w, log_new, sizes))
                return sizes.at[t].add(1.0), t

            return lax.scan(seat, jnp.zeros(T), jax.random.split(key, M))[1].astype(jnp.int32)

        if not sample_shape:  # the common case (a model trace): no batching
            return one(key)
        n = int(np.prod(sample_shape))
        return jax.vmap(one)(jax.random.split(key, n)).reshape(sample_shape + (M,))


def _occupied_log(sizes, offset=0.0):
    return jnp.where(sizes > 0, jnp.log(jnp.maximum(sizes - offset, 1e-300)), -jnp.inf)


class FiniteDirichletPartition(_ExchangeableLabelPrior):
    """Finite mixture labels: weights ``w ~ Dir(γ/K · 1_K)`` integrated out, ``z_i ~ Cat(w)``.

    ``p(z) = Γ(γ) / Γ(γ + M) · Π_k Γ(m_k + γ/K) / Γ(γ/K)``; collapsed conditional and
    predictive rule ``p(z_i = k | z_{-i}) ∝ m_k^{-i} + γ/K`` (thesis ch. 4.2).
    """

    pytree_aux_fields = ("num_customers", "num_clusters", "concentration")
    param_names = ("concentration",)

    def __init__(self, num_customers: int, num_clusters: int, concentration=1.0):
        if not isinstance(num_clusters, int | np.integer) or num_clusters < 1:
            raise ValueError(f"num_clusters: expected an integer >= 1, got {num_clusters!r}")
        self.num_clusters = int(num_clusters)
        self.concentration = _param("concentration", concentration)
        super().__init__(num_customers)

    @property
    def num_slots(self):
        return self.num_clusters

    @classmethod
    def for_prediction(cls, spec: dict):
        new = super().for_prediction(spec)
        new.num_clusters = int(spec["num_slots"])
        return new

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        g = params["concentration"] / self.num_clusters
        return jnp.log(sizes + g), jnp.asarray(-jnp.inf)  # all K clusters exist already

    def partition_log_prob(self, data, params, labels, links, sizes):
        K, g, M = self.num_clusters, params["concentration"], self.num_customers
        return gammaln(g) - gammaln(g + M) + jnp.sum(gammaln(sizes + g / K) - gammaln(g / K))


class ChineseRestaurantProcess(_ExchangeableLabelPrior):
    """``z ~ CRP(η)`` over ``M`` customers (Dirichlet process mixture, thesis ch. 5.1).

    ``p(partition) = η^K Γ(η) / Γ(η + M) · Π_k Γ(m_k)`` for ``K`` tables of sizes ``m_k``;
    collapsed conditional and predictive rule: existing table ``∝ m_k``, new table ``∝ η``.
    """

    pytree_aux_fields = ("num_customers", "concentration")
    param_names = ("concentration",)
    #: The partition's probability depends on the table sizes only (split-merge moves apply).
    exchangeable = True

    def __init__(self, num_customers: int, concentration=1.0):
        self.concentration = _param("concentration", concentration)
        super().__init__(num_customers)

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        return _occupied_log(sizes), jnp.log(params["concentration"])

    def partition_log_prob(self, data, params, labels, links, sizes):
        M, eta = self.num_customers, params["concentration"]
        occupied = sizes > 0
        return (
            jnp.sum(occupied) * jnp.log(eta)
            + gammaln(eta)
            - gammaln(eta + M)
            + jnp.sum(jnp.where(occupied, gammaln(jnp.maximum(sizes, 1)), 0.0))
        )


class PitmanYorProcess(_ExchangeableLabelPrior):
    """The two-parameter CRP ``PY(θ, d)`` (Pitman 1995; Pitman & Yor 1997), ``0 <= d < 1``.

    Customer ``M + 1`` joins table ``k`` with probability ``(m_k − d) / (M + θ)`` and opens a
    new one with ``(θ + d K) / (M + θ)``; the partition has probability

        p = Π_{k=1}^{K−1} (θ + k d) / (θ + 1)_{M−1} · Π_k (1 − d)_{m_k − 1},

    ``(x)_n = Γ(x + n) / Γ(x)``.  ``d = 0`` is the CRP; ``d > 0`` gives power-law table sizes.
    Built only on the sampler protocol (Neal-3 label updates through
    ``label_log_weights``): nothing in ``inference`` names it.

    Args:
      concentration: ``θ > 0`` (or a prior on it).
      discount: ``d`` in ``[0, 1)`` (or a prior on ``(0, 1)``, e.g. ``dist.Beta(1, 3)``).
    """

    pytree_aux_fields = ("num_customers", "concentration", "discount")
    param_names = ("concentration", "discount")
    exchangeable = True

    def __init__(self, num_customers: int, concentration=1.0, discount=0.5):
        self.concentration = _param("concentration", concentration)
        if isinstance(discount, Distribution):
            check_parameter_prior("discount", discount)
        elif not isinstance(discount, jax.core.Tracer):
            d = np.asarray(discount)
            if d.ndim != 0 or not np.isfinite(d) or not 0 <= d < 1:
                raise ValueError(f"discount: expected a number in [0, 1), got {discount!r}")
            discount = float(d)
        self.discount = discount
        super().__init__(num_customers)

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        theta, d = params["concentration"], params["discount"]
        num_tables = jnp.sum(sizes > 0)
        return _occupied_log(sizes, d), jnp.log(theta + d * num_tables)

    def partition_log_prob(self, data, params, labels, links, sizes):
        M, theta, d = self.num_customers, params["concentration"], params["discount"]
        occupied = sizes > 0
        K = jnp.sum(occupied)
        k = jnp.arange(1, M)
        new_tables = jnp.sum(jnp.where(k < K, jnp.log(theta + k * d), 0.0))
        seats = jnp.where(occupied, gammaln(jnp.maximum(sizes, 1) - d) - gammaln(1 - d), 0.0)
        lp = new_tables - (gammaln(theta + M) - gammaln(theta + 1)) + jnp.sum(seats)
        return jnp.where((d >= 0) & (d < 1), lp, -jnp.inf)


class PottsPartition(_PartitionPrior):
    """Potts / MRF labels on a graph: ``p(z) ∝ exp(J Σ_{(i,j)∈E} 1[z_i = z_j])``.

    Args:
      num_clusters: ``K``.
      coupling: ``J >= 0`` (a fixed number: the partition function is intractable, so ``J``
        cannot be sampled exactly).
      neighbours: ``[M, D]`` padded neighbour lists (``NO_NEIGHBOUR`` = -1), symmetric.

    ``log_prob`` is unnormalised (exact up to a constant that does not depend on ``z``).
    """

    pytree_data_fields = ("neighbours",)
    pytree_aux_fields = ("num_customers", "num_clusters", "coupling")
    param_names = ("coupling",)

    def __init__(self, num_clusters: int, coupling: float, neighbours):
        nb = jnp.asarray(neighbours, jnp.int32)
        if nb.ndim != 2:
            raise ValueError(f"neighbours: expected [M, D] neighbour lists, got shape {nb.shape}")
        if not isinstance(num_clusters, int | np.integer) or num_clusters < 1:
            raise ValueError(f"num_clusters: expected an integer >= 1, got {num_clusters!r}")
        if isinstance(coupling, Distribution):
            raise ValueError(
                "coupling: the Potts partition function is intractable, so the coupling must be "
                "a fixed number, not a prior"
            )
        c = np.asarray(coupling)
        if c.ndim != 0 or not np.isfinite(c) or c < 0:
            raise ValueError(f"coupling: expected a finite number >= 0, got {coupling!r}")
        if is_concrete(nb) and (int(nb.max()) >= nb.shape[0] or int(nb.min()) < NO_NEIGHBOUR):
            raise ValueError(f"neighbours: expected indices in [0, {nb.shape[0]}) or -1")
        self.neighbours = nb
        self.num_clusters = int(num_clusters)
        self.coupling = float(c)
        super().__init__(int(nb.shape[0]))

    @property
    def num_slots(self):
        return self.num_clusters

    def sampler_data(self):
        return {"neighbours": self.neighbours}

    def label_log_weights(self, data, params, i, labels, sizes):
        nb = data["neighbours"][i]
        votes = jnp.sum(
            jax.nn.one_hot(jnp.where(nb >= 0, labels[jnp.clip(nb, 0)], -1), sizes.shape[0]), 0
        )
        return params["coupling"] * votes

    def partition_log_prob(self, data, params, labels, links, sizes):
        nb = data["neighbours"]
        zj = jnp.where(nb >= 0, labels[jnp.clip(nb, 0)], -1)
        return 0.5 * params["coupling"] * jnp.sum(zj == labels[:, None])  # edges appear twice

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        raise ValueError("PottsPartition: a new customer has no neighbours to predict from")

    def sample(self, key, sample_shape=()):
        # Exact sampling is intractable: 50 single-site Gibbs sweeps from uniform labels.
        data, params = self.sampler_data(), self.sampler_params()
        M, K = self.num_customers, self.num_clusters

        def one(key):
            k0, k1 = jax.random.split(key)
            z = jax.random.randint(k0, (M,), 0, K)

            def site(z, inp):
                i, g = inp
                w = self.label_log_weights(data, params, i, z, jnp.zeros(K))
                return z.at[i].set(jnp.argmax(w + g)), None

            def sweep(z, k):
                g = jax.random.gumbel(k, (M, K))
                return lax.scan(site, z, (jnp.arange(M), g))[0], None

            return lax.scan(sweep, z, jax.random.split(k1, 50))[0]

        n = int(np.prod(sample_shape)) if sample_shape else 1
        out = jax.vmap(one)(jax.random.split(key, n))
        return out.reshape(sample_shape + (M,))


class SingletonPartition(_PartitionPrior):
    """Every customer at its own table (a point mass): the static model as a partition model.

    No partition moves (``sampler_sweep() == "fixed"``); ``log_prob`` is 0 at ``z = (0, ..., M−1)``
    and ``-inf`` elsewhere.
    """

    pytree_aux_fields = ("num_customers",)

    def sampler_sweep(self) -> str:
        return SWEEP_FIXED

    def partition_log_prob(self, data, params, labels, links, sizes):
        return jnp.where(jnp.all(labels == jnp.arange(self.num_customers)), 0.0, -jnp.inf)

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        raise ValueError("SingletonPartition: a new customer has a table of its own (the prior)")

    def sample(self, key, sample_shape=()):
        return jnp.broadcast_to(
            jnp.arange(self.num_customers), sample_shape + (self.num_customers,)
        )


class DistanceDependentCRP(_PartitionPrior):
    """Customer links of the distance-dependent CRP (Blei & Frazier 2011; thesis ch. 5.2).

    ``p(c_i = j) ∝ f(d_ij)`` for ``j ≠ i`` and ``∝ η`` for ``j = i``, independently over
    customers; tables are the components of the link graph.  A decay with finite support
    (:class:`WindowDecay`, :class:`NearestNeighbourDecay`), or distances that forbid most
    links (``inf``), give sparse candidate lists, so link updates cost ``O(window)``.

    With ``relative_self_weight=True`` the self link weighs ``η · max_{j ≠ i} f(d_ij)``
    instead of ``η``: ``η`` is then measured against each customer's strongest link, so
    ``η = 1`` means "sitting alone is as likely as linking to the nearest customer" whatever
    the scale of the distances (on hitting-time distances of 5-12 steps an absolute ``η = 1``
    outweighs every ``exp(−d / 2)`` link and leaves most customers alone).  A customer
    without any other candidate keeps weight ``η`` (it can only sit alone).

    Args:
      self_weight: ``η > 0`` (or a prior on it).
      decay: a :class:`Decay` (its parameters may carry priors too: ``decay_scale`` ...).
      distances: ``[M, M]`` non-negative distances (``inf``: never link).
      relative_self_weight: measure ``η`` against each customer's largest link weight.
    """

    pytree_data_fields = ("distances",)
    pytree_aux_fields = ("num_customers", "self_weight", "decay", "relative_self_weight")
    link_valued = True

    def __init__(self, self_weight, decay: Decay, distances, *, relative_self_weight=False):
        if not isinstance(decay, Decay):
            raise ValueError(
                f"decay: expected one of {', '.join(sorted(DECAY_KINDS))}, got {decay!r}"
            )
        if not isinstance(relative_self_weight, bool | np.bool_):
            raise ValueError(
                f"relative_self_weight: expected True or False, got {relative_self_weight!r}"
            )
        self.self_weight = _param("self_weight", self_weight)
        self.decay = decay
        self.relative_self_weight = bool(relative_self_weight)
        d = jnp.asarray(distances)
        M = d.shape[0] if d.ndim == 2 else -1
        d = check_distances(d, M if M > 0 else 0)
        self.distances = jnp.asarray(decay.restrict(d, square=True))
        super().__init__(M)

    def _self_log_weight(self, other_log_weights, params):
        """``log η`` of every row, plus (relative) its largest other link's log weight;
        ``other_log_weights [..., K]`` hold ``-inf`` at the self link and at padding."""
        log_eta = jnp.log(params["self_weight"])
        if not self.relative_self_weight:
            return jnp.broadcast_to(log_eta, other_log_weights.shape[:-1])
        top = jnp.max(other_log_weights, axis=-1)
        return log_eta + jnp.where(jnp.isfinite(top), top, 0.0)

    # Parameters: η and the decay's, the latter prefixed "decay_".
    def sampler_params(self) -> dict:
        return {
            "self_weight": self.self_weight,
            **{f"decay_{k}": v for k, v in self.decay.params().items()},
        }

    def with_params(self, params: dict):
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.__dict__.pop("_allowed_cache", None)  # the kept links depend on the parameters
        new._sampled = frozenset(getattr(self, "_sampled", ())) | frozenset(params)
        if "self_weight" in params:
            new.self_weight = params["self_weight"]
        dec = {k[len("decay_") :]: v for k, v in params.items() if k.startswith("decay_")}
        if dec:
            new.decay = self.decay.with_params(dec)
        return new

    def spec(self) -> dict:
        out = super().spec()
        # The decay's description, with None for parameters that are sampled (per draw).
        out["decay"] = {
            k: (None if isinstance(v, Distribution) else v) for k, v in self.decay.spec().items()
        }
        out["relative_self_weight"] = self.relative_self_weight
        return out

    @classmethod
    def for_prediction(cls, spec: dict):
        new = object.__new__(cls)
        new.num_customers = int(spec["num_customers"])
        new.self_weight = spec.get("self_weight")
        new.relative_self_weight = bool(spec.get("relative_self_weight", False))
        decay_spec = dict(spec["decay"])
        decay = object.__new__(DECAY_KINDS[decay_spec.pop("kind")])
        decay.__dict__.update(decay_spec)
        if isinstance(decay, WindowDecay):
            decay.support = decay.width
        new.decay = decay
        return new

    def table_labels(self, value):
        return link_components(value)

    def _decay_params(self, params):
        return {k[len("decay_") :]: v for k, v in params.items() if k.startswith("decay_")}

    @property
    def log_weights(self) -> jax.Array:
        """``[M, M]`` link log weights at the current parameter values."""
        params = self._params_or_error()
        lw = self.decay.log_weight(self.distances, self._decay_params(params))
        eye = jnp.eye(self.num_customers, dtype=bool)
        lw = jnp.where(eye | jnp.isinf(self.distances), -jnp.inf, lw)
        return jnp.where(eye, self._self_log_weight(lw, params)[:, None], lw)

    #: A customer's least likely links are dropped from its candidate list (when no parameter
    #: is sampled) as long as together they carry less than float32 resolution (2^-24) of its
    #: link distribution: the sampler is exact to that resolution.
    RESOLUTION = 2.0**-24

    def _allowed(self) -> np.ndarray:
        """``[M, M]`` links a sampler considers (NumPy, at set-up time; computed once)."""
        cached = self.__dict__.get("_allowed_cache")
        if cached is None:
            cached = self.__dict__["_allowed_cache"] = self._compute_allowed()
        return cached

    def _compute_allowed(self) -> np.ndarray:
        d = np.asarray(self.distances)
        allowed = self.decay.allowed(d)
        np.fill_diagonal(allowed, True)
        fixed = not getattr(self, "_sampled", ()) and not any(
            isinstance(v, Distribution | jax.core.Tracer) for v in self.sampler_params().values()
        )
        if not fixed:
            return allowed
        params = self._params_or_error()
        decay_params = self._decay_params(params)
        M = self.num_customers
        step = max(1, 2**21 // M)  # rows at a time: a few MiB of float64 each
        for r0 in range(0, M, step):
            rows = np.arange(r0, min(r0 + step, M))
            with jax.ensure_compile_time_eval():  # set-up arithmetic, even inside a trace
                lw = np.array(self.decay.log_weight(d[rows], decay_params), np.float64)
            lw[~allowed[rows]] = -np.inf
            lw[rows - r0, rows] = -np.inf
            with jax.ensure_compile_time_eval():
                log_self = np.asarray(self._self_log_weight(jnp.asarray(lw), params), np.float64)
            top = lw == lw.max(1, keepdims=True)  # the strongest links always stay
            lw[rows - r0, rows] = log_self
            p = np.exp(lw - lw.max(1, keepdims=True))
            p /= p.sum(1, keepdims=True)
            kept = _links_above_tail(p, allowed[rows], rows, self.RESOLUTION)
            allowed[rows] &= kept | (top & np.isfinite(lw))
        return allowed

    def sampler_sweep(self) -> str:
        M = self.num_customers
        if not is_concrete(self.distances):  # traced (e.g. jax.eval_shape of the model)
            return SWEEP_LINKS
        allowed = self._allowed()
        if self.decay.support is not None or 2 * int(allowed.sum(1).max()) <= M:
            return SWEEP_LINKS_LOCAL
        return SWEEP_LINKS

    def neighbour_lists(self) -> tuple[np.ndarray, np.ndarray]:
        """Padded candidate lists ``[M, Kn]`` (self first) and their distances (NumPy, set-up).

        Made symmetric for the local sweep: where ``j`` may link to ``i`` but not vice versa,
        ``i``'s list gets ``j`` at distance ``inf`` (weight 0), which leaves the distribution
        unchanged and lets in-links be found among a customer's own candidates.
        """
        d = np.asarray(self.distances)
        allowed = self._allowed()
        both = allowed | allowed.T
        np.fill_diagonal(both, False)
        rows, cols = np.nonzero(both)  # row-major: each row's candidates in index order
        M = self.num_customers
        counts = np.bincount(rows, minlength=M)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(len(rows)) - starts[rows] + 1  # position 0 holds the self link
        width = int(counts.max()) + 1
        idx = np.full((M, width), NO_NEIGHBOUR, np.int32)
        dist = np.full((M, width), np.inf, d.dtype)
        idx[:, 0] = np.arange(M)
        dist[:, 0] = np.diagonal(d)
        idx[rows, pos] = cols
        dist[rows, pos] = np.where(allowed[rows, cols], d[rows, cols], np.inf)
        return idx, dist

    def sampler_data(self):
        if self.sampler_sweep() == SWEEP_LINKS_LOCAL:
            idx, dist = self.neighbour_lists()  # only the links _allowed keeps
            return {"candidates": jnp.asarray(idx), "distances": jnp.asarray(dist)}
        return self._density_data()

    def _density_data(self):
        M = self.num_customers
        return {
            "candidates": jnp.broadcast_to(jnp.arange(M, dtype=jnp.int32), (M, M)),
            "distances": self.distances,
        }

    def link_log_weights(self, data, params):
        cand, dist = data["candidates"], data["distances"]
        lw = self.decay.log_weight(dist, self._decay_params(params))
        is_self = cand == jnp.arange(cand.shape[0], dtype=cand.dtype)[:, None]
        lw = jnp.where(jnp.isinf(dist) | is_self | (cand < 0), -jnp.inf, lw)
        return cand, jnp.where(is_self, self._self_log_weight(lw, params)[:, None], lw)

    def partition_log_prob(self, data, params, labels, links, sizes):
        cand, lw = self.link_log_weights(data, params)
        chosen = jnp.sum(jnp.where(cand == links[:, None], lw, 0.0), -1)
        return jnp.sum(chosen - jax.nn.logsumexp(lw, axis=-1))

    def predictive_log_weights(self, params, *, sizes=None, distances=None):
        """A new customer at ``distances [Q, M]`` from the customers: link log weights."""
        d = self.decay.restrict(jnp.asarray(distances), square=False)
        lw = self.decay.log_weight(d, self._decay_params(params))
        lw = jnp.where(jnp.isinf(d), -jnp.inf, lw)
        return lw, self._self_log_weight(lw, params)

    def sample(self, key, sample_shape=()):
        return jax.random.categorical(
            key, self.log_weights, axis=-1, shape=sample_shape + (self.num_customers,)
        )


def _links_above_tail(p, allowed, rows, mass: float) -> np.ndarray:
    """Links kept when each row drops its smallest probabilities ``p [R, M]`` while their
    total stays below ``mass``; ``rows [R]`` are the rows' customers, whose self links stay
    (NumPy, set-up time).

    Links below ``mass / M`` go first (at most ``M`` of them, so below ``mass`` together); the
    rest are sorted per row only among the survivors below ``mass``.  A group of tied values
    at the boundary is kept whole, so the dropped total is always below ``mass``.
    """
    R, M = p.shape
    off = allowed.copy()
    off[np.arange(R), rows] = False
    keep = off & (p >= mass / M)
    dropped = np.where(off & ~keep, p, 0.0).sum(1)  # < mass
    r, c = np.nonzero(keep & (p < mass))  # only these can still be dropped
    if r.size:
        counts = np.bincount(r, minlength=R)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        vals = np.full((R, int(counts.max()) + 1), np.inf)
        vals[r, np.arange(r.size) - starts[r]] = p[r, c]
        vals.sort(axis=1)
        total = dropped[:, None] + np.cumsum(np.where(np.isinf(vals), 0.0, vals), axis=1)
        n = np.sum((total < mass) & np.isfinite(vals), axis=1)  # how many could go, ascending
        threshold = np.minimum(vals[np.arange(R), n], mass)  # the first value that must stay
        keep &= p >= threshold[:, None]
    keep[np.arange(R), rows] = True
    return keep


def grid_neighbours(coords: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Padded neighbour lists ``[M, D]`` of points within ``radius`` (excluding self)."""
    c = np.asarray(coords)
    d = np.sqrt(((c[:, None, :] - c[None, :, :]) ** 2).sum(-1))
    adj = (d <= radius + 1e-9) & ~np.eye(len(c), dtype=bool)
    width = max(1, int(adj.sum(1).max()))
    out = np.full((len(c), width), NO_NEIGHBOUR, np.int32)
    for i in range(len(c)):
        nb = np.flatnonzero(adj[i])
        out[i, : len(nb)] = nb
    return out
