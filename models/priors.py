"""Partition priors and ddCRP decay functions, as NumPyro distributions a model file can swap.

Every prior here is a distribution over an integer vector with one entry per *customer*:

* :class:`FiniteDirichletPartition` and :class:`PottsPartition` -- cluster labels
  ``z [M]`` in ``{0..K-1}``;
* :class:`ChineseRestaurantProcess` -- table labels ``z [M]`` (any labelling of the same
  partition has the same probability);
* :class:`DistanceDependentCRP` -- customer links ``c [M]``; the tables are the connected
  components of the link graph (:func:`link_components`).

The samplers in :mod:`behaviorzoo.inference.partition` read these objects from a model's
trace, so changing the prior in the model file changes the sampler with it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import gammaln
from numpyro.distributions import Distribution, constraints

from behaviorzoo.datasets.core import _is_concrete
from behaviorzoo.inference.decay import (
    Decay,
    ExponentialDecay,
    LogisticDecay,
    WindowDecay,
    _positive,
    decay_from_spec,
)
from behaviorzoo.inference.partition import canonical_labels

__all__ = [
    "NO_NEIGHBOUR",
    "ChineseRestaurantProcess",
    "Decay",
    "DistanceDependentCRP",
    "ExponentialDecay",
    "FiniteDirichletPartition",
    "LogisticDecay",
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
    if _is_concrete(d):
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


# -- partition priors ----------------------------------------------------------------------
class _PartitionPrior(Distribution):
    arg_constraints = {}

    def __init__(self, num_customers: int):
        if not isinstance(num_customers, int | np.integer) or num_customers < 1:
            raise ValueError(f"num_customers: expected an integer >= 1, got {num_customers!r}")
        self.num_customers = int(num_customers)
        super().__init__(batch_shape=(), event_shape=(self.num_customers,))

    @property
    def num_slots(self) -> int:
        """Table capacity of the label vector."""
        return self.num_customers


class _LabelPrior(_PartitionPrior):
    """Priors over cluster labels ``z [M]`` in ``{0..K-1}``."""

    @property
    def num_slots(self):
        return self.num_clusters

    @constraints.dependent_property(is_discrete=True, event_dim=1)
    def support(self):
        return constraints.integer_interval(0, self.num_clusters - 1)


class FiniteDirichletPartition(_LabelPrior):
    """Finite mixture labels: weights ``w ~ Dir(γ/K · 1_K)`` integrated out, ``z_i ~ Cat(w)``.

    ``p(z) = Γ(γ) / Γ(γ + M) · Π_k Γ(m_k + γ/K) / Γ(γ/K)``; collapsed conditional
    ``p(z_i = k | z_{-i}) ∝ m_k^{-i} + γ/K`` (MODELS.md ch. 4.2).
    """

    pytree_aux_fields = ("num_customers", "num_clusters", "concentration")

    def __init__(self, num_customers: int, num_clusters: int, concentration: float = 1.0):
        if not isinstance(num_clusters, int | np.integer) or num_clusters < 1:
            raise ValueError(f"num_clusters: expected an integer >= 1, got {num_clusters!r}")
        self.num_clusters = int(num_clusters)
        self.concentration = _positive("concentration", concentration)
        super().__init__(num_customers)

    def sample(self, key, sample_shape=()):
        k1, k2 = jax.random.split(key)
        K, g = self.num_clusters, self.concentration
        w = jax.random.dirichlet(k1, jnp.full(K, g / K), sample_shape)
        return jax.random.categorical(
            k2, jnp.log(w)[..., None, :], shape=sample_shape + (self.num_customers,)
        )

    def log_prob(self, value):
        K, g, M = self.num_clusters, self.concentration, self.num_customers
        m = jnp.sum(jax.nn.one_hot(value, K), axis=-2)
        return gammaln(g) - gammaln(g + M) + jnp.sum(gammaln(m + g / K) - gammaln(g / K), -1)


class PottsPartition(_LabelPrior):
    """Potts / MRF labels on a graph: ``p(z) ∝ exp(J Σ_{(i,j)∈E} 1[z_i = z_j])``.

    Args:
      num_clusters: ``K``.
      coupling: ``J >= 0``.
      neighbours: ``[M, D]`` padded neighbour lists (``NO_NEIGHBOUR`` = -1), symmetric.

    ``log_prob`` is unnormalised (the partition function is intractable in general); it is
    exact up to a constant that does not depend on ``z``.
    """

    pytree_data_fields = ("neighbours",)
    pytree_aux_fields = ("num_customers", "num_clusters", "coupling")

    def __init__(self, num_clusters: int, coupling: float, neighbours):
        nb = jnp.asarray(neighbours, jnp.int32)
        if nb.ndim != 2:
            raise ValueError(f"neighbours: expected [M, D] neighbour lists, got shape {nb.shape}")
        if not isinstance(num_clusters, int | np.integer) or num_clusters < 1:
            raise ValueError(f"num_clusters: expected an integer >= 1, got {num_clusters!r}")
        c = np.asarray(coupling)
        if c.ndim != 0 or not np.isfinite(c) or c < 0:
            raise ValueError(f"coupling: expected a finite number >= 0, got {coupling!r}")
        if _is_concrete(nb) and (int(nb.max()) >= nb.shape[0] or int(nb.min()) < NO_NEIGHBOUR):
            raise ValueError(f"neighbours: expected indices in [0, {nb.shape[0]}) or -1")
        self.neighbours = nb
        self.num_clusters = int(num_clusters)
        self.coupling = float(c)
        super().__init__(int(nb.shape[0]))

    def sample(self, key, sample_shape=()):
        # Exact sampling is intractable: 50 single-site Gibbs sweeps from uniform labels.
        def one(key):
            k0, k1 = jax.random.split(key)
            z = jax.random.randint(k0, (self.num_customers,), 0, self.num_clusters)

            def site(z, inp):
                i, g = inp
                nb = self.neighbours[i]
                same = jnp.sum(jax.nn.one_hot(jnp.where(nb >= 0, z[nb], -1), self.num_clusters), 0)
                return z.at[i].set(jnp.argmax(self.coupling * same + g)), None

            def sweep(z, k):
                g = jax.random.gumbel(k, (self.num_customers, self.num_clusters))
                return lax.scan(site, z, (jnp.arange(self.num_customers), g))[0], None

            return lax.scan(sweep, z, jax.random.split(k1, 50))[0]

        n = int(np.prod(sample_shape)) if sample_shape else 1
        out = jax.vmap(one)(jax.random.split(key, n))
        return out.reshape(sample_shape + (self.num_customers,))

    def log_prob(self, value):
        nb = self.neighbours
        zi = value[..., :, None]
        zj = jnp.where(nb >= 0, jnp.take(value, jnp.clip(nb, 0), axis=-1), -1)
        agree = jnp.sum((zi == zj) & (nb >= 0), axis=(-2, -1))
        return 0.5 * self.coupling * agree  # each edge appears twice in symmetric lists


class ChineseRestaurantProcess(_PartitionPrior):
    """``z ~ CRP(η)`` over ``M`` customers (Dirichlet process mixture, MODELS.md ch. 5.1).

    ``p(partition) = η^K Γ(η) / Γ(η + M) · Π_k Γ(m_k)`` for ``K`` tables of sizes ``m_k``;
    collapsed conditional: existing table ``∝ m_k^{-i}``, new table ``∝ η``.
    """

    pytree_aux_fields = ("num_customers", "concentration")

    def __init__(self, num_customers: int, concentration: float = 1.0):
        self.concentration = _positive("concentration", concentration)
        super().__init__(num_customers)

    @constraints.dependent_property(is_discrete=True, event_dim=1)
    def support(self):
        return constraints.integer_interval(0, self.num_customers - 1)

    def sample(self, key, sample_shape=()):
        M, eta = self.num_customers, self.concentration

        def one(key):
            def seat(carry, inp):
                sizes, n_tables = carry
                i, k = inp
                logits = jnp.where(sizes > 0, jnp.log(jnp.maximum(sizes, 1)), -jnp.inf)
                logits = logits.at[n_tables].set(jnp.log(eta))
                t = jax.random.categorical(k, logits)
                return (sizes.at[t].add(1), n_tables + (t == n_tables)), t

            keys = jax.random.split(key, M)
            init = (jnp.zeros(M, jnp.int32), jnp.array(0))
            return lax.scan(seat, init, (jnp.arange(M), keys))[1]

        n = int(np.prod(sample_shape)) if sample_shape else 1
        return jax.vmap(one)(jax.random.split(key, n)).reshape(sample_shape + (M,))

    def log_prob(self, value):
        M, eta = self.num_customers, self.concentration
        sizes = jnp.sum(jax.nn.one_hot(value, M), axis=-2)
        occupied = sizes > 0
        K = jnp.sum(occupied, -1)
        return (
            K * jnp.log(eta)
            + gammaln(eta)
            - gammaln(eta + M)
            + jnp.sum(jnp.where(occupied, gammaln(jnp.maximum(sizes, 1)), 0.0), -1)
        )


class DistanceDependentCRP(_PartitionPrior):
    """Customer links of the distance-dependent CRP (Blei & Frazier 2011; MODELS.md ch. 5.2).

    ``p(c_i = j) ∝ f(d_ij)`` for ``j ≠ i`` and ``∝ η`` for ``j = i``, independently over
    customers; tables are the components of the link graph.  A decay with finite support
    (:class:`WindowDecay`) gives sparse candidate lists, so link updates cost ``O(window)``.

    Args:
      self_weight: ``η > 0``.
      decay: a :class:`Decay`.
      distances: ``[M, M]`` non-negative distances.
    """

    pytree_data_fields = ("distances", "log_weights")
    pytree_aux_fields = ("num_customers", "self_weight", "decay")

    def __init__(self, self_weight: float, decay: Decay, distances):
        if not isinstance(decay, Decay):
            raise ValueError(
                f"decay: expected ExponentialDecay, WindowDecay or LogisticDecay, got {decay!r}"
            )
        self.self_weight = _positive("self_weight", self_weight)
        self.decay = decay
        d = jnp.asarray(distances)
        M = d.shape[0] if d.ndim == 2 else -1
        self.distances = check_distances(d, M if M > 0 else 0)
        lw = decay.log_weight(self.distances)
        eye = jnp.eye(M, dtype=bool)
        self.log_weights = jnp.where(eye, jnp.log(self.self_weight), lw)  # [M, M]
        super().__init__(M)

    def neighbour_lists(self) -> tuple[np.ndarray, np.ndarray]:
        """Padded candidate lists ``[M, Kn]`` (self first) and their log weights."""
        lw = np.asarray(self.log_weights)
        finite = np.isfinite(lw)
        width = int(finite.sum(1).max())
        M = self.num_customers
        idx = np.full((M, width), NO_NEIGHBOUR, np.int32)
        w = np.full((M, width), -np.inf)
        for i in range(M):
            cand = np.flatnonzero(finite[i])
            cand = np.concatenate([[i], cand[cand != i]])
            idx[i, : len(cand)] = cand
            w[i, : len(cand)] = lw[i, cand]
        return idx, w

    @constraints.dependent_property(is_discrete=True, event_dim=1)
    def support(self):
        return constraints.integer_interval(0, self.num_customers - 1)

    def sample(self, key, sample_shape=()):
        return jax.random.categorical(
            key, self.log_weights, axis=-1, shape=sample_shape + (self.num_customers,)
        )

    def log_prob(self, value):
        log_norm = jax.nn.logsumexp(self.log_weights, axis=-1)  # [M]
        chosen = jnp.take_along_axis(
            jnp.broadcast_to(self.log_weights, value.shape[:-1] + self.log_weights.shape),
            value[..., None],
            axis=-1,
        )[..., 0]
        return jnp.sum(chosen - log_norm, -1)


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
