"""NumPyro adapters: read a model's trace, build the matching kernel, run it under ``MCMC``.

A kernel is chosen from what the model *says* in its trace, never from its name: a latent
sample site marked ``infer={"collapsed": "dirichlet-categorical", "parent": P,
"parent_index": idx}`` is a categorical whose probabilities are rows ``idx`` of the
Dirichlet site ``P``; the adapter integrates ``P`` out and runs the collapsed Gibbs sweep
of :mod:`behaviorzoo.inference.gibbs`.  Swapping the Dirichlet concentration, the transition
model or the data in the model file needs no change here.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from numpyro import handlers
from numpyro.infer.mcmc import MCMCKernel

from . import gibbs, partition
from .slice import slice_step_positive

DIRICHLET_CATEGORICAL = "dirichlet-categorical"


def trace_model(model, model_args, model_kwargs, substitutions=None):
    seeded = handlers.seed(model, rng_seed=0)
    if substitutions:
        seeded = handlers.substitute(seeded, data=substitutions)
    return handlers.trace(seeded).get_trace(*model_args, **model_kwargs)


def _site_mask(site) -> jax.Array:
    fn = site["fn"]
    mask = getattr(fn, "_mask", True) if isinstance(fn, dist.MaskedDistribution) else True
    if site.get("mask") is not None:
        mask = mask & site["mask"]
    return jnp.broadcast_to(jnp.asarray(mask, bool), fn.batch_shape)


def _collapsed_sites(trace) -> tuple[str, list[str]]:
    latent, observed = [], []
    for name, site in trace.items():
        if site["type"] != "sample" or site["infer"].get("collapsed") != DIRICHLET_CATEGORICAL:
            continue
        (observed if site["is_observed"] else latent).append(name)
    if len(latent) != 1:
        raise ValueError(
            "model: expected exactly one latent site marked "
            f"infer={{'collapsed': '{DIRICHLET_CATEGORICAL}'}}, found {latent}"
        )
    return latent[0], observed


def has_collapsed_actions(model, model_args, model_kwargs) -> bool:
    tr = trace_model(model, model_args, model_kwargs)
    return any(
        s["type"] == "sample" and s["infer"].get("collapsed") == DIRICHLET_CATEGORICAL
        for s in tr.values()
    )


class ActionModelInfo(NamedTuple):
    """What the adapter read from the trace (also written to ``constant_data``)."""

    site: str  # name of the latent action site
    parent: str  # name of the Dirichlet site integrated out
    observed_actions: jax.Array  # [N] observed values (0 where latent)
    observed_mask: jax.Array  # [N]
    customer: jax.Array  # [N] customer of every step
    partition: str | None  # name of the partition site (None: one row per customer)


def action_problem(model, model_args, model_kwargs) -> tuple[gibbs.ActionProblem, ActionModelInfo]:
    """Build the collapsed-Gibbs problem of a Dirichlet-categorical action model from its trace.

    The likelihood of each candidate action value is found by re-running the model with the
    latent site set to that value at every step (one ``vmap`` over the ``A`` values) and
    adding up the log-probabilities of the observed sites in the same plate.  This is valid
    because a step's action influences only its own step's children.
    """
    tr = trace_model(model, model_args, model_kwargs)
    latent_name, observed_names = _collapsed_sites(tr)
    site = tr[latent_name]
    parent_name = site["infer"]["parent"]
    parent = tr[parent_name]
    if not isinstance(parent["fn"], dist.Dirichlet):
        raise ValueError(
            f"model: site {parent_name!r} must be a Dirichlet to be integrated out, got "
            f"{type(parent['fn']).__name__}"
        )
    concentration = jnp.broadcast_to(
        parent["fn"].concentration, parent["fn"].batch_shape + parent["fn"].event_shape
    )
    num_actions = concentration.shape[-1]
    customer = jnp.asarray(site["infer"]["customer"], jnp.int32)
    partition_site = site["infer"].get("partition")
    # With a partition the row of a step is its customer's table, re-read every sweep.
    parent_index = customer
    (num_steps,) = site["fn"].batch_shape
    latent = _site_mask(site)
    plate_names = {f.name for f in site["cond_indep_stack"]}
    collapsed = {latent_name, *observed_names}

    observed_mask = jnp.zeros(num_steps, bool)
    observed_actions = jnp.zeros(num_steps, jnp.int32)
    for name in observed_names:
        s = tr[name]
        m = _site_mask(s)
        observed_mask = observed_mask | m
        observed_actions = jnp.where(m, s["value"], observed_actions).astype(jnp.int32)

    def child_log_lik(value):
        sub = trace_model(
            model, model_args, model_kwargs, {latent_name: jnp.full(num_steps, value, jnp.int32)}
        )
        total = jnp.zeros(num_steps, concentration.dtype)
        for name, s in sub.items():
            if s["type"] != "sample" or not s["is_observed"] or name in collapsed:
                continue
            if not plate_names & {f.name for f in s["cond_indep_stack"]}:
                continue
            total = total + jnp.broadcast_to(s["fn"].log_prob(s["value"]), (num_steps,))
        return total

    log_lik = jax.vmap(child_log_lik)(jnp.arange(num_actions)).T  # [N, A]
    problem = gibbs.ActionProblem(
        parent_index=parent_index,
        log_lik=log_lik,
        latent=latent,
        counted=latent | observed_mask,
        concentration=concentration,
    )
    info = ActionModelInfo(
        latent_name, parent_name, observed_actions, observed_mask, customer, partition_site
    )
    return problem, info


class CollapsedActionMCMCState(NamedTuple):
    z: dict  # {"actions": [N]}: the sample field collected by MCMC
    counts: jax.Array
    log_joint: jax.Array
    num_changed: jax.Array
    problem: gibbs.ActionProblem
    rng_key: jax.Array


class _VectorisableKernel(MCMCKernel):
    """Shared adapter plumbing: batched keys for numpyro's ``"vectorized"`` chain method."""

    sample_field = "z"

    @property
    def model(self):
        return self._model

    def _init_chains(self, rng_key, one):
        # numpyro's "vectorized" chain method passes a batch of keys [C, 2].
        self._vectorized = jnp.ndim(rng_key) > 1
        return jax.vmap(one)(rng_key) if self._vectorized else one(rng_key)

    def sample(self, state, model_args, model_kwargs):
        if getattr(self, "_vectorized", False):
            return jax.vmap(self._sample_one)(state)
        return self._sample_one(state)

    def postprocess_fn(self, model_args, model_kwargs):
        return lambda z: z


class CollapsedActionGibbs(_VectorisableKernel):
    """``numpyro.infer.MCMC`` kernel: collapsed Gibbs over a model's latent actions.

    Example:
      >>> from numpyro.infer import MCMC
      >>> # mcmc = MCMC(CollapsedActionGibbs(static_model), num_warmup=100, num_samples=500)
      >>> # mcmc.run(jax.random.PRNGKey(0), demos, mdp=mdp, extra_fields=("log_joint",))
    """

    def __init__(self, model):
        self._model = model
        self.site_name = "actions"

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        problem, info = action_problem(self._model, model_args, model_kwargs)
        self.site_name = info.site

        def one(key):
            k_init, k_next = jax.random.split(key)
            if init_params is not None and info.site in init_params:
                actions = jnp.where(problem.latent, init_params[info.site], info.observed_actions)
            else:
                actions = gibbs.initial_actions(k_init, problem, info.observed_actions)
            st = gibbs.init(problem, actions)
            return CollapsedActionMCMCState(
                {info.site: st.actions}, st.counts, st.log_joint, jnp.array(0), problem, k_next
            )

        return self._init_chains(rng_key, one)

    def _sample_one(self, state):
        key, sub = jax.random.split(state.rng_key)
        (actions,) = state.z.values()
        inner = gibbs.ActionGibbsState(actions, state.counts, state.log_joint)
        new, info = gibbs.step(sub, inner, state.problem)
        return CollapsedActionMCMCState(
            {self.site_name: new.actions},
            new.counts,
            new.log_joint,
            info.num_changed,
            state.problem,
            key,
        )

    def get_diagnostics_str(self, state):
        return (
            f"log joint {float(jnp.mean(state.log_joint)):.1f}, "
            f"changed {float(jnp.mean(state.num_changed)):.0f}"
        )


def partition_prior_arrays(fn) -> tuple[str, partition.PartitionPrior, int]:
    """The sampler kind, the array form and the table capacity of a partition prior.

    Priors are recognised by duck typing on their class name (inference never imports
    ``models``): ``FiniteDirichletPartition``, ``PottsPartition``,
    ``ChineseRestaurantProcess`` and ``DistanceDependentCRP``.
    """
    name = type(fn).__name__
    M = fn.num_customers
    none_idx = jnp.zeros((M, 1), jnp.int32)
    none_w = jnp.zeros((M, 1))
    if name == "FiniteDirichletPartition":
        w = jnp.asarray(fn.concentration / fn.num_clusters)
        return partition.LABELS_FINITE, partition.PartitionPrior(w, none_idx, none_w), fn.num_slots
    if name == "PottsPartition":
        prior = partition.PartitionPrior(jnp.asarray(fn.coupling), fn.neighbours, none_w)
        return partition.LABELS_POTTS, prior, fn.num_slots
    if name == "ChineseRestaurantProcess":
        prior = partition.PartitionPrior(jnp.asarray(fn.concentration), none_idx, none_w)
        return partition.LABELS_CRP, prior, M
    if name == "DistanceDependentCRP":
        finite = np.isfinite(np.asarray(fn.log_weights))
        if fn.decay.support is not None or 2 * int(finite.sum(1).max()) <= M:
            idx, w = fn.neighbour_lists()  # sparse: finite support, or most links forbidden
            # With symmetric lists every in-link of a customer comes from its own candidates,
            # which allows the local link updates; a one-way pair (e.g. the backward-only links
            # of a sequential ddCRP) gets its reverse entry with weight 0 (log weight -inf).
            idx, w = partition.symmetrise_candidates(idx, w)
            prior = partition.PartitionPrior(jnp.asarray(0.0), jnp.asarray(idx), jnp.asarray(w))
            return partition.LINKS_DDCRP_LOCAL, prior, M
        else:
            prior = partition.PartitionPrior(
                jnp.asarray(0.0), jnp.tile(jnp.arange(M, dtype=jnp.int32), (M, 1)), fn.log_weights
            )
        return partition.LINKS_DDCRP, prior, M
    raise ValueError(
        f"model: the partition prior {name} has no sampler; expected FiniteDirichletPartition, "
        "PottsPartition, ChineseRestaurantProcess or DistanceDependentCRP"
    )


class PartitionMCMCState(NamedTuple):
    z: dict  # actions, partition (canonical labels), num_tables, links, hyperparameters
    partition: partition.PartitionState
    log_joint: jax.Array
    num_changed: jax.Array
    num_tables: jax.Array
    problem: gibbs.ActionProblem
    prior: partition.PartitionPrior
    customer: jax.Array
    rng_key: jax.Array


class PartitionActionGibbs(_VectorisableKernel):
    """``numpyro.infer.MCMC`` kernel: a collapsed partition block and a latent-action block.

    Each iteration: (1) customers' action counts from the current actions; one sweep of the
    partition sampler of :mod:`behaviorzoo.inference.partition` for the model's prior;
    (2) one collapsed sweep over the latent actions with each step's policy row set to its
    customer's table.  The local policies are integrated out throughout.
    """

    def __init__(self, model):
        self._model = model
        self.kind = None
        self.num_slots = None
        self.site_names = None
        self._prior = None
        self.hypers = {}
        self._hyper_init = {}

    def prepare(self, model_args, model_kwargs) -> None:
        """Read the partition prior from the model's trace, outside any JAX transformation.

        Sparse candidate lists have data-dependent sizes, so they are built here with NumPy
        once; ``init`` (which numpyro may call under ``pmap``) then only reuses them.
        """
        tr = trace_model(self._model, model_args, model_kwargs)
        _, info = action_problem(self._model, model_args, model_kwargs)
        fn = tr[info.partition]["fn"]
        kind, prior, num_slots = partition_prior_arrays(fn)
        self.kind, self.num_slots = kind, num_slots
        self.site_names = (info.site, info.partition)
        self.num_customers = fn.num_customers
        self.prior_spec = {"prior": type(fn).__name__}
        if kind in (partition.LINKS_DDCRP, partition.LINKS_DDCRP_LOCAL):
            self.prior_spec.update(decay=fn.decay.spec(), self_weight=fn.self_weight)
        elif kind in (partition.LABELS_CRP, partition.LABELS_FINITE):
            self.prior_spec.update(concentration=fn.concentration, num_slots=num_slots)
        self._prior = jax.tree.map(np.asarray, prior)
        # Latent hyperparameters (sites marked infer={"hyper": name}) and their priors.
        self.hypers = {
            name: site["fn"]
            for name, site in tr.items()
            if site["type"] == "sample" and site["infer"].get("hyper") and not site["is_observed"]
        }
        unknown = set(self.hypers) - {"alpha", "self_weight"}
        if unknown or (
            "self_weight" in self.hypers
            and kind not in (partition.LINKS_DDCRP, partition.LINKS_DDCRP_LOCAL)
        ):
            raise ValueError(f"model: no sampler for the hyperparameters {sorted(self.hypers)}")
        self._hyper_init = {name: float(tr[name]["value"]) for name in self.hypers}

    def _setup(self, model_args, model_kwargs):
        if getattr(self, "_prior", None) is None:
            self.prepare(model_args, model_kwargs)
        problem, info = action_problem(self._model, model_args, model_kwargs)
        prior = jax.tree.map(jnp.asarray, self._prior)
        return problem, info, prior, problem.concentration

    def _evidence(self, problem):
        return partition.dirichlet_multinomial_evidence(problem.concentration[0])

    def _customer_stats(self, problem, customer, actions):
        A = problem.concentration.shape[1]
        onehot = jax.nn.one_hot(actions, A, dtype=problem.concentration.dtype)
        return jax.ops.segment_sum(onehot * problem.counted[:, None], customer, self.num_customers)

    def _output(self, pst, actions, hypers):
        out = {
            self.site_names[0]: actions,
            "partition": partition.canonical_labels(pst.labels, self.num_slots),
            "num_tables": jnp.sum(pst.table_sizes > 0),
            **hypers,
        }
        if self.kind in (partition.LINKS_DDCRP, partition.LINKS_DDCRP_LOCAL):
            out["links"] = pst.links
        return out

    def _with_hypers(self, problem, prior, hypers):
        """The problem and prior arrays at the current values of sampled hyperparameters."""
        if "alpha" in hypers:
            conc = jnp.full_like(problem.concentration, hypers["alpha"])
            problem = problem._replace(concentration=conc)
        if "self_weight" in hypers:
            is_self = prior.candidates == jnp.arange(prior.candidates.shape[0])[:, None]
            lw = jnp.where(is_self, jnp.log(hypers["self_weight"]), prior.candidate_log_weights)
            prior = prior._replace(candidate_log_weights=lw)
        return problem, prior

    def _update_hypers(self, key, hypers, pst, problem, prior, customer, actions):
        """Slice-sampling blocks: ``η | links`` and ``α | table action counts``."""
        new = dict(hypers)
        k_eta, k_alpha = jax.random.split(key)
        if "self_weight" in hypers:
            fn = self.hypers["self_weight"]
            cand = prior.candidates
            M = cand.shape[0]
            is_self = cand == jnp.arange(M)[:, None]
            others = jnp.where(is_self | (cand < 0), -jnp.inf, prior.candidate_log_weights)
            log_rest = jax.nn.logsumexp(others, axis=1)
            num_self = jnp.sum(pst.links == jnp.arange(M))

            def log_eta(eta):
                return (
                    fn.log_prob(eta)
                    + num_self * jnp.log(eta)
                    - jnp.sum(jnp.logaddexp(jnp.log(eta), log_rest))
                )

            new["self_weight"] = slice_step_positive(k_eta, hypers["self_weight"], log_eta)
        if "alpha" in hypers:
            fn = self.hypers["alpha"]
            counts = gibbs.action_counts(
                problem._replace(parent_index=pst.labels[customer]), actions
            )

            def log_alpha(a):
                return fn.log_prob(a) + gibbs.log_dirichlet_multinomial(
                    counts, jnp.full_like(counts, a)
                )

            new["alpha"] = slice_step_positive(k_alpha, hypers["alpha"], log_alpha)
        return new

    def _log_joint(self, problem, prior, pst, customer, actions, hypers):
        problem, prior = self._with_hypers(problem, prior, hypers)
        aprob = problem._replace(parent_index=pst.labels[customer])
        lj = gibbs.collapsed_log_joint(aprob, actions) + partition.log_prior(self.kind, pst, prior)
        for name, value in hypers.items():
            lj = lj + self.hypers[name].log_prob(value)
        return lj

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        problem, info, prior, _ = self._setup(model_args, model_kwargs)
        M, T = self.num_customers, self.num_slots

        def one(key):
            k_a, k_z, k_next = jax.random.split(key, 3)
            actions = gibbs.initial_actions(k_a, problem, info.observed_actions)
            if self.kind == partition.LABELS_FINITE or self.kind == partition.LABELS_POTTS:
                labels = jax.random.randint(k_z, (M,), 0, T).astype(jnp.int32)
            else:
                labels = jnp.arange(M, dtype=jnp.int32)  # every customer alone
            hypers = {
                k: jnp.asarray(v, problem.concentration.dtype) for k, v in self._hyper_init.items()
            }
            hprob, _ = self._with_hypers(problem, prior, hypers)
            stats = self._customer_stats(problem, info.customer, actions)
            pst = partition.init(
                labels, jnp.arange(M, dtype=jnp.int32), stats, T, self._evidence(hprob)
            )
            lj = self._log_joint(problem, prior, pst, info.customer, actions, hypers)
            return PartitionMCMCState(
                self._output(pst, actions, hypers),
                pst,
                lj,
                jnp.array(0),
                jnp.sum(pst.table_sizes > 0),
                problem,
                prior,
                info.customer,
                k_next,
            )

        return self._init_chains(rng_key, one)

    def _sample_one(self, state):
        key, k_z, k_a, k_h = jax.random.split(state.rng_key, 4)
        hypers = {name: state.z[name] for name in self.hypers}
        problem, prior = self._with_hypers(state.problem, state.prior, hypers)
        ev = self._evidence(problem)
        actions = state.z[self.site_names[0]]
        stats = self._customer_stats(problem, state.customer, actions)
        pst = partition.refresh(state.partition, stats, ev)
        pst, pinfo = partition.step(self.kind, k_z, pst, stats, prior, ev)
        aprob = problem._replace(parent_index=pst.labels[state.customer])
        ast, ainfo = gibbs.step(k_a, gibbs.init(aprob, actions), aprob)
        if hypers:
            hypers = self._update_hypers(
                k_h, hypers, pst, problem, prior, state.customer, ast.actions
            )
        log_joint = self._log_joint(
            state.problem, state.prior, pst, state.customer, ast.actions, hypers
        )
        return PartitionMCMCState(
            self._output(pst, ast.actions, hypers),
            pst,
            log_joint,
            ainfo.num_changed,
            pinfo.num_tables,
            state.problem,
            state.prior,
            state.customer,
            key,
        )

    def get_diagnostics_str(self, state):
        return (
            f"log joint {float(jnp.mean(state.log_joint)):.1f}, "
            f"tables {float(jnp.mean(state.num_tables)):.1f}"
        )


def _has_partition(model, model_args, model_kwargs) -> bool:
    tr = trace_model(model, model_args, model_kwargs)
    return any(
        s["type"] == "sample"
        and s["infer"].get("collapsed") == DIRICHLET_CATEGORICAL
        and s["infer"].get("partition") is not None
        for s in tr.values()
    )


def kernel_for(model, model_args, model_kwargs) -> tuple[MCMCKernel, tuple[str, ...]]:
    """The kernel that belongs to ``model`` (read from its trace) and its extra fields."""
    from .subgoal import SubgoalGibbs, has_subgoal_site

    if has_subgoal_site(trace_model(model, model_args, model_kwargs)):
        return SubgoalGibbs(model), ("log_joint",)
    if has_collapsed_actions(model, model_args, model_kwargs):
        if _has_partition(model, model_args, model_kwargs):
            return PartitionActionGibbs(model), ("log_joint", "num_changed")
        return CollapsedActionGibbs(model), ("log_joint", "num_changed")
    raise ValueError(
        f"model: {getattr(model, '__name__', model)!r} declares no site that a behaviorzoo "
        "kernel can sample (expected a latent site marked infer={'collapsed': ...})"
    )


def model_constant_data(kernel: MCMCKernel, model_args, model_kwargs) -> dict[str, Any]:
    """Arrays describing the sampled problem, for ``constant_data`` and predictions."""
    if hasattr(kernel, "constant_data"):
        return kernel.constant_data()
    if isinstance(kernel, CollapsedActionGibbs | PartitionActionGibbs):
        problem, info = action_problem(kernel.model, model_args, model_kwargs)
        out = {
            "customer_index": info.customer,
            "latent_mask": problem.latent,
            "counted_mask": problem.counted,
            "observed_actions": info.observed_actions,
            "concentration": problem.concentration,
        }
        return out
    raise ValueError(f"kernel: unknown kernel {type(kernel).__name__}")
