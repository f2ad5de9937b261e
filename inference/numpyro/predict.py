"""Posterior predictions, Part I and Part II side by side.

* :func:`predictive_policy` -- ``π̂(a|s)`` from a fitted ``InferenceData``: Rao-Blackwellised
  over the Dirichlet policies (Part I), at new points of a continuous space by the prior's
  rule for a new customer, or read from the ``predictive`` group that ``fit`` stored (Part II,
  NUTS models);
* :func:`coclustering`, :func:`representative_partition` -- label-invariant summaries of the
  sampled partitions;
* :func:`subgoal_predictions` -- what ``fit`` stores for a subgoal model (Part II):
  Rao-Blackwellised over the table subgoals.

Part II.  Per draw the table subgoal posterior ``p(g | D_k) ∝ p(g) exp(ℓ_k(g))`` is exact given
the partition (and β), so the predictions average ``Σ_g p(g | D_k) p(a | s, g)`` over draws.
What a *new* customer does comes from the partition prior's own rule
(``predictive_log_weights``), so any prior the model was given predicts the same way:

* customers are states (ddBNIRL-S): state ``s`` uses its own table;
* customers are observations (BNIRL): a new observation joins table ``k`` or opens a new table
  (subgoal from the prior) with the prior's predictive weights -- the same mixture at every
  state;
* customers are time steps (ddBNIRL-T): the next step of a trajectory links back to its steps
  by the prior's rule for a new customer at lag ``t − t'`` (or to itself), and ``policy`` is the
  next-step predictive of the last trajectory.

``expected_entropy [S]`` is ``E[H(p(· | s, g))]`` under the posterior of ``g`` -- the part of
the predictive entropy that more data cannot remove; the predictive entropy minus it is the
information an action at ``s`` carries about the subgoal (active learning).

A saved posterior names its prior by class (``prior_spec``); :func:`prior_from_spec` finds the
class in the registry of prior classes (which every ``behaviorzoo.models.PartitionPrior``
subclass joins when defined) and rebuilds it with the class's own ``for_prediction``.
"""

from __future__ import annotations

import importlib
import json

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from behaviorzoo.inference.samplers import actions as gibbs
from behaviorzoo.inference.samplers.partition import prior_class_key, registered_prior_class

__all__ = [
    "ASSIGNMENTS_GROUP",
    "ASSIGNMENT_VARIABLES",
    "CUSTOMERS_OBSERVATIONS",
    "CUSTOMERS_STATES",
    "CUSTOMERS_STEPS",
    "coclustering",
    "dirichlet_scale_draws",
    "draw_statistics",
    "draws",
    "has_draws",
    "predictive_policy",
    "prior_from_spec",
    "representative_partition",
    "subgoal_predictions",
]

CUSTOMERS_STATES = "states"
CUSTOMERS_OBSERVATIONS = "observations"
CUSTOMERS_STEPS = "time steps"


def _next_step_distances(traj: np.ndarray, time: np.ndarray):
    """Lags ``[R, N]`` from a new step after each trajectory's last one to every step (``inf``
    in other trajectories) and the index of every trajectory's last step ``[R]``."""
    R = int(traj.max()) + 1
    last = np.array([np.flatnonzero(traj == r)[-1] for r in range(R)])
    lag = (time[last][:, None] + 1 - time[None, :]).astype(float)
    return np.where(traj[None, :] == np.arange(R)[:, None], lag, np.inf), last


def subgoal_predictions(problem, samples: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A subgoal model's predictions, averaged over all draws of ``samples`` (Part II above).

    Args:
      problem: the model's ``CollapsedProblem`` (``read_model``).
      samples: the posterior draws ``[chain, draw, ...]`` (``partition`` and the sampled
        parameters).

    Returns:
      ``policy [S, A]`` and ``policy_sd``, ``expected_entropy [S]``, ``subgoal_posterior
      [M, G]``; customers that are time steps add ``next_step_policy`` and
      ``current_policy`` ``[R, S, A]`` per trajectory.
    """
    spec, data = problem.spec, problem.data.component
    comp, prior = spec.component, spec.prior
    infer = problem.info["subgoal_infer"]
    customers = infer.get("customers", CUSTOMERS_STATES)
    M = spec.num_customers
    z = np.asarray(samples["partition"]).reshape((-1, M))
    D = z.shape[0]
    per_draw = {
        name: jnp.asarray(np.asarray(samples[name]).reshape(-1), problem.params[name].dtype)
        for name in spec.hyper_names
    }
    fixed = {k: v for k, v in problem.params.items() if k not in per_draw}
    lp = data["log_prior_g"]
    scores = data["scores"]
    G, S, A = scores.shape
    if customers == CUSTOMERS_STEPS:
        lag, last = _next_step_distances(np.asarray(infer["trajectory"]), np.asarray(infer["time"]))
        lag, last = jnp.asarray(lag), jnp.asarray(last)

    def body(carry, inp):
        zi, drawn = inp
        params = {**fixed, **drawn}
        pparams = {k: params[k] for k in spec.prior_params}
        stats = comp.customer_stats(data, params, None, M)
        ts = jax.ops.segment_sum(stats, zi, M)
        post = jax.nn.softmax(lp + ts, axis=-1)  # [T, G] (empty slots: the prior)
        pol = jax.nn.softmax(params[comp.param_name] * scores, axis=-1)  # [G, S, A]
        ent_gs = -jnp.sum(pol * jnp.log(jnp.clip(pol, 1e-30)), -1)  # [G, S]
        cust_post = post[zi]  # [M, G]
        out = {"subgoal_posterior": cust_post}
        if customers == CUSTOMERS_STATES:
            pi = jnp.einsum("sg,gsa->sa", cust_post, pol)
            out["expected_entropy"] = jnp.einsum("sg,gs->s", cust_post, ent_gs)
        elif customers == CUSTOMERS_STEPS:
            log_w, log_self = prior.predictive_log_weights(pparams, distances=lag)
            w = jax.nn.softmax(jnp.concatenate([log_self[:, None], log_w], 1), axis=1)
            mix_next = w[:, :1] * jnp.exp(lp) + w[:, 1:] @ cust_post  # [R, G]
            nxt = jnp.einsum("rg,gsa->rsa", mix_next, pol)
            out["next_step_policy"] = nxt
            out["current_policy"] = jnp.einsum("rg,gsa->rsa", cust_post[last], pol)
            pi = nxt[-1]
            out["expected_entropy"] = mix_next[-1] @ ent_gs
        else:  # a new observation, by the prior's predictive rule
            sizes = jax.ops.segment_sum(jnp.ones(M), zi, M)
            log_w, log_new = prior.predictive_log_weights(pparams, sizes=sizes)
            w = jax.nn.softmax(jnp.concatenate([log_w, log_new[None]]))
            mix = w[:-1] @ post + w[-1] * jnp.exp(lp)
            pi = jnp.einsum("g,gsa->sa", mix, pol)
            out["expected_entropy"] = mix @ ent_gs
        out["policy"] = pi
        sums = jax.tree.map(lambda a, b: a + b, carry[0], out)
        return (sums, carry[1] + pi**2), None

    zero = {
        "subgoal_posterior": jnp.zeros((M, G)),
        "policy": jnp.zeros((S, A)),
        "expected_entropy": jnp.zeros(S),
    }
    if customers == CUSTOMERS_STEPS:
        R = lag.shape[0]
        zero["next_step_policy"] = jnp.zeros((R, S, A))
        zero["current_policy"] = jnp.zeros((R, S, A))
    (sums, sq), _ = lax.scan(body, (zero, jnp.zeros((S, A))), (jnp.asarray(z, jnp.int32), per_draw))
    out = {k: np.asarray(v / D) for k, v in sums.items()}
    out["policy_sd"] = np.sqrt(np.maximum(np.asarray(sq / D) - out["policy"] ** 2, 0.0))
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


def dirichlet_scale_draws(posterior, attrs, num_draws):
    """Per-draw scale of the Dirichlet concentration ``[draws]``: the sampled α (named by the
    ``dirichlet_scale`` attribute), or ones."""
    name = attrs.get("dirichlet_scale", "")
    if name and name in posterior:
        return jnp.asarray(np.asarray(posterior[name]).reshape(-1))
    return jnp.ones(num_draws)


def draw_statistics(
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


#: The ``InferenceData`` group in which :func:`~.fit.fit` keeps the per-draw discrete
#: assignments of a collapsed model: the partition labels, the ddCRP links, the latent actions
#: and each customer's subgoal.  Labels switch between draws and many entries stay constant
#: for long stretches, so R-hat and ESS are not defined for them; ``posterior`` keeps the
#: label-invariant quantities (log joint, number of tables, policy entropy, the continuous
#: parameters), which is what ``az.summary(idata)`` and ``az.plot_trace(idata)`` show by
#: default.
ASSIGNMENTS_GROUP = "assignments"
#: The variables :func:`~.fit.fit` moves from ``posterior`` to :data:`ASSIGNMENTS_GROUP`.
ASSIGNMENT_VARIABLES = ("partition", "links", "actions", "subgoal")


def _holder(idata, name):
    for group in (ASSIGNMENTS_GROUP, "posterior"):
        if group in idata.groups() and name in idata[group]:
            return idata[group]
    return None


def has_draws(idata, name: str) -> bool:
    """Whether ``idata`` holds per-draw values of ``name`` (in :data:`ASSIGNMENTS_GROUP` or in
    ``posterior``)."""
    return _holder(idata, name) is not None


def draws(idata, name: str) -> np.ndarray:
    """The ``[chain, draw, ...]`` draws of ``name``, wherever they are kept: in
    :data:`ASSIGNMENTS_GROUP` for the discrete assignments of a :func:`~.fit.fit` result, in
    ``posterior`` for the parameters and for every site of a plain ``az.from_numpyro(mcmc)``.

    Raises:
      ValueError: ``idata`` has no such variable (the message lists the ones it has).
    """
    group = _holder(idata, name)
    if group is None:
        have = sorted(
            v
            for g in (ASSIGNMENTS_GROUP, "posterior")
            if g in idata.groups()
            for v in idata[g].data_vars
        )
        raise ValueError(f"idata: no draws of {name!r} (it has {', '.join(have) or 'none'})")
    return np.asarray(group[name].values)


def _partition_draws(idata):
    return draws(idata, "partition") if has_draws(idata, "partition") else None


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
      idata: the result of :func:`~.fit.fit` (or one loaded with ``load_posterior``).
      query_points: ``[Q, d]`` points (continuous ddCRP only).
      trajectory: ddBNIRL-T only: the trajectory whose next step is predicted.
      return_sd: also return the posterior standard deviation of ``π(a|s)``.
    """
    if "predictive" in idata.groups():
        return _stored_policy(idata, query_points, trajectory, return_sd)
    if trajectory is not None:
        raise ValueError("trajectory: only ddBNIRL-T posteriors predict per trajectory")
    if not has_draws(idata, "actions"):
        raise ValueError("idata: expected a posterior with an 'actions' variable (from fit)")
    cd = idata.constant_data
    partition = _partition_draws(idata)
    if query_points is not None:
        return _query_policy(idata, np.asarray(query_points), return_sd)
    acts = draws(idata, "actions")
    scale = dirichlet_scale_draws(idata.posterior, idata.posterior.attrs, acts[..., 0].size)
    stats = draw_statistics(acts, cd, partition, scale)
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


def prior_from_spec(spec: dict):
    """The partition prior a stored ``prior_spec`` names, rebuilt by its class's own
    ``for_prediction``: predictions use the prior's rule, whatever the prior is.

    The class is looked up by its ``"class"`` key (``"module:qualname"``) in the registry of
    prior classes.  A class not registered yet -- a user's prior whose module this process has
    not imported -- is registered by importing the module the key names (defining the class
    registers it); a class that moved since the posterior was saved is found through the
    name its old module still exports, as long as that name is a registered prior class.
    """
    key = spec.get("class")
    if not key:
        raise ValueError("idata: the posterior stores no partition prior (prior_spec.class)")
    cls = registered_prior_class(key)
    if cls is None:
        module_name, _, qualname = key.partition(":")
        module = importlib.import_module(module_name)  # defining the class registers it
        cls = registered_prior_class(key)
        if cls is None:
            found = module
            for part in qualname.split("."):
                found = getattr(found, part, None)
            if isinstance(found, type) and registered_prior_class(prior_class_key(found)):
                cls = found
    if cls is None:
        raise ValueError(
            f"prior_spec: {key!r} is not a registered partition prior class (subclass "
            "behaviorzoo.models.PartitionPrior, or register it with "
            "inference.samplers.partition.register_prior_class)"
        )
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
    cd = idata.constant_data
    spec = json.loads(idata.posterior.attrs.get("prior_spec", "{}"))
    if "customer_coords" not in cd or not spec.get("class"):
        raise ValueError(
            "query_points: predictions at new points need a posterior of a partition model on "
            f"a continuous space (got prior {spec.get('prior')!r})"
        )
    try:
        prior = prior_from_spec(spec)
    except (ImportError, AttributeError, KeyError, TypeError, ValueError) as err:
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
    actions = draws(idata, "actions")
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
    scale = dirichlet_scale_draws(idata.posterior, idata.posterior.attrs, n)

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
    if not has_draws(idata, "partition"):
        raise ValueError("idata: the posterior has no 'partition' (not a partition model)")
    z = jnp.asarray(draws(idata, "partition"))
    z = z.reshape((-1, z.shape[-1]))

    def body(acc, zi):
        return acc + (zi[:, None] == zi[None, :]), None

    M = z.shape[1]
    acc, _ = lax.scan(body, jnp.zeros((M, M), jnp.float32), z)
    return np.asarray(acc / z.shape[0])


def representative_partition(idata) -> np.ndarray:
    """The sampled partition with the highest log joint (canonical labels) ``[M]``."""
    if not has_draws(idata, "partition"):
        raise ValueError("idata: the posterior has no 'partition' (not a partition model)")
    lj = idata.sample_stats["log_joint"].values.reshape(-1)
    z = draws(idata, "partition").reshape((lj.shape[0], -1))
    return z[int(np.argmax(lj))]
