"""Rollouts of any swarm system under a shared policy table.

:func:`simulate` rolls a system out with ``lax.scan``; it is jit-compiled and ``vmap``-able
over Monte Carlo runs (:func:`simulate_runs` does the ``vmap`` and checks the overflow flag;
:func:`simulate_policies` and :func:`simulate_each` run one rollout per policy table).  The
system is checked against the :class:`~behaviorzoo.datasets.swarm.SwarmSystem` protocol;
nothing here asks which system it is.

Every rollout splits its key into a start key and one key per step, and each step key into
an action key and a transition key.  A system with a ``rollout`` method runs that (a faster
path with these keys); any other runs the generic path, step by step through
``system.observe`` and ``system.transition``: a deterministic table ``[O]`` is read at the
observations, a stochastic one ``[O, A]`` draws one uniform word per agent and step from the
action key and inverts the table's cumulative probabilities
(:func:`~behaviorzoo.datasets.swarm.random.draw_actions`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from ..checks import integer, is_concrete
from .base import (
    SwarmTrajectory,
    check_keep,
    check_overflow,
    check_system,
    lookup,
    policy_table,
    policy_tables,
    with_initial,
)
from .random import action_thresholds, draw_actions, random_words

__all__ = ["simulate", "simulate_each", "simulate_policies", "simulate_runs"]


def _generic_rollout(rng_key, system, table, num_steps, initial, keep):
    """The rollout of a system without a ``rollout`` method (module docstring)."""
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0) if initial is None else initial
    keep_obs = keep != "metric"
    stochastic = table.ndim == 2
    thresholds = action_thresholds(table) if stochastic else None
    obs, overflow = system.observe(state)

    def body(carry, key):
        state, obs, overflow = carry
        ka, kt = jax.random.split(key)
        if stochastic:
            actions = draw_actions(thresholds, obs, random_words(ka, obs.shape))
        else:
            actions = lookup(table, obs)
        state = system.transition(kt, state, actions)
        new_obs, flag = system.observe(state)
        out = (
            state if keep == "all" else None,
            new_obs if keep_obs else None,
            actions if keep_obs else None,
            system.metric(state),
        )
        return (state, new_obs, overflow | flag), out

    (_, _, overflow), (states, obs_t, act_t, metric_t) = lax.scan(
        body, (state, obs, overflow), jax.random.split(krun, num_steps)
    )
    return SwarmTrajectory(
        jax.tree.map(with_initial, state, states) if keep == "all" else None,
        with_initial(obs, obs_t) if keep_obs else None,
        act_t,
        with_initial(system.metric(state), metric_t),
        overflow,
    )


def _simulate(rng_key, system, table, num_steps, initial, keep="all"):
    rollout = getattr(system, "rollout", None)
    if rollout is None:
        return _generic_rollout(rng_key, system, table, num_steps, initial, keep)
    return rollout(rng_key, table, num_steps, initial, keep)


_simulate_one = jax.jit(_simulate, static_argnames=("system", "num_steps", "keep"))
#: Monte Carlo runs: one compiled program per (system, T, keep), whatever the policy values.
_simulate_many = jax.jit(
    jax.vmap(_simulate, in_axes=(0, None, None, None, None, None)),
    static_argnums=(1, 3, 5),
)
#: One rollout per policy table: the tables are an array argument, so a new set of policies of
#: the same kind and number reuses the compiled program.
_simulate_tables = jax.jit(
    jax.vmap(_simulate, in_axes=(0, None, 0, None, None, None)),
    static_argnums=(1, 3, 5),
)


def _check_initial(system, initial):
    if initial is None:
        return None
    check = getattr(system, "check_initial", None)
    return initial if check is None else check(initial)


def simulate(
    rng_key, system, policy, num_steps: int, *, initial=None, keep: str = "all"
) -> SwarmTrajectory:
    """Roll a swarm out for ``num_steps`` under a shared reactive policy table.

    Args:
      rng_key: a JAX PRNG key (may be traced: ``jax.vmap`` over keys for Monte Carlo runs).
      system: a swarm system (:class:`~behaviorzoo.datasets.swarm.SwarmSystem`).
      policy: ``[O]`` action indices or ``[O, A]`` action probabilities.
      num_steps: T ≥ 1.
      initial: optional start state (default: ``system.init``); checked by the system's
        ``check_initial`` when it has one.
      keep: what to return besides the metric: ``"all"``, ``"observations"`` (observations
        and actions, ``states`` None) or ``"metric"`` (``states``, ``observations`` and
        ``actions`` None: long runs of big swarms).

    Returns:
      a :class:`~behaviorzoo.datasets.swarm.SwarmTrajectory`.  When the result is concrete, a
      neighbour-search overflow raises a ``ValueError``; under a caller's ``vmap`` check
      ``trajectory.overflow`` with :func:`~behaviorzoo.datasets.swarm.check_overflow` (or use
      :func:`simulate_runs`).

    Example:
      >>> import jax
      >>> from behaviorzoo.datasets.swarm import ising_expert, ising_system
      >>> s = ising_system(10)
      >>> simulate(jax.random.key(1), s, ising_expert(s), 5).metric_t.shape
      (6,)
    """
    check_system(system)
    table = policy_table(system, policy)
    num_steps = integer("num_steps", num_steps, minimum=1)
    keep = check_keep(keep)
    traj = _simulate_one(rng_key, system, table, num_steps, _check_initial(system, initial), keep)
    if is_concrete(traj.overflow):
        check_overflow(traj, system)
    return traj


def simulate_runs(
    rng_key, system, policy, num_steps: int, num_runs: int, *, keep: str = "metric"
) -> SwarmTrajectory:
    """``num_runs`` independent rollouts (``vmap`` over ``jax.random.split(rng_key,
    num_runs)``); leading axis ``num_runs``.  An overflow in any rollout raises."""
    check_system(system)
    table = policy_table(system, policy)
    num_steps = integer("num_steps", num_steps, minimum=1)
    num_runs = integer("num_runs", num_runs, minimum=1)
    keys = jax.random.split(rng_key, num_runs)
    traj = _simulate_many(keys, system, table, num_steps, None, check_keep(keep))
    check_overflow(traj, system)
    return traj


def simulate_each(
    keys, system, policies, num_steps: int, *, keep: str = "metric"
) -> SwarmTrajectory:
    """One rollout per (key, policy table) pair, all ``J`` in one ``vmap``; leading axis ``J``.

    Args:
      keys: ``J`` PRNG keys (a batch of keys, or a list of them); rollout j uses ``keys[j]``.
      system: a swarm system.
      policies: a stack ``[J, O]`` of action tables or ``[J, O, A]`` of probability tables, or
        a list of ``J`` tables of either kind (mixed kinds run as probability tables: a
        deterministic table's one-hot rows draw its actions whatever the key).
      num_steps: T ≥ 1.
      keep: as for :func:`simulate` (default ``"metric"``).

    Returns:
      a :class:`~behaviorzoo.datasets.swarm.SwarmTrajectory` whose row j is what
      ``simulate(keys[j], system, policies[j], num_steps, keep=keep)`` returns.  A
      neighbour-search overflow in any rollout raises a ``ValueError``.
    """
    check_system(system)
    tables = policy_tables(system, policies)
    num_steps = integer("num_steps", num_steps, minimum=1)
    if isinstance(keys, list | tuple):
        keys = jnp.stack(list(keys))
    if keys.shape[0] != tables.shape[0]:
        raise ValueError(
            f"keys: expected one key per policy table ({tables.shape[0]}), got {keys.shape[0]}"
        )
    traj = _simulate_tables(keys, system, tables, num_steps, None, check_keep(keep))
    check_overflow(traj, system)
    return traj


def simulate_policies(
    rng_key, system, policies, num_steps: int, *, keep: str = "metric"
) -> SwarmTrajectory:
    """One rollout per policy table, all ``J`` in one ``vmap``: :func:`simulate_each` with
    the keys ``jax.random.split(rng_key, J)``; leading axis ``J``.

    Example:
      >>> import jax
      >>> from behaviorzoo.datasets.swarm import random_policy, vicsek_expert, vicsek_system
      >>> s = vicsek_system(40)
      >>> traj = simulate_policies(jax.random.key(0), s, [vicsek_expert(s), random_policy(s)], 5)
      >>> traj.metric_t.shape
      (2, 6)
    """
    check_system(system)
    tables = policy_tables(system, policies)
    num_steps = integer("num_steps", num_steps, minimum=1)
    keys = jax.random.split(rng_key, tables.shape[0])
    traj = _simulate_tables(keys, system, tables, num_steps, None, check_keep(keep))
    check_overflow(traj, system)
    return traj
