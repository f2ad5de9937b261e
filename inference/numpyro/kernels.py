"""The kernel adapter: :class:`CollapsedGibbs`, and :func:`kernel_for` (which kernel a model gets).

:class:`CollapsedGibbs` is the thin ``numpyro.infer.MCMCKernel`` over the pure kernel of
:mod:`behaviorzoo.inference.samplers.collapsed`; the problem it runs is the one
:func:`~.trace.read_model` reads from the model's trace.  :func:`kernel_for` reads the model
once and hands that problem to the kernel, so ``MCMC.run`` reads nothing again.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from numpyro.infer import NUTS
from numpyro.infer.mcmc import MCMCKernel

from behaviorzoo.inference.samplers import collapsed, components
from behaviorzoo.inference.samplers import partition as part

from .trace import (
    SPLIT_MERGE_MOVES,
    CollapsedProblem,
    component_tag,
    gradient_sites,
    read_model,
    trace_model,
)

__all__ = [
    "EMPTY_SLOT",
    "NUTS_FIELDS",
    "CollapsedGibbs",
    "CollapsedMCMCState",
    "by_model_table",
    "collapsed_draws",
    "kernel_for",
    "model_table_permutation",
]


class CollapsedMCMCState(NamedTuple):
    z: dict  # what MCMC collects
    inner: collapsed.CollapsedState
    info: collapsed.CollapsedInfo  # of the last iteration
    rng_key: jax.Array

    @property
    def num_changed(self):
        return self.info.num_changed

    @property
    def split_merge_accepted(self):
        return self.info.split_merge_accepted

    @property
    def log_joint(self):
        return self.inner.log_joint

    @property
    def num_tables(self):
        return jnp.sum(self.inner.partition.table_sizes > 0, -1)


#: The model table of a slot no customer sits at (:func:`model_table_permutation`).
EMPTY_SLOT = -1


def model_table_permutation(pst, model_labels) -> jax.Array:
    """``perm [T]``: the model's table index of each slot of the sampler's partition state.

    The sampler keeps its tables in slots of its own, while a model indexes its per-table
    sites (each table's policy or subgoal) by the table labels it computes from the partition
    site's value (``model_labels [M]``: the labels themselves, canonical labels, or
    ``prior.table_labels(links)``).  A used slot maps to its customers' model label and the
    empty slots, in order, to the labels left over: a bijection, so an empty slot's prior draw
    fills a table index no customer uses."""
    T = pst.table_sizes.shape[0]
    model_labels = jnp.asarray(model_labels, jnp.int32)
    slot_label = jnp.full(T, EMPTY_SLOT, jnp.int32).at[pst.labels].set(model_labels)
    used = slot_label != EMPTY_SLOT
    taken = jnp.zeros(T, bool).at[model_labels].set(True)
    free = jnp.argsort(taken, stable=True).astype(jnp.int32)  # untaken labels first, ascending
    return jnp.where(used, slot_label, free[jnp.cumsum(~used) - 1])


def by_model_table(perm, x) -> jax.Array:
    """Per-slot values ``x [T, ...]`` reordered to the model's table index (see
    :func:`model_table_permutation`)."""
    return jnp.zeros_like(x).at[perm].set(x, unique_indices=True)


def collapsed_draws(spec: collapsed.CollapsedSpec, state: collapsed.CollapsedState) -> dict:
    """What a collapsed state reports per draw: the component's outputs (latent actions,
    each customer's subgoal ...), the canonical ``partition`` and ``num_tables`` (unless the
    partition is fixed), the ddCRP ``links``, every sampled parameter, and the per-table draws
    under the model's per-table site (``component.table_site``: each table's policy or
    subgoal, indexed as the model indexes its tables at the reported partition).

    These are values of the model's own sites wherever the model has one (the partition site,
    the per-table site, the parameters), so the model re-run with them substituted gives the
    likelihood of the draw (``numpyro.infer.log_likelihood``, ``arviz.from_numpyro``)."""
    pst = state.partition
    out = dict(
        spec.component.outputs(state.data.component, pst.labels, state.latent, state.table_draws)
    )
    model_labels = pst.labels
    if spec.sweep != part.SWEEP_FIXED:
        model_labels = out["partition"] = part.canonical_labels(pst.labels, spec.num_slots)
        out["num_tables"] = jnp.sum(pst.table_sizes > 0)
    if spec.sweep in (part.SWEEP_LINKS, part.SWEEP_LINKS_LOCAL):
        out["links"] = pst.links
        model_labels = spec.prior.table_labels(pst.links)
    table_site = getattr(spec.component, "table_site", None)
    if table_site is not None:
        perm = model_table_permutation(pst, model_labels)
        out[table_site] = by_model_table(perm, state.table_draws)
    out.update({name: state.params[name] for name in spec.hyper_names})
    return out


class CollapsedGibbs(MCMCKernel):
    """``numpyro.infer.MCMC`` kernel for every collapsed model of the zoo.

    Reads the model's partition prior, collapsed component and parameter priors from its
    trace and runs :func:`behaviorzoo.inference.samplers.collapsed.step`; see that module for
    the blocks (``read_model(...).spec.blocks`` lists them for a given model, and ``fit``
    stores them in the posterior's ``blocks`` attribute).

    The model is read once per run: ``init`` reads it from the arguments ``MCMC.run`` passes
    (or takes the ``problem`` given here, which :func:`kernel_for` and ``fit`` read already)
    and keeps the problem's static spec for ``sample``; the arrays travel in the state.  The
    kernel's own configuration is two numbers, ``split_merge_moves`` (per iteration,
    exchangeable priors) and ``latent_sweeps`` (Part I latent-action sweeps per iteration).

    Args:
      model: a collapsed model of the zoo (a site marked ``infer={"collapsed": ...}``).
      split_merge_moves, latent_sweeps: see above (>= 0 and >= 1; default
        :data:`~.trace.SPLIT_MERGE_MOVES` and ``components.LATENT_SWEEPS``).
      problem: the :class:`~.trace.CollapsedProblem` ``read_model`` returned for the
        arguments this kernel will be run with (then ``init`` reads nothing; the arguments
        ``MCMC.run`` passes must be those).  Its spec fixes both numbers, so they are not
        given with it.  Default: read at every ``init``.

    Example:
      >>> # mcmc = MCMC(CollapsedGibbs(ddcrp_model), num_warmup=200, num_samples=1000,
      >>> #             num_chains=2, chain_method="parallel")
      >>> # mcmc.run(jax.random.PRNGKey(0), demos, mdp=mdp, extra_fields=("log_joint",))
      >>> # idata = arviz.from_numpyro(mcmc)
    """

    sample_field = "z"

    @property
    def default_fields(self):
        """Collected on every run (``sample_stats`` of ``arviz.from_numpyro``): the draws,
        the collapsed log joint and the number of occupied tables."""
        return ("z", "log_joint", "num_tables")

    def __init__(
        self,
        model,
        *,
        split_merge_moves: int | None = None,
        latent_sweeps: int | None = None,
        problem: CollapsedProblem | None = None,
    ):
        if problem is not None and (split_merge_moves, latent_sweeps) != (None, None):
            raise ValueError(
                "problem: given together with split_merge_moves or latent_sweeps, which the "
                "problem's spec fixes already; pass them to read_model, or leave problem out"
            )
        split_merge_moves = SPLIT_MERGE_MOVES if split_merge_moves is None else split_merge_moves
        latent_sweeps = components.LATENT_SWEEPS if latent_sweeps is None else latent_sweeps
        for name, value, least in (
            ("split_merge_moves", split_merge_moves, 0),
            ("latent_sweeps", latent_sweeps, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name}: expected an integer >= {least}, got {value!r}")
            if value < least:
                raise ValueError(f"{name}: expected an integer >= {least}, got {value}")
        if problem is not None and not isinstance(problem, CollapsedProblem):
            raise ValueError(
                f"problem: expected a CollapsedProblem (from read_model), got "
                f"{type(problem).__name__}"
            )
        self._model = model
        # Configuration, fixed at construction.
        self._options = {"split_merge_moves": split_merge_moves, "latent_sweeps": latent_sweeps}
        self._problem = problem
        self._spec = None if problem is None else problem.spec  # of the current run

    @property
    def model(self):
        return self._model

    @property
    def problem(self) -> CollapsedProblem | None:
        """The problem given at construction (None: read from the model at each ``init``)."""
        return self._problem

    @property
    def spec(self):
        """The sweep's specification of the current run (None before the first ``init``): the
        component (with its ``table_site``), the blocks and the parameter names."""
        return self._spec

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        problem = self._problem
        if problem is None:
            problem = read_model(self._model, model_args, model_kwargs, **self._options)
        spec = self._spec = problem.spec

        def one(key):
            k_init, k_next = jax.random.split(key)
            st = collapsed.init(spec, k_init, problem.data, problem.params)
            return CollapsedMCMCState(
                collapsed_draws(spec, st), st, collapsed.initial_info(st), k_next
            )

        # numpyro's "vectorized" chain method passes a batch of keys [C, 2].
        return jax.vmap(one)(rng_key) if jnp.ndim(rng_key) > 1 else one(rng_key)

    def sample(self, state, model_args, model_kwargs):
        spec = self._spec
        if spec is None:
            raise ValueError("state: CollapsedGibbs.sample runs after init (which reads the model)")

        def one(s):
            key, sub = jax.random.split(s.rng_key)
            st, info = collapsed.step(spec, sub, s.inner)
            return CollapsedMCMCState(collapsed_draws(spec, st), st, info, key)

        return jax.vmap(one)(state) if jnp.ndim(state.rng_key) > 1 else one(state)

    def postprocess_fn(self, model_args, model_kwargs):
        return lambda z: z

    def get_diagnostics_str(self, state):
        return (
            f"log joint {float(jnp.mean(state.log_joint)):.1f}, "
            f"tables {float(jnp.mean(state.num_tables)):.1f}"
        )


#: What ``fit`` collects from NUTS per draw (``log_joint`` is derived from the potential).
NUTS_FIELDS = ("diverging", "num_steps", "accept_prob", "potential_energy", "energy")


def kernel_for(model, model_args, model_kwargs) -> tuple[MCMCKernel, tuple[str, ...]]:
    """The kernel that belongs to ``model`` (read from its trace) and its extra fields.

    A model with a collapsed site gets :class:`CollapsedGibbs` with the problem read here
    (``kernel.problem``: the one read of the model, for ``fit`` and the predictions too); a
    model without one whose latent sites are all continuous (e.g.
    ``models.reward.boltzmann_irl_model``) gets ``numpyro.infer.NUTS`` and the fields
    :data:`NUTS_FIELDS`.
    """
    with jax.ensure_compile_time_eval():
        tr = trace_model(model, model_args, model_kwargs)
    if component_tag(tr) is None:
        if gradient_sites(tr) is not None:
            return NUTS(model), NUTS_FIELDS
        latent = [n for n, s in tr.items() if s["type"] == "sample" and not s["is_observed"]]
        raise ValueError(
            f"model: {getattr(model, '__name__', model)!r} declares no site that a behaviorzoo "
            "kernel can sample (expected a latent site marked infer={'collapsed': ...}, or only "
            f"continuous latent sites for NUTS; its latent sites are {latent})"
        )
    problem = read_model(model, model_args, model_kwargs, model_trace=tr)
    spec = problem.spec
    fields = ["log_joint"]
    if spec.component.latent_blocks:
        fields.append("num_changed")
    if spec.split_merge_moves:
        fields.append("split_merge_accepted")
    return CollapsedGibbs(model, problem=problem), tuple(fields)
