"""Collapsed Gibbs sampling of latent actions under Dirichlet-categorical policies.

Pure ``init`` / ``step(rng_key, state, problem) -> (state, info)`` functions on NamedTuples,
in the style of blackjax.  The problem is stated by arrays only (no model, no MDP):

* ``parent_index [N]``: which Dirichlet row (a state in the static model, a table in the
  clustering models) the action of step ``n`` is drawn from;
* ``log_lik [N, A]``: the log-likelihood of everything that depends on ``a_n`` other than
  the policy, e.g. ``log T(s_{n+1} | s_n, a)``;
* ``latent [N]``: which steps are resampled; the others keep their (observed) action;
* ``counted [N]``: which steps' actions count towards the Dirichlet statistics;
* ``concentration [P, A]``: the Dirichlet parameters ``α`` of each row.

With ``φ_{p,a}`` the number of counted steps of row ``p`` taking action ``a``, the collapsed
conditional (thesis §4.1, eq. for the static model) is

    p(a_n = a | a_{-n}, s) ∝ exp(log_lik[n, a]) · (φ^{-n}_{p(n), a} + α_{p(n), a}),

and the collapsed log joint is
``Σ_p [log B(α_p + φ_p) − log B(α_p)] + Σ_n counted_n · log_lik[n, a_n]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .partition import dirichlet_multinomial_evidence


class ActionProblem(NamedTuple):
    parent_index: jax.Array  # [N] int
    log_lik: jax.Array  # [N, A]
    latent: jax.Array  # [N] bool
    counted: jax.Array  # [N] bool
    concentration: jax.Array  # [P, A]


class ActionGibbsState(NamedTuple):
    actions: jax.Array  # [N] int32: latent steps sampled, observed ones fixed
    counts: jax.Array  # [P, A] Dirichlet statistics φ
    log_joint: jax.Array  # scalar collapsed log joint


class ActionGibbsInfo(NamedTuple):
    num_changed: jax.Array  # latent actions that changed in the sweep


def action_counts(problem: ActionProblem, actions: jax.Array) -> jax.Array:
    """``φ [P, A]``: counted actions per Dirichlet row."""
    P, A = problem.concentration.shape
    onehot = jax.nn.one_hot(actions, A, dtype=problem.concentration.dtype)
    weights = onehot * problem.counted[:, None]
    return jax.ops.segment_sum(weights, problem.parent_index, P)


def log_dirichlet_multinomial(counts: jax.Array, concentration: jax.Array) -> jax.Array:
    """``Σ_p [log B(α_p + φ_p) − log B(α_p)]``, ``B(x) = Π Γ(x_a) / Γ(Σ x_a)``."""
    return jnp.sum(
        jax.vmap(lambda c, n: dirichlet_multinomial_evidence(c)(n))(concentration, counts)
    )


def collapsed_log_joint(problem: ActionProblem, actions: jax.Array) -> jax.Array:
    counts = action_counts(problem, actions)
    chosen = jnp.take_along_axis(problem.log_lik, actions[:, None], axis=1)[:, 0]
    lik = jnp.sum(jnp.where(problem.counted, chosen, 0.0))
    return log_dirichlet_multinomial(counts, problem.concentration) + lik


def init(problem: ActionProblem, actions: jax.Array) -> ActionGibbsState:
    """State from a full action vector ``[N]`` (observed entries must hold the observations)."""
    actions = jnp.asarray(actions, jnp.int32)
    return ActionGibbsState(
        actions,
        action_counts(problem, actions),
        collapsed_log_joint(problem, actions),
    )


def initial_actions(rng_key: jax.Array, problem: ActionProblem, observed: jax.Array) -> jax.Array:
    """Latent actions drawn from their normalised likelihood; others set to ``observed``."""
    drawn = jax.random.categorical(rng_key, problem.log_lik, axis=-1)
    return jnp.where(problem.latent, drawn, observed).astype(jnp.int32)


def step(
    rng_key: jax.Array, state: ActionGibbsState, problem: ActionProblem, *, with_log_joint=True
) -> tuple[ActionGibbsState, ActionGibbsInfo]:
    """One systematic-scan sweep over all steps (each latent action resampled once).

    ``with_log_joint=False`` skips the collapsed log joint (the partition kernel computes
    its own); the state's ``log_joint`` is then left as it came.
    """
    gumbel = jax.random.gumbel(rng_key, problem.log_lik.shape, problem.log_lik.dtype)

    def update(counts, inputs):
        parent, log_lik, latent, a_old, g = inputs
        # Remove the step's own count (latent steps are always counted when informative).
        w = latent.astype(counts.dtype)
        counts = counts.at[parent, a_old].add(-w)
        logits = log_lik + jnp.log(counts[parent] + problem.concentration[parent])
        a_new = jnp.where(latent, jnp.argmax(logits + g), a_old).astype(jnp.int32)
        counts = counts.at[parent, a_new].add(w)
        return counts, a_new

    counts, actions = lax.scan(
        update,
        state.counts,
        (problem.parent_index, problem.log_lik, problem.latent, state.actions, gumbel),
    )
    log_joint = collapsed_log_joint(problem, actions) if with_log_joint else state.log_joint
    new = ActionGibbsState(actions, counts, log_joint)
    return new, ActionGibbsInfo(jnp.sum(actions != state.actions))


def posterior_mean_policy(counts: jax.Array, concentration: jax.Array) -> jax.Array:
    """``E[θ_p | a] = (φ_p + α_p) / Σ_a (φ_{p,a} + α_{p,a})``, ``[P, A]``."""
    post = counts + concentration
    return post / jnp.sum(post, -1, keepdims=True)
