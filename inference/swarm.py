"""Inverse reinforcement learning in swarms (Šošić et al., AAMAS 2017; thesis Part III).

Algorithms only (jax/numpy/scipy).  A *system* is any object with the part of the swarm
protocol of :mod:`behaviorzoo.datasets.swarm` that learning needs -- ``num_agents``,
``num_observations``, ``num_actions``, ``init(key)``, ``observe(state) -> (obs [N],
overflow)``, ``transition(key, state, actions)`` -- hashable, so it is a static ``jit``
argument; an object without them is refused with the names of what it lacks.  Rewards live
on the local observation, ``R(o) = wᵀφ(o)`` with one-hot features φ, so a reward is a vector
``w [O]``.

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

**Max-margin step** (:func:`max_margin`).  With ``d_j = μ_E − μ_j``,
``max_{‖w‖≤1} min_j wᵀd_j = min_{λ∈Δ} ‖Σ_j λ_j d_j‖`` (minimax theorem on two compact convex
sets), so the optimal w is the minimum-norm point ``p*`` of the convex hull of the ``d_j``,
normalised, and the margin is ``‖p*‖`` (zero, with w = 0, when ``μ_E`` lies in the hull of the
``μ_j``).  :func:`min_norm_point` finds ``p*`` exactly (Wolfe 1976, an active-set method that
ends after finitely many steps); ``method="projection"`` is Abbeel & Ng's projection method.

**IRL meta-loop** (:func:`swarm_irl`).  ``w₀ = μ_E / ‖μ_E‖``; repeat: policy update
(heterogeneous Q-learning for ``R = w``), value estimation (feature expectations of one simulated
trajectory), reward update (max margin over all policies so far); stop when the margin is at
most ``tol ‖μ_E‖``, when it has not shrunk for ``patience`` iterations, or after
``num_iterations``.  Returns the last policy and the best one (the
smallest estimated ``‖μ_E − μ_j‖``).

**Successor features** (:func:`successor_features`), for the Bayesian reward posterior of
:mod:`behaviorzoo.models.swarm`: ``ψ(o, a) = φ(o) + γ Σ_o' P(o'|o, a) ψ_E(o')`` with
``ψ_E = (I − γ P_E)⁻¹ Φ`` under the expert's policy, the transition frequencies ``P(o'|o, a)``
counted in one swarm run in which a few agents try random actions among expert neighbours; then
``Q_w(o, a) = wᵀψ(o, a)``.  The posterior's data enter through the action counts ``n(o, a)`` of
a demonstration (:func:`action_counts`).
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from behaviorzoo.datasets.checks import in_interval, integer

__all__ = [
    "IRLResult",
    "QLearningResult",
    "action_counts",
    "feature_expectations",
    "greedy_policy",
    "heterogeneous_q_learning",
    "max_margin",
    "min_norm_point",
    "rollout_observations",
    "successor_features",
    "swarm_irl",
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


def _check_system(system):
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


@partial(jax.jit, static_argnames=("system", "num_iterations", "redraw"))
def _q_learning(rng_key, system, reward, q0, discount, explore0, rate0, num_iterations, redraw):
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
) -> QLearningResult:
    """The optimal homogeneous policy for ``R(o) = reward[o]`` by heterogeneous Q-learning.

    See the module docstring for the update.  Args: ``reward [O]``; ``num_iterations`` K
    (system steps); ``initial_explore`` f₀ (fraction of N exploring at k = 0);
    ``initial_learning_rate`` α₀; ``redraw`` re-draws the explorers every step (ablation);
    ``q_init [O, A]`` (default zeros).  Returns a :class:`QLearningResult`.

    Example:
      >>> import jax
      >>> from behaviorzoo.datasets.swarm import ising_system
      >>> s = ising_system(10)
      >>> res = heterogeneous_q_learning(jax.random.key(0), s, -jnp.arange(25.0), num_iterations=20)
      >>> res.q.shape, res.policy.shape
      ((25, 2), (25,))
    """
    _check_system(system)
    reward = _check_reward(system, reward)
    num_iterations = integer("num_iterations", num_iterations, minimum=1)
    discount = in_interval("discount", discount, 0.0, 1.0, closed_high=False)
    initial_explore = in_interval("initial_explore", initial_explore, 0.0, 1.0)
    initial_learning_rate = in_interval("initial_learning_rate", initial_learning_rate, 0.0, 1.0)
    shape = (system.num_observations, system.num_actions)
    q0 = jnp.zeros(shape, reward.dtype) if q_init is None else jnp.asarray(q_init, reward.dtype)
    if q0.shape != shape:
        raise ValueError(f"q_init: expected shape {shape}, got {tuple(q0.shape)}")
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
    )
    _raise_overflow(res.overflow)
    return res


def _raise_overflow(flag):
    if not isinstance(flag, jax.core.Tracer) and bool(flag):
        raise ValueError(
            "system: a cell list overflowed during the run (neighbours would have been "
            "dropped); build the system with a larger cell_capacity or neighbours='dense'"
        )


@partial(jax.jit, static_argnames=("system", "num_steps"))
def _rollout(rng_key, system, policy, num_steps):
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0)
    obs, overflow = system.observe(state)

    def body(carry, key):
        state, obs, overflow = carry
        state = system.transition(key, state, policy[obs])
        obs, flag = system.observe(state)
        return (state, obs, overflow | flag), obs

    (_, _, overflow), obs_t = lax.scan(
        body, (state, obs, overflow), jax.random.split(krun, num_steps)
    )
    return jnp.concatenate([obs[None], obs_t]), overflow


def rollout_observations(rng_key, system, policy, num_steps: int):
    """Observations ``[T+1, N]`` of one rollout from ``system.init`` under a table ``[O]``."""
    _check_system(system)
    policy = _check_policy(system, policy)
    num_steps = integer("num_steps", num_steps, minimum=1)
    obs, overflow = _rollout(rng_key, system, policy, num_steps)
    _raise_overflow(overflow)
    return obs


def _check_policy(system, policy):
    p = np.asarray(policy)
    if p.shape != (system.num_observations,) or not np.issubdtype(p.dtype, np.integer):
        raise ValueError(
            f"policy: expected {system.num_observations} integer actions (one per observation), "
            f"got shape {p.shape} dtype {p.dtype}"
        )
    if p.min() < 0 or p.max() >= system.num_actions:
        raise ValueError(f"policy: expected actions in 0..{system.num_actions - 1}")
    return jnp.asarray(p, jnp.int32)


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


# --------------------------------------------------------------------------- max margin


def _affine_minimizer(points):
    """Coefficients ``μ`` (summing to one) of the min-norm point of the affine hull."""
    k = len(points)
    gram = points @ points.T
    kkt = np.zeros((k + 1, k + 1))
    kkt[:k, :k] = gram
    kkt[:k, k] = kkt[k, :k] = 1.0
    rhs = np.zeros(k + 1)
    rhs[k] = 1.0
    sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
    mu = sol[:k]
    return mu / mu.sum()


def min_norm_point(points, *, tol: float = 1e-12, max_steps: int = 10_000):
    """Exact minimum-norm point of the convex hull of ``points [J, K]`` (Wolfe's algorithm).

    Returns ``(λ [J], p [K])`` with ``λ`` in the simplex and ``p = λ @ points`` minimising
    ``‖p‖``.  Wolfe's active-set method visits finitely many affinely independent corral sets;
    each step solves the affine problem of the current set exactly.

    Example:
      >>> lam, p = min_norm_point(np.array([[1.0, 1.0], [1.0, -1.0]]))
      >>> bool(np.allclose(p, [1.0, 0.0])), np.round(lam, 6).tolist()
      (True, [0.5, 0.5])
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or len(P) == 0 or not np.all(np.isfinite(P)):
        raise ValueError(f"points: expected a finite [J, K] array, J >= 1, got {P.shape}")
    J = len(P)
    scale = max(float(np.max(np.sum(P * P, 1))), 1e-300)
    j0 = int(np.argmin(np.sum(P * P, 1)))
    active, lam = [j0], np.array([1.0])
    x = P[j0].copy()
    for _ in range(max_steps):
        j = int(np.argmin(P @ x))
        if x @ x - P[j] @ x <= tol * scale or j in active:
            break
        active.append(j)
        lam = np.append(lam, 0.0)
        while True:  # minor cycles: move towards the affine minimiser, dropping points
            mu = _affine_minimizer(P[active])
            if np.all(mu > tol):
                lam = mu
                break
            neg = mu <= tol
            theta = np.min(lam[neg] / np.maximum(lam[neg] - mu[neg], 1e-300))
            theta = min(max(theta, 0.0), 1.0)
            lam = lam + theta * (mu - lam)
            keep = lam > tol
            keep[np.argmax(lam)] = True
            active = [a for a, k in zip(active, keep, strict=True) if k]
            lam = lam[keep] / lam[keep].sum()
        x = lam @ P[active]
    full = np.zeros(J)
    full[active] = lam
    return full, full @ P


def max_margin(expert_mu, mus, *, method: str = "exact", tol: float = 1e-10):
    """Reward update ``w = argmax_{‖w‖≤1} min_j wᵀ(μ_E − μ_j)``: ``(w [K], margin)``.

    ``method="exact"``: the normalised minimum-norm point of the hull of the ``μ_E − μ_j``
    (margin = its norm; w = 0, margin 0 when ``μ_E`` is in the hull of the ``μ_j``).
    ``method="projection"``: Abbeel & Ng's projection method over the ``μ_j`` in order:
    ``μ̄₀ = μ₀``, ``μ̄_j`` = the projection of ``μ_E`` on the line through ``μ̄_{j−1}`` and ``μ_j``;
    ``w ∝ μ_E − μ̄``, margin ``‖μ_E − μ̄‖``.

    Example:
      >>> w, t = max_margin(np.array([1.0, 0.0]), np.array([[0.0, 0.0]]))
      >>> w.tolist(), t
      ([1.0, 0.0], 1.0)
    """
    mu_e = np.asarray(expert_mu, dtype=float)
    mus = np.atleast_2d(np.asarray(mus, dtype=float))
    if mu_e.ndim != 1 or mus.shape[1] != mu_e.shape[0]:
        raise ValueError(
            f"mus: expected [J, {mu_e.shape[0]}] feature expectations, got {mus.shape}"
        )
    if method == "exact":
        _, p = min_norm_point(mu_e[None] - mus)
    elif method == "projection":
        bar = mus[0]
        for mu in mus[1:]:
            step = mu - bar
            denom = step @ step
            if denom > 0:
                bar = bar + np.clip(step @ (mu_e - bar) / denom, 0.0, 1.0) * step
        p = mu_e - bar
    else:
        raise ValueError(f"method: expected 'exact' or 'projection', got {method!r}")
    margin = float(np.linalg.norm(p))
    if margin <= tol * max(1.0, float(np.linalg.norm(mu_e))):
        return np.zeros_like(mu_e), 0.0
    return p / margin, margin


# --------------------------------------------------------------------------- meta-loop


class IRLResult(NamedTuple):
    """Result of :func:`swarm_irl` (J = iterations run).

    Attributes:
      weights: ``[O]`` the last reward weights (the ones the last policy was *not* trained on
        if the loop ran to its end: the reward the next iteration would use).
      policy: ``[O]`` the last learned policy.
      best_policy: ``[O]`` the policy with the smallest estimated ``‖μ_E − μ_j‖``.
      best_index: its iteration.
      best_weights: ``[O]`` the reward it was trained on.
      expert_mu: ``[O]``; mus: ``[J, O]``; weights_t: ``[J, O]`` (reward of iteration j);
      margins: ``[J]`` max-margin value after iteration j; distances: ``[J]`` ``‖μ_E − μ_j‖``;
      policies: ``[J, O]``.
    """

    weights: np.ndarray
    policy: np.ndarray
    best_policy: np.ndarray
    best_index: int
    best_weights: np.ndarray
    expert_mu: np.ndarray
    mus: np.ndarray
    weights_t: np.ndarray
    margins: np.ndarray
    distances: np.ndarray
    policies: np.ndarray


def swarm_irl(
    rng_key,
    system,
    expert_observations,
    *,
    discount: float = 0.9,
    num_iterations: int = 20,
    horizon: int | None = None,
    estimator: str = "swarm",
    method: str = "exact",
    tol: float = 1e-2,
    patience: int | None = 3,
    q_learning: dict[str, Any] | None = None,
    log=None,
) -> IRLResult:
    """Max-margin IRL in a swarm (module docstring): ``(μ_E, policy update, value, reward)``.

    Args:
      rng_key: PRNG key.
      system: a swarm system (protocol above).
      expert_observations: ``[T+1, N]`` observations of one expert run (its estimator is the
        same as the learner's: ``estimator``).
      discount: γ of the feature expectations and of Q-learning.
      num_iterations: at most this many policy updates.
      horizon: steps of each learner rollout (default ``T``).
      estimator: ``"swarm"`` or ``"single"`` (feature expectations of agent 0 only).
      method: ``"exact"`` or ``"projection"`` max-margin step.
      tol: stop when the margin is at most ``tol ‖μ_E‖``.
      patience: also stop when the margin has not shrunk for this many iterations (the new
        policies add nothing to the hull; None: never).  With one-shot Q-learning this is
        the rule that usually ends the loop.
      q_learning: keyword arguments of :func:`heterogeneous_q_learning`.
      log: optional callable receiving one progress line per iteration.
    """
    _check_system(system)
    obs_e = jnp.asarray(expert_observations)
    if obs_e.ndim != 2 or obs_e.shape[1] != system.num_agents:
        raise ValueError(
            f"expert_observations: expected [T+1, {system.num_agents}], got {tuple(obs_e.shape)}"
        )
    O = system.num_observations
    horizon = int(horizon or obs_e.shape[0] - 1)
    mu_e = np.asarray(feature_expectations(obs_e, O, discount, estimator=estimator))
    w = mu_e / np.linalg.norm(mu_e)
    qkw = {"discount": discount, **(q_learning or {})}
    mus, ws, margins, policies = [], [], [], []
    best_margin, stale = np.inf, 0
    for j in range(integer("num_iterations", num_iterations, minimum=1)):
        rng_key, k_q, k_roll = jax.random.split(rng_key, 3)
        res = heterogeneous_q_learning(k_q, system, w, **qkw)
        policy = np.asarray(res.policy)
        obs = rollout_observations(k_roll, system, policy, horizon)
        mus.append(np.asarray(feature_expectations(obs, O, discount, estimator=estimator)))
        ws.append(w)
        policies.append(policy)
        w, margin = max_margin(mu_e, np.stack(mus), method=method)
        margins.append(margin)
        if log is not None:
            log(
                f"irl {estimator} it {j}: margin {margin:.4f} "
                f"dist {np.linalg.norm(mu_e - mus[-1]):.4f}"
            )
        if margin <= tol * np.linalg.norm(mu_e):
            break
        stale = 0 if margin < best_margin * (1 - 1e-9) else stale + 1
        best_margin = min(best_margin, margin)
        if patience is not None and stale >= patience:
            break
    mus = np.stack(mus)
    distances = np.linalg.norm(mu_e[None] - mus, axis=1)
    best = int(np.argmin(distances))
    return IRLResult(
        weights=w,
        policy=policies[-1],
        best_policy=policies[best],
        best_index=best,
        best_weights=ws[best],
        expert_mu=mu_e,
        mus=mus,
        weights_t=np.stack(ws),
        margins=np.asarray(margins),
        distances=distances,
        policies=np.stack(policies),
    )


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
        actions = jnp.where(explore, jax.random.randint(ka, (N,), 0, A), policy[obs])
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

    ``P(o'|o, a)`` is counted over ``num_runs`` runs of ``num_steps`` steps in which each agent
    takes a uniform random action with probability ``explore_fraction`` (else the expert's);
    ``ψ_E = (I − γ P_E)⁻¹`` (rows: observations, columns: features) with
    ``P_E(o'|o) = P(o'|o, π_E(o))``; ``ψ(o, a) = φ(o) + γ P(·|o, a) ψ_E``.  A pair never tried
    has ``ψ(o, a) = φ(o)`` (its row of ``counts`` sums to 0).  Returns ``(psi, counts)``.
    """
    _check_system(system)
    policy = _check_policy(system, expert_policy)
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
    p_e = trans[np.arange(O), pol]  # [O, O]
    # an observation whose expert action was never tried ends there (row of zeros): fine,
    # (I − γ P_E) stays invertible since γ < 1 and rows sum to at most one
    psi_e = np.linalg.solve(np.eye(O) - discount * p_e, np.eye(O))
    psi = np.eye(O)[:, None, :] + discount * np.einsum("oap,pk->oak", trans, psi_e)
    return psi, counts
