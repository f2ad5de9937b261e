"""One collapsed partition sampler for every CRP-style prior (the README's Architecture section).

Customers carry additive sufficient statistics ``stats [M, D]``; a table's evidence is
``log_evidence_fn(table_stats [..., D]) -> [...]`` (vectorised over leading axes), with the
table's parameters integrated out.  Merging tables adds statistics; splitting subtracts.
Tables live in ``T`` fixed slots (``T = M`` for the CRP and the ddCRP, ``T = K`` for the
finite priors); an empty slot has size 0.  Everything runs inside ``lax.scan``.

Updates (one systematic sweep over the customers each):

* labels (finite Dirichlet, Potts, CRP, Pitman-Yor, ... -- Neal 2000, algorithm 3):
  ``p(z_i = k | ·) ∝ prior_k · exp(E(T_k + x_i) − E(T_k))``, where ``log prior_k`` is the
  prior's own ``label_log_weights`` (e.g. ``m_k + γ/K`` finite, ``m_k`` or ``η`` for the first
  empty slot under the CRP): the formulas live with the priors (``models.priors``);
* links (distance-dependent CRP -- Blei & Frazier 2011): remove ``c_i`` (i's table may split
  into the customers whose links lead to ``i`` and the rest, found by traversing i's in-links),
  then ``p(c_i = j | ·) ∝ w_ij · exp(Δ_j)`` with
  ``Δ_j = E(T_i ∪ T_j) − E(T_i) − E(T_j)`` if ``j`` sits at another table, else 0.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import gammaln

#: How a prior's partition is updated (:meth:`PartitionPriorProtocol.sampler_sweep`).
SWEEP_LABELS = "labels"  # table labels, one customer at a time (Neal 2000, algorithm 3)
SWEEP_LINKS = "links"  # ddCRP customer links, dense candidate lists [M, M]
SWEEP_LINKS_LOCAL = "links-local"  # ddCRP customer links, padded sparse lists [M, Kn]
SWEEP_FIXED = "fixed"  # a partition that is not sampled (e.g. every customer alone)
SWEEPS = (SWEEP_LABELS, SWEEP_LINKS, SWEEP_LINKS_LOCAL, SWEEP_FIXED)


#: Padding entry of a candidate list (:class:`LinkArrays`), and "no customer" in the in-link
#: lists of the link sweep (the end of a list, a customer without in-links).
NO_CANDIDATE = -1
NO_CUSTOMER = -1


@runtime_checkable
class PartitionPriorProtocol(Protocol):
    """Everything the collapsed sampler, ``fit`` and the predictions ask of a partition prior.

    A prior is an object with a table capacity and the maths of its own conditionals; the
    numpyro glue calls these methods and never looks at the prior's class.  ``data`` is what
    :meth:`sampler_data` returned (a pytree of arrays built once, outside any JAX
    transformation); ``params`` is a dict of the prior's scalar parameters (fixed numbers or
    the current values of sampled ones), so every method is a pure function of
    ``(data, params, partition)`` that ``jit``, ``vmap`` and ``grad`` see through.
    ``behaviorzoo.models.PartitionPrior`` implements the plumbing (and
    ``behaviorzoo.models.check_prior`` exercises the whole contract on a tiny problem).

    Attributes:
      num_customers: ``M``.
      num_slots: table capacity ``T`` (``M`` for nonparametric priors, ``K`` for finite ones).

      exchangeable: (optional, default False) ``partition_log_prob`` depends on the table
        sizes only (CRP, Pitman-Yor); the kernel then adds split-merge moves.
      link_valued: (optional, default False) values are customer links whose components are
        the tables (ddCRP-type), not table labels; ``table_labels(value)`` gives the labels.

    Methods (every prior):
      sampler_sweep(): one of :data:`SWEEPS`.
      table_labels(value): table labels ``[M]`` of a value of the prior (for model files).
      sampler_params(): ``{name: value}`` for every scalar parameter; a value may be a NumPyro
        distribution (a prior on the parameter, sampled by the kernel's slice block).
      with_params(params): the same prior with those parameter values (used by models).
      sampler_data(): static arrays for the methods below.
      partition_log_prob(data, params, labels, links, sizes): ``log p(partition)``; exact in
        every parameter that may carry a prior (normalising constants included).
      predictive_log_weights(params, *, sizes=None, distances=None): the rule for a new
        customer at prediction time: label priors return ``(log w [T] of joining each slot,
        log w of a new table)`` from the table ``sizes``; link priors return ``(log w [Q, M]
        of linking to each customer, log w [Q] of a self link)`` from the new customers'
        ``distances [Q, M]``.  A prior without such a rule raises ``ValueError``.
      spec(): a JSON-able dict describing the prior, stored with a posterior: ``"prior"`` (a
        name), ``"class"`` (``"module:qualname"``, the key of :func:`register_prior_class`),
        ``"num_customers"``, ``"num_slots"`` and every scalar parameter (``None`` where it is
        sampled: its draws are in the posterior).
      for_prediction(spec) (a classmethod): the prior rebuilt from :meth:`spec` far enough to
        evaluate ``predictive_log_weights`` (no data arrays).

    Methods (by sweep):
      label_log_weights(data, params, i, labels, sizes) -> [T]  (``"labels"``): the log prior
        weight of customer ``i`` joining each slot given everyone else (``sizes`` exclude
        ``i``; ``-inf`` where impossible), i.e. ``log p(z_i = k | z_{-i}) + const``.
      link_log_weights(data, params) -> (candidates [M, Kn], log_weights [M, Kn])
        (``"links"``, ``"links-local"``): every customer's candidate links
        (:data:`NO_CANDIDATE` padding) and their log weights.
    """

    num_customers: int
    num_slots: int

    def sampler_sweep(self) -> str: ...

    def table_labels(self, value) -> jax.Array: ...

    def sampler_params(self) -> dict[str, Any]: ...

    def with_params(self, params: dict[str, Any]) -> Any: ...

    def sampler_data(self) -> Any: ...

    def partition_log_prob(self, data, params, labels, links, sizes) -> jax.Array: ...

    def predictive_log_weights(self, params, *, sizes=None, distances=None): ...

    def spec(self) -> dict[str, Any]: ...

    @classmethod
    def for_prediction(cls, spec: dict[str, Any]) -> Any: ...


#: The attributes and methods of :class:`PartitionPriorProtocol`, in its order.
PROTOCOL_MEMBERS = (
    "num_customers",
    "num_slots",
    "sampler_sweep",
    "table_labels",
    "sampler_params",
    "with_params",
    "sampler_data",
    "partition_log_prob",
    "predictive_log_weights",
    "spec",
    "for_prediction",
)
#: The method each sweep needs besides the protocol's.
SWEEP_METHODS = {
    SWEEP_LABELS: ("label_log_weights",),
    SWEEP_LINKS: ("link_log_weights",),
    SWEEP_LINKS_LOCAL: ("link_log_weights",),
    SWEEP_FIXED: (),
}


def is_partition_prior(obj) -> bool:
    """True if ``obj`` implements :class:`PartitionPriorProtocol` (every method listed there;
    the sweep's own method is checked where the sweep is chosen)."""
    return isinstance(obj, PartitionPriorProtocol)


#: Prior classes by the ``"module:qualname"`` their ``spec()`` stores under ``"class"``.
_PRIOR_CLASSES: dict[str, type] = {}


def prior_class_key(cls: type) -> str:
    """``"module:qualname"``: how a posterior names the class of its prior."""
    return f"{cls.__module__}:{cls.__qualname__}"


def register_prior_class(cls: type) -> type:
    """Make ``cls`` findable by :func:`registered_prior_class` (usable as a decorator).

    Subclasses of ``behaviorzoo.models.PartitionPrior`` join when they are defined; a prior
    written against the protocol alone registers itself with this function.  A later class
    of the same module and name replaces an earlier one (a re-run notebook cell).
    """
    if not isinstance(cls, type):
        raise ValueError(f"cls: expected a class, got {type(cls).__name__}")
    _PRIOR_CLASSES[prior_class_key(cls)] = cls
    return cls


def registered_prior_class(key: str) -> type | None:
    """The prior class registered under ``key`` (``"module:qualname"``), or None."""
    return _PRIOR_CLASSES.get(key)


def sweep_inputs(prior, data=None, params=None, sweep=None) -> dict:
    """Keyword arguments of :func:`step` for ``prior`` (its data and parameters bound):
    ``label_log_weights_fn`` for label sweeps, ``links`` for link sweeps, none when fixed.
    ``sweep`` defaults to ``prior.sampler_sweep()`` (pass it inside ``jit``: the prior decides
    it from concrete arrays)."""
    data = prior.sampler_data() if data is None else data
    params = prior.sampler_params() if params is None else params
    sweep = prior.sampler_sweep() if sweep is None else sweep
    if sweep == SWEEP_LABELS:

        def label_log_weights_fn(i, labels, sizes):
            return prior.label_log_weights(data, params, i, labels, sizes)

        return {"label_log_weights_fn": label_log_weights_fn}
    if sweep in (SWEEP_LINKS, SWEEP_LINKS_LOCAL):
        return {"links": LinkArrays(*prior.link_log_weights(data, params))}
    return {}


def log_prior(prior, state: PartitionState, data=None, params=None) -> jax.Array:
    """``log p(partition)`` of ``state`` under ``prior`` (the prior's own formula)."""
    data = prior.sampler_data() if data is None else data
    params = prior.sampler_params() if params is None else params
    sizes = state.table_sizes.astype(state.table_log_evidence.dtype)
    return prior.partition_log_prob(data, params, state.labels, state.links, sizes)


class LinkArrays(NamedTuple):
    """Candidate links of every customer: ``candidates [M, Kn]`` (:data:`NO_CANDIDATE`
    padding) and their log weights."""

    candidates: jax.Array
    log_weights: jax.Array


class PartitionState(NamedTuple):
    labels: jax.Array  # [M] table slot of every customer
    links: jax.Array  # [M] ddCRP links (i itself for the label priors)
    table_stats: jax.Array  # [T, D]
    table_sizes: jax.Array  # [T]
    table_log_evidence: jax.Array  # [T]


class PartitionInfo(NamedTuple):
    num_tables: jax.Array


def dirichlet_multinomial_evidence(
    alpha: jax.Array, max_count: int | None = None
) -> Callable[[jax.Array], jax.Array]:
    """``E(n) = log B(α + n) − log B(α)`` for count vectors ``n [..., A]``.

    With ``max_count`` (static: the largest total count a table can hold), the counts must be
    whole numbers in ``[0, max_count]`` and ``E`` is read from a table of
    ``log Γ(α_a + n) − log Γ(α_a)`` and ``log Γ(Σα + n) − log Γ(Σα)``, ``n = 0..max_count``,
    built once per call of this function: the same values as the direct formula (to
    rounding) for ``A + 1`` gathers instead of ``A + 1`` ``log Γ`` evaluations per table, which
    is what the partition sweeps spend most of their time on.  Counts outside that range are
    clipped, so pass the true bound (Part I: the number of counted steps).
    """
    alpha = jnp.asarray(alpha)
    if max_count is not None:
        return _lookup_evidence(alpha, int(max_count))

    def log_beta(x):
        return jnp.sum(gammaln(x), -1) - gammaln(jnp.sum(x, -1))

    def log_evidence_fn(counts):
        return log_beta(alpha + counts) - log_beta(alpha)

    return log_evidence_fn


def _lookup_evidence(alpha: jax.Array, max_count: int) -> Callable[[jax.Array], jax.Array]:
    A = alpha.shape[-1]
    n = jnp.arange(max_count + 1, dtype=alpha.dtype)
    per_action = gammaln(alpha[:, None] + n) - gammaln(alpha)[:, None]  # [A, max_count + 1]
    a0 = jnp.sum(alpha)
    total = gammaln(a0 + n) - gammaln(a0)  # [max_count + 1]
    flat = per_action.reshape(-1)
    offset = jnp.arange(A, dtype=jnp.int32) * (max_count + 1)

    def log_evidence_fn(counts):
        c = jnp.clip(jnp.round(counts).astype(jnp.int32), 0, max_count)
        num = jnp.clip(jnp.sum(c, -1), 0, max_count)
        return jnp.sum(flat[c + offset], -1) - total[num]

    return log_evidence_fn


def canonical_labels(z: jax.Array, num_slots: int | None = None) -> jax.Array:
    """Relabel ``z [M]`` (labels in ``[0, num_slots)``, default ``M``) by first occurrence."""
    M = z.shape[0]
    T = M if num_slots is None else int(num_slots)
    first = jnp.full(T, M).at[z].min(jnp.arange(M))  # first customer of each label
    is_first = first[z] == jnp.arange(M)
    rank = jnp.cumsum(is_first) - 1  # rank of customer i among first occurrences
    return rank[first[z]].astype(jnp.int32)


def init(
    labels: jax.Array, links: jax.Array, stats: jax.Array, num_slots: int, log_evidence_fn
) -> PartitionState:
    labels = jnp.asarray(labels, jnp.int32)
    table_stats = jax.ops.segment_sum(stats, labels, num_slots)
    sizes = jax.ops.segment_sum(jnp.ones_like(labels), labels, num_slots)
    return PartitionState(
        labels, jnp.asarray(links, jnp.int32), table_stats, sizes, log_evidence_fn(table_stats)
    )


def refresh(state: PartitionState, stats: jax.Array, log_evidence_fn) -> PartitionState:
    """Recompute the table statistics after the customers' statistics changed."""
    return init(state.labels, state.links, stats, state.table_sizes.shape[0], log_evidence_fn)


#: Label sweeps evaluate the table evidences ``E(T_k + x_i)`` only at the slots customer ``i``
#: may join -- those with a finite prior weight: the occupied tables and (CRP, Pitman-Yor)
#: one empty slot -- while there are at most this many of them, and at every slot otherwise.
#: The draw is the same either way (the other slots have probability 0); the cost per
#: customer drops from O(T D) to O(K D) for K occupied tables (BNIRL: D = G candidate
#: subgoals, T = N observations).
LABEL_CANDIDATES = 64


def _label_sweep(
    rng_key, state, stats, label_log_weights_fn, log_evidence_fn, candidates=LABEL_CANDIDATES
):
    M = stats.shape[0]
    T = state.table_sizes.shape[0]
    gumbel = jax.random.gumbel(rng_key, (M, T), stats.dtype)
    compact = candidates is not None and T > int(candidates)

    def draw_all(ts, tev, x, prior_lw, g):
        ev_with = log_evidence_fn(ts + x)  # [T]
        k = jnp.argmax(prior_lw + ev_with - tev + g).astype(jnp.int32)
        return k, ev_with[k]

    def draw_few(ts, tev, x, prior_lw, g):
        C = int(candidates)
        ok = prior_lw > -jnp.inf
        idx = jnp.nonzero(ok, size=C, fill_value=0)[0]  # ascending, like the full argmax
        ev_with = log_evidence_fn(ts[idx] + x)  # [C]
        valid = jnp.arange(C) < jnp.sum(ok)
        logits = jnp.where(valid, prior_lw[idx] + ev_with - tev[idx], -jnp.inf)
        j = jnp.argmax(logits + g[idx])
        return idx[j].astype(jnp.int32), ev_with[j]

    def update(carry, inp):
        labels, ts, sizes, tev = carry
        i, g = inp
        x, k_old = stats[i], labels[i]
        ts = ts.at[k_old].add(-x)
        sizes = sizes.at[k_old].add(-1)
        tev = tev.at[k_old].set(log_evidence_fn(ts[k_old]))
        prior_lw = label_log_weights_fn(i, labels, sizes)  # [T]
        args = (ts, tev, x, prior_lw, g)
        if compact:
            few = jnp.sum(prior_lw > -jnp.inf) <= int(candidates)
            k, ev_k = lax.cond(few, draw_few, draw_all, *args)
        else:
            k, ev_k = draw_all(*args)
        ts = ts.at[k].add(x)
        sizes = sizes.at[k].add(1)
        tev = tev.at[k].set(ev_k)
        return (labels.at[i].set(k), ts, sizes, tev), None

    carry = (state.labels, state.table_stats, state.table_sizes, state.table_log_evidence)
    (labels, ts, sizes, tev), _ = lax.scan(
        update, carry, (jnp.arange(M, dtype=state.labels.dtype), gumbel)
    )
    return PartitionState(labels, state.links, ts, sizes, tev)


def _set_rows(x, slots, values):
    """``x[slots[k]] = values[k]`` as one scatter.  (Two separate row updates of a ``[T, D]``
    carry whose new values derive from its own rows make XLA copy the whole array each time;
    one scatter of all rows is done in place.)  Equal slots must carry equal values."""
    return x.at[jnp.stack(slots)].set(jnp.stack(values))


def _split_off(ts, sizes, tev, lab, target, split, side_stats, side_size, log_evidence_fn):
    """Move ``side_stats`` / ``side_size`` from table ``lab`` to ``target`` when ``split``."""
    side_size = side_size.astype(sizes.dtype)
    new_lab = ts[lab] - jnp.where(split, side_stats, 0)
    new_target = jnp.where(split, side_stats, ts[target])  # = new_lab when nothing splits
    size_lab = sizes[lab] - jnp.where(split, side_size, 0)
    size_target = jnp.where(split, side_size, sizes[target])
    ts = _set_rows(ts, (lab, target), (new_lab, new_target))
    sizes = _set_rows(sizes, (lab, target), (size_lab, size_target))
    # The evidences from the written rows, read back (computing them from ``new_lab`` /
    # ``new_target`` directly makes XLA keep the old ``ts`` alive: a full copy per customer).
    slots = jnp.stack([lab, target])
    tev = tev.at[slots].set(log_evidence_fn(ts[slots]))
    return ts, sizes, tev


#: Table tiers of the link proposal: with more candidates than a tier and at most that many
#: occupied tables, the customer's table is merged with each occupied table once instead of
#: once per candidate.
LINK_TABLES = (64, 1024)


def _propose_link(i, u, labels, ts, tev, sizes, lab_i, links_arrays, log_evidence_fn, rows=None):
    """Draw ``c_i`` among i's candidates: ``log w_ij + Δ_j`` (Δ = 0 within i's own table), by
    the uniform ``u``.

    The merged evidences ``E(T_i + T_t)`` are needed per candidate's table ``t``, not per
    candidate: with more candidates than a tier of :data:`LINK_TABLES` and at most that many
    occupied tables, each occupied table is merged once and candidates read their table's
    value.
    Otherwise every candidate is merged, or, with ``rows`` (the evidence's per-table row cache,
    see :func:`_row_cache`), every slot's merge comes from one matrix-vector product.  The
    chosen merge is evaluated directly, so the table evidences in the state stay exact.
    """
    c_i = links_arrays.candidates[i]
    t_j = labels[jnp.clip(c_i, 0)]
    x = ts[lab_i]

    def per_candidate():
        if rows is None:
            return log_evidence_fn(x + ts[t_j])
        return log_evidence_fn.merge_all(rows, x)[t_j]

    def per_table(cap):
        def merge():
            occupied = sizes > 0
            slots = jnp.nonzero(occupied, size=cap, fill_value=0)[0]
            merged_few = log_evidence_fn(ts[slots] + x)  # [cap]
            position = jnp.cumsum(occupied) - 1  # slot -> its index among the occupied slots
            return merged_few[position[t_j]]

        return merge

    # The cheapest exact route: the smallest table tier that holds every occupied table.
    merged = per_candidate
    num_occupied = jnp.sum(sizes > 0)
    for cap in sorted((c for c in LINK_TABLES if c < c_i.shape[0]), reverse=True):
        merged = functools.partial(lax.cond, num_occupied <= cap, per_table(cap), merged)
    merged = merged()
    delta = jnp.where(t_j == lab_i, 0.0, merged - tev[lab_i] - tev[t_j])
    logits = jnp.where(c_i >= 0, links_arrays.log_weights[i] + delta, -jnp.inf)
    pick = _categorical_by_cdf(logits, u)
    return c_i[pick], t_j[pick]


def _categorical_by_cdf(logits: jax.Array, u: jax.Array) -> jax.Array:
    """A draw from ``softmax(logits)`` by inverting its cumulative sum at ``u ~ U[0, 1)``: one
    uniform per draw instead of a Gumbel variate per entry.  Entries below float32 resolution
    of the total are never drawn (as with Gumbel-max in float32).  ``logits`` must have a
    finite maximum (a candidate list always holds the self link)."""
    p = jnp.exp(logits - jnp.max(logits))
    c = jnp.cumsum(p)
    k = jnp.sum(c <= u * c[-1])  # the first index whose cumulative weight exceeds u * total
    k = jnp.minimum(k, logits.shape[0] - 1)
    # Rounding can put u * total on the last step of the sum; never return a zero-weight entry.
    return jnp.where(p[k] > 0, k, jnp.argmax(logits)).astype(jnp.int32)


def _row_cache(log_evidence_fn):
    """True if the evidence offers merges by rows: ``rows(table_stats) -> R`` (a per-table
    cache, a pytree with leading axis T) and ``merge_all(R, x) -> [T]``, the evidences
    ``E(T_t + x)`` of every slot (e.g. one matrix-vector product for a log-sum-exp evidence,
    :class:`~.components.LogSumExpEvidence`)."""
    return hasattr(log_evidence_fn, "rows") and hasattr(log_evidence_fn, "merge_all")


def _update_rows(log_evidence_fn, rows, ts, slots):
    """Refresh the row cache at ``slots`` (a few table slots whose statistics changed), one
    scatter per cache array."""
    fresh = [log_evidence_fn.rows(ts[k]) for k in slots]
    return jax.tree.map(lambda r, *f: _set_rows(r, slots, f), rows, *fresh)


def _merge_into(ts, sizes, tev, t_new, lab_i, merge, log_evidence_fn, ev_empty):
    """Join table ``lab_i`` into ``t_new`` when ``merge`` (statistics add up); the merged
    table's evidence is evaluated directly from its written row."""
    zeros = jnp.zeros_like(ts[lab_i])
    new_t = ts[t_new] + jnp.where(merge, ts[lab_i], 0)
    new_i = jnp.where(merge, zeros, ts[lab_i])  # = new_t when t_new == lab_i (no merge)
    ts = _set_rows(ts, (t_new, lab_i), (new_t, new_i))
    size_t = sizes[t_new] + jnp.where(merge, sizes[lab_i], 0)
    size_i = jnp.where(merge, 0, sizes[lab_i]).astype(sizes.dtype)
    sizes = _set_rows(sizes, (t_new, lab_i), (size_t, size_i))
    ev_t = jnp.where(merge, log_evidence_fn(ts[t_new]), tev[t_new])  # read back (see _split_off)
    ev_i = jnp.where(merge, ev_empty, tev[lab_i])
    tev = _set_rows(tev, (t_new, lab_i), (ev_t, ev_i))
    return ts, sizes, tev


#: Sides with fewer than ``M / RELABEL_LOOP_RATIO`` customers are relabelled one by one; larger
#: ones by one vector pass over all M (a scalar loop step costs about that many vector lanes).
RELABEL_LOOP_RATIO = 256


def _relabel(labels, when, value, queue, count, stamp, mark):
    """``labels[queue[:count]] = value`` if ``when``: a scalar loop over the side for a small
    side, one vector pass (``stamp == mark`` marks the side) for a large one."""
    M = labels.shape[0]

    def loop(lab):
        return lax.fori_loop(0, count, lambda k, lb: lb.at[queue[k]].set(value), lab)

    def vector(lab):
        return jnp.where(stamp == mark, value, lab)

    def apply(lab):
        return lax.cond(count * RELABEL_LOOP_RATIO < M, loop, vector, lab)

    return lax.cond(when, apply, lambda lab: lab, labels)


def _child_lists(links: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Doubly linked lists of every customer's in-links: ``first[v]`` (the first ``u`` with
    ``links[u] = v ≠ u``, or :data:`NO_CUSTOMER`), ``next_[u]`` and ``prev[u]`` (u's siblings
    under ``links[u]``, :data:`NO_CUSTOMER` at the ends).  Built in O(M log M) by one sort of
    the customers by link target."""
    M = links.shape[0]
    i32 = links.dtype
    idx = jnp.arange(M, dtype=i32)
    is_child = links != idx
    key = jnp.where(is_child, links, M)  # self-links sort last and belong to no list
    order = jnp.argsort(key, stable=True).astype(i32)
    k_sorted = key[order]
    same = (k_sorted[1:] == k_sorted[:-1]) & (k_sorted[1:] < M)  # neighbours in one list
    same_next = jnp.concatenate([same, jnp.zeros(1, bool)])
    same_prev = jnp.concatenate([jnp.zeros(1, bool), same])
    nxt_sorted = jnp.where(same_next, jnp.roll(order, -1), NO_CUSTOMER).astype(i32)
    prv_sorted = jnp.where(same_prev, jnp.roll(order, 1), NO_CUSTOMER).astype(i32)
    next_ = jnp.full(M, NO_CUSTOMER, i32).at[order].set(nxt_sorted)
    prev = jnp.full(M, NO_CUSTOMER, i32).at[order].set(prv_sorted)
    first_pos = jnp.where(~same_prev & (k_sorted < M), k_sorted, M)
    first = jnp.full(M, NO_CUSTOMER, i32).at[first_pos].set(order, mode="drop")
    return first, next_, prev


def _unlink_child(first, next_, prev, u, parent):
    """Remove ``u`` from ``parent``'s in-link list (a no-op when ``u`` links to itself)."""
    live = parent != u
    p, n = prev[u], next_[u]
    first = first.at[jnp.where(live & (p < 0), parent, first.shape[0])].set(n, mode="drop")
    next_ = next_.at[jnp.where(live & (p >= 0), p, next_.shape[0])].set(n, mode="drop")
    prev = prev.at[jnp.where(live & (n >= 0), n, prev.shape[0])].set(p, mode="drop")
    return first, next_, prev


def _link_child(first, next_, prev, u, parent):
    """Put ``u`` at the head of ``parent``'s in-link list (a no-op when ``parent == u``)."""
    live = parent != u
    M = first.shape[0]
    head = first[parent]
    next_ = next_.at[u].set(jnp.where(live, head, NO_CUSTOMER))
    prev = prev.at[u].set(NO_CUSTOMER)
    prev = prev.at[jnp.where(live & (head >= 0), head, M)].set(u, mode="drop")
    first = first.at[jnp.where(live, parent, M)].set(u, mode="drop")
    return first, next_, prev


def _link_sweep(rng_key, state, stats, links_arrays, log_evidence_fn):
    """The ddCRP link sweep (dense or sparse candidate lists), one customer at a time.

    Work per customer is proportional to its table's size and its candidate list, not to M.
    When customer ``i``'s link is removed, its table becomes the set of customers whose links
    lead to ``i``: the subtree under ``i`` of the in-link forest.  The sweep keeps every
    customer's in-links as a doubly linked list (rebuilt once per sweep in O(M log M), then
    updated in O(1) per link change), so a traversal of that subtree touches only its
    members, one scalar step per member.  The table splits iff the old link target is outside
    it.  Free table slots are kept on a stack; the side is relabelled customer by customer, or
    by one vector pass over the traversal's marks when it is large.  Then the new link is
    drawn among i's candidates (:func:`_propose_link`: one evidence merge per candidate or per
    occupied table, or a row-cache matrix-vector product).  The
    conditional of each link is exact (Blei & Frazier 2011, eq. for ``p(c_i | c_{-i}, x)``).
    (An earlier sweep found i's side by pointer doubling over all M customers, O(M log M) per
    customer, and drew links by Gumbel-max.)
    """
    M = stats.shape[0]
    uniforms = jax.random.uniform(rng_key, (M,), stats.dtype)
    ev_empty = log_evidence_fn(jnp.zeros_like(stats[0]))
    i32 = state.labels.dtype
    empty = state.table_sizes == 0
    free = jnp.argsort(~empty, stable=True).astype(i32)  # empty slots first
    num_free = jnp.sum(empty).astype(i32)
    stamp = jnp.full(M, -1, i32)
    queue = jnp.zeros(M, i32)
    first, next_, prev = _child_lists(state.links.astype(i32))
    by_rows = _row_cache(log_evidence_fn)

    def update(carry, inp):
        labels, links, ts, sizes, tev, free, num_free, stamp, queue, first, next_, prev, rows = (
            carry
        )
        i, u = inp
        c_old = links[i]
        first, next_, prev = _unlink_child(first, next_, prev, i, c_old)
        links = links.at[i].set(i)
        queue = queue.at[0].set(i)
        stamp = stamp.at[i].set(i)

        # Breadth-first over in-links: pop a customer, then push its children one by one.
        def cond(c):
            head, tail, cur = c[0], c[1], c[2]
            return (head < tail) | (cur >= 0)

        def body(c):
            head, tail, cur, queue, stamp, side_stats = c
            push = cur >= 0
            u = jnp.maximum(cur, 0)
            queue = queue.at[jnp.where(push, tail, M)].set(u, mode="drop")
            stamp = stamp.at[jnp.where(push, u, M)].set(i, mode="drop")
            side_stats = side_stats + jnp.where(push, stats[u], 0)
            v = queue[jnp.minimum(head, M - 1)]
            cur = jnp.where(push, next_[u], first[v])
            return (
                head + (~push).astype(i32),
                tail + push.astype(i32),
                cur,
                queue,
                stamp,
                side_stats,
            )

        init = (jnp.asarray(0, i32), jnp.asarray(1, i32), jnp.asarray(-1, i32), queue, stamp)
        _, side_size, _, queue, stamp, side_stats = lax.while_loop(cond, body, (*init, stats[i]))
        lab = labels[i]
        split = stamp[c_old] != i
        target = jnp.where(split, free[jnp.maximum(num_free - 1, 0)], lab).astype(i32)
        num_free = num_free - split.astype(i32)
        labels = _relabel(labels, split, target, queue, side_size, stamp, i)
        ts, sizes, tev = _split_off(
            ts, sizes, tev, lab, target, split, side_stats, side_size, log_evidence_fn
        )
        if by_rows:
            rows = _update_rows(log_evidence_fn, rows, ts, (lab, target))
        j, t_new = _propose_link(
            i, u, labels, ts, tev, sizes, target, links_arrays, log_evidence_fn, rows
        )
        j = j.astype(i32)
        links = links.at[i].set(j)
        first, next_, prev = _link_child(first, next_, prev, i, j)
        merge = t_new != target
        labels = _relabel(labels, merge, t_new, queue, side_size, stamp, i)
        ts, sizes, tev = _merge_into(
            ts, sizes, tev, t_new, target, merge, log_evidence_fn, ev_empty
        )
        free = free.at[num_free].set(jnp.where(merge, target, free[num_free]), mode="drop")
        num_free = num_free + merge.astype(i32)
        if by_rows:
            rows = _update_rows(log_evidence_fn, rows, ts, (t_new, target))
        lists = (first, next_, prev)
        return (labels, links, ts, sizes, tev, free, num_free, stamp, queue, *lists, rows), None

    rows = log_evidence_fn.rows(state.table_stats) if by_rows else None
    carry = (*state, free, num_free, stamp, queue, first, next_, prev, rows)
    (labels, links, ts, sizes, tev, *_), _ = lax.scan(
        update, carry, (jnp.arange(M, dtype=i32), uniforms)
    )
    return PartitionState(labels, links, ts, sizes, tev)


def _candidate_pairs(candidates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns and flat positions of the valid entries of padded lists ``[M, Kn]``."""
    c = np.asarray(candidates)
    flat = np.flatnonzero(c.ravel() >= 0)
    rows = flat // c.shape[1]
    return rows, c.ravel()[flat].astype(np.int64), flat


def symmetric_candidates(candidates) -> bool:
    """True if ``j`` is a candidate of ``i`` exactly when ``i`` is one of ``j`` (NumPy check)."""
    M = np.asarray(candidates).shape[0]
    rows, cols, _ = _candidate_pairs(candidates)
    return bool(np.all(np.isin(cols * M + rows, rows * M + cols)))


def step(
    sweep: str,
    rng_key: jax.Array,
    state: PartitionState,
    stats: jax.Array,
    log_evidence_fn,
    *,
    label_log_weights_fn=None,
    links: LinkArrays | None = None,
    label_candidates: int | None = LABEL_CANDIDATES,
) -> tuple[PartitionState, PartitionInfo]:
    """One sweep of the partition block (``sweep`` is static: one of :data:`SWEEPS`).

    Label sweeps need ``label_log_weights_fn(i, labels, sizes) -> [T]`` (a prior's
    ``label_log_weights`` with its data and parameters bound); link sweeps need the candidate
    ``links``.  ``SWEEP_FIXED`` leaves the partition as it is.  ``label_candidates`` (static):
    see :data:`LABEL_CANDIDATES` (None: always every slot).
    """
    if sweep in (SWEEP_LINKS, SWEEP_LINKS_LOCAL):  # one algorithm; the lists differ
        new = _link_sweep(rng_key, state, stats, links, log_evidence_fn)
    elif sweep == SWEEP_LABELS:
        new = _label_sweep(
            rng_key, state, stats, label_log_weights_fn, log_evidence_fn, label_candidates
        )
    elif sweep == SWEEP_FIXED:
        new = state
    else:
        raise ValueError(f"sweep: expected one of {SWEEPS}, got {sweep!r}")
    return new, PartitionInfo(jnp.sum(new.table_sizes > 0))
