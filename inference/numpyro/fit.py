"""``fit``: the one runner every model plugs into.

``fit`` reads the model once (:func:`~.kernels.kernel_for`, which traces it and reads its
collapsed problem), runs the kernel that belongs to it under ``numpyro.infer.MCMC``, and
assembles an ``arviz.InferenceData`` with the posterior, sample statistics, the data and what
the predictions (:mod:`.predict`) need; the kernel, the NUTS-within-Gibbs block and the
predictions are handed that one problem.
"""

from __future__ import annotations

import inspect
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro.infer import MCMC

from behaviorzoo.datasets.checks import integer
from behaviorzoo.datasets.core import MDP, Trajectories
from behaviorzoo.inference.compile_cache import release_compiled_code, use_process_cache
from behaviorzoo.inference.keys import seed_key

from .kernels import CollapsedGibbs, kernel_for
from .nuts_within_gibbs import nuts_within_gibbs
from .predict import (
    ASSIGNMENT_VARIABLES,
    dirichlet_scale_draws,
    draw_statistics,
    subgoal_predictions,
)
from .trace import COLLAPSED_SUBGOAL, CollapsedProblem, model_constant_data


def _check_model_kwargs(model, model_kwargs: dict[str, Any]) -> None:
    params = inspect.signature(model).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    accepted = [n for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY]
    unknown = sorted(set(model_kwargs) - set(accepted))
    if unknown:
        raise ValueError(
            f"{', '.join(unknown)}: not an argument of model {model.__name__!r}; it accepts "
            f"{accepted}"
        )


def _check_slice_draws(posterior, names):
    """An error naming the parameter if its slice block returned NaN (it found no point of
    finite log density, see ``slice_step_positive``), instead of NaN draws in the output."""
    for name in names:
        bad = ~np.isfinite(np.asarray(posterior[name]))
        if bad.any():
            chain, draw = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{name}: its slice sampler found no value of finite log density (the model's "
                f"log density is NaN or infinite around it; first at chain {chain}, draw "
                f"{draw}); check the prior given for {name} and the data"
            )


def fit(
    model,
    data: Trajectories,
    *,
    num_samples: int = 1000,
    num_warmup: int = 200,
    num_chains: int = 2,
    seed: int = 0,
    thinning: int = 1,
    chain_method: str | None = None,
    progress_bar: bool = True,
    parameter_sampler: str = "slice",
    **model_kwargs,
):
    """Run the kernel that belongs to ``model`` and return an ``arviz.InferenceData``.

    The model's own keyword arguments (``mdp=``, ``alpha=``, ...) pass through unchanged;
    the kernel is chosen from the model's trace (:func:`~.kernels.kernel_for`, the one read
    of the model) and run by ``numpyro.infer.MCMC`` (its progress bar, ``num_chains`` and
    thinning).
    Compiled once per process: a second ``fit`` with the same shapes (other data, seed or
    parameter values) reads the sampler's executable from a per-process compilation cache
    (:mod:`behaviorzoo.inference.compile_cache`) instead of compiling it again.

    Args:
      model: a behaviorzoo model, e.g. ``policy_recognition.static_model``.
      data: the demonstrations.
      num_samples, num_warmup: draws kept and discarded per chain.
      num_chains: number of independent chains (run in parallel when there are enough
        devices, else one after another).
      seed: an integer in [0, 2**64 - 1], honoured in full; the same seed gives the same
        result.
      thinning: keep every ``thinning``-th draw.
      chain_method: ``"sequential"``, ``"parallel"`` or ``"vectorized"`` (default: parallel
        if ``jax.local_device_count() >= num_chains``).
      progress_bar: show numpyro's progress bar.
      parameter_sampler: how a collapsed model's parameters given a prior (β of the subgoal
        models; α, η or a decay scale in Part I) move: ``"slice"`` (the slice block of
        :class:`~.kernels.CollapsedGibbs`, the default) or ``"nuts"`` (NUTS on the model's
        joint density within the collapsed sweep,
        :func:`~.nuts_within_gibbs.nuts_within_gibbs`; one chain per key, so not
        ``chain_method="vectorized"``).  Both target the same posterior; the
        posterior and ``sample_stats`` have the same variables either way, plus NUTS's
        ``diverging``, ``accept_prob`` and ``num_steps`` with ``"nuts"``.  Models without a
        collapsed site always run NUTS.

    Returns:
      ``InferenceData`` with groups ``posterior`` (label-invariant quantities: the
      continuous parameters, ``log_joint``, ``num_tables``, ``policy_entropy``; what
      ``az.summary(idata)`` reports), ``assignments`` (collapsed models: the per-draw
      ``partition``, ``links``, latent ``actions`` and per-customer ``subgoal``, which switch
      labels; read them with :func:`~.predict.draws`), ``sample_stats`` (``log_joint``,
      ...), ``log_likelihood`` (the model's
      observed site, one term ``log p(trajectory i | draw)`` per trajectory, the values
      ``arviz.from_numpyro`` computes on a plain ``MCMC`` run: ready for ``az.loo`` and
      ``az.compare``), ``observed_data`` and ``constant_data`` (sizes and the arrays
      predictions need).  The attribute ``model_arguments`` records every model argument.

    Example:
      >>> # idata = fit(policy_recognition.static_model, demos, mdp=mdp, num_samples=1000)
      >>> # pi = predictive_policy(idata)   # [S, A], behaviorzoo.inference.predictive_policy
    """
    num_samples = integer("num_samples", num_samples, minimum=1)
    num_warmup = integer("num_warmup", num_warmup, minimum=0)
    num_chains = integer("num_chains", num_chains, minimum=1)
    thinning = integer("thinning", thinning, minimum=1)
    seed_key(seed)  # validates: an integer in [0, 2**64 - 1]
    if not isinstance(data, Trajectories):
        raise ValueError(f"data: expected a Trajectories object, got {type(data).__name__}")
    _check_model_kwargs(model, model_kwargs)
    if chain_method is None:
        chain_method = "parallel" if jax.local_device_count() >= num_chains > 1 else "sequential"
    if chain_method not in ("sequential", "parallel", "vectorized"):
        raise ValueError(
            f"chain_method: expected 'sequential', 'parallel' or 'vectorized', got {chain_method!r}"
        )
    if parameter_sampler not in ("slice", "nuts"):
        raise ValueError(
            f"parameter_sampler: expected 'slice' or 'nuts', got {parameter_sampler!r}"
        )
    args = (data,)
    use_process_cache()  # a later fit of the same shapes reuses the compiled sampler
    release_compiled_code()  # a long loop of fits would run out of memory mappings
    kernel, extra_fields = kernel_for(model, args, model_kwargs)
    # The one read of the model (None for NUTS models): kernels and predictions share it.
    problem = kernel.problem if isinstance(kernel, CollapsedGibbs) else None
    nuts_block = parameter_sampler == "nuts" and problem is not None
    if nuts_block:
        kernel, extra_fields = _nuts_within_gibbs_kernel(model, problem, chain_method)
    mcmc = MCMC(
        kernel,
        num_warmup=num_warmup,
        num_samples=num_samples,
        num_chains=num_chains,
        thinning=thinning,
        chain_method=chain_method,
        progress_bar=progress_bar,
    )
    mcmc.run(seed_key(seed), *args, extra_fields=extra_fields, **model_kwargs)
    posterior = {k: np.asarray(v) for k, v in mcmc.get_samples(group_by_chain=True).items()}
    extras = dict(mcmc.get_extra_fields(group_by_chain=True))
    # A default field of CollapsedGibbs: reported in the posterior (where the partition moves)
    extras.pop("num_tables", None)
    if nuts_block:
        posterior, extras = _nuts_block_draws(posterior, extras)
    sample_stats = {k: np.asarray(v) for k, v in extras.items()}
    if problem is None:
        return _gradient_fit_data(
            model, args, model_kwargs, kernel, posterior, sample_stats, seed, num_warmup, thinning
        )
    if not nuts_block:
        _check_slice_draws(posterior, problem.spec.hyper_names)
    constant = model_constant_data(problem)
    predictive = None
    spec_dict = problem.info["prior"].spec()
    if problem.info["component_tag"] == COLLAPSED_SUBGOAL:
        predictive = subgoal_predictions(problem, posterior)  # Rao-Blackwellised, all draws
        infer = problem.info["subgoal_infer"]
        spec_dict.update({k: infer.get(k) for k in ("likelihood", "q", "discount")})
    else:
        # Label-invariant per-draw summary for convergence checks.
        scale = dirichlet_scale_draws(posterior, problem.info, posterior["actions"][..., 0].size)
        posterior["policy_entropy"] = np.asarray(
            draw_statistics(posterior["actions"], constant, posterior.get("partition"), scale)[
                "entropy"
            ]
        )
    log_lik = pointwise_log_likelihood(model, args, model_kwargs, posterior)
    # The per-table draws (each table's policy or subgoal) are indexed by table, so they
    # switch labels; they served the pointwise likelihood and are not kept.
    table_site = getattr(problem.spec.component, "table_site", None)
    posterior.pop(table_site, None)
    attrs_spec = json.dumps(spec_dict, default=_plain)
    if data.is_continuous:
        flat = np.asarray(data.states).reshape(-1, data.states.shape[-1])
        counted = np.asarray(constant["counted_mask"])
        cust = np.asarray(constant["customer_index"])
        num_customers = int(posterior["partition"].shape[-1]) if "partition" in posterior else 0
        coords = np.zeros((num_customers, flat.shape[1]), flat.dtype)
        coords[cust[counted]] = flat[counted]
        constant["customer_coords"] = coords
    _add_mdp_constants(constant, model_kwargs.get("mdp"))
    # The discrete assignments get a group of their own; the posterior keeps label-invariant
    # quantities, with the log joint beside them for trace and rank plots.
    assignments = {k: posterior.pop(k) for k in ASSIGNMENT_VARIABLES if k in posterior}
    if "log_joint" in sample_stats:
        posterior["log_joint"] = sample_stats["log_joint"]
    attrs = {
        "model": getattr(model, "__name__", str(model)),
        "kernel": "NUTS within collapsed Gibbs" if nuts_block else type(kernel).__name__,
        "blocks": ", ".join(
            b.replace("(slice)", "(NUTS)") if nuts_block else b for b in problem.spec.blocks
        ),
        "seed": int(seed),
        "num_warmup": num_warmup,
        "thinning": thinning,
        "prior_spec": attrs_spec,
        "dirichlet_scale": problem.info.get("dirichlet_scale", ""),
        "model_kwargs": repr(
            {k: v for k, v in model_kwargs.items() if isinstance(v, int | float | str)}
        ),
        "model_arguments": model_arguments(model_kwargs),
    }
    from behaviorzoo.inference import diagnostics  # ArviZ is loaded only here

    return diagnostics.to_inference_data(
        posterior=posterior,
        sample_stats=sample_stats,
        observed_data=_observed_data(data),
        constant_data=constant,
        attrs=attrs,
        predictive=predictive,
        log_likelihood=log_lik,
        assignments=assignments,
    )


#: NUTS's per-draw fields kept by ``fit(..., parameter_sampler="nuts")`` (the HMC block's).
NUTS_BLOCK_FIELDS = ("diverging", "accept_prob", "num_steps")


def _nuts_within_gibbs_kernel(model, problem: CollapsedProblem, chain_method):
    """The ``parameter_sampler="nuts"`` kernel of a collapsed model (given the problem ``fit``
    read) and the extra fields that give ``fit`` the same draws and ``log_joint`` as the
    slice-block kernel."""
    if chain_method == "vectorized":
        raise ValueError(
            "chain_method: parameter_sampler='nuts' runs one chain per key (numpyro's Gibbs "
            "composite refuses batched keys); use 'sequential' or 'parallel', got 'vectorized'"
        )
    if not problem.spec.hyper_names:
        raise ValueError(
            f"parameter_sampler: 'nuts' needs a parameter with a prior (e.g. beta=dist.Gamma(2, "
            f"1)); model {getattr(model, '__name__', model)!r} samples none with these arguments"
        )
    fields = ("block_states.1.draws", "block_states.1.log_joint") + tuple(
        f"block_states.0.{name}" for name in NUTS_BLOCK_FIELDS
    )
    return nuts_within_gibbs(model, problem=problem), fields


def _nuts_block_draws(samples, extras):
    """Posterior and sample statistics of a NUTS-within-Gibbs run in the layout of
    ``CollapsedGibbs``: the collapsed block's derived draws (canonical partition, tables,
    component outputs) and the parameters' NUTS draws; the model's raw discrete sites (slot
    labels, per-table subgoals, Part I's table policies) are dropped, as the slice kernel does
    not report them either."""
    draws = {k: np.asarray(v) for k, v in extras["block_states.1.draws"].items()}
    hyper = [k for k in draws if k in samples and np.issubdtype(samples[k].dtype, np.floating)]
    posterior = {**draws, **{k: np.asarray(samples[k]) for k in hyper}}
    stats = {"log_joint": np.asarray(extras["block_states.1.log_joint"])}
    stats.update({n: np.asarray(extras[f"block_states.0.{n}"]) for n in NUTS_BLOCK_FIELDS})
    return posterior, stats


#: Posterior draws (evenly spaced) at which a NUTS model is re-run for its predictions.
MAX_PREDICTIVE_DRAWS = 400


def _model_outputs(model, args, model_kwargs, posterior, max_draws=MAX_PREDICTIVE_DRAWS):
    """The model's returned ``policy`` and ``reward`` at up to ``max_draws`` posterior draws
    (the model re-run with its latent sites substituted), ``[D, ...]`` each."""
    from numpyro import handlers

    flat = {k: v.reshape((-1,) + v.shape[2:]) for k, v in posterior.items()}
    n = next(iter(flat.values())).shape[0]
    idx = np.unique(np.linspace(0, n - 1, min(n, max_draws)).round().astype(int))
    params = {k: jnp.asarray(v[idx]) for k, v in flat.items()}

    def one(p):
        out = handlers.substitute(handlers.seed(model, rng_seed=0), data=p)(*args, **model_kwargs)
        return out["policy"], out["reward"]

    policy, reward = jax.jit(lambda p: lax.map(one, p, batch_size=16))(params)
    return np.asarray(policy), np.asarray(reward), len(idx)


def _gradient_fit_data(
    model, args, model_kwargs, kernel, posterior, sample_stats, seed, num_warmup, thinning
):
    """``InferenceData`` of a NUTS fit (a model without a collapsed site).

    ``sample_stats`` holds NUTS's own fields and ``log_joint = −potential_energy`` (the log
    joint density in the sampler's unconstrained coordinates, Jacobians included).  A model
    that returns ``{"policy": [S, A], "reward": ..., "constant": {...}}`` (as
    ``models.reward.boltzmann_irl_model`` does) gets a ``predictive`` group: the posterior mean
    and sd of ``π(a|s)`` and of the reward, over evenly spaced draws, and its ``constant``
    arrays (the features) in ``constant_data``.
    """
    from numpyro import handlers

    data = args[0]
    if "potential_energy" in sample_stats:
        sample_stats["log_joint"] = -sample_stats["potential_energy"]
    first = handlers.seed(model, rng_seed=0)(*args, **model_kwargs)
    constant: dict[str, np.ndarray] = {}
    predictive = None
    reward_stats = {}
    num_used = 0
    if isinstance(first, dict) and "policy" in first:
        constant.update({k: np.asarray(v) for k, v in first.get("constant", {}).items()})
        policy, reward, num_used = _model_outputs(model, args, model_kwargs, posterior)
        predictive = {"policy": policy.mean(0), "policy_sd": policy.std(0)}
        reward_stats = {"reward_mean": reward.mean(0), "reward_sd": reward.std(0)}
    _add_mdp_constants(constant, model_kwargs.get("mdp"))
    attrs = {
        "model": getattr(model, "__name__", str(model)),
        "kernel": type(kernel).__name__,
        "blocks": ", ".join(f"{name} (NUTS)" for name in posterior),
        "seed": int(seed),
        "num_warmup": num_warmup,
        "thinning": thinning,
        "prior_spec": "{}",
        "dirichlet_scale": "",
        "predictive_draws": int(num_used),
        "model_kwargs": repr(
            {k: v for k, v in model_kwargs.items() if isinstance(v, int | float | str)}
        ),
        "model_arguments": model_arguments(model_kwargs),
    }
    from behaviorzoo.inference import diagnostics  # ArviZ is loaded only here

    idata = diagnostics.to_inference_data(
        posterior=posterior,
        sample_stats=sample_stats,
        observed_data=_observed_data(data),
        constant_data=constant,
        attrs=attrs,
        predictive=predictive,
        log_likelihood=pointwise_log_likelihood(model, args, model_kwargs, posterior),
    )
    for name, value in reward_stats.items():
        dims = ("state",) if value.ndim == 1 else ("state", "action")
        idata.predictive[name] = (dims, value)
    return idata


#: Posterior draws per batch when ``fit`` evaluates the pointwise log-likelihood.
LOG_LIKELIHOOD_CHUNK = 256


def pointwise_log_likelihood(model, args, model_kwargs, posterior) -> dict[str, np.ndarray]:
    """``log p(y_i | draw)`` at every observed site of ``model``, ``[chain, draw, ...]`` each:
    the model re-run with every draw substituted, as ``numpyro.infer.log_likelihood`` (and so
    ``arviz.from_numpyro``) computes it.  For the zoo's models the observed site has one term
    per trajectory, with Part I's latent actions summed out inside it.  Draws are evaluated
    in batches of :data:`LOG_LIKELIHOOD_CHUNK` (what does not depend on the draw, such as a
    subgoal model's planning, is computed once per batch)."""
    from numpyro.infer import log_likelihood

    chains, draws = next(iter(posterior.values())).shape[:2]
    flat = {k: np.asarray(v).reshape((chains * draws,) + v.shape[2:]) for k, v in posterior.items()}
    total = chains * draws
    pieces: dict[str, list[np.ndarray]] = {}
    for start in range(0, total, LOG_LIKELIHOOD_CHUNK):
        chunk = {k: jnp.asarray(v[start : start + LOG_LIKELIHOOD_CHUNK]) for k, v in flat.items()}
        out = log_likelihood(model, chunk, *args, parallel=True, **model_kwargs)
        for name, value in out.items():
            pieces.setdefault(name, []).append(np.asarray(value))
    result = {}
    for name, parts in pieces.items():
        value = np.concatenate(parts)
        result[name] = value.reshape((chains, draws) + value.shape[1:])
    return result


def model_arguments(model_kwargs: dict[str, Any]) -> str:
    """Every keyword argument given to the model, as JSON of readable strings (a prior or
    decay object by its description, an array by its shape), for reports and provenance."""

    def describe(value) -> str:
        if hasattr(value, "spec") and callable(value.spec):
            try:
                return json.dumps(value.spec(), default=_plain)
            except (TypeError, ValueError):
                pass
        if isinstance(value, MDP):
            return f"MDP({value.num_states} states, {value.num_actions} actions)"
        if isinstance(value, np.ndarray | jax.Array) and np.ndim(value) > 0:
            return f"array{list(np.shape(value))}"
        text = repr(value)
        return text if len(text) <= 200 else text[:197] + "..."

    return json.dumps({k: describe(v) for k, v in model_kwargs.items()})


def _add_mdp_constants(constant: dict, mdp) -> None:
    """Sizes, coordinates and action displacements of a finite MDP, for predictions/plots."""
    if isinstance(mdp, MDP):
        constant["num_states"] = np.asarray(mdp.num_states)
        constant["num_actions"] = np.asarray(mdp.num_actions)
        if mdp.coords is not None:
            constant["coords"] = np.asarray(mdp.coords)
            constant["action_displacement"] = np.asarray(mdp.action_displacement())


def _plain(x):
    """JSON fallback for NumPy scalars and arrays in a prior description."""
    a = np.asarray(x)
    return a.item() if a.ndim == 0 else a.tolist()


def _observed_data(data: Trajectories) -> dict[str, np.ndarray]:
    out = {"states": np.asarray(data.states), "mask": np.asarray(data.mask)}
    if data.actions is not None:
        out["actions"] = np.asarray(data.actions)
    return out
