"""``fit``: the one runner every model plugs into, and posterior predictions."""

from __future__ import annotations

import inspect
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro.infer import MCMC

from behaviorzoo.datasets.checks import integer
from behaviorzoo.datasets.core import MDP, Trajectories

from .compile_cache import release_compiled_code, use_process_cache
from .keys import seed_key
from .mcmc import (
    COLLAPSED_SUBGOAL,
    CollapsedGibbs,
    kernel_for,
    model_constant_data,
    read_model,
)
from .samplers import actions as gibbs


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
    the kernel is chosen from the model's trace (:func:`behaviorzoo.inference.mcmc.kernel_for`)
    and run by ``numpyro.infer.MCMC`` (its progress bar, ``num_chains`` and thinning).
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
        :class:`~.mcmc.CollapsedGibbs`, the default) or ``"nuts"`` (NUTS on the model's joint
        density within the collapsed sweep, :func:`~.hmc_gibbs.nuts_within_gibbs`; one chain
        per key, so not ``chain_method="vectorized"``).  Both target the same posterior; the
        posterior and ``sample_stats`` have the same variables either way, plus NUTS's
        ``diverging``, ``accept_prob`` and ``num_steps`` with ``"nuts"``.  Models without a
        collapsed site always run NUTS.

    Returns:
      ``InferenceData`` with groups ``posterior`` (sampled latent sites and label-invariant
      summaries), ``sample_stats`` (``log_joint``, ...), ``observed_data`` and
      ``constant_data`` (sizes and the arrays predictions need).

    Example:
      >>> # idata = fit(policy_recognition.static_model, demos, mdp=mdp, num_samples=1000)
      >>> # pi = predictive_policy(idata)   # [S, A]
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
    nuts_block = parameter_sampler == "nuts" and isinstance(kernel, CollapsedGibbs)
    if nuts_block:
        kernel, extra_fields = _nuts_within_gibbs_kernel(model, args, model_kwargs, chain_method)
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
    extras = mcmc.get_extra_fields(group_by_chain=True)
    if nuts_block:
        posterior, extras = _nuts_block_draws(posterior, extras)
    sample_stats = {k: np.asarray(v) for k, v in extras.items()}
    if not isinstance(kernel, CollapsedGibbs) and not nuts_block:
        return _gradient_fit_data(
            model, args, model_kwargs, kernel, posterior, sample_stats, seed, num_warmup, thinning
        )
    problem = read_model(model, args, model_kwargs)  # the same problem the kernel read
    if not nuts_block:
        _check_slice_draws(posterior, problem.spec.hyper_names)
    constant = model_constant_data(problem)
    predictive = None
    spec_dict = problem.info["prior"].spec()
    if problem.info["component_tag"] == COLLAPSED_SUBGOAL:
        from .subgoal import predict

        predictive = predict(problem, posterior)  # Rao-Blackwellised, over all draws
        infer = problem.info["subgoal_infer"]
        spec_dict.update({k: infer.get(k) for k in ("likelihood", "q", "discount")})
    else:
        # Label-invariant per-draw summary for convergence checks.
        scale = _alpha_draws(posterior, problem.info, posterior["actions"][..., 0].size)
        posterior["policy_entropy"] = np.asarray(
            _draw_statistics(posterior["actions"], constant, posterior.get("partition"), scale)[
                "entropy"
            ]
        )
    import json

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
    }
    from . import diagnostics  # ArviZ is loaded only here

    return diagnostics.to_inference_data(
        posterior=posterior,
        sample_stats=sample_stats,
        observed_data=_observed_data(data),
        constant_data=constant,
        attrs=attrs,
        predictive=predictive,
    )


#: NUTS's per-draw fields kept by ``fit(..., parameter_sampler="nuts")`` (the HMC block's).
NUTS_BLOCK_FIELDS = ("diverging", "accept_prob", "num_steps")


def _nuts_within_gibbs_kernel(model, args, model_kwargs, chain_method):
    """The ``parameter_sampler="nuts"`` kernel of a collapsed model and the extra fields that
    give ``fit`` the same draws and ``log_joint`` as the slice-block kernel."""
    from .hmc_gibbs import nuts_within_gibbs

    if chain_method == "vectorized":
        raise ValueError(
            "chain_method: parameter_sampler='nuts' runs one chain per key (numpyro's Gibbs "
            "composite refuses batched keys); use 'sequential' or 'parallel', got 'vectorized'"
        )
    spec = read_model(model, args, model_kwargs).spec
    if not spec.hyper_names:
        raise ValueError(
            f"parameter_sampler: 'nuts' needs a parameter with a prior (e.g. beta=dist.Gamma(2, "
            f"1)); model {getattr(model, '__name__', model)!r} samples none with these arguments"
        )
    fields = ("block_states.1.draws", "block_states.1.log_joint") + tuple(
        f"block_states.0.{name}" for name in NUTS_BLOCK_FIELDS
    )
    return nuts_within_gibbs(model), fields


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
    }
    from . import diagnostics  # ArviZ is loaded only here

    idata = diagnostics.to_inference_data(
        posterior=posterior,
        sample_stats=sample_stats,
        observed_data=_observed_data(data),
        constant_data=constant,
        attrs=attrs,
        predictive=predictive,
    )
    for name, value in reward_stats.items():
        dims = ("state",) if value.ndim == 1 else ("state", "action")
        idata.predictive[name] = (dims, value)
    return idata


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


def _problem_from_constants(constant) -> gibbs.ActionProblem:
    c = {
        k: jnp.asarray(np.asarray(constant[k]))
        for k in ("customer_index", "latent_mask", "counted_mask", "dirichlet_concentration")
    }
    conc = c["dirichlet_concentration"]
    log_lik = jnp.zeros((c["customer_index"].shape[0], conc.shape[1]))
    return gibbs.ActionProblem(
        c["customer_index"], log_lik, c["latent_mask"], c["counted_mask"], conc
    )


def _alpha_draws(posterior, attrs, num_draws):
    """Per-draw scale of the Dirichlet concentration: the sampled α, or ones."""
    name = attrs.get("dirichlet_scale", "")
    if name and name in posterior:
        return jnp.asarray(np.asarray(posterior[name]).reshape(-1))
    return jnp.ones(num_draws)


def _draw_statistics(
    actions: np.ndarray, constant, partition=None, scale=None
) -> dict[str, jax.Array]:
    """Per-draw mean policy entropy and moments of every customer's policy over draws.

    For each draw (actions ``a`` and, for partition models, tables ``z``),
    ``θ_k | a, z ~ Dir(α + φ_k)`` for every table ``k``; a customer's policy is its table's.
    The predictive mean averages ``E[θ_{z(i)} | a, z]`` over draws and the posterior variance
    follows from the law of total variance, ``Var θ = E[Var(θ | a, z)] + Var(E[θ | a, z])``.
    Without a partition every customer is its own row.  ``scale [draws]`` multiplies the
    concentration per draw (a sampled α; the stored concentration is then its base).
    """
    problem = _problem_from_constants(constant)
    lead = actions.shape[:-1]
    flat = jnp.asarray(actions.reshape((-1, actions.shape[-1])), jnp.int32)
    scale = jnp.ones(flat.shape[0]) if scale is None else jnp.asarray(scale)
    customer = problem.parent_index
    num_rows = problem.concentration.shape[0]
    if partition is None:
        num_customers = num_rows
        z_flat = jnp.broadcast_to(jnp.arange(num_rows), (flat.shape[0], num_rows))
    else:
        num_customers = partition.shape[-1]
        z_flat = jnp.asarray(partition.reshape((-1, num_customers)), jnp.int32)
    visited = jax.ops.segment_max(problem.counted.astype(jnp.int32), customer, num_customers) > 0

    def body(carry, inp):
        s1, s2, var = carry
        a, z, c = inp
        counts = gibbs.action_counts(problem._replace(parent_index=z[customer]), a)
        post = counts + c * problem.concentration
        total = jnp.sum(post, -1, keepdims=True)
        mean_rows = post / total
        mean = mean_rows[z]  # [customers, A]
        ent = -jnp.sum(mean * jnp.log(mean), -1)
        ent = jnp.sum(jnp.where(visited, ent, 0.0)) / jnp.maximum(visited.sum(), 1)
        dir_var = mean * (1 - mean) / (total[z] + 1)
        return (s1 + mean, s2 + mean**2, var + dir_var), ent

    zeros = jnp.zeros((num_customers, problem.concentration.shape[1]), problem.concentration.dtype)
    (s1, s2, var), ent = lax.scan(body, (zeros, zeros, zeros), (flat, z_flat, scale))
    n = flat.shape[0]
    mean = s1 / n
    total_var = var / n + jnp.maximum(s2 / n - mean**2, 0.0)
    return {"entropy": ent.reshape(lead), "mean": mean, "sd": jnp.sqrt(total_var)}


def _partition_draws(idata):
    return idata.posterior["partition"].values if "partition" in idata.posterior else None


def predictive_policy(idata, *, query_points=None, trajectory=None, return_sd: bool = False):
    """Posterior predictive policy ``π̂(a|s)`` from an ``InferenceData``.

    * Finite MDPs: ``[S, A]``.  For the static model (thesis §4.1),
      ``π̂(a|s) = E[(φ_{s,a} + α) / (n_s + Σ_a α)]``; for the partition models the counts
      are those of the state's table.  Rao-Blackwellised over the draws (the Dirichlet
      policies are integrated out exactly); an unvisited state of the static model keeps
      the prior mean ``α / Σα``.
    * Continuous ddCRP: ``[M, A]`` at the data points, or, with ``query_points [Q, d]``, the
      ddCRP predictive (thesis ch. 5.2): a virtual customer at ``s*`` links to data point
      ``j`` with weight ``f(d(s*, s_j))`` or to itself with weight ``η`` (then the policy is
      uniform), and the linked table's posterior-mean policy is averaged over draws.

    * NUTS models (``models.reward.boltzmann_irl_model``): ``[S, A]``, the posterior mean of
      the Boltzmann policy ``softmax(β Q_w)`` (over the evenly spaced draws named by the
      posterior's ``predictive_draws`` attribute), computed at fit time (group ``predictive``).
    * Subgoal models (Part II): ``[S, A]`` at every state, visited or not, computed at fit
      time (group ``predictive``): ``mean over draws of Σ_g p(g | D_k(s)) p(a | s, g)``; for
      ddBNIRL-T the next-step predictive after the end of ``trajectory`` (default: the last).

    Args:
      idata: the result of :func:`fit` (or one loaded with ``load_posterior``).
      query_points: ``[Q, d]`` points (continuous ddCRP only).
      trajectory: ddBNIRL-T only: the trajectory whose next step is predicted.
      return_sd: also return the posterior standard deviation of ``π(a|s)``.
    """
    if "predictive" in idata.groups():
        return _stored_policy(idata, query_points, trajectory, return_sd)
    if trajectory is not None:
        raise ValueError("trajectory: only ddBNIRL-T posteriors predict per trajectory")
    if "actions" not in idata.posterior:
        raise ValueError("idata: expected a posterior with an 'actions' variable (from fit)")
    cd = idata.constant_data
    partition = _partition_draws(idata)
    if query_points is not None:
        return _query_policy(idata, np.asarray(query_points), return_sd)
    acts = idata.posterior["actions"].values
    scale = _alpha_draws(idata.posterior, idata.posterior.attrs, acts[..., 0].size)
    stats = _draw_statistics(acts, cd, partition, scale)
    mean = np.asarray(stats["mean"])
    return (mean, np.asarray(stats["sd"])) if return_sd else mean


def _stored_policy(idata, query_points, trajectory, return_sd):
    """The predictive policy a subgoal model stored at fit time."""
    if query_points is not None:
        raise ValueError("query_points: subgoal models predict at every state of the MDP already")
    pred = idata.predictive
    if trajectory is None:
        mean, sd = pred["policy"].values, pred["policy_sd"].values
    else:
        if "next_step_policy" not in pred:
            raise ValueError("trajectory: only ddBNIRL-T posteriors predict per trajectory")
        R = pred["next_step_policy"].shape[0]
        if isinstance(trajectory, bool) or not isinstance(trajectory, int | np.integer):
            raise ValueError(f"trajectory: expected an integer in [0, {R}), got {trajectory!r}")
        if not -R <= trajectory < R:
            raise ValueError(f"trajectory: expected an integer in [0, {R}), got {trajectory}")
        mean = pred["next_step_policy"].values[trajectory]
        sd = None
    if return_sd:
        if sd is None:
            raise ValueError("return_sd: the per-trajectory predictive stores no sd")
        return mean, sd
    return mean


def _prior_for_prediction(spec: dict):
    """The partition prior named by a stored ``prior_spec`` (its ``class`` path), rebuilt by its
    own ``for_prediction``: predictions use the prior's rule, whatever the prior is."""
    import importlib

    path = spec.get("class")
    if not path:
        raise ValueError("idata: the posterior stores no partition prior (prior_spec.class)")
    module, _, name = path.partition(":")
    cls = importlib.import_module(module)
    for part in name.split("."):
        cls = getattr(cls, part)
    return cls.for_prediction(spec)


def _query_policy(idata, query_points, return_sd):
    """Predictive policy at new points of a continuous partition model (see predictive_policy).

    The virtual customer at ``s*`` follows the prior's rule for a new customer
    (``predictive_log_weights``), averaged over draws: a link prior (ddCRP) links to data point
    ``j`` w.p. ``∝ f(d(s*, s_j))`` or to itself w.p. ``∝ η`` (prior-mean policy); a label prior
    joins table ``k`` or opens a new one by its predictive weights (CRP: ``m_k`` and ``η``;
    finite mixture: ``m_k + γ/K``; Pitman-Yor: ``m_k − d`` and ``θ + dK``) -- the same
    everywhere.
    """
    import json

    cd = idata.constant_data
    spec = json.loads(idata.posterior.attrs.get("prior_spec", "{}"))
    if "customer_coords" not in cd or not spec.get("class"):
        raise ValueError(
            "query_points: predictions at new points need a posterior of a partition model on "
            f"a continuous space (got prior {spec.get('prior')!r})"
        )
    try:
        prior = _prior_for_prediction(spec)
    except (ImportError, AttributeError, KeyError, TypeError) as err:
        raise ValueError(
            f"query_points: cannot rebuild the prior {spec.get('prior')!r}: {err}"
        ) from err
    coords = np.asarray(cd["customer_coords"].values)
    if query_points.ndim != 2 or query_points.shape[1] != coords.shape[1]:
        raise ValueError(
            f"query_points: expected shape [Q, {coords.shape[1]}], got {query_points.shape}"
        )
    Q, M = len(query_points), len(coords)
    partition = _partition_draws(idata)
    actions = idata.posterior["actions"].values
    problem = _problem_from_constants(cd)
    T, A = problem.concentration.shape
    flat_a = jnp.asarray(actions.reshape((-1, actions.shape[-1])), jnp.int32)
    flat_z = jnp.asarray(partition.reshape((-1, partition.shape[-1])), jnp.int32)
    n = flat_a.shape[0]
    # The prior's parameters per draw: fixed ones from the spec, sampled ones from the draws.
    names = [k for k in prior.sampler_params() if k in spec or k in idata.posterior]
    params = {
        k: (
            jnp.asarray(idata.posterior[k].values.reshape(-1))
            if k in idata.posterior
            else jnp.full(n, float(spec[k]))
        )
        for k in names
    }
    link_valued = bool(getattr(prior, "link_valued", False))
    d = jnp.asarray(np.sqrt(((query_points[:, None, :] - coords[None, :, :]) ** 2).sum(-1)))
    scale = _alpha_draws(idata.posterior, idata.posterior.attrs, n)

    def body(carry, inp):
        s1, s2 = carry
        a, z, c, p = inp
        counts = gibbs.action_counts(problem._replace(parent_index=z[problem.parent_index]), a)
        post = counts + c * problem.concentration
        rows = post / post.sum(-1, keepdims=True)  # [T, A]
        prior_mean = problem.concentration[0] / jnp.sum(problem.concentration[0])
        if link_valued:
            log_w, log_self = prior.predictive_log_weights(p, distances=d)  # [Q, M], [Q]
            w = jax.nn.softmax(jnp.concatenate([log_self[:, None], log_w], 1), axis=1)
            pred = w[:, :1] * prior_mean + w[:, 1:] @ rows[z]
        else:
            sizes = jax.ops.segment_sum(jnp.ones(M), z, T)
            log_w, log_new = prior.predictive_log_weights(p, sizes=sizes)
            w = jax.nn.softmax(jnp.concatenate([log_w, jnp.reshape(log_new, (1,))]))
            pred_one = w[:-1] @ rows + w[-1] * prior_mean
            pred = jnp.broadcast_to(pred_one, (Q, A))
        return (s1 + pred, s2 + pred**2), None

    zeros = jnp.zeros((Q, A))
    (s1, s2), _ = lax.scan(body, (zeros, zeros), (flat_a, flat_z, scale, params))
    mean = np.asarray(s1 / n)
    sd = np.sqrt(np.maximum(np.asarray(s2 / n) - mean**2, 0.0))
    return (mean, sd) if return_sd else mean


def coclustering(idata) -> np.ndarray:
    """Posterior co-clustering matrix ``P(z_i = z_j | data)`` ``[M, M]`` (label-invariant)."""
    if "partition" not in idata.posterior:
        raise ValueError("idata: the posterior has no 'partition' (not a partition model)")
    z = jnp.asarray(idata.posterior["partition"].values)
    z = z.reshape((-1, z.shape[-1]))

    def body(acc, zi):
        return acc + (zi[:, None] == zi[None, :]), None

    M = z.shape[1]
    acc, _ = lax.scan(body, jnp.zeros((M, M), jnp.float32), z)
    return np.asarray(acc / z.shape[0])


def representative_partition(idata) -> np.ndarray:
    """The sampled partition with the highest log joint (canonical labels) ``[M]``."""
    if "partition" not in idata.posterior:
        raise ValueError("idata: the posterior has no 'partition' (not a partition model)")
    lj = idata.sample_stats["log_joint"].values.reshape(-1)
    z = idata.posterior["partition"].values.reshape((lj.shape[0], -1))
    return z[int(np.argmax(lj))]
