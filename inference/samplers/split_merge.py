"""Split-merge Metropolis-Hastings moves for exchangeable partition priors (pure JAX).

Single-site Gibbs (:mod:`.partition`) moves one customer at a time, so two tables that should
become one -- or one table that should become two -- must pass through low-probability
intermediate states.  A split-merge move proposes the whole change at once and corrects it
with an exact Metropolis-Hastings ratio.

Setting (shared with :mod:`.partition`).  Customers ``0..M-1`` carry additive statistics
``stats [M, D]``; a table ``A`` has statistics ``X_A = Σ_{k∈A} x_k`` and evidence
``E(A) = log_evidence_fn(X_A)`` (parameters integrated out).  The state is a
``PartitionState(labels [M], links [M], table_stats [T, D], table_sizes [T],
table_log_evidence [T])`` with tables in ``T`` fixed slots (empty slot: size 0, statistics 0,
evidence ``E(∅)``).  The target is

    π(c) ∝ p(c) · exp(Σ_{A∈c} E(A)),

with an *exchangeable* prior: ``log p(c) = log_prior_fn(table_sizes) + const`` depends only
on the multiset of table sizes (CRP, Pitman-Yor, ... -- :func:`exchangeable_log_prior` turns
such a prior object into ``log_prior_fn``).  The move only reads ``labels`` and the table arrays;
``links`` is carried unchanged (it is not meaningful for label priors; do not use this move
with the ddCRP, whose prior is not exchangeable).

The move (Dahl 2003; Jain & Neal 2004).

1. Pick an ordered pair ``i ≠ j`` uniformly.  Let ``S`` be the other customers seated at
   ``i``'s or ``j``'s table.
2. Allocation passes over ``S`` build two groups ``A ∋ i`` and ``B ∋ j``.  Each pass visits
   ``S`` in a fresh uniformly random order and puts customer ``k`` in ``B`` with probability

       P(k → B) = σ(δ_k),   δ_k = [E(B + x_k) − E(B)] − [E(A + x_k) − E(A)],

   (``σ`` the logistic function; ``A``, ``B`` the current groups without ``k``).  Pass 0 is
   *sequential allocation* (Dahl 2003): the groups start as ``{i}`` and ``{j}`` and grow one
   customer at a time.  Passes ``1..num_scans`` are *restricted Gibbs scans* (Jain & Neal
   2004): ``k`` is first taken out of its group.  The last pass is the proposal; the
   earlier ones make the *launch state* ``L``.
3. If ``c_i = c_j``: propose the split ``c_split`` (``A`` keeps ``i``'s slot, ``B`` takes the
   first empty slot), with ``q(c_split | c) = Π_{k∈S} P(k → its group)`` in the last pass,
   and accept with probability

       min{1, π(c_split) / π(c) / q(c_split | c)}.

   If ``c_i ≠ c_j``: propose the merge ``c_merge`` (``i``'s slot gets both tables; ``j``'s
   slot is emptied).  The last pass is run *forced*: each ``k`` goes to the group it sits in
   under ``c`` (``A`` = ``i``'s table, ``B`` = ``j``'s), giving ``q(c | c_merge)``, the
   probability that the split proposal from ``c_merge`` would produce ``c``; accept with

       min{1, π(c_merge) / π(c) · q(c | c_merge)}.

   Here ``π(c') / π(c) = exp(log_prior_fn(sizes') − log_prior_fn(sizes) + ΔE)`` with ``ΔE``
   the change in table evidences (merging adds statistics, splitting subtracts).

Why it is exact (detailed balance).  The pair ``(i, j)``, the visiting orders and the launch
state are auxiliary variables whose distribution depends only on ``(i, j, S)`` and the
statistics -- never on how ``S ∪ {i, j}`` is currently split, because the launch passes start
from scratch (sequential allocation from ``{i}``, ``{j}``) in both directions.  Conditional on
them, the move is a Metropolis-Hastings step between a merged state ``c_m`` and each of its
splits ``c_s`` that separate ``i`` from ``j``: the forward proposal ``c_m → c_s`` has
probability ``q(c_s | c_m)`` (the last pass's allocation product), the reverse ``c_s → c_m``
is deterministic, and the forced last pass evaluates exactly that same ``q(c_s | c_m)`` from
``c_s``.  So ``π(c_m) q(c_s | c_m) a(c_m → c_s) = π(c_s) a(c_s → c_m) =
min{π(c_m) q(c_s | c_m), π(c_s)}`` for every auxiliary value, and mixing over them preserves
``π``.  The transition probabilities between partitions never look at slot numbers, so the
chain on partitions is reversible with respect to ``π``; slots are bookkeeping.  The
allocation weights need not be the Gibbs conditionals -- any probabilities that are computed
identically in both directions give a valid proposal; the evidence ratio is used so that the
move needs no per-customer evaluation of the prior (O(D) per customer instead of O(T)).

No free slot.  A split needs an empty slot for ``B``.  If every slot is occupied (possible
only when ``T < M``; with ``T = M`` a table of two or more customers leaves at least one slot
free), the split is impossible and the move is a no-op (``info.is_possible`` is false, the
acceptance rate 0).  This is exact for the target restricted to partitions with at most
``T`` tables: the split would leave that support and is rejected; a merge from ``T`` tables
leaves a free slot, so its reverse split is always possible.

Cost.  ``(1 + num_scans)`` passes, each a loop over the ``|S|`` members of the two tables in a
random order (found by sorting a random permutation of all ``M``), ~3 evidence evaluations of
size ``D`` per member and pass, plus two calls of ``log_prior_fn`` on ``[T]``:
``O((1 + num_scans) (|S| D + M log M) + T)`` per move, fixed shapes, ``jit``/``vmap``-able
(``log_evidence_fn``, ``log_prior_fn`` and ``num_scans`` are static).

References.
  D. B. Dahl (2003), An improved merge-split sampler for conjugate Dirichlet process mixture
  models.  Technical report 1086, Department of Statistics, University of Wisconsin.
  S. Jain & R. M. Neal (2004), A split-merge Markov chain Monte Carlo procedure for the
  Dirichlet process mixture model.  J. Comput. Graph. Stat. 13(1), 158-182.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

if TYPE_CHECKING:
    from .partition import PartitionState


class SplitMergeProposal(NamedTuple):
    """A proposed split or merge, before the accept/reject decision.

    ``log_target_ratio`` = ``log π(proposed) − log π(current)``; ``log_proposal_ratio`` =
    ``log q(current | proposed) − log q(proposed | current)`` (``−log q`` of the split for a
    split, ``+log q`` of producing the current split for a merge).  Where ``is_possible`` is
    false (a split with no free slot), ``state`` is the current state.
    """

    state: PartitionState
    log_target_ratio: jax.Array
    log_proposal_ratio: jax.Array
    is_split: jax.Array
    is_possible: jax.Array


class SplitMergeInfo(NamedTuple):
    """Diagnostics of one split-merge move (blackjax style).

    acceptance_rate: ``min(1, exp(log_accept_ratio))`` (0 for an impossible split);
    is_accepted: whether the proposal was taken;  is_split: split (true) or merge proposal;
    is_possible: false for a split with no free table slot;  log_accept_ratio: the MH log
    ratio (``-inf`` when impossible);  num_tables: occupied tables after the move.
    """

    acceptance_rate: jax.Array
    is_accepted: jax.Array
    is_split: jax.Array
    is_possible: jax.Array
    log_accept_ratio: jax.Array
    num_tables: jax.Array


def exchangeable_log_prior(prior, params=None) -> Callable[[jax.Array], jax.Array]:
    """``log_prior_fn(table_sizes)`` of an exchangeable partition prior (CRP, Pitman-Yor, any
    object of the partition prior protocol whose ``partition_log_prob`` depends on the table
    sizes only): the prior's own formula, so it is written once."""
    params = prior.sampler_params() if params is None else params
    data = prior.sampler_data()

    def log_prior_fn(table_sizes):
        sizes = table_sizes.astype(jnp.result_type(float))
        return prior.partition_log_prob(data, params, None, None, sizes)

    return log_prior_fn


def _allocation_pass(
    rng_key, stats, log_evidence_fn, in_s, to_b, x_i, x_j, *, sequential, force, forced_b
):
    """One pass over ``S`` (mask ``in_s``) in a random order; returns ``(to_b, log q)``.

    ``sequential``: (static) groups start as ``{i}``, ``{j}`` and grow (Dahl 2003); otherwise
    a restricted Gibbs scan from the allocation ``to_b`` (Jain & Neal 2004).  ``force``
    (traced bool): take ``forced_b`` instead of sampling; ``log q`` is the log probability of
    the pass producing the allocation it returns.
    """
    M = stats.shape[0]
    k_perm, k_u = jax.random.split(rng_key)
    order = jax.random.permutation(k_perm, M)
    # The members of S first, in the permutation's (uniformly random) order: the loop below
    # visits only them, so a pass costs O(|S|) steps, not O(M).
    order = order[jnp.argsort(~in_s[order], stable=True)]
    num_visits = jnp.sum(in_s)
    log_u = jnp.log(jax.random.uniform(k_u, (M,), stats.dtype))
    if sequential:
        a, b = x_i, x_j
    else:
        side_b = (in_s & to_b)[:, None]
        side_a = (in_s & ~to_b)[:, None]
        a = x_i + jnp.sum(jnp.where(side_a, stats, 0), 0)
        b = x_j + jnp.sum(jnp.where(side_b, stats, 0), 0)
    ev = log_evidence_fn(jnp.stack([a, b]))

    def visit(carry, inp):
        to_b, a, b, ev_a, ev_b, log_q = carry
        k, lu = inp
        x, active = stats[k], in_s[k]
        if sequential:
            ra, rb, ev_ra, ev_rb = a, b, ev_a, ev_b
        else:  # take k out of its group
            was_b = to_b[k]
            ra = jnp.where(was_b, a, a - x)
            rb = jnp.where(was_b, b - x, b)
            ev_left = log_evidence_fn(jnp.where(was_b, rb, ra))
            ev_ra = jnp.where(was_b, ev_a, ev_left)
            ev_rb = jnp.where(was_b, ev_left, ev_b)
        ev_with = log_evidence_fn(jnp.stack([ra + x, rb + x]))
        delta = (ev_with[1] - ev_rb) - (ev_with[0] - ev_ra)
        log_pb, log_pa = jax.nn.log_sigmoid(delta), jax.nn.log_sigmoid(-delta)
        go_b = jnp.where(force, forced_b[k], lu < log_pb)
        new = (
            to_b.at[k].set(go_b),
            jnp.where(go_b, ra, ra + x),
            jnp.where(go_b, rb + x, rb),
            jnp.where(go_b, ev_ra, ev_with[0]),
            jnp.where(go_b, ev_with[1], ev_rb),
            log_q + jnp.where(go_b, log_pb, log_pa),
        )
        carry = jax.tree.map(lambda n, o: jnp.where(active, n, o), new, carry)
        return carry, None

    carry = (to_b, a, b, ev[0], ev[1], jnp.zeros((), ev.dtype))
    to_b, *_, log_q = lax.fori_loop(
        0, num_visits, lambda t, c: visit(c, (order[t], log_u[t]))[0], carry
    )
    return to_b, log_q


def _pick_pair(rng_key, M):
    """An ordered pair ``i ≠ j``, uniform over the ``M (M − 1)`` choices."""
    k1, k2 = jax.random.split(rng_key)
    i = jax.random.randint(k1, (), 0, M)
    j = jax.random.randint(k2, (), 0, M - 1)
    return i, j + (j >= i)


def split_merge_proposal(
    rng_key: jax.Array,
    state: PartitionState,
    stats: jax.Array,
    log_evidence_fn: Callable[[jax.Array], jax.Array],
    log_prior_fn: Callable[[jax.Array], jax.Array],
    *,
    num_scans: int = 0,
) -> SplitMergeProposal:
    """Draw a split or merge proposal and its log ratios (no accept/reject; see module doc).

    ``num_scans`` (static) restricted Gibbs scans follow the sequential allocation; 0 is
    Dahl's sequentially-allocated split-merge, ``t ≥ 1`` Jain & Neal's restricted Gibbs
    split-merge with ``t − 1`` intermediate scans (launch state from sequential allocation).
    """
    M = stats.shape[0]
    num_scans = int(num_scans)
    if M < 2:
        raise ValueError(f"split-merge needs at least two customers, got M = {M}")
    if num_scans < 0:
        raise ValueError(f"num_scans: expected a non-negative integer, got {num_scans}")
    labels, ts, sizes, tev = (
        state.labels,
        state.table_stats,
        state.table_sizes,
        state.table_log_evidence,
    )
    key_pair, key_passes = jax.random.split(rng_key)
    i, j = _pick_pair(key_pair, M)
    zi, zj = labels[i], labels[j]
    is_split = zi == zj
    idx = jnp.arange(M)
    in_s = ((labels == zi) | (labels == zj)) & (idx != i) & (idx != j)
    forced_b = labels == zj  # the current allocation (used for a merge only)
    x_i, x_j = stats[i], stats[j]
    keys = jax.random.split(key_passes, num_scans + 1)

    def run(key, to_b, sequential, force):
        return _allocation_pass(
            key,
            stats,
            log_evidence_fn,
            in_s,
            to_b,
            x_i,
            x_j,
            sequential=sequential,
            force=force,
            forced_b=forced_b,
        )

    no = jnp.zeros((), bool)
    to_b = jnp.zeros(M, bool)
    if num_scans == 0:
        to_b, log_q = run(keys[0], to_b, True, ~is_split)
    else:
        to_b, _ = run(keys[0], to_b, True, no)
        to_b = lax.fori_loop(1, num_scans, lambda s, tb: run(keys[s], tb, False, no)[0], to_b)
        to_b, log_q = run(keys[num_scans], to_b, False, ~is_split)

    # Split: B (j and the customers allocated to it) moves to the first empty slot.
    free = sizes == 0
    has_free = jnp.any(free)
    new_slot = jnp.argmax(free).astype(labels.dtype)
    in_b = (in_s & to_b) | (idx == j)
    b_stats = jnp.sum(jnp.where(in_b[:, None], stats, 0), 0)
    b_size = jnp.sum(in_b).astype(sizes.dtype)
    a_stats = ts[zi] - b_stats
    ev_a, ev_b = log_evidence_fn(jnp.stack([a_stats, b_stats]))
    split = (
        jnp.where(in_b, new_slot, labels),
        ts.at[zi].set(a_stats).at[new_slot].set(b_stats),
        sizes.at[zi].add(-b_size).at[new_slot].set(b_size),
        tev.at[zi].set(ev_a).at[new_slot].set(ev_b),
    )
    split_dev = ev_a + ev_b - tev[zi]
    # Merge: j's table joins i's slot; j's slot becomes empty.
    m_stats = ts[zi] + ts[zj]
    ev_m, ev_empty = log_evidence_fn(jnp.stack([m_stats, jnp.zeros_like(m_stats)]))
    merge = (
        jnp.where(labels == zj, zi, labels),
        ts.at[zi].set(m_stats).at[zj].set(0),
        sizes.at[zi].add(sizes[zj]).at[zj].set(0),
        tev.at[zi].set(ev_m).at[zj].set(ev_empty),
    )
    merge_dev = ev_m - tev[zi] - tev[zj]

    is_possible = ~is_split | has_free
    new = jax.tree.map(lambda s, m: jnp.where(is_split, s, m), split, merge)
    new = jax.tree.map(lambda n, o: jnp.where(is_possible, n, o), new, (labels, ts, sizes, tev))
    log_target = (
        log_prior_fn(new[2]) - log_prior_fn(sizes) + jnp.where(is_split, split_dev, merge_dev)
    )
    new_state = state._replace(
        labels=new[0], table_stats=new[1], table_sizes=new[2], table_log_evidence=new[3]
    )
    return SplitMergeProposal(
        new_state, log_target, jnp.where(is_split, -log_q, log_q), is_split, is_possible
    )


def split_merge_step(
    rng_key: jax.Array,
    state: PartitionState,
    stats: jax.Array,
    log_evidence_fn: Callable[[jax.Array], jax.Array],
    log_prior_fn: Callable[[jax.Array], jax.Array],
    *,
    num_scans: int = 0,
) -> tuple[PartitionState, SplitMergeInfo]:
    """One split-merge Metropolis-Hastings move (a pure function; see the module docstring).

    Args:
      rng_key: a PRNG key.
      state: the current ``PartitionState`` (tables in ``T`` slots).
      stats: ``[M, D]`` customer statistics (those the state's tables were built from).
      log_evidence_fn: ``[..., D] -> [...]``, a table's log evidence from its statistics.
      log_prior_fn: ``table_sizes [T] -> scalar``, the log prior probability of the partition
        up to a constant; must depend only on the multiset of occupied sizes (exchangeable).
      num_scans: (static) restricted Gibbs scans after the sequential allocation (0: Dahl
        2003; ``t ≥ 1``: Jain & Neal 2004 with ``t − 1`` intermediate scans).

    Returns:
      ``(new_state, SplitMergeInfo)``; ``links`` is carried unchanged.
    """
    k_prop, k_acc = jax.random.split(rng_key)
    prop = split_merge_proposal(
        k_prop, state, stats, log_evidence_fn, log_prior_fn, num_scans=num_scans
    )
    log_ratio = prop.log_target_ratio + prop.log_proposal_ratio
    log_ratio = jnp.where(prop.is_possible & ~jnp.isnan(log_ratio), log_ratio, -jnp.inf)
    log_u = jnp.log(jax.random.uniform(k_acc, (), log_ratio.dtype))
    accept = log_u < log_ratio
    new = jax.tree.map(lambda p, o: jnp.where(accept, p, o), prop.state, state)
    info = SplitMergeInfo(
        acceptance_rate=jnp.exp(jnp.minimum(log_ratio, 0.0)),
        is_accepted=accept,
        is_split=prop.is_split,
        is_possible=prop.is_possible,
        log_accept_ratio=log_ratio,
        num_tables=jnp.sum(new.table_sizes > 0),
    )
    return new, info
