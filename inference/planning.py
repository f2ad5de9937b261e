"""Planning in finite MDPs: (soft) value iteration, policies, occupancies, hitting times.

Every function takes an :class:`~behaviorzoo.datasets.MDP` (dense ``[S, A, S]`` or sparse
``[S, A, K]`` successor lists) and works unchanged under ``jit`` and ``vmap``.  Conventions
(thesis ch. 2):

* ``Q(s, a) = R(s, a) + γ Σ_s' T(s'|s, a) V(s')``; a state reward ``R [S]`` is collected in
  ``s`` whatever the action (``R(s, a) = R(s)``);
* hard backup ``V(s) = max_a Q(s, a)``; soft backup ``V(s) = τ logsumexp_a(Q(s, a) / τ)``,
  which tends to the hard one as ``τ → 0``.

Iteration counts are static (``lax.fori_loop`` with fixed bounds, i.e. a ``scan``), so the
soft planner is reverse-mode differentiable with respect to the reward; only the hard
planner's optional convergence test uses a ``while_loop``, and it is never differentiated.
:func:`soft_bellman_fixed_point` differentiates the soft planner implicitly at its fixed point
instead (one adjoint linear solve, memory independent of the iteration count).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero

from behaviorzoo.datasets.checks import in_interval, is_concrete
from behaviorzoo.datasets.core import MDP

__all__ = [
    "boltzmann_policy",
    "default_num_iterations",
    "finite_horizon_value_iteration",
    "hitting_time_distance",
    "normalized_q",
    "policy_evaluation",
    "q_from_values",
    "soft_bellman_fixed_point",
    "soft_value_iteration",
    "state_occupancy",
    "subgoal_q_values",
    "value_iteration",
]


def default_num_iterations(discount: float, tol: float = 1e-6, cap: int = 100_000) -> int:
    """Backups after which the contraction factor ``γ^n`` is below ``tol``; ``discount`` is a
    number in ``[0, 1)`` (an infinite horizon needs ``γ < 1``)."""
    discount = in_interval("discount", discount, 0, 1, closed_high=False)
    if discount == 0.0:
        return 1
    return int(min(cap, max(1, math.ceil(math.log(tol) / math.log(discount)))))


def _check_discount(discount) -> None:
    # A discount traced by jit, or batched by the caller, cannot be inspected here; the
    # caller vouches for it.
    if is_concrete(discount) and np.ndim(discount) == 0:
        in_interval("discount", discount, 0, 1, closed_high=False)


def _reward_sa(mdp: MDP, reward: jax.Array) -> jax.Array:
    reward = jnp.asarray(reward)
    S, A = mdp.num_states, mdp.num_actions
    if reward.shape == (S,):
        return reward[:, None]
    if reward.shape in ((S, A), (S, 1)):
        return reward
    raise ValueError(f"reward: expected shape [{S}] or [{S}, {A}], got {reward.shape}")


def q_from_values(mdp: MDP, reward: jax.Array, values: jax.Array, discount) -> jax.Array:
    """One Bellman backup of Q: ``R(s, a) + γ Σ_s' T(s'|s, a) V(s')``, ``[S, A]``."""
    return _reward_sa(mdp, reward) + discount * mdp.expected_next(values)


def _soft_max(q: jax.Array, temperature) -> jax.Array:
    return temperature * jax.nn.logsumexp(q / temperature, axis=-1)


def value_iteration(
    mdp: MDP,
    reward: jax.Array,
    discount: float = 0.9,
    *,
    num_iterations: int | None = None,
    tol: float = 1e-8,
    max_iterations: int = 100_000,
    initial_values: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Optimal values by value iteration, ``V ← max_a (R + γ T V)``.

    Args:
      mdp: the MDP.
      reward: ``[S]`` state reward or ``[S, A]`` state-action reward.
      discount: ``γ ∈ [0, 1)``.
      num_iterations: a fixed number of backups; if None, iterate until
        ``max_s |V_{k+1} - V_k| < tol`` (at most ``max_iterations``).
      initial_values: ``[S]`` start values (default 0).

    Returns:
      ``(V [S], Q [S, A])``, with ``Q`` one backup of the returned ``V``.

    Example:
      >>> from behaviorzoo.datasets import gridworld
      >>> mdp = gridworld(3, 1, actions=4)
      >>> V, Q = value_iteration(mdp, jnp.array([0.0, 0.0, 1.0]), 0.5)
      >>> [round(float(v), 3) for v in V]
      [0.5, 1.0, 2.0]
    """
    _check_discount(discount)
    _reward_sa(mdp, reward)
    return _value_iteration(
        mdp,
        reward,
        discount,
        initial_values,
        num_iterations=num_iterations,
        tol=tol,
        max_iterations=int(max_iterations),
    )


@partial(jax.jit, static_argnames=("num_iterations", "tol", "max_iterations"))
def _value_iteration(mdp, reward, discount, initial_values, *, num_iterations, tol, max_iterations):
    r = _reward_sa(mdp, reward)
    v0 = jnp.zeros(mdp.num_states, r.dtype) if initial_values is None else initial_values

    def backup(v):
        return jnp.max(q_from_values(mdp, r, v, discount), axis=-1)

    if num_iterations is not None:
        v = lax.fori_loop(0, int(num_iterations), lambda _, v: backup(v), v0)
    else:

        def cond(carry):
            i, _, delta = carry
            return (i < max_iterations) & (delta >= tol)

        def body(carry):
            i, v, _ = carry
            v_new = backup(v)
            return i + 1, v_new, jnp.max(jnp.abs(v_new - v))

        _, v, _ = lax.while_loop(cond, body, (0, v0, jnp.asarray(jnp.inf, r.dtype)))
    return v, q_from_values(mdp, r, v, discount)


def soft_value_iteration(
    mdp: MDP,
    reward: jax.Array,
    discount: float = 0.9,
    *,
    temperature: float = 1.0,
    num_iterations: int | None = None,
    tol: float = 1e-6,
    initial_values: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Soft (log-sum-exp) value iteration, ``V(s) ← τ logsumexp_a(Q(s, a) / τ)``.

    The loop has a static trip count (default :func:`default_num_iterations` for ``tol``),
    so ``jax.grad`` with respect to ``reward`` (or ``temperature``) works and is exact for
    the computed iterate.

    Args:
      mdp: the MDP.
      reward: ``[S]`` or ``[S, A]``.
      discount: ``γ ∈ [0, 1)``; must be a Python float when ``num_iterations`` is None.
      temperature: ``τ > 0``; the Boltzmann policy of the result is
        ``softmax(Q / τ)`` (maximum-entropy RL).
      num_iterations: number of backups (static).
      tol: target contraction ``γ^n`` when ``num_iterations`` is None.
      initial_values: ``[S]`` start values (default 0).

    Returns:
      ``(V [S], Q [S, A])``.
    """
    if isinstance(temperature, int | float) and temperature <= 0:
        raise ValueError(f"temperature: expected > 0, got {temperature}")
    if num_iterations is None:
        num_iterations = default_num_iterations(discount, tol)
    _check_discount(discount)
    _reward_sa(mdp, reward)
    return _soft_value_iteration(
        mdp, reward, discount, temperature, initial_values, num_iterations=int(num_iterations)
    )


@partial(jax.jit, static_argnames=("num_iterations",))
def _soft_value_iteration(mdp, reward, discount, temperature, initial_values, *, num_iterations):
    r = _reward_sa(mdp, reward)
    v0 = jnp.zeros(mdp.num_states, r.dtype) if initial_values is None else initial_values

    def body(_, v):
        return _soft_max(q_from_values(mdp, r, v, discount), temperature)

    v = lax.fori_loop(0, num_iterations, body, v0)
    return v, q_from_values(mdp, r, v, discount)


def finite_horizon_value_iteration(
    mdp: MDP,
    reward: jax.Array,
    horizon: int,
    discount: float = 1.0,
    *,
    temperature: float | None = None,
    terminal_values: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Backward induction over ``horizon`` steps (hard, or soft when ``temperature`` is set).

    ``Q_t(s, a) = R(s, a) + γ Σ_s' T(s'|s, a) V_{t+1}(s')``, ``V_t = max_a Q_t`` (or the soft
    maximum), ``V_H = terminal_values`` (default 0).

    Returns:
      ``(V_t [H + 1, S], Q_t [H, S, A])``; index ``t`` counts steps from the start.
    """
    if int(horizon) < 1:
        raise ValueError(f"horizon: expected an integer >= 1, got {horizon}")
    r = _reward_sa(mdp, reward)
    v_end = jnp.zeros(mdp.num_states, r.dtype) if terminal_values is None else terminal_values

    def step(v_next, _):
        q = q_from_values(mdp, r, v_next, discount)
        v = jnp.max(q, -1) if temperature is None else _soft_max(q, temperature)
        return v, (v, q)

    _, (v_t, q_t) = lax.scan(step, v_end, None, length=int(horizon), reverse=True)
    return jnp.concatenate([v_t, v_end[None]], axis=0), q_t


def boltzmann_policy(q: jax.Array, beta) -> jax.Array:
    """``π(a|s) ∝ exp(β Q(s, a))`` along the last axis."""
    return jax.nn.softmax(beta * q, axis=-1)


def normalized_q(q: jax.Array, *, tie_tol: float | None = None) -> jax.Array:
    """Per-state min-max normalised Q (thesis §10.1): values in ``[0, 1]``.

    ``Q•(s, a) = (Q(s, a) − min_a' Q(s, a')) / (max_a' Q(s, a') − min_a' Q(s, a'))``.
    Where all actions tie (range below ``tie_tol`` times the magnitude of Q; default 64
    machine epsilons) the result is 0 for every action, so ``softmax(β Q•)`` is uniform.
    Invariant under ``Q → x Q + y`` for ``x > 0`` (up to rounding).
    """
    q_max = jnp.max(q, axis=-1, keepdims=True)
    q_min = jnp.min(q, axis=-1, keepdims=True)
    spread = q_max - q_min
    eps = 64 * jnp.finfo(q.dtype).eps if tie_tol is None else tie_tol
    tie = spread <= eps * jnp.maximum(jnp.abs(q_max), jnp.abs(q_min))
    # Double `where` keeps gradients finite at ties.
    safe = jnp.where(tie, 1.0, spread)
    return jnp.where(tie, 0.0, (q - q_min) / safe)


def _policy_matrix(mdp: MDP, policy: jax.Array) -> jax.Array:
    """``T^π [S, S]`` for a dense MDP."""
    return jnp.einsum("sa,sak->sk", policy, mdp.to_dense())


def _push_forward(mdp: MDP, weights: jax.Array) -> jax.Array:
    """``Σ_{s,a} w(s, a) T(· | s, a)`` as ``[S]``."""
    if mdp.is_sparse:
        flow = weights[..., None] * mdp.probs
        return jax.ops.segment_sum(flow.ravel(), mdp.successors.ravel(), mdp.num_states)
    return jnp.einsum("sa,sak->k", weights, mdp.transitions)


def policy_evaluation(
    mdp: MDP,
    policy: jax.Array,
    reward: jax.Array,
    discount: float = 0.9,
    *,
    num_iterations: int | None = None,
    tol: float = 1e-8,
) -> tuple[jax.Array, jax.Array]:
    """Values of a stochastic policy, ``V^π = (I − γ T^π)^{-1} R^π``.

    Dense MDPs solve the linear system; sparse ones (or when ``num_iterations`` is given)
    iterate ``V ← R^π + γ T^π V`` a fixed number of times.

    Args:
      policy: ``[S, A]`` action probabilities.
      reward: ``[S]`` or ``[S, A]``.

    Returns:
      ``(V^π [S], Q^π [S, A])``.
    """
    _check_discount(discount)
    _reward_sa(mdp, reward)
    if mdp.is_sparse or num_iterations is not None:
        n = default_num_iterations(discount, tol) if num_iterations is None else num_iterations
    else:
        n = None
    return _policy_evaluation(mdp, policy, reward, discount, num_iterations=n)


@partial(jax.jit, static_argnames=("num_iterations",))
def _policy_evaluation(mdp, policy, reward, discount, *, num_iterations):
    r = _reward_sa(mdp, reward)
    r_sa = jnp.broadcast_to(r, (mdp.num_states, mdp.num_actions))
    r_pi = jnp.sum(policy * r_sa, axis=-1)
    if num_iterations is not None:

        def body(_, v):
            return r_pi + discount * jnp.sum(policy * mdp.expected_next(v), axis=-1)

        v = lax.fori_loop(0, int(num_iterations), body, jnp.zeros_like(r_pi))
    else:
        eye = jnp.eye(mdp.num_states, dtype=r_pi.dtype)
        v = jnp.linalg.solve(eye - discount * _policy_matrix(mdp, policy), r_pi)
    return v, q_from_values(mdp, r, v, discount)


def state_occupancy(
    mdp: MDP,
    policy: jax.Array,
    horizon: int,
    *,
    initial: jax.Array | None = None,
    discount: float = 1.0,
) -> jax.Array:
    """Expected (discounted) state visitation ``Σ_{t<H} γ^t D_t(s)`` (maximum-entropy IRL).

    ``D_0 = initial`` (default ``mdp.initial``),
    ``D_{t+1}(s') = Σ_{s,a} D_t(s) π_t(a|s) T(s'|s, a)``.

    Args:
      policy: ``[S, A]`` (stationary) or ``[H, S, A]`` (time-varying, e.g. from
        :func:`finite_horizon_value_iteration`).
      horizon: number of steps ``H``.

    Returns:
      ``[S]`` expected visit counts (they sum to ``Σ_t γ^t``).
    """
    if int(horizon) < 1:
        raise ValueError(f"horizon: expected an integer >= 1, got {horizon}")
    policy = jnp.asarray(policy)
    if policy.ndim == 3 and policy.shape[0] != int(horizon):
        raise ValueError(f"policy: expected {horizon} time steps, got {policy.shape[0]}")
    d0 = mdp.initial if initial is None else jnp.asarray(initial)
    return _state_occupancy(mdp, policy, d0, discount, horizon=int(horizon))


@partial(jax.jit, static_argnames=("horizon",))
def _state_occupancy(mdp, policy, d0, discount, *, horizon):
    policies = policy if policy.ndim == 3 else jnp.broadcast_to(policy, (horizon,) + policy.shape)

    def step(carry, pi_t):
        d, weight = carry
        return (_push_forward(mdp, d[:, None] * pi_t), weight * discount), weight * d

    _, visits = lax.scan(step, (d0, jnp.asarray(1.0, d0.dtype)), policies)
    return jnp.sum(visits, axis=0)


@partial(jax.jit, static_argnames=("soft", "num_iterations", "tol"))
def _subgoal_q(mdp, goals, discount, temperature, *, soft, num_iterations, tol):
    def one(goal):
        reward = jax.nn.one_hot(goal, mdp.num_states, dtype=mdp.initial.dtype)
        if soft:
            return _soft_value_iteration(
                mdp, reward, discount, temperature, None, num_iterations=num_iterations
            )[1]
        return _value_iteration(
            mdp,
            reward,
            discount,
            None,
            num_iterations=num_iterations,
            tol=tol,
            max_iterations=100_000,
        )[1]

    return jax.vmap(one)(goals)


def subgoal_q_values(
    mdp: MDP,
    goals: jax.Array | None = None,
    discount: float = 0.9,
    *,
    soft: bool = False,
    temperature: float = 1.0,
    num_iterations: int | None = None,
    tol: float = 1e-8,
) -> jax.Array:
    """Optimal Q of every candidate subgoal MDP, in one batched call: ``[G, S, A]``.

    Candidate ``g`` has reward ``R_g(s) = 1[s = g]``, collected at every visit (``g`` is not
    absorbing), thesis Part II.  The goals are planned together (``vmap``), so a dense
    backup becomes one matrix-matrix product over all goals.

    Args:
      goals: ``[G]`` state indices (default: all states).
      soft: use soft value iteration (``temperature``) instead of the hard maximum.
      num_iterations: fixed number of backups (default: until converged for the hard
        planner, ``default_num_iterations(discount)`` for the soft one).
    """
    goals = jnp.arange(mdp.num_states) if goals is None else jnp.asarray(goals, jnp.int32)
    if goals.ndim != 1:
        raise ValueError(f"goals: expected a 1-D array of state indices, got shape {goals.shape}")
    if soft and num_iterations is None:
        num_iterations = default_num_iterations(discount)
    _check_discount(discount)
    return _subgoal_q(
        mdp, goals, discount, temperature, soft=soft, num_iterations=num_iterations, tol=tol
    )


def _reachability(mdp: MDP) -> jax.Array:
    """``reach[i, j]``: j can be reached from i with positive probability (i reaches i)."""
    S = mdp.num_states
    if mdp.is_sparse:
        adj = jnp.zeros((S, S), bool)
        rows = jnp.broadcast_to(jnp.arange(S)[:, None, None], mdp.successors.shape)
        adj = adj.at[rows.ravel(), mdp.successors.ravel()].max(mdp.probs.ravel() > 0)
    else:
        adj = jnp.any(mdp.transitions > 0, axis=1)
    reach = (adj | jnp.eye(S, dtype=bool)).astype(jnp.float32)
    num_squarings = max(1, math.ceil(math.log2(max(S, 2))))
    # Repeated squaring: after k squarings, paths of length up to 2^k are covered.
    reach = lax.fori_loop(0, num_squarings, lambda _, r: jnp.minimum(r @ r, 1.0), reach)
    return reach > 0


def hitting_time_distance(
    mdp: MDP,
    *,
    symmetric: bool = True,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
) -> jax.Array:
    """Expected first-arrival times under the fastest policy, ``[S, S]`` (thesis Part II).

    ``m(i → j) = min_π E[τ_j | s_0 = i]`` solves the stochastic-shortest-path equations
    ``m(j → j) = 0``, ``m(i → j) = 1 + min_a Σ_s' T(s'|i, a) m(s' → j)``, computed for all
    targets at once by value iteration from 0 (monotone from below).  With ``symmetric`` the
    result is ``Δ(i, j) = ½ (m(i → j) + m(j → i))``.

    Pairs where ``j`` cannot be reached from ``i`` get ``inf`` (found by a graph closure, not
    by iteration).  States from which every policy risks never arriving have unbounded
    expected times: their iterates keep growing, and entries still changing by more than
    ``tol`` after ``max_iterations`` are also set to ``inf``.
    """
    return _hitting_time(mdp, symmetric=symmetric, tol=tol, max_iterations=int(max_iterations))


@partial(jax.jit, static_argnames=("symmetric", "tol", "max_iterations"))
def _hitting_time(mdp, *, symmetric, tol, max_iterations):
    S = mdp.num_states
    reach = _reachability(mdp)
    dtype = mdp.initial.dtype
    # Unreachable targets carry a huge finite cost while iterating (inf * 0 would make NaN in
    # the dense contraction); a value that picked up any share of it (above `suspect`, far
    # beyond any real expected time) means the target can be missed for good.
    big = jnp.asarray(1e30, dtype)
    suspect = 1e15
    not_self = ~jnp.eye(S, dtype=bool)

    def backup(m):
        m = jnp.where(reach, m, big)
        new = 1.0 + jnp.min(mdp.expected_next(m), axis=1)  # [S(i), S(j)]
        return jnp.where(not_self, jnp.minimum(new, big), 0.0)

    def cond(carry):
        i, _, delta = carry
        return (i < max_iterations) & (delta >= tol)

    def body(carry):
        i, m, _ = carry
        m_new = backup(m)
        change = jnp.where(reach, jnp.abs(m_new - m), 0.0)
        return i + 1, m_new, jnp.max(change)

    m0 = jnp.zeros((S, S), dtype)
    _, m, _ = lax.while_loop(cond, body, (0, m0, jnp.asarray(jnp.inf, dtype)))
    still_moving = jnp.abs(backup(m) - m) >= tol
    m = jnp.where(reach & ~still_moving & (m < suspect), m, jnp.inf)
    return 0.5 * (m + m.T) if symmetric else m


# -- implicit differentiation at the soft-Bellman fixed point -------------------------------------
#: How :func:`soft_bellman_fixed_point` differentiates.
GRADIENTS = ("implicit", "unrolled")
#: How the implicit gradient solves its adjoint system.
ADJOINT_SOLVERS = ("iterative", "direct")


def soft_bellman_fixed_point(
    mdp: MDP,
    reward: jax.Array,
    discount: float = 0.9,
    *,
    temperature: float = 1.0,
    num_iterations: int | None = None,
    tol: float = 1e-6,
    gradient: str = "implicit",
    adjoint: str = "iterative",
) -> tuple[jax.Array, jax.Array]:
    """Soft values and Q at the soft-Bellman fixed point, differentiated implicitly.

    The forward pass is the soft value iteration of :func:`soft_value_iteration` (from 0, a
    static number of backups).  With ``gradient="implicit"`` (default) the reverse pass does
    not replay the loop: ``V* = F(V*, θ)`` with ``F(V) = τ logsumexp_a((R + γ T V) / τ)``, and
    the implicit function theorem gives, for a cotangent ``ḡ = ∂L/∂V*``,

    * the adjoint ``λ [S]`` solving ``(I − γ P_π)ᵀ λ = ḡ``, where
      ``P_π(s, s') = Σ_a π(a|s) T(s'|s, a)`` is the transition matrix of the soft policy
      ``π = softmax(Q / τ)`` (``∂F/∂V = γ P_π``);
    * ``∂L/∂R(s, a) = π(a|s) λ(s)`` (summed over ``a`` for a state reward ``R [S]``),
      ``∂L/∂γ = Σ_s λ(s) Σ_a π(a|s) (T V*)(s, a)``,
      ``∂L/∂τ = Σ_s λ(s) (V*(s) − Σ_a π(a|s) Q(s, a)) / τ`` (the soft policy's entropy),
      ``∂L/∂T(s'|s, a) = γ π(a|s) λ(s) V*(s')``.

    The direct path ``Q = R + γ T V*`` is differentiated as usual.  ``adjoint="iterative"``
    solves ``λ ← ḡ + γ P_πᵀ λ`` for as many sweeps as the forward pass (the same contraction
    ``γ^n``), ``"direct"`` builds ``P_π`` densely and calls ``jnp.linalg.solve`` (small ``S``).
    Either way the memory of the gradient is that of a few ``[S, A]`` arrays, whatever the
    number of iterations.  The gradient is that of the exact fixed point; it agrees with the
    unrolled gradient up to the contraction error ``γ^n`` of the forward iterate.
    ``gradient="unrolled"`` differentiates through the loop instead (what
    :func:`soft_value_iteration` does; memory grows with ``num_iterations``).

    Args:
      mdp: the MDP (dense or sparse).
      reward: ``[S]`` or ``[S, A]``.
      discount: ``γ ∈ [0, 1)``; a Python float when ``num_iterations`` is None.
      temperature: ``τ > 0``.
      num_iterations: backups of the forward pass (and sweeps of the iterative adjoint);
        default :func:`default_num_iterations` for ``tol``.
      tol: target contraction ``γ^n`` when ``num_iterations`` is None.
      gradient: ``"implicit"`` or ``"unrolled"``.
      adjoint: ``"iterative"`` or ``"direct"`` (implicit gradient only).

    Returns:
      ``(V [S], Q [S, A])``, the same values as :func:`soft_value_iteration`.

    Example:
      >>> from behaviorzoo.datasets import gridworld
      >>> mdp = gridworld(3, 1, actions=4)
      >>> def loss(r):
      ...     return soft_bellman_fixed_point(mdp, r, 0.5)[0].sum()
      >>> g = jax.grad(loss)(jnp.array([0.0, 0.0, 1.0]))
      >>> g.shape
      (3,)
    """
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient: expected one of {GRADIENTS}, got {gradient!r}")
    if adjoint not in ADJOINT_SOLVERS:
        raise ValueError(f"adjoint: expected one of {ADJOINT_SOLVERS}, got {adjoint!r}")
    if isinstance(temperature, int | float) and temperature <= 0:
        raise ValueError(f"temperature: expected > 0, got {temperature}")
    if num_iterations is None:
        num_iterations = default_num_iterations(discount, tol)
    if isinstance(num_iterations, bool) or int(num_iterations) < 1:
        raise ValueError(f"num_iterations: expected an integer >= 1, got {num_iterations!r}")
    _check_discount(discount)
    _reward_sa(mdp, reward)
    if gradient == "unrolled":
        return _soft_value_iteration(
            mdp, reward, discount, temperature, None, num_iterations=int(num_iterations)
        )
    return _soft_fixed_point(
        mdp, reward, discount, temperature, num_iterations=int(num_iterations), adjoint=adjoint
    )


@partial(jax.jit, static_argnames=("num_iterations", "adjoint"))
def _soft_fixed_point(mdp, reward, discount, temperature, *, num_iterations, adjoint):
    r = _reward_sa(mdp, reward)
    dtype = r.dtype
    discount = jnp.asarray(discount, dtype)
    temperature = jnp.asarray(temperature, dtype)
    v = _soft_fixed_point_values(mdp, r, discount, temperature, num_iterations, adjoint)
    return v, q_from_values(mdp, r, v, discount)


def _soft_iterate(mdp, r, discount, temperature, num_iterations):
    def body(_, v):
        return _soft_max(q_from_values(mdp, r, v, discount), temperature)

    return lax.fori_loop(0, num_iterations, body, jnp.zeros(mdp.num_states, r.dtype))


@partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _soft_fixed_point_values(mdp, r, discount, temperature, num_iterations, adjoint):
    return _soft_iterate(mdp, r, discount, temperature, num_iterations)


def _soft_fixed_point_fwd(mdp, r, discount, temperature, num_iterations, adjoint):
    # With symbolic zeros, every input leaf arrives as a CustomVJPPrimal (value, perturbed):
    # the transition model's cotangent ([S, A, S] for a dense MDP) is built only when the MDP
    # itself is differentiated.
    def is_primal(x):
        return isinstance(x, CustomVJPPrimal)

    mdp_perturbed = any(p.perturbed for p in jax.tree.leaves(mdp, is_leaf=is_primal))
    mdp, r, discount, temperature = jax.tree.map(
        lambda p: p.value, (mdp, r, discount, temperature), is_leaf=is_primal
    )
    v = _soft_iterate(mdp, r, discount, temperature, num_iterations)
    # Residuals are the fixed point and the inputs only: nothing per iteration is kept.
    # (A residual that is None when the MDP is not differentiated: a static flag.)
    return v, (mdp, r, discount, temperature, v, v if mdp_perturbed else None)


def _soft_fixed_point_bwd(num_iterations, adjoint, residuals, g):
    mdp, r, discount, temperature, v, v_for_mdp = residuals
    if isinstance(g, SymbolicZero):
        g = jnp.zeros_like(v)
    next_v = mdp.expected_next(v)  # [S, A]
    q = r + discount * next_v
    pi = jax.nn.softmax(q / temperature, axis=-1)
    if adjoint == "direct":
        eye = jnp.eye(mdp.num_states, dtype=v.dtype)
        lam = jnp.linalg.solve((eye - discount * _policy_matrix(mdp, pi)).T, g)
    else:

        def body(_, lam):
            return g + discount * _transpose_backup(mdp, lam[:, None] * pi)

        lam = lax.fori_loop(0, num_iterations, body, g)
    weights = lam[:, None] * pi  # ∂L/∂R(s, a) through V*
    r_bar = jnp.sum(weights, axis=-1, keepdims=True) if r.shape[-1] == 1 else weights
    discount_bar = jnp.sum(weights * next_v)
    temperature_bar = jnp.sum(lam * (v - jnp.sum(pi * q, axis=-1))) / temperature
    mdp_bar = None if v_for_mdp is None else _mdp_cotangent(mdp, discount * weights, v)
    return (mdp_bar, r_bar, discount_bar, temperature_bar)


def _transpose_backup(mdp: MDP, weights: jax.Array) -> jax.Array:
    """``Σ_{s,a} w(s, a) T(· | s, a)`` ``[S]``, the transpose of ``MDP.expected_next``.

    Dense: a vector-matrix product with ``T`` viewed as ``[S·A, S]`` (on the CPU about 4x
    faster than the equivalent two-axis ``einsum`` of :func:`_push_forward`)."""
    if mdp.is_sparse:
        return _push_forward(mdp, weights)
    S, A = mdp.num_states, mdp.num_actions
    return weights.reshape(S * A) @ mdp.transitions.reshape(S * A, S)


def _mdp_cotangent(mdp: MDP, scaled_weights: jax.Array, v: jax.Array) -> MDP:
    """``∂L/∂T(s'|s, a) = scaled_weights(s, a) V(s')`` in the MDP's own layout (integer
    successor lists get the ``float0`` zero cotangent; ``initial`` and ``coords`` zeros)."""
    children = []
    for name in MDP._fields:
        leaf = getattr(mdp, name)
        if leaf is None:
            children.append(None)
        elif name == "transitions":
            children.append(scaled_weights[:, :, None] * v[None, None, :])
        elif name == "probs":
            children.append(scaled_weights[:, :, None] * v[mdp.successors])
        elif name == "successors":
            children.append(np.zeros(leaf.shape, jax.dtypes.float0))
        else:
            children.append(jnp.zeros_like(leaf))
    return MDP.tree_unflatten(None, tuple(children))


_soft_fixed_point_values.defvjp(_soft_fixed_point_fwd, _soft_fixed_point_bwd, symbolic_zeros=True)
