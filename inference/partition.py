"""One collapsed partition sampler for every CRP-style prior (DESIGN.md, "the one mechanism").

Customers carry additive sufficient statistics ``stats [M, D]``; a table's evidence is
``log_evidence_fn(table_stats [..., D]) -> [...]`` (vectorised over leading axes), with the
table's parameters integrated out.  Merging tables adds statistics; splitting subtracts.
Tables live in ``T`` fixed slots (``T = M`` for the CRP and the ddCRP, ``T = K`` for the
finite priors); an empty slot has size 0.  Everything runs inside ``lax.scan``.

Updates (one systematic sweep over the customers each):

* labels (finite Dirichlet, Potts, CRP -- Neal 2000, algorithm 3):
  ``p(z_i = k | ·) ∝ prior_k · exp(E(T_k + x_i) − E(T_k))``, with ``prior_k`` =
  ``m_k + γ/K`` (finite), ``exp(J · #{j ~ i : z_j = k})`` (Potts), ``m_k`` or ``η`` for the
  first empty slot (CRP);
* links (distance-dependent CRP -- Blei & Frazier 2011): remove ``c_i`` (i's table may split
  into the customers whose links lead to ``i`` and the rest, found by pointer doubling on the
  link graph), then ``p(c_i = j | ·) ∝ w_ij · exp(Δ_j)`` with
  ``Δ_j = E(T_i ∪ T_j) − E(T_i) − E(T_j)`` if ``j`` sits at another table, else 0.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import gammaln

LABELS_FINITE = "finite"
LABELS_POTTS = "potts"
LABELS_CRP = "crp"
LINKS_DDCRP = "ddcrp"
#: ddCRP link updates by a traversal of in-links (needs symmetric candidate lists).
LINKS_DDCRP_LOCAL = "ddcrp-local"
KINDS = (LABELS_FINITE, LABELS_POTTS, LABELS_CRP, LINKS_DDCRP, LINKS_DDCRP_LOCAL)


class PartitionPrior(NamedTuple):
    """Array form of a partition prior (``kind`` is static, the rest are arrays).

    * finite: ``weight`` = γ/K;  * CRP: ``weight`` = η;  * Potts: ``weight`` = J and
      ``candidates [M, D]`` the neighbour lists;  * ddCRP: ``candidates [M, Kn]`` candidate
      links (-1 padding) with ``candidate_log_weights [M, Kn]``.
    """

    weight: jax.Array
    candidates: jax.Array
    candidate_log_weights: jax.Array


class PartitionState(NamedTuple):
    labels: jax.Array  # [M] table slot of every customer
    links: jax.Array  # [M] ddCRP links (i itself for the label priors)
    table_stats: jax.Array  # [T, D]
    table_sizes: jax.Array  # [T]
    table_log_evidence: jax.Array  # [T]


class PartitionInfo(NamedTuple):
    num_tables: jax.Array


def dirichlet_multinomial_evidence(alpha: jax.Array) -> Callable[[jax.Array], jax.Array]:
    """``E(n) = log B(α + n) − log B(α)`` for count vectors ``n [..., A]``."""
    alpha = jnp.asarray(alpha)

    def log_beta(x):
        return jnp.sum(gammaln(x), -1) - gammaln(jnp.sum(x, -1))

    def log_evidence_fn(counts):
        return log_beta(alpha + counts) - log_beta(alpha)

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


def _label_prior_logits(kind, prior: PartitionPrior, i, labels, sizes):
    T = sizes.shape[0]
    if kind == LABELS_FINITE:
        return jnp.log(sizes + prior.weight)
    if kind == LABELS_POTTS:
        nb = prior.candidates[i]
        votes = jnp.sum(jax.nn.one_hot(jnp.where(nb >= 0, labels[jnp.clip(nb, 0)], -1), T), 0)
        return prior.weight * votes
    # CRP: occupied tables by size, the first empty slot by η, other empty slots never.
    occupied = sizes > 0
    first_empty = jnp.argmin(occupied)
    logits = jnp.where(occupied, jnp.log(jnp.maximum(sizes, 1)), -jnp.inf)
    return logits.at[first_empty].set(jnp.log(prior.weight))


def _label_sweep(kind, rng_key, state, stats, prior, log_evidence_fn):
    M = stats.shape[0]
    T = state.table_sizes.shape[0]
    gumbel = jax.random.gumbel(rng_key, (M, T), stats.dtype)

    def update(carry, inp):
        labels, ts, sizes, tev = carry
        i, g = inp
        x, k_old = stats[i], labels[i]
        ts = ts.at[k_old].add(-x)
        sizes = sizes.at[k_old].add(-1)
        tev = tev.at[k_old].set(log_evidence_fn(ts[k_old]))
        ev_with = log_evidence_fn(ts + x)  # [T]
        logits = _label_prior_logits(kind, prior, i, labels, sizes) + ev_with - tev
        k = jnp.argmax(logits + g).astype(jnp.int32)
        ts = ts.at[k].add(x)
        sizes = sizes.at[k].add(1)
        tev = tev.at[k].set(ev_with[k])
        return (labels.at[i].set(k), ts, sizes, tev), None

    carry = (state.labels, state.table_stats, state.table_sizes, state.table_log_evidence)
    (labels, ts, sizes, tev), _ = lax.scan(update, carry, (jnp.arange(M), gumbel))
    return PartitionState(labels, state.links, ts, sizes, tev)


def _doubling_steps(M: int) -> int:
    return max(1, int(np.ceil(np.log2(max(M, 2)))) + 1)


def _split_off(ts, sizes, tev, lab, target, split, side_stats, side_size, log_evidence_fn):
    """Move ``side_stats`` / ``side_size`` from table ``lab`` to ``target`` when ``split``."""
    side_size = side_size.astype(sizes.dtype)
    ts = ts.at[lab].add(jnp.where(split, -side_stats, 0))
    ts = ts.at[target].set(jnp.where(split, side_stats, ts[target]))
    sizes = sizes.at[lab].add(jnp.where(split, -side_size, 0))
    sizes = sizes.at[target].set(jnp.where(split, side_size, sizes[target]))
    tev = tev.at[lab].set(log_evidence_fn(ts[lab]))
    tev = tev.at[target].set(log_evidence_fn(ts[target]))
    return ts, sizes, tev


def _propose_link(i, g, labels, ts, tev, lab_i, prior, log_evidence_fn):
    """Draw ``c_i`` among i's candidates: ``log w_ij + Δ_j`` (Δ = 0 within i's own table)."""
    c_i = prior.candidates[i]
    t_j = labels[jnp.clip(c_i, 0)]
    merged = log_evidence_fn(ts[lab_i] + ts[t_j])
    delta = jnp.where(t_j == lab_i, 0.0, merged - tev[lab_i] - tev[t_j])
    logits = jnp.where(c_i >= 0, prior.candidate_log_weights[i] + delta, -jnp.inf)
    pick = jnp.argmax(logits + g)
    return c_i[pick], t_j[pick], merged[pick]


def _merge_into(ts, sizes, tev, t_new, lab_i, merge, merged_ev, ev_empty):
    """Join table ``lab_i`` into ``t_new`` when ``merge`` (statistics add up)."""
    ts = ts.at[t_new].add(jnp.where(merge, ts[lab_i], 0))
    ts = ts.at[lab_i].set(jnp.where(merge, 0, ts[lab_i]))
    sizes = sizes.at[t_new].add(jnp.where(merge, sizes[lab_i], 0))
    sizes = sizes.at[lab_i].set(jnp.where(merge, 0, sizes[lab_i]))
    tev = tev.at[t_new].set(jnp.where(merge, merged_ev, tev[t_new]))
    tev = tev.at[lab_i].set(jnp.where(merge, ev_empty, tev[lab_i]))
    return ts, sizes, tev


def _link_sweep(rng_key, state, stats, prior, log_evidence_fn):
    M = stats.shape[0]
    steps = _doubling_steps(M)
    cand = prior.candidates
    gumbel = jax.random.gumbel(rng_key, cand.shape, stats.dtype)
    idx = jnp.arange(M)
    ev_empty = log_evidence_fn(jnp.zeros_like(stats[0]))

    def update(carry, inp):
        labels, links, ts, sizes, tev = carry
        i, g = inp
        links = links.at[i].set(i)
        # Customers whose links lead to i now form i's table (pointer doubling).
        side, ptr = idx == i, links

        def hop(_, c):
            h, p = c
            return h | h[p], p[p]

        side, _ = lax.fori_loop(0, steps, hop, (side, ptr))
        lab = labels[i]
        rest = (labels == lab) & ~side
        split = jnp.any(rest)
        new_slot = jnp.argmin(sizes > 0).astype(labels.dtype)
        side_stats = jnp.sum(jnp.where(side[:, None], stats, 0), 0)
        side_size = jnp.sum(side)
        # Apply the split (a no-op when nothing splits off).
        target = jnp.where(split, new_slot, lab).astype(labels.dtype)
        labels = jnp.where(side, target, labels)
        ts, sizes, tev = _split_off(
            ts, sizes, tev, lab, target, split, side_stats, side_size, log_evidence_fn
        )
        j, t_new, merged_ev = _propose_link(i, g, labels, ts, tev, target, prior, log_evidence_fn)
        links = links.at[i].set(j)
        merge = t_new != target
        labels = jnp.where(merge & (labels == target), t_new, labels)
        ts, sizes, tev = _merge_into(ts, sizes, tev, t_new, target, merge, merged_ev, ev_empty)
        return (labels, links, ts, sizes, tev), None

    (labels, links, ts, sizes, tev), _ = lax.scan(update, tuple(state), (idx, gumbel))
    return PartitionState(labels, links, ts, sizes, tev)


def _relabel(labels, queue, count, value):
    """``labels[queue[:count]] = value`` in ``count`` scalar steps (no pass over all of M)."""

    def body(k, lab):
        return lab.at[queue[k]].set(value)

    return lax.fori_loop(0, count, body, labels)


def _link_sweep_local(rng_key, state, stats, prior, log_evidence_fn):
    """The ddCRP link sweep with work proportional to table sizes, not to M.

    When customer ``i``'s link is removed, its table becomes the set of customers whose links
    lead to ``i``; with symmetric candidate lists (``j`` may link to ``i`` iff ``i`` may link
    to ``j``, as for a symmetric distance and any decay) every in-link of ``v`` comes from
    ``v``'s own candidates, so a breadth-first traversal over in-links finds that set while
    touching only its members and their candidates.  The table splits iff the old link
    target is outside it.  Free table slots are kept on a stack; relabelling visits only the
    traversed customers.  Exactly the same conditional distribution as ``_link_sweep``.
    """
    M = stats.shape[0]
    cand = prior.candidates
    gumbel = jax.random.gumbel(rng_key, cand.shape, stats.dtype)
    ev_empty = log_evidence_fn(jnp.zeros_like(stats[0]))
    i32 = state.labels.dtype
    empty = state.table_sizes == 0
    free = jnp.argsort(~empty, stable=True).astype(i32)  # empty slots first
    num_free = jnp.sum(empty).astype(i32)
    stamp = jnp.full(M, -1, i32)
    queue = jnp.zeros(M, i32)

    def update(carry, inp):
        labels, links, ts, sizes, tev, free, num_free, stamp, queue = carry
        i, g = inp
        c_old = links[i]
        links = links.at[i].set(i)
        queue = queue.at[0].set(i)
        stamp = stamp.at[i].set(i)

        def cond(c):
            return c[0] < c[1]

        def body(c):
            head, tail, queue, stamp, side_stats = c
            v = queue[head]
            u = cand[v]
            uu = jnp.clip(u, 0)
            ok = (u >= 0) & (links[uu] == v) & (uu != v) & (stamp[uu] != i)
            pos = jnp.where(ok, tail + jnp.cumsum(ok) - 1, M)
            queue = queue.at[pos].set(uu, mode="drop")
            stamp = stamp.at[jnp.where(ok, uu, M)].set(i, mode="drop")
            side_stats = side_stats + jnp.sum(jnp.where(ok[:, None], stats[uu], 0), 0)
            return head + 1, tail + jnp.sum(ok).astype(i32), queue, stamp, side_stats

        init = (jnp.asarray(0, i32), jnp.asarray(1, i32), queue, stamp, stats[i])
        _, side_size, queue, stamp, side_stats = lax.while_loop(cond, body, init)
        lab = labels[i]
        split = stamp[c_old] != i
        target = jnp.where(split, free[jnp.maximum(num_free - 1, 0)], lab).astype(i32)
        num_free = num_free - split.astype(i32)
        labels = lax.cond(
            split, lambda lb: _relabel(lb, queue, side_size, target), lambda lb: lb, labels
        )
        ts, sizes, tev = _split_off(
            ts, sizes, tev, lab, target, split, side_stats, side_size, log_evidence_fn
        )
        j, t_new, merged_ev = _propose_link(i, g, labels, ts, tev, target, prior, log_evidence_fn)
        links = links.at[i].set(j)
        merge = t_new != target
        labels = lax.cond(
            merge, lambda lb: _relabel(lb, queue, side_size, t_new), lambda lb: lb, labels
        )
        ts, sizes, tev = _merge_into(ts, sizes, tev, t_new, target, merge, merged_ev, ev_empty)
        free = free.at[num_free].set(jnp.where(merge, target, free[num_free]), mode="drop")
        num_free = num_free + merge.astype(i32)
        return (labels, links, ts, sizes, tev, free, num_free, stamp, queue), None

    carry = (*state, free, num_free, stamp, queue)
    (labels, links, ts, sizes, tev, *_), _ = lax.scan(update, carry, (jnp.arange(M), gumbel))
    return PartitionState(labels, links, ts, sizes, tev)


def symmetric_candidates(candidates) -> bool:
    """True if ``j`` is a candidate of ``i`` exactly when ``i`` is one of ``j`` (NumPy check)."""
    c = np.asarray(candidates)
    M = c.shape[0]
    rows = np.repeat(np.arange(M), c.shape[1])
    cols = c.ravel()
    keep = cols >= 0
    pairs = set(zip(rows[keep].tolist(), cols[keep].tolist(), strict=True))
    return all((j, i) in pairs for i, j in pairs)


def symmetrise_candidates(candidates, log_weights) -> tuple[np.ndarray, np.ndarray]:
    """Add ``i`` to ``j``'s list (log weight ``-inf``) wherever ``j`` is a candidate of ``i``
    but not vice versa; the link distribution is unchanged (NumPy, at set-up time)."""
    c = np.asarray(candidates)
    lw = np.asarray(log_weights)
    if symmetric_candidates(c):
        return c, lw
    M = c.shape[0]
    lists = [
        dict(zip(c[i][c[i] >= 0].tolist(), lw[i][c[i] >= 0].tolist(), strict=True))
        for i in range(M)
    ]
    for i in range(M):
        for j in c[i][c[i] >= 0].tolist():
            lists[j].setdefault(i, -np.inf)
    width = max(len(d) for d in lists)
    out_c = np.full((M, width), -1, c.dtype)
    out_w = np.full((M, width), -np.inf, lw.dtype)
    for i, d in enumerate(lists):
        out_c[i, : len(d)] = list(d)
        out_w[i, : len(d)] = list(d.values())
    return out_c, out_w


def step(
    kind: str,
    rng_key: jax.Array,
    state: PartitionState,
    stats: jax.Array,
    prior: PartitionPrior,
    log_evidence_fn,
) -> tuple[PartitionState, PartitionInfo]:
    """One sweep of the partition block (``kind`` is static: one of :data:`KINDS`)."""
    if kind == LINKS_DDCRP:
        new = _link_sweep(rng_key, state, stats, prior, log_evidence_fn)
    elif kind == LINKS_DDCRP_LOCAL:
        new = _link_sweep_local(rng_key, state, stats, prior, log_evidence_fn)
    elif kind in (LABELS_FINITE, LABELS_POTTS, LABELS_CRP):
        new = _label_sweep(kind, rng_key, state, stats, prior, log_evidence_fn)
    else:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    return new, PartitionInfo(jnp.sum(new.table_sizes > 0))


def log_prior(kind: str, state: PartitionState, prior: PartitionPrior) -> jax.Array:
    """Log prior probability of the current partition (Potts: up to a constant)."""
    sizes = state.table_sizes.astype(prior.candidate_log_weights.dtype)
    M = state.labels.shape[0]
    if kind == LABELS_FINITE:
        K = sizes.shape[0]
        g = prior.weight * K
        return (
            gammaln(g)
            - gammaln(g + M)
            + jnp.sum(gammaln(sizes + prior.weight) - gammaln(prior.weight))
        )
    if kind == LABELS_POTTS:
        nb = prior.candidates
        zj = jnp.where(nb >= 0, state.labels[jnp.clip(nb, 0)], -1)
        return 0.5 * prior.weight * jnp.sum(zj == state.labels[:, None])
    if kind == LABELS_CRP:
        occ = sizes > 0
        eta = prior.weight
        return (
            jnp.sum(occ) * jnp.log(eta)
            + gammaln(eta)
            - gammaln(eta + M)
            + jnp.sum(jnp.where(occ, gammaln(jnp.maximum(sizes, 1)), 0.0))
        )
    lw = prior.candidate_log_weights  # ddCRP (either sweep)
    chosen = jnp.sum(jnp.where(prior.candidates == state.links[:, None], lw, 0.0), -1)
    return jnp.sum(chosen - jax.nn.logsumexp(lw, axis=-1))
