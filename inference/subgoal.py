"""The subgoal kernel of Part II and its posterior predictions.

A model marks its observed action site with ``infer={"collapsed": "subgoal", "partition": P,
"subgoal": G, "customer": idx}``: the actions follow a distribution with a
``goal_log_prob(value, beta) -> [N, G]`` method (``models.distributions.SubgoalPolicy``),
the subgoal of every table of partition ``P`` sits at site ``G`` with a categorical prior.
The kernel integrates the subgoals out and runs the generic partition sampler of
:mod:`behaviorzoo.inference.partition` on the per-customer statistics

    ℓ_i(g) = Σ_{d : customer(d) = i} log p(a_d | s_d, g)          (``stats [M, G]``)

with the table evidence ``E(ℓ) = logsumexp_g(log p(g) + ℓ(g))``.  Each iteration then draws
every table's subgoal from ``p(g | D_k) ∝ p(g) exp(ℓ_k(g))`` and, if the rationality ``β`` has a
prior (site marked ``infer={"hyper": "beta"}``), updates ``β | z, g`` by slice sampling.

Why slice sampling and not HMC/NUTS for β: it is one positive scalar whose conditional costs
one pass over the steps; slice sampling needs no step size or mass matrix, is exact for any
prior, and mixes as well as NUTS does in one dimension.  The likelihood is differentiable in
β (``jax.grad`` works through it), so a NUTS block could be dropped in.
"""

from __future__ import annotations

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import partition
from .mcmc import _VectorisableKernel, partition_prior_arrays, trace_model
from .slice import slice_step_positive

COLLAPSED_SUBGOAL = "subgoal"


def has_subgoal_site(trace) -> bool:
    return any(
        s["type"] == "sample" and s["infer"].get("collapsed") == COLLAPSED_SUBGOAL
        for s in trace.values()
    )


def subgoal_evidence(log_prior_g: jax.Array):
    """``E(ℓ) = logsumexp_g(log p(g) + ℓ(g))`` for table statistics ``ℓ [..., G]``."""

    def log_evidence_fn(stats):
        return jax.nn.logsumexp(log_prior_g + stats, axis=-1)

    return log_evidence_fn


class SubgoalMCMCState(NamedTuple):
    z: dict  # partition (canonical labels), num_tables, subgoal per customer, links, beta
    partition: partition.PartitionState  # table statistics consistent with ``stats``
    stats: jax.Array  # [M, G] customer statistics at the current β
    log_joint: jax.Array
    num_tables: jax.Array
    rng_key: jax.Array


class SubgoalGibbs(_VectorisableKernel):
    """``numpyro.infer.MCMC`` kernel for the subgoal models (BNIRL, ddBNIRL-S, ddBNIRL-T).

    One iteration: a collapsed sweep of the partition sampler (subgoals integrated out), a
    draw of every table's subgoal given the partition, and (if ``β`` has a prior) a slice
    step on ``β`` given partition and subgoals.  The kernel reads the partition prior, the
    subgoal prior and the likelihood from the model's trace (:meth:`prepare`).
    """

    def __init__(self, model):
        self._model = model
        self._prepared = False

    # -- reading the model ------------------------------------------------------------------
    def prepare(self, model_args, model_kwargs) -> None:
        """Trace the model once, outside any JAX transformation, and keep what sampling needs."""
        tr = trace_model(self._model, model_args, model_kwargs)
        obs = [
            n
            for n, s in tr.items()
            if s["type"] == "sample" and s["infer"].get("collapsed") == COLLAPSED_SUBGOAL
        ]
        if len(obs) != 1 or not tr[obs[0]]["is_observed"]:
            raise ValueError(
                "model: expected exactly one observed site marked "
                f"infer={{'collapsed': '{COLLAPSED_SUBGOAL}'}}, found {obs}"
            )
        site = tr[obs[0]]
        infer = site["infer"]
        lik = site["fn"]
        if not hasattr(lik, "goal_log_prob"):
            raise ValueError(
                f"model: the distribution of site {obs[0]!r} needs a goal_log_prob(value, beta) "
                f"method, got {type(lik).__name__}"
            )
        pfn = tr[infer["partition"]]["fn"]
        kind, prior, num_slots = partition_prior_arrays(pfn)
        goal_fn = tr[infer["subgoal"]]["fn"]
        logits = jnp.broadcast_to(goal_fn.logits, goal_fn.batch_shape + goal_fn.logits.shape[-1:])
        log_pg = np.asarray(jax.nn.log_softmax(logits.reshape(-1, logits.shape[-1])[0]))
        hypers = {
            n: s["fn"]
            for n, s in tr.items()
            if s["type"] == "sample" and s["infer"].get("hyper") and not s["is_observed"]
        }
        if set(hypers) - {"beta"}:
            raise ValueError(
                f"model: no sampler for the hyperparameters {sorted(set(hypers) - {'beta'})} "
                "of a subgoal model (only beta may have a prior)"
            )
        self.kind, self.num_slots = kind, num_slots
        self.num_customers = pfn.num_customers
        self.site_name = obs[0]
        self.partition_site = infer["partition"]
        self._prior = jax.tree.map(np.asarray, prior)
        self._lik = lik
        self._value = np.asarray(site["value"], np.int32)
        self.customer = np.asarray(infer["customer"], np.int32)
        self.candidates = np.asarray(infer.get("candidates", np.arange(log_pg.shape[0])))
        self.log_prior_g = log_pg
        self.beta_prior = hypers.get("beta")
        self.beta_init = float(tr["beta"]["value"]) if self.beta_prior is not None else None
        self.beta_fixed = None if self.beta_prior is not None else float(np.asarray(lik.beta))
        self.sequential = None
        if "trajectory" in infer:
            self.sequential = (np.asarray(infer["trajectory"]), np.asarray(infer["time"]))
        self.prior_fn = pfn
        self.prior_spec = {
            "prior": type(pfn).__name__,
            "likelihood": infer.get("likelihood"),
            "q": infer.get("q"),
            "discount": infer.get("discount"),
        }
        if kind in (partition.LINKS_DDCRP, partition.LINKS_DDCRP_LOCAL):
            self.prior_spec.update(decay=pfn.decay.spec(), self_weight=pfn.self_weight)
        else:
            self.prior_spec.update(concentration=pfn.concentration)
        self._fixed_stats = None
        if self.beta_prior is None:
            self._fixed_stats = np.asarray(self.customer_stats(None))
        self._prepared = True

    def customer_stats(self, beta) -> jax.Array:
        """``ℓ [M, G]``: every customer's summed log-likelihood under each candidate."""
        per_step = self._lik.goal_log_prob(jnp.asarray(self._value), beta)  # [N, G]
        return jax.ops.segment_sum(per_step, jnp.asarray(self.customer), self.num_customers)

    def _stats(self, beta):
        if self._fixed_stats is not None:
            return jnp.asarray(self._fixed_stats)
        return self.customer_stats(beta)

    # -- sampling -----------------------------------------------------------------------------
    def _draw_goals(self, key, pst):
        """Every table's subgoal from ``p(g | D_k)``: candidate index per customer ``[M]``."""
        lp = jnp.asarray(self.log_prior_g)
        g = jax.random.gumbel(key, pst.table_stats.shape, pst.table_stats.dtype)
        per_table = jnp.argmax(lp + pst.table_stats + g, axis=-1)  # [T]
        return per_table[pst.labels]

    def _log_joint(self, pst, prior, beta):
        lj = partition.log_prior(self.kind, pst, prior) + jnp.sum(
            jnp.where(pst.table_sizes > 0, pst.table_log_evidence, 0.0)
        )
        if self.beta_prior is not None:
            lj = lj + self.beta_prior.log_prob(beta)
        return lj

    def _output(self, pst, goals, beta):
        out = {
            "partition": partition.canonical_labels(pst.labels, self.num_slots),
            "num_tables": jnp.sum(pst.table_sizes > 0),
            "subgoal": jnp.asarray(self.candidates)[goals],  # as a state index
        }
        if self.kind in (partition.LINKS_DDCRP, partition.LINKS_DDCRP_LOCAL):
            out["links"] = pst.links
        if self.beta_prior is not None:
            out["beta"] = beta
        return out

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        if not self._prepared:
            self.prepare(model_args, model_kwargs)
        M, T = self.num_customers, self.num_slots
        prior = jax.tree.map(jnp.asarray, self._prior)
        ev = subgoal_evidence(jnp.asarray(self.log_prior_g))

        def one(key):
            k_g, k_next = jax.random.split(key)
            dtype = jnp.asarray(self.log_prior_g).dtype
            beta = jnp.asarray(self.beta_init if self.beta_init is not None else 0.0, dtype)
            stats = self._stats(beta)
            if self.kind in (partition.LABELS_FINITE, partition.LABELS_POTTS):
                labels = jnp.arange(M, dtype=jnp.int32) % T
            else:
                labels = jnp.arange(M, dtype=jnp.int32)  # every customer alone
            pst = partition.init(labels, jnp.arange(M, dtype=jnp.int32), stats, T, ev)
            goals = self._draw_goals(k_g, pst)
            return SubgoalMCMCState(
                self._output(pst, goals, beta),
                pst,
                stats,
                self._log_joint(pst, prior, beta),
                jnp.sum(pst.table_sizes > 0),
                k_next,
            )

        return self._init_chains(rng_key, one)

    def _sample_one(self, state):
        key, k_z, k_g, k_b = jax.random.split(state.rng_key, 4)
        prior = jax.tree.map(jnp.asarray, self._prior)
        ev = subgoal_evidence(jnp.asarray(self.log_prior_g))
        beta = state.z.get("beta", jnp.asarray(0.0))
        stats = state.stats
        pst, pinfo = partition.step(self.kind, k_z, state.partition, stats, prior, ev)
        goals = self._draw_goals(k_g, pst)
        if self.beta_prior is not None:
            value = jnp.asarray(self._value)
            step_goal = goals[jnp.asarray(self.customer)]

            def log_beta(b):
                ll = self._lik.goal_log_prob(value, b)
                ll = jnp.take_along_axis(ll, step_goal[:, None], 1)[:, 0]
                return self.beta_prior.log_prob(b) + jnp.sum(ll)

            beta = slice_step_positive(k_b, beta, log_beta)
            stats = self.customer_stats(beta)  # β moved: the statistics change with it
            pst = partition.refresh(pst, stats, ev)
        return SubgoalMCMCState(
            self._output(pst, goals, beta),
            pst,
            stats,
            self._log_joint(pst, prior, beta),
            pinfo.num_tables,
            key,
        )

    def get_diagnostics_str(self, state):
        return (
            f"log joint {float(jnp.mean(state.log_joint)):.1f}, "
            f"tables {float(jnp.mean(state.num_tables)):.1f}"
        )

    # -- what goes with the posterior -----------------------------------------------------------
    def constant_data(self) -> dict[str, np.ndarray]:
        out = {
            "customer_index": self.customer,
            "observed_actions": self._value,
            "candidates": self.candidates,
            "step_state": np.asarray(self._lik.state, np.int32),
        }
        if self.sequential is not None:
            out["step_trajectory"], out["step_time"] = self.sequential
        return out

    def predictions(self, samples: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Rao-Blackwellised predictive quantities over all draws (see :func:`predict`)."""
        return predict(self, samples)


def _next_step_weights(kernel: SubgoalGibbs) -> tuple[np.ndarray, np.ndarray]:
    """ddBNIRL-T: prior link weights of a new step after each trajectory's last one.

    Returns ``w [R, 1 + N]`` (self link first, then the observed steps) and the index of
    every trajectory's last step ``[R]``.
    """
    traj, time = kernel.sequential
    fn = kernel.prior_fn
    R = int(traj.max()) + 1
    last = np.array([np.flatnonzero(traj == r)[-1] for r in range(R)])
    lag = (time[last][:, None] + 1 - time[None, :]).astype(float)
    lag = np.where(traj[None, :] == np.arange(R)[:, None], lag, np.inf)
    lw = np.asarray(fn.decay.log_weight(jnp.asarray(lag)))
    lw = np.concatenate([np.full((R, 1), np.log(fn.self_weight)), lw], axis=1)
    w = np.exp(lw - lw.max(1, keepdims=True))
    return w / w.sum(1, keepdims=True), last


def predict(kernel: SubgoalGibbs, samples: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Posterior predictive policy at every state, subgoal posteriors, and (ddBNIRL-T) the
    current intention's policy and the next-step predictive of each trajectory.

    ``expected_entropy [S]`` is ``E[H(p(· | s, g))]`` under the posterior of ``g`` -- the part
    of the predictive entropy that more data cannot remove; the predictive entropy minus it
    is the information an action at ``s`` carries about the subgoal (active learning).

    Per draw the table subgoal posterior ``p(g | D_k)`` is exact given the partition, so the
    predictions average ``Σ_g p(g | D_k) p(a | s, g)`` over draws (Rao-Blackwellised):

    * ddBNIRL-S: state ``s`` uses its own table;
    * BNIRL: a new observation joins table ``k`` w.p. ``n_k / (N + η)`` or a new table
      (subgoal from the prior) w.p. ``η / (N + η)`` -- the same mixture at every state;
    * ddBNIRL-T: ``policy`` is the next-step predictive of the last trajectory: a new step
      links back by the prior (to step ``j`` with weight ``f(lag)``, to itself with ``η``).
    """
    z = np.asarray(samples["partition"]).reshape((-1, kernel.num_customers))
    D = z.shape[0]
    betas = (
        np.asarray(samples["beta"]).reshape(-1)
        if "beta" in samples
        else np.full(D, kernel.beta_fixed)
    )
    lp = jnp.asarray(kernel.log_prior_g)
    M = kernel.num_customers
    G = lp.shape[0]
    fixed_policy = kernel._lik.policy(kernel.beta_fixed) if kernel.beta_fixed else None
    S, A = kernel._lik.scores.shape[1:]
    kind = kernel.kind
    seq = kernel.sequential is not None
    if seq:
        w_next, last = _next_step_weights(kernel)
        w_next, last = jnp.asarray(w_next), jnp.asarray(last)
    is_state_customers = not seq and kind != partition.LABELS_CRP
    eta = float(getattr(kernel.prior_fn, "concentration", 1.0))

    def body(carry, inp):
        zi, beta = inp
        stats = kernel._stats(beta)
        ts = jax.ops.segment_sum(stats, zi, M)
        post = jax.nn.softmax(lp + ts, axis=-1)  # [T, G] (empty slots: the prior)
        pol = fixed_policy if fixed_policy is not None else kernel._lik.policy(beta)
        ent_gs = -jnp.sum(pol * jnp.log(jnp.clip(pol, 1e-30)), -1)  # [G, S]
        cust_post = post[zi]  # [M, G]
        out = {"subgoal_posterior": cust_post}
        if is_state_customers:
            pi = jnp.einsum("sg,gsa->sa", cust_post, pol)
            out["expected_entropy"] = jnp.einsum("sg,gs->s", cust_post, ent_gs)
        elif seq:
            prior_g = jnp.exp(lp)
            mix_next = w_next[:, :1] * prior_g + w_next[:, 1:] @ cust_post  # [R, G]
            current = cust_post[last]  # [R, G]
            nxt = jnp.einsum("rg,gsa->rsa", mix_next, pol)
            out["next_step_policy"] = nxt
            out["current_policy"] = jnp.einsum("rg,gsa->rsa", current, pol)
            pi = nxt[-1]
            out["expected_entropy"] = mix_next[-1] @ ent_gs
        else:  # BNIRL: the CRP predictive for a new observation
            sizes = jax.ops.segment_sum(jnp.ones(M), zi, M)
            mix = (sizes @ post + eta * jnp.exp(lp)) / (M + eta)
            pi = jnp.einsum("g,gsa->sa", mix, pol)
            out["expected_entropy"] = mix @ ent_gs
        out["policy"] = pi
        sums = jax.tree.map(lambda a, b: a + b, carry[0], out)
        sq = carry[1] + pi**2
        return (sums, sq), None

    zero = {
        "subgoal_posterior": jnp.zeros((M, G)),
        "policy": jnp.zeros((S, A)),
        "expected_entropy": jnp.zeros(S),
    }
    if seq:
        R = w_next.shape[0]
        zero["next_step_policy"] = jnp.zeros((R, S, A))
        zero["current_policy"] = jnp.zeros((R, S, A))
    (sums, sq), _ = lax.scan(
        body,
        (zero, jnp.zeros((S, A))),
        (jnp.asarray(z, jnp.int32), jnp.asarray(betas, lp.dtype)),
    )
    out = {k: np.asarray(v / D) for k, v in sums.items()}
    out["policy_sd"] = np.sqrt(np.maximum(np.asarray(sq / D) - out["policy"] ** 2, 0.0))
    return out


def spec_json(kernel: SubgoalGibbs) -> str:
    return json.dumps(kernel.prior_spec, default=float)
