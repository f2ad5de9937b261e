"""Posterior predictions of the subgoal models (Part II), Rao-Blackwellised over subgoals.

Per draw the table subgoal posterior ``p(g | D_k) ∝ p(g) exp(ℓ_k(g))`` is exact given the
partition (and β), so the predictions average ``Σ_g p(g | D_k) p(a | s, g)`` over draws.  What
a *new* customer does comes from the partition prior's own rule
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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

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


def predict(problem, samples: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Predictive policy at every state, subgoal posteriors and (time steps) the current and
    next-step policies, averaged over all draws of ``samples`` (see the module docstring)."""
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
