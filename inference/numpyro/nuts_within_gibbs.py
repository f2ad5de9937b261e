"""NUTS for the continuous sites of a collapsed model, the collapsed sweep as its Gibbs block.

:func:`nuts_within_gibbs` builds a ``numpyro.infer.HMCGibbs`` kernel with two blocks:

1. **collapsed Gibbs**, run second (the sites that are discrete, or that the collapsed kernel
   integrates out): the partition site (labels or ddCRP links), and

   * Part II (subgoal models): the per-table subgoals ``g [T]``;
   * Part I (Dirichlet-categorical): the table policies ``θ [T, A]`` (the model sums the
     actions out; the block augments them, drawing ``a ~ p(a | z, θ, D)`` exactly at the start
     of each update).

   Given the current values ``h`` of the continuous sites, the block rebuilds the collapsed
   state (customer statistics at ``h``, tables from the labels or links, the latent actions)
   and runs the blocks of :func:`behaviorzoo.inference.samplers.collapsed.step` *except the
   slice block*: one partition sweep (+ split-merge for exchangeable priors), the latent
   block, the table draws.  For Part I the table policies are then drawn from their exact
   conditional ``θ_k | z, a, α ~ Dir(α c + n_k)`` (``n_k``: the table's action counts).
2. **NUTS**, run first, on the remaining sites -- exactly the sites marked ``infer={"hyper": ...}``
   (``beta``, ``alpha``, a prior's ``concentration`` ...) -- on the model's own joint density
   with every site of block 1 held fixed.

Why this targets ``p(h, z, g | D)`` (or ``p(h, z, θ | D)``): block 1 is the composition
``K_z(z → z' | h) p(g' | z', h, D)``.  ``K_z`` leaves the *collapsed* conditional
``p(z | h, D) = Σ_g p(z, g | h, D)`` invariant and ignores the old ``g``, so

    Σ_{z, g} p(z, g | h) K_z(z → z') p(g' | z', h) = p(z' | h) p(g' | z', h) = p(z', g' | h),

i.e. block 1 leaves the joint conditional of the discrete sites invariant, provided the table
draws are fresh (a stale ``g`` paired with a new ``z`` is not a draw of ``p(g | z', h)``).  The
same holds in Part I: from ``(z, θ) ~ p(z, θ | h, D)`` the exact draw ``a ~ p(a | z, θ, D)``
gives the joint ``(z, θ, a)``; dropping ``θ``, the sweeps of ``z`` and ``a`` (collapsed over
``θ``) keep ``p(z, a | h, D)``, and the exact ``θ`` draw restores ``p(z, a, θ | h, D)``, whose
``(z, θ)``-marginal is the target.  Block 2 is NUTS on ``p(h | z, g, D)``, read from the
model's trace.  The two blocks alternate (``numpyro.infer.Gibbs``; NUTS first, so that a step
ends with the collapsed block and its derived draws and log joint describe the reported
``h``), so the chain targets the joint posterior, whose ``h``-marginal is the one the slice block of
:class:`~.kernels.CollapsedGibbs` samples.

Only one chain per key (``numpyro.infer.Gibbs`` refuses batched keys): run several chains with
``chain_method="sequential"`` or ``"parallel"``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from numpyro.infer import NUTS, HMCGibbs
from numpyro.infer.gibbs import GIBBS_SITES_KWARG, Gibbs
from numpyro.infer.mcmc import MCMCKernel

from behaviorzoo.inference.samplers import collapsed
from behaviorzoo.inference.samplers import partition as part

from .kernels import by_model_table, collapsed_draws, model_table_permutation
from .trace import (
    COMPONENT_READERS,
    DIRICHLET_CATEGORICAL,
    HYPER,
    SPLIT_MERGE_MOVES,
    CollapsedProblem,
    read_model,
)

__all__ = ["CollapsedBlockState", "collapsed_gibbs_sites", "nuts_within_gibbs"]


def collapsed_gibbs_sites(model_trace) -> tuple[str, ...]:
    """The sites the collapsed block owns, read from a model trace (a ``Gibbs`` selector).

    The partition site (the one named by the collapsed likelihood's ``infer["partition"]``);
    Part II: the per-table subgoal site (``infer["subgoal"]``); Part I: the table policies,
    the Dirichlet ``parent`` (the model sums the actions out).  Everything else latent must be
    a parameter site marked
    ``infer={"hyper": ...}`` (left to NUTS).
    """
    names: list[str] = []
    for site in model_trace.values():
        if site["type"] != "sample" or site["infer"].get("collapsed") not in COMPONENT_READERS:
            continue
        infer = site["infer"]
        extra = [infer.get("partition"), infer.get("subgoal"), infer.get("parent")]
        names += [n for n in extra if n is not None and n not in names]
    if not names:
        raise ValueError(
            "model: expected a site marked infer={'collapsed': ...} (a collapsed behaviorzoo "
            f"model); found none among {list(model_trace)}"
        )
    rest = [
        n
        for n, s in model_trace.items()
        if s["type"] == "sample" and not s["is_observed"] and n not in names
    ]
    not_hyper = [n for n in rest if HYPER not in model_trace[n]["infer"]]
    if not_hyper:
        raise ValueError(
            f"model: NUTS would sample the latent sites {not_hyper}, which the collapsed "
            "block does not own and which are not parameter sites (infer={'hyper': ...})"
        )
    if not rest:
        raise ValueError(
            "model: no site for NUTS; give a parameter a prior (e.g. beta=dist.Gamma(2, 1)) "
            "or use CollapsedGibbs"
        )
    return tuple(names)


class CollapsedBlockState(NamedTuple):
    z: dict  # the block's site values (constrained)
    data: collapsed.CollapsedData  # the problem's arrays (travel in the state, not the kernel)
    params: dict  # the fixed scalar parameters (sampled ones come from NUTS each step)
    rng_key: jax.Array
    # What ``CollapsedGibbs`` would report of the state the block left (extra fields
    # ``block_states.1.draws`` / ``block_states.1.log_joint``; NUTS moved ``h`` before it):
    draws: dict  # partition (canonical labels), num_tables, links, component outputs
    log_joint: jax.Array  # collapsed log joint + the sampled parameters' log priors


def _link_sweep(spec) -> bool:
    """Whether the partition is a ddCRP link vector (else table labels)."""
    return spec.sweep in (part.SWEEP_LINKS, part.SWEEP_LINKS_LOCAL)


def _plain_kwargs(model_kwargs):
    return {k: v for k, v in (model_kwargs or {}).items() if k != GIBBS_SITES_KWARG}


def _no_slice(spec: collapsed.CollapsedSpec) -> collapsed.CollapsedSpec:
    """The same problem with no sampled parameters: ``collapsed.step`` then runs partition,
    split-merge, latent and table blocks only (the parameters are NUTS's)."""
    return dataclasses.replace(spec, hyper_names=(), hyper_priors=())


def _current_state(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites):
    """The collapsed state at the block's site values and the current ``h`` (statistics,
    tables, evidences; its table draw is overwritten by a step's own), with the spec that has
    no slice block and the fixed and sampled parameters merged."""
    spec = _no_slice(problem_spec)
    comp = spec.component
    dtype = next(iter(params.values())).dtype if params else jnp.result_type(float)
    params = dict(params)
    for name in problem_spec.hyper_names:
        params[name] = jnp.asarray(hmc_sites[name], dtype)
    value = jnp.asarray(gibbs_sites[info["partition_site"]], jnp.int32)
    M = spec.num_customers
    if _link_sweep(spec):
        labels, links = spec.prior.table_labels(value).astype(jnp.int32), value
    else:
        labels, links = value, jnp.arange(M, dtype=jnp.int32)
    if info["component_tag"] == DIRICHLET_CATEGORICAL:
        # The model sums the actions out; the collapsed sweep augments them: draw them from
        # their exact conditional p(a_n | z, θ, D) ∝ θ_{z(c_n)}(a) exp(log_lik[n, a]).
        rng_key, k_actions = jax.random.split(rng_key)
        d = data.component
        theta = jnp.asarray(gibbs_sites[info["policy_site"]])
        rows = theta[spec.prior.table_labels(value) if _link_sweep(spec) else labels]
        logits = jnp.log(rows[d["customer"]]) + d["log_lik"]
        drawn = jax.random.categorical(k_actions, logits)
        latent = jnp.where(d["latent"], drawn, d["observed_actions"]).astype(jnp.int32)
    else:
        latent = comp.init_latent(None, data.component, params)
    return spec, collapsed.assemble_state(spec, rng_key, data, params, labels, links, latent)


def _log_joint(problem_spec, state) -> jax.Array:
    """The collapsed log joint with the sampled parameters' log priors, as the slice-block
    kernel reports it (``CollapsedGibbs``'s ``log_joint``)."""
    lj = state.log_joint
    for name, prior in zip(problem_spec.hyper_names, problem_spec.hyper_priors, strict=True):
        lj = lj + prior.log_prob(state.params[name])
    return lj


def _update(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites):
    """:func:`collapsed_gibbs_update`, also returning the new collapsed state."""
    k_build, k_step = jax.random.split(rng_key)
    spec, state = _current_state(problem_spec, info, k_build, data, params, gibbs_sites, hmc_sites)
    new, _ = collapsed.step(spec, k_step, state)
    pst = new.partition
    psite = info["partition_site"]
    out = {psite: (pst.links if _link_sweep(spec) else pst.labels).astype(jnp.int32)}
    model_labels = spec.prior.table_labels(pst.links) if _link_sweep(spec) else pst.labels
    perm = model_table_permutation(pst, model_labels)
    # The per-table site (Part I: each table's policy θ_k ~ Dir(α c + n_k); Part II: each
    # table's subgoal), drawn fresh by the step's table block, in the model's table order.
    table_site = spec.component.table_site
    draws = by_model_table(perm, new.table_draws)
    out[table_site] = draws.astype(jnp.asarray(gibbs_sites[table_site]).dtype)
    return out, new


def collapsed_gibbs_update(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites):
    """One collapsed Gibbs update of the discrete sites given the continuous ones.

    Args:
      problem_spec: the model's
        :class:`~behaviorzoo.inference.samplers.collapsed.CollapsedSpec`.
      info: ``CollapsedProblem.info`` (site names).
      data: ``CollapsedData``; ``params``: the fixed scalar parameters.
      gibbs_sites: current values of the block's sites; ``hmc_sites``: the others (the sampled
        parameters ``h``, constrained).

    Returns:
      the new values of ``gibbs_sites`` (same keys), a draw that leaves
      ``p(gibbs sites | h, D)`` invariant.
    """
    return _update(problem_spec, info, rng_key, data, params, gibbs_sites, hmc_sites)[0]


class _CollapsedBlock(MCMCKernel):
    """The collapsed block of :func:`nuts_within_gibbs` (a ``numpyro.infer.Gibbs`` block).

    It holds the model privately (not as ``.model``: the composite would wrap it) and reads
    the problem from the model's trace once per run (at ``init``, unless it was given the
    problem); the arrays travel in :class:`CollapsedBlockState`.
    """

    sample_field = "z"

    def __init__(self, model, split_merge_moves: int, problem: CollapsedProblem | None = None):
        self._collapsed_model = model
        self._split_merge_moves = split_merge_moves
        self._given = problem
        self._problem = problem  # of the current run

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        problem = self._given
        if problem is None:
            problem = read_model(
                self._collapsed_model,
                model_args,
                _plain_kwargs(model_kwargs),
                split_merge_moves=self._split_merge_moves,
            )
        self._problem = problem
        given = set((model_kwargs or {}).get(GIBBS_SITES_KWARG, {}))
        missing = set(problem.spec.hyper_names) - given
        if missing:
            raise ValueError(f"model: the parameter sites {sorted(missing)} are not NUTS's")
        params = {k: v for k, v in problem.params.items() if k not in problem.spec.hyper_names}
        z = {k: jnp.asarray(v) for k, v in init_params.items()}
        rng_key, k_state = jax.random.split(rng_key)
        _, st = _current_state(
            problem.spec,
            problem.info,
            k_state,
            problem.data,
            params,
            z,
            model_kwargs[GIBBS_SITES_KWARG],
        )
        return CollapsedBlockState(
            z,
            problem.data,
            params,
            rng_key,
            collapsed_draws(problem.spec, st),
            _log_joint(problem.spec, st),
        )

    def sample(self, state, model_args, model_kwargs):
        problem = self._problem
        if problem is None:
            raise ValueError(
                "state: the collapsed block samples after init (which reads the model)"
            )
        key, sub = jax.random.split(state.rng_key)
        z, new = _update(
            problem.spec,
            problem.info,
            sub,
            state.data,
            state.params,
            state.z,
            (model_kwargs or {}).get(GIBBS_SITES_KWARG, {}),
        )
        z = {k: v.astype(jnp.asarray(state.z[k]).dtype) for k, v in z.items()}
        draws = jax.tree.map(
            lambda a, b: a.astype(b.dtype), collapsed_draws(problem.spec, new), state.draws
        )
        log_joint = _log_joint(problem.spec, new).astype(state.log_joint.dtype)
        return state._replace(z=z, rng_key=key, draws=draws, log_joint=log_joint)

    def refresh(self, state, model_args, model_kwargs):
        return state  # nothing cached depends on the other block

    def wrap_model(self, wrapper):
        return self

    def get_constrain_fn(self, model_args, model_kwargs):
        return lambda z: z


class _CollapsedHMCGibbs(HMCGibbs):
    """``HMCGibbs`` whose Gibbs block is :class:`_CollapsedBlock` (it needs the model's
    arguments, which a plain ``gibbs_fn`` never sees, and its sites come from the trace)."""

    def __init__(self, inner_kernel, block: _CollapsedBlock):
        # NUTS first, then the collapsed block: the state a step ends in is then the one the
        # block's derived draws and log joint describe (same h).
        Gibbs.__init__(self, [(inner_kernel, None), (block, collapsed_gibbs_sites)])
        self.inner_kernel = self._kernels[0]
        self._gibbs_fn = collapsed_gibbs_update
        self._gibbs_sites = ()  # resolved from the trace at init: see self.blocks


def nuts_within_gibbs(
    model,
    *,
    split_merge_moves: int = SPLIT_MERGE_MOVES,
    problem: CollapsedProblem | None = None,
    **nuts_kwargs,
) -> HMCGibbs:
    """NUTS on a collapsed model's parameter sites within its collapsed Gibbs sweep.

    An alternative to the slice block of :class:`~.kernels.CollapsedGibbs` for the parameters
    given priors (``beta`` of the subgoal models, ``alpha`` or a prior's ``concentration``
    for Part I): NUTS moves them on the model's joint density given the discrete sites; the
    Gibbs block runs the collapsed partition sweep, split-merge (exchangeable priors), latent
    block and table draws at the current parameter values (see the module docstring for why
    the pair targets the same posterior).

    Args:
      model: a collapsed model of the zoo (a site marked ``infer={"collapsed": ...}``) with at
        least one parameter given a prior.
      split_merge_moves: split-merge moves per iteration for exchangeable priors (>= 0).
      problem: the model's problem as ``read_model`` returned it for the arguments the kernel
        will be run with (``fit`` passes the one it read); default: read at ``init``.  It
        fixes the split-merge moves, so ``split_merge_moves`` is left at its default then.
      **nuts_kwargs: passed to ``numpyro.infer.NUTS`` (e.g. ``target_accept_prob``).

    Returns:
      a ``numpyro.infer.HMCGibbs`` kernel; one chain per key.

    Example:
      >>> # from numpyro.infer import MCMC
      >>> # mcmc = MCMC(nuts_within_gibbs(subgoal.bnirl_model), num_warmup=500,
      >>> #             num_samples=2000)
      >>> # mcmc.run(key, demos, mdp=mdp, beta=dist.Gamma(2, 1))
      >>> # mcmc.get_samples()["beta"]
    """
    if isinstance(split_merge_moves, bool) or not isinstance(split_merge_moves, int):
        raise ValueError(f"split_merge_moves: expected an integer >= 0, got {split_merge_moves!r}")
    if split_merge_moves < 0:
        raise ValueError(f"split_merge_moves: expected an integer >= 0, got {split_merge_moves}")
    if not callable(model):
        raise ValueError(f"model: expected a model function, got {type(model).__name__}")
    if problem is not None and not isinstance(problem, CollapsedProblem):
        raise ValueError(
            f"problem: expected a CollapsedProblem (from read_model), got {type(problem).__name__}"
        )
    block = _CollapsedBlock(model, split_merge_moves, problem)
    return _CollapsedHMCGibbs(NUTS(model, **nuts_kwargs), block)
