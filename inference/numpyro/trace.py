"""Reading a model's trace: what a model states may be integrated out, as a problem to run.

A model *states* what may be integrated out, and :func:`read_model` reads it from the trace:

* a partition site whose distribution implements
  :class:`~behaviorzoo.inference.samplers.partition.PartitionPriorProtocol` (recognised by the
  protocol, never by class name);
* a collapsed likelihood site marked ``infer={"collapsed": <component>, "partition": P, ...}``
  -- ``"dirichlet-categorical"`` (Part I: a categorical whose probabilities are rows of the
  Dirichlet site ``parent``, latent and observed actions) or ``"subgoal"`` (Part II: a
  distribution with scores ``[G, S, A]`` per candidate subgoal, one subgoal per table);
* parameter sites marked ``infer={"hyper": {"site": S, "param": name}}``: a scalar parameter of
  the prior at site ``S`` (its ``sampler_params`` name) or of the collapsed likelihood.

:func:`read_model` turns that into a :class:`CollapsedProblem` (static spec + arrays) for the
pure kernel of :mod:`behaviorzoo.inference.samplers.collapsed`.  It reads the model once: the
kernels (:mod:`.kernels`, :mod:`.nuts_within_gibbs`), ``fit`` and the predictions are handed
the problem it returns, and nothing is cached between calls.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from numpyro import handlers

from behaviorzoo.inference.samplers import actions, collapsed, components
from behaviorzoo.inference.samplers import partition as part

__all__ = [
    "COLLAPSED_SUBGOAL",
    "COMPONENT_READERS",
    "DIRICHLET_CATEGORICAL",
    "HYPER",
    "SPLIT_MERGE_MOVES",
    "ActionModelInfo",
    "CollapsedProblem",
    "action_problem",
    "component_tag",
    "gradient_sites",
    "model_constant_data",
    "read_model",
    "trace_model",
]

DIRICHLET_CATEGORICAL = "dirichlet-categorical"
#: The name under which the kernel reports Part I's augmented actions (not a model site: the
#: model sums them out).
ACTIONS = "actions"
COLLAPSED_SUBGOAL = "subgoal"
HYPER = "hyper"


def trace_model(model, model_args, model_kwargs, substitutions=None):
    """The model's trace as the readers see it: ``substitutions`` fix named sites, and every
    other latent site whose drawn value no reader uses gets a fixed valid value instead of a
    draw (:func:`_placeholder`).  Drawing them cost most of a first ``fit``'s set-up (a
    Dirichlet draw alone compiles a rejection sampler: seconds), and a prior draw's value is
    arbitrary anyway.  Parameter sites (``infer["hyper"]``) and partition priors are drawn as
    before: their values start the chain."""
    substitutions = substitutions or {}

    def value(site):
        if site["name"] in substitutions:
            return substitutions[site["name"]]
        return _placeholder(site)

    seeded = handlers.substitute(handlers.seed(model, rng_seed=0), substitute_fn=value)
    return handlers.trace(seeded).get_trace(*model_args, **model_kwargs)


def _placeholder(site):
    """A fixed value in the support of a latent site (``None``: draw it as usual)."""
    fn = site["fn"]
    if (
        site["type"] != "sample"
        or site["is_observed"]
        or site["infer"].get(HYPER) is not None
        or not isinstance(fn, dist.Distribution)
        or part.is_partition_prior(fn)
    ):
        return None
    shape = fn.shape(site["kwargs"].get("sample_shape", ()))
    support = fn.support
    if support.is_discrete:
        low = getattr(support, "lower_bound", None)
        if low is None:
            return None
        return jnp.broadcast_to(jnp.asarray(low, jnp.int32), shape)
    if support is dist.constraints.simplex:  # the common case, without a transform
        return jnp.full(shape, 1.0 / shape[-1])
    to_support = dist.transforms.biject_to(support)
    return to_support(jnp.zeros(to_support.inverse_shape(shape)))


def _site_mask(site) -> jax.Array:
    fn = site["fn"]
    mask = getattr(fn, "_mask", True) if isinstance(fn, dist.MaskedDistribution) else True
    if site.get("mask") is not None:
        mask = mask & site["mask"]
    return jnp.broadcast_to(jnp.asarray(mask, bool), fn.batch_shape)


def _collapsed_sites(trace, tag) -> tuple[list[str], list[str]]:
    latent, observed = [], []
    for name, site in trace.items():
        if site["type"] == "sample" and site["infer"].get("collapsed") == tag:
            (observed if site["is_observed"] else latent).append(name)
    return latent, observed


class CollapsedProblem(NamedTuple):
    """What the kernel runs (``spec``, ``data``, initial ``params``) and what goes with the
    posterior (``constant_data``; ``info``: site names and the objects predictions need)."""

    spec: collapsed.CollapsedSpec
    data: collapsed.CollapsedData
    params: dict
    constant_data: dict
    info: dict


# -- components, read from the trace -----------------------------------------------------------
def _read_dirichlet_categorical(model, model_args, model_kwargs, tr):
    """Part I: an observed site whose steps' actions are categorical with probabilities given
    by rows of a Dirichlet site (``parent``), the actions summed out of its likelihood.

    The site's distribution (``models.distributions.PolicyTrajectories``) gives, at the
    observed value, every step's move log-likelihood under each action (``move_log_lik [n,
    A]``) and its masks: which steps have a latent action to augment, which an observed one.
    """
    latent_names, observed_names = _collapsed_sites(tr, DIRICHLET_CATEGORICAL)
    if latent_names or len(observed_names) != 1:
        raise ValueError(
            "model: expected exactly one observed site marked "
            f"infer={{'collapsed': '{DIRICHLET_CATEGORICAL}'}}, found "
            f"{latent_names + observed_names}"
        )
    name = observed_names[0]
    site = tr[name]
    lik = site["fn"]
    for attr in ("move_log_lik", "latent", "observed", "observed_action"):
        if not hasattr(lik, attr):
            raise ValueError(
                f"model: the distribution of site {name!r} needs a {attr!r} attribute "
                "(models.distributions.PolicyTrajectories has them), got "
                f"{type(lik).__name__}"
            )
    parent_name = site["infer"]["parent"]
    parent = tr[parent_name]
    if not isinstance(parent["fn"], dist.Dirichlet):
        raise ValueError(
            f"model: site {parent_name!r} must be a Dirichlet to be integrated out, got "
            f"{type(parent['fn']).__name__}"
        )
    fn = parent["fn"]
    concentration = jnp.broadcast_to(fn.concentration, fn.batch_shape + fn.event_shape)
    num_actions = concentration.shape[-1]
    log_lik = lik.move_log_lik(site["value"]).astype(concentration.dtype)  # [n, A]
    latent = jnp.asarray(lik.latent, bool)
    observed_mask = jnp.asarray(lik.observed, bool)
    observed_actions = jnp.where(observed_mask, lik.observed_action, 0).astype(jnp.int32)
    customer = jnp.asarray(site["infer"]["customer"], jnp.int32)
    data = {
        "customer": customer,
        "log_lik": log_lik,
        "latent": latent,
        "counted": latent | observed_mask,
        "observed_actions": observed_actions,
        "concentration": concentration.reshape(-1, num_actions)[0],
    }
    constant = {
        "customer_index": customer,
        "latent_mask": latent,
        "counted_mask": latent | observed_mask,
        "observed_actions": observed_actions,
        "dirichlet_concentration": concentration.reshape(-1, num_actions),
    }
    return {
        "make": lambda param, latent_sweeps=components.LATENT_SWEEPS: (
            components.DirichletCategorical(param, ACTIONS, latent_sweeps, table_site=parent_name)
        ),
        "default_param": ("alpha", jnp.asarray(1.0, concentration.dtype)),
        # A sampled parameter of the Dirichlet site is its symmetric concentration α itself.
        "data_if_sampled": {"concentration": jnp.ones(num_actions, concentration.dtype)},
        "data": data,
        "partition_site": site["infer"].get("partition"),
        "sites": {name, parent_name},
        "constant": constant,
        "info": {"action_site": ACTIONS, "likelihood_site": name, "policy_site": parent_name},
    }


def _read_subgoal(model, model_args, model_kwargs, tr):
    """Part II: an observed action site whose distribution scores every candidate subgoal."""
    latent_names, observed_names = _collapsed_sites(tr, COLLAPSED_SUBGOAL)
    if latent_names or len(observed_names) != 1:
        raise ValueError(
            "model: expected exactly one observed site marked "
            f"infer={{'collapsed': '{COLLAPSED_SUBGOAL}'}}, found {latent_names + observed_names}"
        )
    name = observed_names[0]
    site = tr[name]
    infer, lik = site["infer"], site["fn"]
    for attr in ("scores", "state", "beta", "step_values"):
        if not hasattr(lik, attr):
            raise ValueError(
                f"model: the distribution of site {name!r} needs a {attr!r} attribute (scores "
                f"[G, S, A], states [N], rationality), got {type(lik).__name__}"
            )
    goal_fn = tr[infer["subgoal"]]["fn"]
    logits = jnp.broadcast_to(goal_fn.logits, goal_fn.batch_shape + goal_fn.logits.shape[-1:])
    log_pg = jax.nn.log_softmax(logits.reshape(-1, logits.shape[-1])[0])
    scores = jnp.asarray(lik.scores)
    candidates = jnp.asarray(infer.get("candidates", np.arange(log_pg.shape[0])), jnp.int32)
    customer = jnp.asarray(infer["customer"], jnp.int32)
    data = {
        "scores": scores,
        "state": jnp.asarray(lik.state, jnp.int32),
        "action": jnp.asarray(lik.step_values(site["value"]), jnp.int32),
        "customer": customer,
        "log_prior_g": log_pg,
        "candidates": candidates,
    }
    constant = {
        "customer_index": customer,
        "observed_actions": data["action"],
        "candidates": candidates,
        "step_state": data["state"],
    }
    info = {"subgoal_site": name, "subgoal_infer": infer, "likelihood_site": name}
    if "trajectory" in infer:
        constant["step_trajectory"] = jnp.asarray(infer["trajectory"])
        constant["step_time"] = jnp.asarray(infer["time"])
    return {
        "make": lambda param, latent_sweeps=None: components.SubgoalEvidence(
            param, table_site=infer["subgoal"]
        ),
        "default_param": ("beta", jnp.asarray(lik.beta, scores.dtype)),
        "data": data,
        "partition_site": infer["partition"],
        "sites": {name, infer["subgoal"]},
        "constant": constant,
        "info": info,
    }


#: Component readers by the tag a model puts in ``infer["collapsed"]``.
COMPONENT_READERS = {
    DIRICHLET_CATEGORICAL: _read_dirichlet_categorical,
    COLLAPSED_SUBGOAL: _read_subgoal,
}


def component_tag(tr) -> str | None:
    """The collapsed component a model trace declares (a key of :data:`COMPONENT_READERS`),
    or None for a model without a collapsed site."""
    tags = {s["infer"].get("collapsed") for s in tr.values() if s["type"] == "sample"}
    found = sorted(t for t in tags if t in COMPONENT_READERS)
    if len(found) > 1:
        raise ValueError(f"model: expected one kind of collapsed site, found {found}")
    return found[0] if found else None


#: Split-merge moves per iteration for exchangeable priors (CRP, Pitman-Yor).
SPLIT_MERGE_MOVES = 1


def read_model(
    model,
    model_args,
    model_kwargs,
    *,
    model_trace=None,
    split_merge_moves: int = SPLIT_MERGE_MOVES,
    latent_sweeps: int | None = None,
) -> CollapsedProblem:
    """Read the collapsed problem of ``model`` from its trace (concrete, even under ``pmap``).

    ``model_trace``: the model's :func:`trace_model` at these arguments, when the caller has
    it already (``kernel_for`` traced the model to choose the kernel).  ``latent_sweeps``
    (Part I: latent-action sweeps per iteration) defaults to ``components.LATENT_SWEEPS``.
    Every call reads the model again (nothing is cached): read once, pass the problem along.
    """
    latent_sweeps = components.LATENT_SWEEPS if latent_sweeps is None else latent_sweeps
    with jax.ensure_compile_time_eval():
        tr = trace_model(model, model_args, model_kwargs) if model_trace is None else model_trace
        return _read_model(model, model_args, model_kwargs, tr, split_merge_moves, latent_sweeps)


def _read_model(
    model, model_args, model_kwargs, tr, split_merge_moves, latent_sweeps
) -> CollapsedProblem:
    tag = component_tag(tr)
    if tag is None:
        raise ValueError(
            f"model: {getattr(model, '__name__', model)!r} declares no site that a behaviorzoo "
            f"kernel can sample (expected a site marked infer={{'collapsed': ...}} with one of "
            f"{sorted(COMPONENT_READERS)})"
        )
    comp = COMPONENT_READERS[tag](model, model_args, model_kwargs, tr)
    psite = comp["partition_site"]
    if psite is None or psite not in tr:
        raise ValueError(f"model: the collapsed site names no partition site (got {psite!r})")
    prior = tr[psite]["fn"]
    if not part.is_partition_prior(prior):
        raise ValueError(
            f"model: the distribution at site {psite!r} ({type(prior).__name__}) does not "
            "implement the partition prior protocol (behaviorzoo.inference.samplers.partition."
            "PartitionPriorProtocol)"
        )
    dtype = comp["default_param"][1].dtype
    params = {}
    for k, v in prior.sampler_params().items():
        if isinstance(v, dist.Distribution):
            raise ValueError(
                f"model: the prior at site {psite!r} has a prior on {k!r} that the model did "
                "not sample; call priors.sample_parameters(site, prior) before numpyro.sample"
            )
        params[k] = jnp.asarray(v, dtype)
    hyper_names, hyper_priors, comp_param = [], [], None
    for name, site in tr.items():
        target = site["infer"].get(HYPER) if site["type"] == "sample" else None
        if target is None or site["is_observed"]:
            continue
        owner, param = target.get("site"), target.get("param", name)
        if owner == psite:
            if param not in params:
                raise ValueError(
                    f"model: site {name!r} is a parameter {param!r} of the prior at {psite!r}, "
                    f"which has the parameters {sorted(params)}"
                )
            params.pop(param)
        elif owner in comp["sites"]:
            if comp_param is not None:
                raise ValueError(
                    f"model: two parameter sites of the likelihood: {comp_param}, {name}"
                )
            comp_param = name
        else:
            raise ValueError(f"model: site {name!r} is a parameter of unknown site {owner!r}")
        params[name] = jnp.asarray(site["value"], dtype)
        hyper_names.append(name)
        hyper_priors.append(site["fn"])
    prior_params = tuple(
        k for k in params if k not in (comp_param,) and k in prior.sampler_params()
    )
    comp_data, constant, extra_info = comp["data"], dict(comp["constant"]), {}
    if comp_param is not None:
        comp_data = {**comp_data, **comp.get("data_if_sampled", {})}
        if "dirichlet_concentration" in constant:  # stored as the base of the sampled α
            rows = constant["dirichlet_concentration"]
            constant["dirichlet_concentration"] = jnp.ones_like(rows)
            extra_info["dirichlet_scale"] = comp_param
    else:
        comp_param, value = comp["default_param"]
        if comp_param in params:
            raise ValueError(
                f"model: parameter name {comp_param!r} is used by prior and likelihood"
            )
        params[comp_param] = value
    spec = collapsed.CollapsedSpec(
        prior=prior,
        component=comp["make"](comp_param, latent_sweeps),
        prior_params=prior_params,
        hyper_names=tuple(hyper_names),
        hyper_priors=tuple(hyper_priors),
        split_merge_moves=int(split_merge_moves),
    )
    data = collapsed.CollapsedData(prior.sampler_data(), comp_data)
    info = {**comp["info"], **extra_info, "partition_site": psite, "prior": prior}
    info["component_tag"] = tag
    return CollapsedProblem(spec, data, params, constant, info)


def gradient_sites(tr) -> list[str] | None:
    """The latent sites of a model NUTS can sample (all continuous), or None."""
    latent = [n for n, s in tr.items() if s["type"] == "sample" and not s["is_observed"]]
    if not latent or any(tr[n]["fn"].support.is_discrete for n in latent):
        return None
    return latent


def model_constant_data(problem: CollapsedProblem) -> dict[str, Any]:
    """Arrays describing the sampled problem, for ``constant_data`` and predictions."""
    return {k: np.asarray(v) for k, v in problem.constant_data.items()}


class ActionModelInfo(NamedTuple):
    """What :func:`action_problem` read besides the problem (NumPy-free views of the trace)."""

    site: str
    observed_actions: jax.Array  # [N] observed values (0 where latent)
    observed_mask: jax.Array  # [N]
    customer: jax.Array  # [N] customer of every step


def action_problem(model, model_args, model_kwargs):
    """The latent-action problem of a Dirichlet-categorical model (each step's row is its
    customer's), for using :mod:`behaviorzoo.inference.samplers.actions` on its own."""
    problem = read_model(model, model_args, model_kwargs)
    if problem.info["component_tag"] != DIRICHLET_CATEGORICAL:
        raise ValueError("model: expected a model with Dirichlet-categorical action sites")
    d, c = problem.data.component, problem.constant_data
    ap = actions.ActionProblem(
        d["customer"], d["log_lik"], d["latent"], d["counted"], c["dirichlet_concentration"]
    )
    info = ActionModelInfo(
        problem.info["action_site"],
        d["observed_actions"],
        d["counted"] & ~d["latent"],
        d["customer"],
    )
    return ap, info
