"""Collapsed components: the likelihood of one table with its parameters integrated out.

A component is the second half of "a partition prior over customers + a component whose
parameters integrate out in closed form" (the README's Architecture section).  It states, as
pure functions of its problem ``data`` (a dict of arrays) and its scalar ``params``:

* ``customer_stats(data, params, latent, num_customers) -> [M, D]``: additive statistics;
* ``log_evidence_fn(data, params)``: ``E(table_stats [..., D]) -> [...]``;
* ``init_latent`` / ``update_latent``: a block for latent variables outside the partition
  (the unobserved actions of Part I; none for the subgoal models);
* ``log_likelihood(data, params, latent)``: what the table evidences leave out (constant in
  the partition, e.g. ``log T(s' | s, a)`` of the chosen actions);
* ``draw_tables(rng_key, data, params, table_stats) -> [T, ...]``: per-table parameters drawn
  from their exact conditional given the partition and the latent values (each table's
  subgoal; each table's policy), the values a model's per-table site takes at that draw;
* ``table_site``: the name of that per-table site in the model (the kernel reports the draws
  under it, indexed as the model indexes its tables), or None;
* ``outputs(data, labels, latent, table_draws) -> dict``: the draws reported to the user;
* ``latent_blocks`` / ``table_blocks``: names of those blocks (``CollapsedSpec.blocks``).

Parameters live in ``params`` under ``self.param_name``; a sampler moves them by slice steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import actions as _actions
from .partition import dirichlet_multinomial_evidence

#: Latent-action sweeps per iteration of the Part I kernels (see :class:`DirichletCategorical`).
LATENT_SWEEPS = 10


class DirichletCategorical:
    """Part I: a table is a Dirichlet policy ``θ ~ Dir(α c)`` over ``A`` actions; its
    customers' (latent or observed) actions are integrated out to the Dirichlet-multinomial
    ``log B(α c + n) − log B(α c)`` of the table's action counts ``n [A]``.

    ``data``: ``customer [N]`` (the customer of every step), ``log_lik [N, A]`` (everything
    else that depends on ``a_n``, e.g. ``log T(s_{n+1} | s_n, a)``), ``latent [N]``,
    ``counted [N]``, ``observed_actions [N]``, ``concentration [A]`` (the base vector ``c``);
    ``params[param_name]`` is the scalar ``α``.  Latent actions are resampled by
    ``latent_sweeps`` collapsed sweeps of :mod:`.actions` per iteration, with every step's row
    set to its customer's table.

    Why several sweeps: on the demo's data (circular grid, 900 latent actions, ddCRP) the
    latent actions, not the partition, limit the mixing of the log joint -- one action sweep
    costs about a tenth of a dense link sweep, and three of them per iteration more than
    double the log joint's effective sample size per second, while extra partition sweeps do
    not help (``benchmarks/gibbs.py``, "mixing").
    """

    latent_blocks = ("latent actions",)
    table_blocks = ("table policies",)

    def __init__(
        self,
        param_name: str = "alpha",
        action_site: str = "actions",
        latent_sweeps: int = LATENT_SWEEPS,
        table_site: str | None = None,
    ):
        if isinstance(latent_sweeps, bool) or not isinstance(latent_sweeps, int):
            raise ValueError(f"latent_sweeps: expected an integer >= 1, got {latent_sweeps!r}")
        if latent_sweeps < 1:
            raise ValueError(f"latent_sweeps: expected an integer >= 1, got {latent_sweeps}")
        self.param_name = param_name
        self.action_site = action_site
        self.latent_sweeps = latent_sweeps
        self.table_site = table_site
        self.latent_blocks = (f"latent actions ({latent_sweeps} sweeps)",)

    def _concentration(self, data, params):
        return params[self.param_name] * data["concentration"]

    def _problem(self, data, params, parent_index, num_rows):
        conc = self._concentration(data, params)
        return _actions.ActionProblem(
            parent_index=parent_index,
            log_lik=data["log_lik"],
            latent=data["latent"],
            counted=data["counted"],
            concentration=jnp.broadcast_to(conc, (num_rows, conc.shape[-1])),
        )

    def customer_stats(self, data, params, latent, num_customers):
        problem = self._problem(data, params, data["customer"], num_customers)
        return _actions.action_counts(problem, latent)

    def log_evidence_fn(self, data, params):
        # A table holds at most every counted step: the evidence is read from a table of
        # log-gamma values (exact for the whole-number counts of Part I).
        max_count = data["log_lik"].shape[0]
        return dirichlet_multinomial_evidence(self._concentration(data, params), max_count)

    def init_latent(self, rng_key, data, params):
        problem = self._problem(data, params, data["customer"], 1)
        return _actions.initial_actions(rng_key, problem, data["observed_actions"])

    def update_latent(self, rng_key, data, params, labels, latent):
        problem = self._problem(data, params, labels[data["customer"]], labels.shape[0])
        state = _actions.ActionGibbsState(latent, _actions.action_counts(problem, latent), 0.0)

        def sweep(st, key):
            return _actions.step(key, st, problem, with_log_joint=False)[0], None

        keys = jax.random.split(rng_key, self.latent_sweeps)
        new, _ = jax.lax.scan(sweep, state, keys)
        return new.actions, jnp.sum(new.actions != latent).astype(jnp.int32)

    def log_likelihood(self, data, params, latent):
        chosen = jnp.take_along_axis(data["log_lik"], latent[:, None], axis=1)[:, 0]
        return jnp.sum(jnp.where(data["counted"], chosen, 0.0))

    def draw_tables(self, rng_key, data, params, table_stats):
        """Every table's policy from its exact conditional ``θ_k ~ Dir(α c + n_k)`` (the
        prior ``Dir(α c)`` at an empty table): ``[T, A]``."""
        conc = self._concentration(data, params) + table_stats
        return jax.random.dirichlet(rng_key, conc).astype(table_stats.dtype)

    def outputs(self, data, labels, latent, table_draws):
        return {self.action_site: latent}


def subgoal_log_lik(scores, beta, state, action) -> jax.Array:
    """``log p(a_n | s_n, g) = log softmax(β · score_g(s_n, ·))[a_n]`` for every step and every
    candidate subgoal: ``scores [G, S, A]``, ``state``/``action [N]`` -> ``[N, G]``."""
    per_goal = jax.nn.log_softmax(beta * scores[:, state], axis=-1)  # [G, N, A]
    return jnp.take_along_axis(per_goal, jnp.asarray(action)[None, :, None], -1)[..., 0].T


class LogSumExpEvidence:
    """``E(ℓ) = logsumexp_g(log p(g) + ℓ(g))`` for table statistics ``ℓ [..., G]``, with
    merges by rows for the dense ddCRP link sweep (:mod:`.partition`).

    ``rows(ℓ)`` keeps every table as ``(P = exp(ℓ − m), m = max_g ℓ)``; the merged evidences
    of customer ``i``'s table ``x`` with every slot are then one matrix-vector product,
    ``E(ℓ_t + x) = m_t + m_x + log Σ_g P_tg · exp(log p(g) + x_g − m_x)``: ``T G``
    multiply-adds instead of ``T G`` exponentials.  A term below the floating-point range
    underflows to 0 (a merge with probability below ~1e-38 relative to the others is then
    never proposed: exact to float32 resolution); the sweep evaluates the chosen merge
    directly, so the table evidences it keeps are exact.
    """

    def __init__(self, log_prior_g):
        self.log_prior_g = log_prior_g

    def __call__(self, stats):
        return jax.nn.logsumexp(self.log_prior_g + stats, axis=-1)

    @staticmethod
    def _shift(v):
        m = jnp.max(v, axis=-1)
        return jnp.where(jnp.isfinite(m), m, 0.0)

    def rows(self, stats):
        m = self._shift(stats)
        return jnp.exp(stats - m[..., None]), m

    def merge_all(self, rows, x):
        p, m = rows
        a = self.log_prior_g + x
        ma = self._shift(a)
        return jnp.log(p @ jnp.exp(a - ma)) + m + ma


class SubgoalEvidence:
    """Part II: a table pursues one subgoal ``g ~ p(g)`` among ``G`` candidates; integrated out,
    its evidence is ``logsumexp_g(log p(g) + ℓ(g))`` with ``ℓ(g) = Σ_members log p(a | s, g)``.

    ``data``: ``scores [G, S, A]``, ``state``/``action``/``customer [N]``, ``log_prior_g [G]``,
    ``candidates [G]`` (the state of every candidate); ``params[param_name]`` is ``β``.
    ``draw_tables`` draws every table's subgoal from ``p(g | D_k) ∝ p(g) exp(ℓ_k(g))``.
    """

    latent_blocks = ()
    table_blocks = ("table subgoals",)

    def __init__(self, param_name: str = "beta", table_site: str | None = None):
        self.param_name = param_name
        self.table_site = table_site

    def step_log_lik(self, data, params):
        return subgoal_log_lik(
            data["scores"], params[self.param_name], data["state"], data["action"]
        )

    def customer_stats(self, data, params, latent, num_customers):
        return jax.ops.segment_sum(self.step_log_lik(data, params), data["customer"], num_customers)

    def log_evidence_fn(self, data, params):
        return LogSumExpEvidence(data["log_prior_g"])

    def init_latent(self, rng_key, data, params):
        return jnp.zeros((0,), jnp.int32)

    def update_latent(self, rng_key, data, params, labels, latent):
        return latent, jnp.asarray(0)

    def log_likelihood(self, data, params, latent):
        return jnp.zeros((), data["log_prior_g"].dtype)

    def draw_tables(self, rng_key, data, params, table_stats):
        g = jax.random.gumbel(rng_key, table_stats.shape, table_stats.dtype)
        return jnp.argmax(data["log_prior_g"] + table_stats + g, axis=-1).astype(jnp.int32)

    def outputs(self, data, labels, latent, table_draws):
        return {"subgoal": data["candidates"][table_draws[labels]]}  # as a state index
