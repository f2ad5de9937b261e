"""The distance-dependent CRP (Blei & Frazier 2011; thesis ch. 5.2) and its link helpers.

A ddCRP prior is a distribution over customer *links* ``c [M]`` (customer ``i`` sits with
customer ``c_i``); the tables are the connected components of the link graph
(:func:`link_components`).  Its decay function ``f(d)`` lives in :mod:`.decay`; its distances
come from the model file (:func:`euclidean_distances`, hitting times, time lags ...), checked by
:func:`check_distances`.  Model files use these names through :mod:`behaviorzoo.models.priors`,
which re-exports them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro.distributions import Distribution

from behaviorzoo.datasets.checks import is_concrete
from behaviorzoo.inference.samplers.partition import SWEEP_LINKS, SWEEP_LINKS_LOCAL

from .decay import DECAY_KINDS, Decay
from .prior_base import NO_NEIGHBOUR, PartitionPrior, scalar_parameter

__all__ = [
    "DistanceDependentCRP",
    "check_distances",
    "euclidean_distances",
    "link_components",
]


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


class DistanceDependentCRP(PartitionPrior):
    """Customer links of the distance-dependent CRP (Blei & Frazier 2011; thesis ch. 5.2).

    ``p(c_i = j) ∝ f(d_ij)`` for ``j ≠ i`` and ``∝ η`` for ``j = i``, independently over
    customers; tables are the components of the link graph.  A decay with finite support
    (:class:`~.decay.WindowDecay`, :class:`~.decay.NearestNeighbourDecay`), or distances that
    forbid most links (``inf``), give sparse candidate lists, so link updates cost
    ``O(window)``.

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
        self.self_weight = scalar_parameter("self_weight", self_weight)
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
        """The ddCRP's rule for a new customer rebuilt from :meth:`spec`: η, the decay and
        ``relative_self_weight`` (the distances are the new customers' own)."""
        new = super().for_prediction(spec)
        new.self_weight = spec.get("self_weight")
        new.relative_self_weight = bool(spec.get("relative_self_weight", False))
        decay_spec = dict(spec["decay"])
        kind = decay_spec.pop("kind", None)
        if kind not in DECAY_KINDS:
            raise ValueError(
                f"prior_spec: unknown decay {kind!r}; expected one of {sorted(DECAY_KINDS)}"
            )
        new.decay = DECAY_KINDS[kind].for_prediction(decay_spec)
        return new

    def table_labels(self, value):
        return link_components(value)

    def _decay_params(self, params):
        return {k[len("decay_") :]: v for k, v in params.items() if k.startswith("decay_")}

    @property
    def log_weights(self) -> jax.Array:
        """``[M, M]`` link log weights at the current parameter values."""
        params = self.fixed_params()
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
        params = self.fixed_params()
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
        return self.log_prob_data()

    def log_prob_data(self):
        M = self.num_customers
        return {
            "candidates": jnp.broadcast_to(jnp.arange(M, dtype=jnp.int32), (M, M)),
            "distances": self.distances,
        }

    def link_log_weights(self, data, params):
        cand, dist = data["candidates"], data["distances"]
        lw = self.decay.log_weight(dist, self._decay_params(params))
        is_self = cand == jnp.arange(cand.shape[0], dtype=cand.dtype)[:, None]
        lw = jnp.where(jnp.isinf(dist) | is_self | (cand == NO_NEIGHBOUR), -jnp.inf, lw)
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
