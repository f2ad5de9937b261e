"""``fit``: the one runner every model plugs into, and posterior predictions."""

from __future__ import annotations

import inspect
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from behaviorzoo.datasets.core import MDP, Trajectories
from jax import lax
from numpyro.infer import MCMC

from . import diagnostics, gibbs
from .mcmc import kernel_for, model_constant_data


def _positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)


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
    **model_kwargs,
):
    """Run the kernel that belongs to ``model`` and return an ``arviz.InferenceData``.

    The model's own keyword arguments (``mdp=``, ``alpha=``, ...) pass through unchanged;
    the kernel is chosen from the model's trace (:func:`behaviorzoo.inference.mcmc.kernel_for`)
    and run by ``numpyro.infer.MCMC`` (its progress bar, ``num_chains`` and thinning).

    Args:
      model: a behaviorzoo model, e.g. ``policy_recognition.static_model``.
      data: the demonstrations.
      num_samples, num_warmup: draws kept and discarded per chain.
      num_chains: number of independent chains (run in parallel when there are enough
        devices, else one after another).
      seed: integer seed; the same seed gives the same result.
      thinning: keep every ``thinning``-th draw.
      chain_method: ``"sequential"``, ``"parallel"`` or ``"vectorized"`` (default: parallel
        if ``jax.local_device_count() >= num_chains``).
      progress_bar: show numpyro's progress bar.

    Returns:
      ``InferenceData`` with groups ``posterior`` (sampled latent sites and label-invariant
      summaries), ``sample_stats`` (``log_joint``, ...), ``observed_data`` and
      ``constant_data`` (sizes and the arrays predictions need).

    Example:
      >>> # idata = fit(policy_recognition.static_model, demos, mdp=mdp, num_samples=1000)
      >>> # pi = predictive_policy(idata)   # [S, A]
    """
    num_samples = _positive_int("num_samples", num_samples)
    num_warmup = _positive_int("num_warmup", num_warmup, minimum=0)
    num_chains = _positive_int("num_chains", num_chains)
    thinning = _positive_int("thinning", thinning)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed: expected an integer, got {seed!r}")
    if not isinstance(data, Trajectories):
        raise ValueError(f"data: expected a Trajectories object, got {type(data).__name__}")
    _check_model_kwargs(model, model_kwargs)
    if chain_method is None:
        chain_method = "parallel" if jax.local_device_count() >= num_chains > 1 else "sequential"
    if chain_method not in ("sequential", "parallel", "vectorized"):
        raise ValueError(
            f"chain_method: expected 'sequential', 'parallel' or 'vectorized', got {chain_method!r}"
        )
    args = (data,)
    kernel, extra_fields = kernel_for(model, args, model_kwargs)
    mcmc = MCMC(
        kernel,
        num_warmup=num_warmup,
        num_samples=num_samples,
        num_chains=num_chains,
        thinning=thinning,
        chain_method=chain_method,
        progress_bar=progress_bar,
    )
    mcmc.run(jax.random.PRNGKey(int(seed)), *args, extra_fields=extra_fields, **model_kwargs)
    posterior = {k: np.asarray(v) for k, v in mcmc.get_samples(group_by_chain=True).items()}
    extras = mcmc.get_extra_fields(group_by_chain=True)
    sample_stats = {k: np.asarray(v) for k, v in extras.items()}
    constant = {
        k: np.asarray(v) for k, v in model_constant_data(kernel, args, model_kwargs).items()
    }
    # Label-invariant per-draw summary for convergence checks.
    posterior["policy_entropy"] = np.asarray(
        _draw_statistics(posterior["actions"], constant)["entropy"]
    )
    mdp = model_kwargs.get("mdp")
    if isinstance(mdp, MDP):
        constant["num_states"] = np.asarray(mdp.num_states)
        constant["num_actions"] = np.asarray(mdp.num_actions)
        if mdp.coords is not None:
            constant["coords"] = np.asarray(mdp.coords)
            constant["action_displacement"] = np.asarray(mdp.action_displacement())
    attrs = {
        "model": getattr(model, "__name__", str(model)),
        "kernel": type(kernel).__name__,
        "seed": int(seed),
        "num_warmup": num_warmup,
        "thinning": thinning,
        "model_kwargs": repr(
            {k: v for k, v in model_kwargs.items() if isinstance(v, int | float | str)}
        ),
    }
    return diagnostics.to_inference_data(
        posterior=posterior,
        sample_stats=sample_stats,
        observed_data=_observed_data(data),
        constant_data=constant,
        attrs=attrs,
    )


def _observed_data(data: Trajectories) -> dict[str, np.ndarray]:
    out = {"states": np.asarray(data.states), "mask": np.asarray(data.mask)}
    if data.actions is not None:
        out["actions"] = np.asarray(data.actions)
    return out


def _problem_from_constants(constant) -> gibbs.ActionProblem:
    c = {
        k: jnp.asarray(np.asarray(constant[k]))
        for k in ("parent_index", "latent_mask", "counted_mask", "concentration")
    }
    log_lik = jnp.zeros((c["parent_index"].shape[0], c["concentration"].shape[1]))
    return gibbs.ActionProblem(
        c["parent_index"], log_lik, c["latent_mask"], c["counted_mask"], c["concentration"]
    )


def _draw_statistics(actions: np.ndarray, constant) -> dict[str, jax.Array]:
    """Per-draw mean policy entropy and running moments of the policy over draws.

    For each draw ``a``, ``θ | a ~ Π_p Dir(α_p + φ_p(a))``; the predictive mean is the
    average of ``E[θ | a]`` and the posterior variance follows from the law of total
    variance: ``Var θ = E[Var(θ | a)] + Var(E[θ | a])``.
    """
    problem = _problem_from_constants(constant)
    lead = actions.shape[:-1]
    flat = jnp.asarray(actions.reshape((-1, actions.shape[-1])), jnp.int32)
    visited = jnp.asarray(np.asarray(constant["counted_mask"]))
    row_visited = (
        jax.ops.segment_max(
            visited.astype(jnp.int32), problem.parent_index, problem.concentration.shape[0]
        )
        > 0
    )

    def body(carry, a):
        s1, s2, var = carry
        counts = gibbs.action_counts(problem, a)
        post = counts + problem.concentration
        total = jnp.sum(post, -1, keepdims=True)
        mean = post / total
        ent = -jnp.sum(mean * jnp.log(mean), -1)
        ent = jnp.sum(jnp.where(row_visited, ent, 0.0)) / jnp.maximum(row_visited.sum(), 1)
        dir_var = mean * (1 - mean) / (total + 1)
        return (s1 + mean, s2 + mean**2, var + dir_var), ent

    zeros = jnp.zeros_like(problem.concentration)
    (s1, s2, var), ent = lax.scan(body, (zeros, zeros, zeros), flat)
    n = flat.shape[0]
    mean = s1 / n
    total_var = var / n + jnp.maximum(s2 / n - mean**2, 0.0)
    return {"entropy": ent.reshape(lead), "mean": mean, "sd": jnp.sqrt(total_var)}


def predictive_policy(idata, *, return_sd: bool = False):
    """Posterior predictive policy ``π̂(a|s)`` ``[S, A]`` from an ``InferenceData``.

    For the static model (thesis §4.1),
    ``π̂(a|s) = E[(φ_{s,a} + α) / (n_s + Σ_a α)]`` over the posterior draws of the latent
    actions (Rao-Blackwellised: the Dirichlet draws are integrated out exactly); at an
    unvisited state it is the prior mean ``α / Σα``.

    Args:
      idata: the result of :func:`fit` (or one loaded with ``load_posterior``).
      return_sd: also return the posterior standard deviation of ``π(a|s)``.
    """
    if "actions" not in idata.posterior:
        raise ValueError("idata: expected a posterior with an 'actions' variable (from fit)")
    stats = _draw_statistics(idata.posterior["actions"].values, idata.constant_data)
    mean = np.asarray(stats["mean"])
    return (mean, np.asarray(stats["sd"])) if return_sd else mean
