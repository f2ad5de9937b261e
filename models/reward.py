"""Bayesian inverse reinforcement learning with a linear reward and a Boltzmann expert.

Ramachandran & Amir, "Bayesian inverse reinforcement learning" (IJCAI 2007), with the
maximum-entropy (soft) planner of Ziebart et al. (2008) in place of the optimal one:

    w ~ p(w)                                       (default N(0, I_F))
    R(s, a) = Σ_f φ_f(s, a) w_f                    (features [S, F] or [S, A, F])
    Q = soft value iteration of R                  (discount γ, temperature τ)
    a_t | s_t ~ Categorical(logits = β Q(s_t, ·))

(thesis ch. 2: ``V(s) = τ logsumexp_a(Q(s, a)/τ)``.)  ``β = 1/τ`` makes the
expert the soft-optimal policy of the planner itself; ``β`` may also carry a prior.

When a step's action is not observed (state-only demonstrations, or ``MISSING_ACTION``), the
action is summed out exactly: the step contributes the next-state probability

    p(s_{t+1} | s_t) = Σ_a π(a | s_t) T(s_{t+1} | s_t, a),   π = softmax(β Q),

which is as differentiable in ``w`` as the action likelihood (a ``logsumexp`` of
``log π + log T``).  A step with an observed action contributes ``π(a_t | s_t)``; its
transition factor ``T(s_{t+1} | s_t, a_t)`` does not depend on ``w`` and is left out, as is the
start state.  Padding (``mask``) contributes nothing.  The observed site ``"trajectories"``
(:class:`~.distributions.PolicyTrajectories`) adds each trajectory's steps: one pointwise term
per trajectory, the unit a leave-one-out estimate leaves out.

The planner is :func:`behaviorzoo.inference.planning.soft_bellman_fixed_point`, differentiated
implicitly at the fixed point by default, so gradient-based samplers (NUTS) pay about one extra
solve per gradient.  The model has no collapsed site: ``fit`` runs NUTS on it.

The model *returns* ``{"policy": π [S, A], "reward": R [S] or [S, A], "constant": {...}}``
(ignored by MCMC): predictions re-run it at posterior draws and read the policy and reward.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import Distribution

from behaviorzoo.datasets.checks import in_interval, positive_parameter, real
from behaviorzoo.datasets.core import MDP, MISSING_ACTION, Trajectories
from behaviorzoo.inference import planning

from . import priors
from .distributions import PolicyTrajectories, finite_move_log_prob

__all__ = ["FEATURE_SETS", "boltzmann_irl_model", "check_features", "one_hot_state_features"]

#: Default rationality: the soft-optimal expert of the planner at temperature 1.
DEFAULT_BETA = 1.0


def one_hot_state_features(num_states: int) -> np.ndarray:
    """``[S, S]`` identity features: one free reward per state (``R = w``)."""
    if isinstance(num_states, bool) or int(num_states) < 1:
        raise ValueError(f"num_states: expected an integer >= 1, got {num_states!r}")
    return np.eye(int(num_states))


#: Named feature sets (what the command line can pass as ``--set features=NAME``).
FEATURE_SETS = ("one-hot", "coords")


def check_features(features, mdp: MDP) -> np.ndarray:
    """``features`` as a finite ``[S, F]`` or ``[S, A, F]`` array.

    ``None`` or ``"one-hot"``: one-hot state features; ``"coords"``: the state coordinates
    ``mdp.coords [S, d]`` (a reward linear in position).
    """
    S, A = mdp.num_states, mdp.num_actions
    if features is None or (isinstance(features, str) and features == "one-hot"):
        return one_hot_state_features(S)
    if isinstance(features, str):
        if features != "coords":
            raise ValueError(
                f"features: expected an array [S, F] or [S, A, F] or one of {FEATURE_SETS}, "
                f"got {features!r}"
            )
        if mdp.coords is None:
            raise ValueError("features: 'coords' needs an MDP with coords")
        return np.asarray(mdp.coords, dtype=float)
    if isinstance(features, jax.core.Tracer):
        raise ValueError("features: expected a concrete array, got one traced under JAX")
    try:
        phi = np.asarray(features, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"features: expected a numeric array [S, F] or [S, A, F] ({err})") from err
    if phi.ndim == 2:
        ok = phi.shape[0] == S and phi.shape[1] >= 1
    elif phi.ndim == 3:
        ok = phi.shape[:2] == (S, A) and phi.shape[2] >= 1
    else:
        ok = False
    if not ok:
        raise ValueError(
            f"features: expected shape [{S}, F] (state features) or [{S}, {A}, F] "
            f"(state-action features) with F >= 1, got {phi.shape}"
        )
    if not np.all(np.isfinite(phi)):
        bad = np.argwhere(~np.isfinite(phi))[0]
        raise ValueError(
            f"features: expected finite values, found {phi[tuple(bad)]} at index "
            f"{tuple(bad.tolist())} ({int((~np.isfinite(phi)).sum())} such entries)"
        )
    return phi


def _weight_prior(weight_prior, num_features: int) -> Distribution:
    if weight_prior is None:
        return dist.Normal(0.0, 1.0).expand([num_features]).to_event(1)
    if not isinstance(weight_prior, Distribution):
        raise ValueError(
            "weight_prior: expected a numpyro distribution over the F weights (e.g. "
            f"dist.Normal(0, 2).expand([F]).to_event(1)), got {type(weight_prior).__name__}"
        )
    if weight_prior.event_shape == () and weight_prior.batch_shape == (num_features,):
        weight_prior = weight_prior.to_event(1)
    if weight_prior.batch_shape != () or weight_prior.event_shape != (num_features,):
        raise ValueError(
            f"weight_prior: expected a distribution with event shape ({num_features},) (one "
            f"weight per feature), got batch shape {weight_prior.batch_shape} and event shape "
            f"{weight_prior.event_shape}"
        )
    return weight_prior


def _check_demos(demos, mdp) -> None:
    if not isinstance(demos, Trajectories):
        raise ValueError(f"demos: expected a Trajectories object, got {type(demos).__name__}")
    if not isinstance(mdp, MDP):
        raise ValueError(
            f"mdp: expected a finite MDP (behaviorzoo.datasets.MDP), got {type(mdp).__name__}"
        )
    demos.validate_for(mdp)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((demos, mdp))):
        return
    # The moves of state-only steps are scored (Σ_a π(a|s) T(s'|s, a)): an impossible one is an
    # error; a move that contradicts an observed action is not scored (only π(a|s) is): a warning.
    demos.check_transitions(mdp, scored="state-only")


class _Steps(NamedTuple):
    """Every ``(trajectory, t)`` cell, flattened ``[N·T]``, with what it contributes."""

    state: jax.Array  # s_t
    action: jax.Array  # a_t (0 where not observed)
    next_state: jax.Array  # s_{t+1} (0 where none)
    with_action: jax.Array  # the step contributes π(a_t | s_t)
    transition: jax.Array  # the step contributes Σ_a π(a | s_t) T(s_{t+1} | s_t, a)


def _steps(demos: Trajectories) -> _Steps:
    """Masks instead of index lists: the same shapes for every dataset of one size (the model
    may be traced with the data as arguments, ``jit_model_args``)."""
    mask = jnp.asarray(demos.mask, bool)
    states = jnp.asarray(demos.states, jnp.int32)
    if demos.actions is None:
        actions = jnp.full(states.shape, MISSING_ACTION, jnp.int32)
    else:
        actions = jnp.asarray(demos.actions, jnp.int32)
    with_action = mask & (actions != MISSING_ACTION)
    has_next = jnp.concatenate([mask[:, 1:], jnp.zeros_like(mask[:, :1])], axis=1)
    next_state = jnp.concatenate([states[:, 1:], jnp.zeros_like(states[:, :1])], axis=1)
    return _Steps(
        states.ravel(),
        jnp.where(with_action, actions, 0).ravel(),
        jnp.where(has_next, next_state, 0).ravel(),
        with_action.ravel(),
        (mask & has_next & ~with_action).ravel(),
    )


def boltzmann_irl_model(
    demos: Trajectories,
    *,
    mdp: MDP,
    features=None,
    weight_prior: Distribution | None = None,
    beta=DEFAULT_BETA,
    discount: float = 0.9,
    temperature: float = 1.0,
    gradient: str = "implicit",
):
    """Bayesian IRL: a prior on reward weights, soft value iteration, a Boltzmann expert.

    Args:
      demos: trajectories of ``mdp``: state-action, state-only, or mixed (``MISSING_ACTION``
        steps have their action summed out through the next state).
      mdp: the finite MDP (dense or sparse).
      features: ``[S, F]`` state features or ``[S, A, F]`` state-action features; the reward is
        ``R = features @ w``.  Default (``None`` or ``"one-hot"``): one-hot state features
        (``F = S``); ``"coords"``: the state coordinates of ``mdp``.
      weight_prior: a distribution with event shape ``(F,)`` (default ``N(0, I)``).
      beta: the rationality ``β > 0`` of ``π ∝ exp(β Q)``, or a scalar prior on ``(0, ∞)``
        (then sampled with ``w``).
      discount: ``γ ∈ [0, 1)``.
      temperature: ``τ > 0`` of the soft planner.
      gradient: ``"implicit"`` (default) or ``"unrolled"``, passed to the planner.

    Returns:
      ``{"policy": [S, A], "reward": [S] or [S, A], "constant": {"features": ...}}`` at the
      sampled values (MCMC ignores it; predictions use it).

    Example:
      >>> # idata = fit(boltzmann_irl_model, demos, mdp=mdp, features=phi)
      >>> # policy = predictive_policy(idata)   # posterior-mean Boltzmann policy [S, A]
    """
    _check_demos(demos, mdp)
    phi = check_features(features, mdp)
    prior_w = _weight_prior(weight_prior, phi.shape[-1])
    if not priors.check_parameter_prior("beta", beta):
        positive_parameter("beta", beta)
    discount = in_interval("discount", discount, 0.0, 1.0, closed_high=False)
    temperature = real("temperature", temperature, positive=True)
    if gradient not in planning.GRADIENTS:
        raise ValueError(f"gradient: expected one of {planning.GRADIENTS}, got {gradient!r}")

    w = numpyro.sample("w", prior_w)
    b = numpyro.sample("beta", beta) if isinstance(beta, Distribution) else beta
    reward = jnp.asarray(phi, w.dtype) @ w  # [S] or [S, A]
    _, q = planning.soft_bellman_fixed_point(
        mdp, reward, discount, temperature=temperature, gradient=gradient
    )
    log_pi = jax.nn.log_softmax(b * q, axis=-1)  # [S, A]
    steps = _steps(demos)
    N, T = demos.states.shape[:2]
    traj, time = jnp.meshgrid(jnp.arange(N), jnp.arange(T), indexing="ij")
    # One term per trajectory: log π(a_t|s_t) where the action is observed (the move is not
    # scored), log Σ_a π(a|s_t) T(s_{t+1}|s_t, a) where it is missing and a successor exists.
    with numpyro.plate("trajectory", N):
        numpyro.sample(
            "trajectories",
            PolicyTrajectories(
                None,
                finite_move_log_prob(mdp, steps.state),
                log_rows=log_pi[steps.state],
                score_observed_moves=False,
                observed=steps.with_action,
                observed_action=steps.action,
                latent=steps.transition,
                has_next=steps.transition,
                trajectory=traj.ravel(),
                time=time.ravel(),
                grid_shape=(N, T),
                support=dist.constraints.integer_interval(0, mdp.num_states - 1),
            ),
            obs=steps.next_state.reshape(N, T),
            infer={"event_dims": ["time"]},
        )
    return {"policy": jnp.exp(log_pi), "reward": reward, "constant": {"features": phi}}
