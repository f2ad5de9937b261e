"""Learning in swarms (Šošić et al., AAMAS 2017; thesis Part III): the policy update, rollouts
and successor features.

Algorithms only (jax/numpy/scipy).  A *system* is any object with the part of the swarm
protocol of :mod:`behaviorzoo.datasets.swarm` that learning needs -- ``num_agents``,
``num_observations``, ``num_actions``, ``init(key)``, ``observe(state) -> (obs [N],
overflow)``, ``transition(key, state, actions)`` -- hashable, so it is a static ``jit``
argument; an object without them is refused with the names of what it lacks
(:func:`check_learning_system`).  Rewards live on the local observation, ``R(o) = wᵀφ(o)``
with one-hot features φ, so a reward is a vector ``w [O]``.  The max-margin IRL loop built
on these is :mod:`behaviorzoo.inference.swarm_irl`.

**Heterogeneous Q-learning** (:func:`heterogeneous_q_learning`).  One shared table ``Q(o, a)``.
At iteration k = 0…K−1 (one system step each) with ``c_k = (1 − k/K)²``, the first
``⌊f₀ c_k N⌋`` agents of a random ranking explore (uniform random actions) and the others act
greedily (``argmax_a Q(o, a)``, ties broken at random); the ranking is drawn once, so explorers
keep their role across consecutive steps and leave the set as it shrinks (``redraw=True``: a new
ranking every step, the ablation).  The system steps once and all N transitions
``(o_n, a_n, R(o_n), o'_n)`` update Q one after another (``lax.scan``)::

    Q(o, a) ← (1 − α_k) Q(o, a) + α_k (R(o) + γ max_a' Q(o', a')),   α_k = α₀ c_k.

**Feature expectations** (:func:`feature_expectations`).  Swarm estimator
``μ̂ = (1/N) Σ_n Σ_t γ^t φ(o_{n,t})``; single-agent estimator ``Σ_t γ^t φ(o_{1,t})``.

**Successor features** (:func:`successor_features`), for the Bayesian reward posterior of
:mod:`behaviorzoo.models.swarm`: ``ψ(o, a) = φ(o) + γ Σ_o' P(o'|o, a) ψ_E(o')`` with
``ψ_E = (I − γ P_E)⁻¹ Φ`` under the expert's policy, the transition frequencies ``P(o'|o, a)``
counted in one swarm run in which a few agents try random actions among expert neighbours; then
``Q_w(o, a) = wᵀψ(o, a)``.  The posterior's data enter through the action counts ``n(o, a)`` of
a demonstration (:func:`action_counts`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from behaviorzoo.datasets.checks import in_interval, integer, policy_table

__all__ = [
    "QLearningResult",
    "action_counts",
    "check_learning_system",
    "feature_expectations",
    "greedy_policy",
    "heterogeneous_q_learning",
    "rollout_observations",
    "successor_features",
]


class QLearningResult(NamedTuple):
    """Result of :func:`heterogeneous_q_learning`.

    Attributes:
      q: ``[O, A]`` the shared Q table.
      policy: ``[O]`` int32, greedy in ``q`` (ties broken at random).
      visits: ``[O, A]`` int32, how often each pair was updated.
      num_explorers_t: ``[K]`` explorers at each iteration.
      explorer_t: ``[K, N]`` bool, who explored at each iteration.
      overflow: bool, a cell list overflowed (the run is then invalid).
    """

    q: jax.Array
    policy: jax.Array
    visits: jax.Array
    num_explorers_t: jax.Array
    explorer_t: jax.Array
    overflow: jax.Array


#: What the learners use of a swarm system (the rest of the protocol they do not need).
_LEARNING_MEMBERS = ("num_agents", "num_observations", "num_actions", "init", "observe",
                     "transition")  # fmt: skip


def check_learning_system(system):
    """``system`` if it has what the learners use of a swarm system (the members above) and
    is hashable, else a ``ValueError`` naming what it lacks."""
    missing = [m for m in _LEARNING_MEMBERS if not hasattr(system, m)]
    if missing:
        raise ValueError(
            f"system: expected a swarm system (num_agents, num_observations, num_actions, "
            f"init, observe, transition), got {type(system).__name__}, which lacks "
            + ", ".join(missing)
        )
    try:
        hash(system)
    except TypeError as err:
        raise ValueError(
            f"system: expected a hashable (frozen) system, a static jit argument; "
            f"{type(system).__name__} is not hashable"
        ) from err
    return system


def _check_reward(system, reward):
    r = np.asarray(reward, dtype=float)
    if r.shape != (system.num_observations,):
        raise ValueError(
            f"reward: expected shape ({system.num_observations},) (one value per observation), "
            f"got {r.shape}"
        )
    if not np.all(np.isfinite(r)):
        raise ValueError("reward: expected finite values")
    return jnp.asarray(r)


def _random_argmax(rng_key, values):
    """Argmax over the last axis with ties broken uniformly at random."""
    best = values == jnp.max(values, -1, keepdims=True)
    return jax.random.categorical(rng_key, jnp.where(best, 0.0, -jnp.inf)).astype(jnp.int32)


def greedy_policy(rng_key, q) -> jax.Array:
    """``argmax_a Q(o, a)`` for every observation, ties broken at random: ``[O]`` int32."""
    return _random_argmax(rng_key, jnp.asarray(q))


def _sequential_update(q, obs, actions, rewards, obs_next, rate, discount):
    """The N transitions of one step update ``q`` one after another (agent order)."""

    def update(q, transition):
        o, a, r, o_next = transition
        target = r + discount * jnp.max(q[o_next])
        return q.at[o, a].add(rate * (target - q[o, a])), None

    return lax.scan(update, q, (obs, actions, rewards, obs_next))[0]


def _where_tree(flag, new, old):
    return jax.tree.map(lambda a, b: jnp.where(flag, a, b), new, old)


@partial(jax.jit, static_argnames=("system", "num_iterations", "redraw", "episode_length"))
def _q_learning(
    rng_key, system, reward, q0, discount, explore0, rate0, num_iterations, redraw, episode_length
):
    N, A = system.num_agents, system.num_actions
    k_init, k_rank, k_run, k_pol = jax.random.split(rng_key, 4)
    state = system.init(k_init)
    obs, overflow = system.observe(state)
    rank0 = jnp.argsort(jax.random.permutation(k_rank, N))  # agent n's place in the ranking

    def body(carry, inp):
        state, obs, q, visits, overflow = carry
        key, k = inp
        decay = (1.0 - k / num_iterations) ** 2
        num_explore = jnp.floor(explore0 * decay * N).astype(jnp.int32)
        rate = rate0 * decay
        k_redraw, k_rand, k_tie, k_step = jax.random.split(key, 4)
        rank = jnp.argsort(jax.random.permutation(k_redraw, N)) if redraw else rank0
        explore = rank < num_explore
        actions = jnp.where(
            explore,
            jax.random.randint(k_rand, (N,), 0, A, dtype=jnp.int32),
            _random_argmax(k_tie, q[obs]),
        )
        state = system.transition(k_step, state, actions)
        obs_next, flag = system.observe(state)
        q = _sequential_update(q, obs, actions, reward[obs], obs_next, rate, discount)
        visits = visits.at[obs, actions].add(1)
        if episode_length is not None:  # a fresh start after every episode_length steps
            restart = (k + 1) % episode_length == 0
            state = _where_tree(restart, system.init(jax.random.fold_in(key, 1)), state)
            obs_restart, flag_restart = system.observe(state)
            obs_next = jnp.where(restart, obs_restart, obs_next)
            flag = flag | flag_restart
        return (state, obs_next, q, visits, overflow | flag), (num_explore, explore)

    carry = (state, obs, q0, jnp.zeros(q0.shape, jnp.int32), overflow)
    inputs = (jax.random.split(k_run, num_iterations), jnp.arange(num_iterations))
    (_, _, q, visits, overflow), (num_explore_t, explorer_t) = lax.scan(body, carry, inputs)
    return QLearningResult(q, greedy_policy(k_pol, q), visits, num_explore_t, explorer_t, overflow)


def heterogeneous_q_learning(
    rng_key,
    system,
    reward,
    *,
    num_iterations: int = 200,
    discount: float = 0.9,
    initial_explore: float = 0.5,
    initial_learning_rate: float = 1.0,
    redraw: bool = False,
    q_init=None,
    episode_length: int | None = None,
) -> QLearningResult:
    """The optimal homogeneous policy for ``R(o) = reward[o]`` by heterogeneous Q-learning.

    See the module docstring for the update.  Args: ``reward [O]``; ``num_iterations`` K
    (system steps); ``initial_explore`` f₀ (fraction of N exploring at k = 0);
    ``initial_learning_rate`` α₀; ``redraw`` re-draws the explorers every step (ablation);
    ``q_init [O, A]`` (default zeros; a warm start); ``episode_length`` L: the swarm restarts
    from a fresh ``system.init`` after every L steps (each episode's last transition is
    learned from, none links two episodes; the schedules ``c_k`` run over all K steps), None:
    one episode of K steps.
    Returns a :class:`QLearningResult`.

    Example:
      >>> import jax
      >>> from behaviorzoo.datasets.swarm import ising_system
      >>> s = ising_system(10)
      >>> res = heterogeneous_q_learning(jax.random.key(0), s, -jnp.arange(25.0), num_iterations=20)
      >>> res.q.shape, res.policy.shape
      ((25, 2), (25,))
    """
    check_learning_system(system)
    reward = _check_reward(system, reward)
    num_iterations = integer("num_iterations", num_iterations, minimum=1)
    discount = in_interval("discount", discount, 0.0, 1.0, closed_high=False)
    initial_explore = in_interval("initial_explore", initial_explore, 0.0, 1.0)
    initial_learning_rate = in_interval("initial_learning_rate", initial_learning_rate, 0.0, 1.0)
    shape = (system.num_observations, system.num_actions)
    q0 = jnp.zeros(shape, reward.dtype) if q_init is None else jnp.asarray(q_init, reward.dtype)
    if q0.shape != shape:
        raise ValueError(f"q_init: expected shape {shape}, got {tuple(q0.shape)}")
    if not bool(jnp.all(jnp.isfinite(q0))):
        raise ValueError("q_init: expected finite values")
    if episode_length is not None:
        episode_length = integer("episode_length", episode_length, minimum=1)
    res = _q_learning(
        rng_key,
        system,
        reward,
        q0,
        discount,
        initial_explore,
        initial_learning_rate,
        int(num_iterations),
        bool(redraw),
        episode_length,
    )
    _raise_overflow(res.overflow)
    return res


def _raise_overflow(flag):
    if not isinstance(flag, jax.core.Tracer) and bool(flag):
        raise ValueError(
            "system: a cell list overflowed during the run (neighbours would have been "
            "dropped); build the system with a larger cell_capacity or neighbours='dense'"
        )


def _actions(key, policy, obs):
    """The actions of a table at ``obs``: looked up (``[O]`` actions) or drawn (``[O, A]``
    log-probabilities; ``policy.ndim`` is static)."""
    if policy.ndim == 1:
        return policy[obs]
    return jax.random.categorical(key, policy[obs]).astype(jnp.int32)


def _rollout_impl(rng_key, system, policy, num_steps):
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0)
    obs, overflow = system.observe(state)

    def body(carry, key):
        state, obs, overflow = carry
        # a stochastic table draws from its own key; a deterministic one keeps the step key
        actions = _actions(jax.random.fold_in(key, 1), policy, obs)
        state = system.transition(key, state, actions)
        obs, flag = system.observe(state)
        return (state, obs, overflow | flag), obs

    (_, _, overflow), obs_t = lax.scan(
        body, (state, obs, overflow), jax.random.split(krun, num_steps)
    )
    return jnp.concatenate([obs[None], obs_t]), overflow


_rollout = jax.jit(_rollout_impl, static_argnames=("system", "num_steps"))
#: Rollouts under one table, a leading key axis.
_rollouts = jax.jit(jax.vmap(_rollout_impl, in_axes=(0, None, None, None)), static_argnums=(1, 3))


def rollout_observations(rng_key, system, policy, num_steps: int, *, num_runs: int | None = None):
    """Observations ``[T+1, N]`` of one rollout from ``system.init`` under a table (``[O]``
    actions or ``[O, A]`` probabilities); with ``num_runs`` R, ``[R, T+1, N]`` of R rollouts
    (keys ``jax.random.split(rng_key, R)``)."""
    check_learning_system(system)
    policy = policy_table(system, policy)  # [O] actions or [O, A] log-probabilities
    num_steps = integer("num_steps", num_steps, minimum=1)
    if num_runs is None:
        obs, overflow = _rollout(rng_key, system, policy, num_steps)
    else:
        keys = jax.random.split(rng_key, integer("num_runs", num_runs, minimum=1))
        obs, overflow = _rollouts(keys, system, policy, num_steps)
        overflow = jnp.any(overflow)
    _raise_overflow(overflow)
    return obs


def feature_expectations(
    observations, num_observations: int, discount: float, *, estimator: str = "swarm", agent=0
):
    """Discounted one-hot feature expectations of one trajectory ``[..., T, N] -> [..., O]``.

    ``estimator="swarm"``: ``μ̂ = (1/N) Σ_n Σ_t γ^t φ(o_{n,t})``; ``"single"``: agent
    ``agent`` only, ``Σ_t γ^t φ(o_{agent,t})``.  Leading axes are batch axes.

    Example:
      >>> feature_expectations(jnp.array([[0, 1], [1, 1]]), 2, 0.5).tolist()
      [0.5, 1.0]
    """
    obs = jnp.asarray(observations)
    if obs.ndim < 2:
        raise ValueError(f"observations: expected shape [..., T, N], got {tuple(obs.shape)}")
    if estimator == "single":
        obs = obs[..., agent : agent + 1]
    elif estimator != "swarm":
        raise ValueError(f"estimator: expected 'swarm' or 'single', got {estimator!r}")
    T, N = obs.shape[-2:]
    weight = jnp.broadcast_to((discount ** jnp.arange(T))[:, None] / N, obs.shape[-2:])
    onehot = jax.nn.one_hot(obs, num_observations, dtype=weight.dtype)
    return jnp.einsum("...tno,tn->...o", onehot, weight)


# --------------------------------------------------------------------------- successor features


def action_counts(observations, actions, num_observations: int, num_actions: int):
    """How often each action was taken at each observation: ``n [O, A]`` (int64).

    ``observations`` and ``actions`` are integer arrays of one shape (e.g. ``[T, N]``: the
    observations at t = 0…T−1 of a rollout and the actions taken there); the counts are the
    sufficient statistic of the Boltzmann likelihood of
    :func:`behaviorzoo.models.swarm.swarm_reward_count_model`.

    Example:
      >>> action_counts(np.array([[0, 1], [1, 1]]), np.array([[1, 0], [0, 1]]), 2, 2).tolist()
      [[0, 1], [2, 1]]
    """
    obs, act = np.asarray(observations), np.asarray(actions)
    if obs.shape != act.shape:
        raise ValueError(
            f"actions: expected the shape of observations {obs.shape}, got {act.shape}"
        )
    for name, x, size in (("observations", obs, num_observations), ("actions", act, num_actions)):
        if not np.issubdtype(x.dtype, np.integer) or (x.size and (x.min() < 0 or x.max() >= size)):
            raise ValueError(f"{name}: expected integers in 0..{size - 1}")
    flat = obs.ravel().astype(np.int64) * num_actions + act.ravel()
    counts = np.bincount(flat, minlength=num_observations * num_actions)
    return counts.reshape(num_observations, num_actions).astype(np.int64)


@partial(jax.jit, static_argnames=("system", "num_steps"))
def _transition_counts(rng_key, system, policy, explore_fraction, num_steps):
    O, A, N = system.num_observations, system.num_actions, system.num_agents
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0)
    obs, overflow = system.observe(state)

    def body(carry, key):
        state, obs, counts, overflow = carry
        ke, ka, ks = jax.random.split(key, 3)
        explore = jax.random.uniform(ke, (N,)) < explore_fraction
        chosen = _actions(jax.random.fold_in(ka, 1), policy, obs)
        actions = jnp.where(explore, jax.random.randint(ka, (N,), 0, A), chosen)
        state = system.transition(ks, state, actions)
        obs_next, flag = system.observe(state)
        counts = counts.at[obs, actions, obs_next].add(1)
        return (state, obs_next, counts, overflow | flag), None

    counts = jnp.zeros((O, A, O), jnp.int32)
    (_, _, counts, overflow), _ = lax.scan(
        body, (state, obs, counts, overflow), jax.random.split(krun, num_steps)
    )
    return counts, overflow


def successor_features(
    rng_key,
    system,
    expert_policy,
    *,
    discount: float = 0.9,
    num_steps: int = 200,
    num_runs: int = 1,
    explore_fraction: float = 0.1,
):
    """Successor features ``ψ [O, A, O]`` under the expert's swarm, and the counts behind them.

    ``expert_policy`` is ``[O]`` actions or ``[O, A]`` probabilities.  ``P(o'|o, a)`` is
    counted over ``num_runs`` runs of ``num_steps`` steps in which each agent takes a uniform
    random action with probability ``explore_fraction`` (else the expert's);
    ``ψ_E = (I − γ P_E)⁻¹`` (rows: observations, columns: features) with
    ``P_E(o'|o) = Σ_a π_E(a|o) P(o'|o, a)``; ``ψ(o, a) = φ(o) + γ P(·|o, a) ψ_E``.  A pair
    never tried has ``ψ(o, a) = φ(o)`` (its row of ``counts`` sums to 0).  Returns
    ``(psi, counts)``.
    """
    check_learning_system(system)
    policy = policy_table(system, expert_policy)
    discount = in_interval("discount", discount, 0.0, 1.0, closed_high=False)
    num_steps = integer("num_steps", num_steps, minimum=1)
    explore_fraction = in_interval("explore_fraction", explore_fraction, 0.0, 1.0)
    keys = jax.random.split(rng_key, integer("num_runs", num_runs, minimum=1))
    counts, overflow = jax.vmap(
        lambda k: _transition_counts(k, system, policy, explore_fraction, num_steps)
    )(keys)
    _raise_overflow(jnp.any(overflow))
    counts = np.asarray(counts).sum(0)
    O = system.num_observations
    totals = counts.sum(-1, keepdims=True)
    trans = np.where(totals > 0, counts / np.maximum(totals, 1), 0.0)  # [O, A, O]
    pol = np.asarray(policy)
    if pol.ndim == 1:
        p_e = trans[np.arange(O), pol]  # [O, O]
    else:  # a stochastic expert: P_E(o'|o) = Σ_a π_E(a|o) P(o'|o, a)
        p_e = np.einsum("oa,oap->op", np.exp(pol.astype(float)), trans)
    # an observation whose expert action was never tried ends there (row of zeros): fine,
    # (I − γ P_E) stays invertible since γ < 1 and rows sum to at most one
    psi_e = np.linalg.solve(np.eye(O) - discount * p_e, np.eye(O))
    psi = np.eye(O)[:, None, :] + discount * np.einsum("oap,pk->oak", trans, psi_e)
    return psi, counts
