"""The one collapsed-partition kernel: any partition prior × any collapsed component.

Pure ``init`` / ``step(rng_key, state) -> (state, info)`` functions on NamedTuples (blackjax
style).  What the kernel runs is fixed by a :class:`CollapsedSpec` (static: the prior object and
the component object, whose *methods* hold the maths) and by :class:`CollapsedData` (arrays:
the prior's and the component's problem data), which travels in the state -- an input of the
compiled sweep, not a constant baked into it.

One iteration runs these blocks, in order (each leaves the joint posterior invariant):

1. **partition** -- one sweep of :mod:`.partition` chosen by ``prior.sampler_sweep()``: label
   updates with the prior's ``label_log_weights``, ddCRP link updates with its
   ``link_log_weights``, or none (``"fixed"``); the component's parameters integrated out;
   then, for exchangeable priors (CRP, Pitman-Yor), split-merge moves (:mod:`.split_merge`);
2. **latent** -- the component's own block (Part I: the unobserved actions given the tables);
3. **hyperparameters** -- every sampled scalar parameter of the prior or of the component (any
   name), one slice step each on ``log p(h) + log p(partition, data | h)`` with the table
   parameters integrated out;
4. **tables** -- the component's per-table draws (Part II: each table's subgoal) from their
   exact conditional given everything above.

``CollapsedInfo`` reports ``num_tables``, ``num_changed`` (latent values that changed) and
``split_merge_accepted``; ``CollapsedSpec.blocks`` names the blocks a given problem runs.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import partition, split_merge
from .slice import slice_step_positive


@dataclasses.dataclass(frozen=True, eq=False)
class CollapsedSpec:
    """Static description of a collapsed problem (hashed by identity under ``jit``).

    Attributes:
      prior: a :class:`~.partition.PartitionPriorProtocol` object.
      component: a collapsed component (see :mod:`.components`).
      prior_params: names in ``params`` that belong to the prior (the rest: the component).
      hyper_names: the sampled parameters, in update order.
      hyper_priors: their prior distributions (objects with ``log_prob``), same order.
      split_merge_moves: split-merge Metropolis-Hastings moves (:mod:`.split_merge`) after each
        label sweep; only for priors that declare ``exchangeable = True`` (the partition's
        probability depends on the table sizes only) and have a slot for every customer.
    """

    prior: Any
    component: Any
    prior_params: tuple[str, ...]
    hyper_names: tuple[str, ...] = ()
    hyper_priors: tuple[Any, ...] = ()
    split_merge_moves: int = 0

    @property
    def sweep(self) -> str:
        return self._sweep

    def __post_init__(self):
        object.__setattr__(self, "_sweep", self.prior.sampler_sweep())
        if self.split_merge_moves and not (
            self._sweep == partition.SWEEP_LABELS
            and getattr(self.prior, "exchangeable", False)
            and self.prior.num_slots == self.prior.num_customers
        ):
            object.__setattr__(self, "split_merge_moves", 0)

    @property
    def num_customers(self) -> int:
        return self.prior.num_customers

    @property
    def num_slots(self) -> int:
        return self.prior.num_slots

    @property
    def blocks(self) -> tuple[str, ...]:
        """The blocks one iteration runs (for docs, reports and ``info``)."""
        out = [] if self.sweep == partition.SWEEP_FIXED else [f"partition ({self.sweep})"]
        if self.split_merge_moves:
            out.append(f"split-merge ({self.split_merge_moves} moves)")
        out += list(getattr(self.component, "latent_blocks", ()))
        out += [f"hyper {name} (slice)" for name in self.hyper_names]
        out += list(getattr(self.component, "table_blocks", ()))
        return tuple(out)


class CollapsedData(NamedTuple):
    prior: Any  # prior.sampler_data()
    component: Any  # the component's arrays


class CollapsedState(NamedTuple):
    partition: partition.PartitionState
    latent: jax.Array  # the component's latent variables (Part I: actions [N])
    table_draws: jax.Array  # per-table draws (Part II: subgoal index [T])
    stats: jax.Array  # [M, D] customer statistics at the current latent values and params
    params: dict  # every scalar parameter (fixed and sampled) by name
    log_joint: jax.Array  # collapsed log joint (table parameters integrated out)
    data: CollapsedData


class CollapsedInfo(NamedTuple):
    """Diagnostics of one iteration, one field per block that has them."""

    num_tables: jax.Array  # occupied tables after the iteration
    num_changed: jax.Array  # latent values changed by the latent block
    split_merge_accepted: jax.Array  # accepted split-merge moves (0 when the block is off)


def _prior_params(spec, params):
    return {k: params[k] for k in spec.prior_params}


def _sweep_args(spec, data, params):
    return partition.sweep_inputs(spec.prior, data.prior, _prior_params(spec, params), spec.sweep)


def collapsed_log_joint(spec, data, params, labels, links, latent) -> jax.Array:
    """``log p(partition, latent, data, hyperparameters)`` with the tables' parameters
    integrated out: prior + Σ_occupied table evidence + the component's remaining likelihood
    + the log priors of the sampled parameters.  Pure in ``params``."""
    comp = spec.component
    stats = comp.customer_stats(data.component, params, latent, spec.num_customers)
    ev = comp.log_evidence_fn(data.component, params)
    pst = partition.init(labels, links, stats, spec.num_slots, ev)
    return _log_joint(spec, data, params, pst, latent)


def _log_joint(spec, data, params, pst, latent):
    sizes = pst.table_sizes.astype(pst.table_log_evidence.dtype)
    lj = jnp.sum(jnp.where(sizes > 0, pst.table_log_evidence, 0.0))
    lj = lj + partition.log_prior(spec.prior, pst, data.prior, _prior_params(spec, params))
    lj = lj + spec.component.log_likelihood(data.component, params, latent)
    for name, fn in zip(spec.hyper_names, spec.hyper_priors, strict=True):
        lj = lj + fn.log_prob(params[name])
    return lj


def init(spec: CollapsedSpec, rng_key, data: CollapsedData, params: dict) -> CollapsedState:
    """Start with every customer alone (priors with ``T < M`` slots: random labels)."""
    M, T = spec.num_customers, spec.num_slots
    k_latent, k_labels, k_tables = jax.random.split(rng_key, 3)
    latent = spec.component.init_latent(k_latent, data.component, params)
    if T < M:
        labels = jax.random.randint(k_labels, (M,), 0, T).astype(jnp.int32)
    else:
        labels = jnp.arange(M, dtype=jnp.int32)
    links = jnp.arange(M, dtype=jnp.int32)
    return assemble_state(spec, k_tables, data, params, labels, links, latent)


def assemble_state(
    spec: CollapsedSpec,
    rng_key,
    data: CollapsedData,
    params: dict,
    labels,
    links,
    latent,
    stats=None,
) -> CollapsedState:
    """The state at a given partition (``labels [M]``, ``links [M]``) and latent values.

    Builds the tables (statistics, sizes, evidences) from the customers' statistics (``stats
    [M, D]``, computed from ``latent`` and ``params`` when not given), draws the per-table
    values with ``rng_key`` and evaluates the collapsed log joint.  :func:`init` and
    :func:`step` end with it; a Gibbs block that moves the partition elsewhere (NUTS within
    Gibbs) rebuilds its state with it.
    """
    comp = spec.component
    if stats is None:
        stats = comp.customer_stats(data.component, params, latent, spec.num_customers)
    ev = comp.log_evidence_fn(data.component, params)
    pst = partition.init(labels, links, stats, spec.num_slots, ev)
    draws = comp.draw_tables(rng_key, data.component, params, pst.table_stats)
    lj = _log_joint(spec, data, params, pst, latent)
    return CollapsedState(pst, latent, draws, stats, params, lj, data)


def step(spec: CollapsedSpec, rng_key, state: CollapsedState):
    """One iteration: partition sweep, latent block, slice steps, table draws."""
    k_part, k_latent, k_hyper, k_tables = jax.random.split(rng_key, 4)
    comp, data, params = spec.component, state.data, state.params
    ev = comp.log_evidence_fn(data.component, params)
    pst, _ = partition.step(
        spec.sweep, k_part, state.partition, state.stats, ev, **_sweep_args(spec, data, params)
    )
    if spec.split_merge_moves:
        pparams = _prior_params(spec, params)

        def log_prior_fn(sizes):  # exchangeable: a function of the table sizes only
            return spec.prior.partition_log_prob(data.prior, pparams, None, None, sizes)

        def move(pst, key):
            pst, info = split_merge.split_merge_step(key, pst, state.stats, ev, log_prior_fn)
            return pst, info.is_accepted

        keys = jax.random.split(jax.random.fold_in(k_part, 1), spec.split_merge_moves)
        pst, accepted = jax.lax.scan(move, pst, keys)
        num_accepted = jnp.sum(accepted)
    else:
        num_accepted = jnp.asarray(0)
    latent, num_changed = comp.update_latent(
        k_latent, data.component, params, pst.labels, state.latent
    )
    hyper_keys = jax.random.split(k_hyper, max(len(spec.hyper_names), 1))
    for name, key in zip(spec.hyper_names, hyper_keys, strict=False):

        def log_density(value, name=name, params=params):
            p = {**params, name: value}
            return collapsed_log_joint(spec, data, p, pst.labels, pst.links, latent)

        params = {**params, name: slice_step_positive(key, params[name], log_density)}
    # The statistics change only with the latent values or a sampled parameter.
    unchanged = not spec.hyper_names and not getattr(comp, "latent_blocks", True)
    stats = state.stats if unchanged else None
    new = assemble_state(spec, k_tables, data, params, pst.labels, pst.links, latent, stats)
    return new, _info(new.partition, num_changed, num_accepted)


def _info(pst, num_changed, num_accepted) -> CollapsedInfo:
    # Fixed dtypes (not weak types), so a jitted step's output matches its input exactly and
    # a second call never retraces.
    def i32(x):
        return jnp.asarray(x, jnp.int32)

    return CollapsedInfo(i32(jnp.sum(pst.table_sizes > 0)), i32(num_changed), i32(num_accepted))


def initial_info(state: CollapsedState) -> CollapsedInfo:
    """The ``CollapsedInfo`` of a state no step has produced yet (zero counts)."""
    return _info(state.partition, 0, 0)
