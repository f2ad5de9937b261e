"""Partition priors as NumPyro distributions a model file can swap.

Every prior here is a distribution over an integer vector with one entry per *customer*:

* :class:`FiniteDirichletPartition` and :class:`PottsPartition` -- cluster labels
  ``z [M]`` in ``{0..K-1}``;
* :class:`ChineseRestaurantProcess` -- table labels ``z [M]`` (any labelling of the same
  partition has the same probability);
* :class:`PitmanYorProcess` -- table labels under the two-parameter CRP (built only on the
  sampler protocol: nothing in ``inference`` knows it);
* :class:`~behaviorzoo.models.ddcrp.DistanceDependentCRP` -- customer links ``c [M]``; the
  tables are the connected components of the link graph (:func:`link_components`), with a
  decay function of :mod:`behaviorzoo.models.decay`;
* :class:`SingletonPartition` -- every customer alone (the static model).

Each implements :class:`~behaviorzoo.inference.samplers.partition.PartitionPriorProtocol`
through the public bases of :mod:`behaviorzoo.models.prior_base`: it carries the maths its
sampler needs (the conditional weights a customer sees, the log prior, the rule for a new
customer, its scalar parameters).  The collapsed kernel reads the prior object from the
model's trace and calls those methods, so a prior of your own -- in your own file,
subclassing :class:`PartitionPrior` -- is fitted with no change in ``inference``
(:func:`behaviorzoo.models.check_prior` checks it against the contract).

This module is the model files' one namespace for priors: it re-exports the bases, the
parameter helpers, the ddCRP and the decays.  Any positive scalar parameter
(``concentration``, ``discount``, ``self_weight``, a decay's ``scale`` ...) may be given as a
NumPyro distribution: the model then samples it (:func:`sample_parameters`) and the kernel
updates it with a slice-sampling block.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import gammaln
from numpyro.distributions import Distribution

from behaviorzoo.datasets.checks import is_concrete
from behaviorzoo.inference.samplers.partition import (
    SWEEP_FIXED,
    SWEEP_LABELS,
    SWEEP_LINKS,
    SWEEP_LINKS_LOCAL,
    PartitionPriorProtocol,
    canonical_labels,
    is_partition_prior,
)

from .ddcrp import DistanceDependentCRP, check_distances, euclidean_distances, link_components
from .decay import (
    DECAY_KINDS,
    Decay,
    ExponentialDecay,
    LogisticDecay,
    NearestNeighbourDecay,
    WindowDecay,
    decay_from_spec,
    parse_decay,
)
from .prior_base import (
    HYPER,
    NO_NEIGHBOUR,
    ExchangeableLabelPrior,
    PartitionPrior,
    check_no_prior_options,
    check_parameter_prior,
    num_tables,
    resolve_prior,
    sample_parameter,
    sample_parameters,
    scalar_parameter,
)

__all__ = [
    "DECAY_KINDS",
    "HYPER",
    "NO_LABEL",
    "NO_NEIGHBOUR",
    "SWEEP_FIXED",
    "SWEEP_LABELS",
    "SWEEP_LINKS",
    "SWEEP_LINKS_LOCAL",
    "ChineseRestaurantProcess",
    "Decay",
    "DistanceDependentCRP",
    "ExchangeableLabelPrior",
    "ExponentialDecay",
    "FiniteDirichletPartition",
    "LogisticDecay",
    "NearestNeighbourDecay",
    "PartitionPrior",
    "PartitionPriorProtocol",
    "PitmanYorProcess",
    "PottsPartition",
    "SingletonPartition",
    "WindowDecay",
    "canonical_labels",
    "check_distances",
    "check_no_prior_options",
    "check_parameter_prior",
    "decay_from_spec",
    "euclidean_distances",
    "grid_neighbours",
    "is_partition_prior",
    "link_components",
    "num_tables",
    "parse_decay",
    "resolve_prior",
    "sample_parameter",
    "sample_parameters",
    "scalar_parameter",
]


#: The label a padding neighbour contributes (Potts): it matches no table, so it casts no vote.
NO_LABEL = -1


def _occupied_log(sizes, offset=0.0):
    return jnp.where(sizes > 0, jnp.log(jnp.maximum(sizes - offset, 1e-300)), -jnp.inf)


class FiniteDirichletPartition(ExchangeableLabelPrior):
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
        self.concentration = scalar_parameter("concentration", concentration)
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


class ChineseRestaurantProcess(ExchangeableLabelPrior):
    """``z ~ CRP(η)`` over ``M`` customers (Dirichlet process mixture, thesis ch. 5.1).

    ``p(partition) = η^K Γ(η) / Γ(η + M) · Π_k Γ(m_k)`` for ``K`` tables of sizes ``m_k``;
    collapsed conditional and predictive rule: existing table ``∝ m_k``, new table ``∝ η``.
    """

    pytree_aux_fields = ("num_customers", "concentration")
    param_names = ("concentration",)
    #: The partition's probability depends on the table sizes only (split-merge moves apply).
    exchangeable = True

    def __init__(self, num_customers: int, concentration=1.0):
        self.concentration = scalar_parameter("concentration", concentration)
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


class PitmanYorProcess(ExchangeableLabelPrior):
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
        self.concentration = scalar_parameter("concentration", concentration)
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


class PottsPartition(PartitionPrior):
    """Potts / MRF labels on a graph: ``p(z) ∝ exp(J Σ_{(i,j)∈E} 1[z_i = z_j])``.

    Args:
      num_clusters: ``K``.
      coupling: ``J >= 0`` (a fixed number: the partition function is intractable, so ``J``
        cannot be sampled exactly).
      neighbours: ``[M, D]`` padded neighbour lists (padding :data:`NO_NEIGHBOUR`), symmetric.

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
            raise ValueError(
                f"neighbours: expected indices in [0, {nb.shape[0]}) or NO_NEIGHBOUR "
                f"({NO_NEIGHBOUR})"
            )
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
            jax.nn.one_hot(jnp.where(nb >= 0, labels[jnp.clip(nb, 0)], NO_LABEL), sizes.shape[0]), 0
        )
        return params["coupling"] * votes

    def partition_log_prob(self, data, params, labels, links, sizes):
        nb = data["neighbours"]
        zj = jnp.where(nb >= 0, labels[jnp.clip(nb, 0)], NO_LABEL)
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


class SingletonPartition(PartitionPrior):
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
