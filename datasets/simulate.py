"""Demonstration simulators: roll out a stochastic policy in a finite MDP or a continuous model."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .core import MDP, Trajectories
from .environments import GaussianMotion


def _policy_probs_fn(policy, num_actions: int) -> Callable:
    if callable(policy):
        return policy
    probs = jnp.asarray(policy)
    if probs.ndim != 2 or probs.shape[1] != num_actions:
        raise ValueError(
            f"policy: expected an array [S, {num_actions}] or a callable, got shape {probs.shape}"
        )
    p = np.asarray(probs)
    if np.any(p < 0) or np.any(np.abs(p.sum(-1) - 1) > 1e-5):
        raise ValueError("policy: expected rows of non-negative probabilities that sum to 1")
    return lambda s: probs[s]


def _sample_next_finite(mdp: MDP, rng_key, state, action):
    if mdp.is_sparse:
        k = jax.random.categorical(rng_key, jnp.log(mdp.probs[state, action]))
        return mdp.successors[state, action, k]
    return jax.random.categorical(rng_key, jnp.log(mdp.transitions[state, action])).astype(
        jnp.int32
    )


def sample_trajectories(
    rng_key: jax.Array,
    mdp: MDP | GaussianMotion,
    policy,
    num_trajectories: int,
    length: int,
    initial=None,
) -> Trajectories:
    """Roll out ``policy`` for ``num_trajectories`` trajectories of ``length`` states.

    ``p(s, a) = p(s_1) Π_t π(a_t | s_t) T(s_{t+1} | s_t, a_t)``; the action of every step is
    recorded (``a_T`` included), so a dataset with latent actions is
    ``demos.replace(actions=None)``.

    Args:
      rng_key: JAX PRNG key.
      mdp: a finite :class:`MDP` or a continuous :class:`GaussianMotion` model.
      policy: ``[S, A]`` probabilities (finite), or a callable mapping states to ``[..., A]``
        probabilities.
      num_trajectories, length: output sizes ``N``, ``T``.
      initial: start distribution ``[S]`` (finite; default ``mdp.initial``), or explicit start
        states ``[N]`` (finite) / ``[N, d]`` (continuous; default uniform in the start box).

    Returns:
      :class:`Trajectories` with ``states [N, T]`` (or ``[N, T, d]``) and ``actions [N, T]``.

    Example:
      >>> import jax
      >>> from behaviorzoo.datasets import gridworld
      >>> mdp = gridworld(3, 3)
      >>> demos = sample_trajectories(jax.random.PRNGKey(0), mdp, jnp.full((9, 4), 0.25), 2, 5)
      >>> demos.states.shape
      (2, 5)
    """
    if int(num_trajectories) < 1 or int(length) < 1:
        raise ValueError(
            f"num_trajectories, length: expected >= 1, got {num_trajectories}, {length}"
        )
    N, T = int(num_trajectories), int(length)
    k_init, k_roll = jax.random.split(rng_key)
    probs_fn = _policy_probs_fn(policy, mdp.num_actions)
    if isinstance(mdp, GaussianMotion):
        if initial is None:
            s0 = mdp.sample_initial(k_init, N)
        else:
            s0 = jnp.asarray(initial, mdp.directions.dtype)
            if s0.shape != (N, mdp.dim):
                raise ValueError(f"initial: expected shape [{N}, {mdp.dim}], got {s0.shape}")

        def next_fn(key, s, a):
            return mdp.sample_next(key, s, a)
    else:
        if initial is None:
            s0 = jax.random.categorical(k_init, jnp.log(mdp.initial), shape=(N,)).astype(jnp.int32)
        else:
            init = jnp.asarray(initial)
            if init.shape == (mdp.num_states,) and jnp.issubdtype(init.dtype, jnp.floating):
                s0 = jax.random.categorical(k_init, jnp.log(init), shape=(N,)).astype(jnp.int32)
            elif init.shape == (N,):
                s0 = init.astype(jnp.int32)
                if int(s0.min()) < 0 or int(s0.max()) >= mdp.num_states:
                    raise ValueError(f"initial: expected states in [0, {mdp.num_states})")
            else:
                raise ValueError(
                    f"initial: expected a distribution [{mdp.num_states}] or start states [{N}], "
                    f"got shape {init.shape}"
                )

        def next_fn(key, s, a):
            return _sample_next_finite(mdp, key, s, a)

    def one(key, s_start):
        def body(s, key_t):
            k_a, k_s = jax.random.split(key_t)
            a = jax.random.categorical(k_a, jnp.log(probs_fn(s)))
            return next_fn(k_s, s, a), (s, a)

        _, (states, actions) = jax.lax.scan(body, s_start, jax.random.split(key, T))
        return states, actions

    states, actions = jax.jit(jax.vmap(one))(jax.random.split(k_roll, N), s0)
    return Trajectories(states=np.asarray(states), actions=np.asarray(actions))
