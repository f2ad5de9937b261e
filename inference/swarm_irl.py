"""Max-margin inverse reinforcement learning in swarms (Šošić et al., AAMAS 2017; thesis
Part III): the reward update and the IRL loop around the learners of
:mod:`behaviorzoo.inference.swarm`.

Algorithms only (jax/numpy/scipy); a *system* and a reward ``w [O]`` are those of
:mod:`behaviorzoo.inference.swarm` (the part of the swarm protocol that learning needs; one-hot
features of the local observation, ``R(o) = wᵀφ(o)``).

**Max-margin step** (:func:`max_margin`).  With ``d_j = μ_E − μ_j``,
``max_{‖w‖≤1} min_j wᵀd_j = min_{λ∈Δ} ‖Σ_j λ_j d_j‖`` (minimax theorem on two compact convex
sets), so the optimal w is the minimum-norm point ``p*`` of the convex hull of the ``d_j``,
normalised, and the margin is ``‖p*‖`` (zero, with w = 0, when ``μ_E`` lies in the hull of the
``μ_j``).  :func:`min_norm_point` finds ``p*`` exactly (Wolfe 1976, an active-set method that
ends after finitely many steps); ``method="projection"`` is Abbeel & Ng's projection method.

**IRL meta-loop** (:func:`swarm_irl`).  ``w₀ = μ_E / ‖μ_E‖``; repeat: policy update
(heterogeneous Q-learning for ``R = w``, from zeros or warm-started from the previous update's
table), value estimation (feature expectations averaged over ``num_rollouts`` simulated
trajectories; one is the paper's one-shot estimate), reward update (max margin over all
policies so far); stop when the margin is at most ``tol ‖μ_E‖``, when it has not shrunk for
``patience`` iterations, or after ``num_iterations``.  Returns the last policy, the best one
(the smallest estimated ``‖μ_E − μ_j‖``), Abbeel & Ng's mixture (the λ of the final
minimum-norm point: π_j with probability λ_j per rollout, :func:`mixture_draws`), and the
score matrix ``w_jᵀμ_k`` with which :func:`policy_step_margins` checks each policy update
against the earlier policies on its own reward.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets.checks import integer
from behaviorzoo.inference.swarm import (
    check_learning_system,
    feature_expectations,
    heterogeneous_q_learning,
    rollout_observations,
)

__all__ = [
    "IRLResult",
    "max_margin",
    "min_norm_point",
    "mixture_draws",
    "policy_step_margins",
    "swarm_irl",
]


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
      mixture_weights: ``[J]`` Abbeel & Ng's mixture: the λ of the minimum-norm point of the
        hull of the ``μ_E − μ_j`` over all J policies (λ ≥ 0, Σλ = 1), so ``Σ_j λ_j μ_j`` is
        the point of the policies' hull nearest ``μ_E``; the mixture policy draws π_j with
        probability λ_j once per rollout (:func:`mixture_draws`).
      scores: ``[J, J]`` ``scores[j, k] = w_jᵀ μ_k``, policy k's estimated value under the
        reward of iteration j (row j, column j: the policy trained on it).
      score_se: ``[J, J]`` the standard error of ``scores[j, k]`` over the ``num_rollouts``
        rollouts behind ``μ_k`` (NaN with one rollout).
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
    mixture_weights: np.ndarray
    scores: np.ndarray
    score_se: np.ndarray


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
    warm_start: bool = False,
    num_rollouts: int = 1,
    log=None,
) -> IRLResult:
    """Max-margin IRL in a swarm (module docstring): ``(μ_E, policy update, value, reward)``.

    Args:
      rng_key: PRNG key.
      system: a swarm system (what the learners of :mod:`behaviorzoo.inference.swarm` use).
      expert_observations: ``[T+1, N]`` observations of one expert run, or ``[R, T+1, N]`` of
        R runs (μ_E is then their mean); its estimator is the learner's (``estimator``).
      discount: γ of the feature expectations and of Q-learning.
      num_iterations: at most this many policy updates.
      horizon: steps of each learner rollout (default ``T``).
      estimator: ``"swarm"`` or ``"single"`` (feature expectations of agent 0 only).
      method: ``"exact"`` or ``"projection"`` max-margin step.
      tol: stop when the margin is at most ``tol ‖μ_E‖``.
      patience: also stop when the margin has not shrunk for this many iterations (the new
        policies add nothing to the hull; None: never).
      q_learning: keyword arguments of
        :func:`~behaviorzoo.inference.swarm.heterogeneous_q_learning`.
      warm_start: start each policy update's Q-learning from the previous update's Q table
        (the first from ``q_learning["q_init"]`` or zeros); else every update starts afresh.
      num_rollouts: M, the rollouts whose feature expectations are averaged into ``μ_j``
        (M = 1: one-shot, the paper's; M > 1 also gives ``score_se``).
      log: optional callable receiving one progress line per iteration.

    Returns:
      an :class:`IRLResult`.  With M = 1 and no warm start the keys are those of one-shot
      learning (a rollout's key is the ``k_roll`` of ``rng_key, k_q, k_roll = split(rng_key,
      3)``); with M > 1, ``split(k_roll, M)``.
    """
    check_learning_system(system)
    obs_e = jnp.asarray(expert_observations)
    if obs_e.ndim not in (2, 3) or obs_e.shape[-1] != system.num_agents:
        raise ValueError(
            f"expert_observations: expected [T+1, {system.num_agents}] or "
            f"[R, T+1, {system.num_agents}], got {tuple(obs_e.shape)}"
        )
    num_rollouts = integer("num_rollouts", num_rollouts, minimum=1)
    O = system.num_observations
    horizon = int(horizon or obs_e.shape[-2] - 1)
    mu_e = np.asarray(feature_expectations(obs_e, O, discount, estimator=estimator))
    mu_e = mu_e.mean(0) if mu_e.ndim == 2 else mu_e
    w = mu_e / np.linalg.norm(mu_e)
    qkw = {"discount": discount, **(q_learning or {})}
    mus, mu_runs, ws, margins, policies = [], [], [], [], []
    best_margin, stale = np.inf, 0
    for j in range(integer("num_iterations", num_iterations, minimum=1)):
        rng_key, k_q, k_roll = jax.random.split(rng_key, 3)
        res = heterogeneous_q_learning(k_q, system, w, **qkw)
        if warm_start:
            qkw["q_init"] = res.q
        policy = np.asarray(res.policy)
        if num_rollouts == 1:
            obs = rollout_observations(k_roll, system, policy, horizon)[None]
        else:
            obs = rollout_observations(k_roll, system, policy, horizon, num_runs=num_rollouts)
        runs = np.asarray(feature_expectations(obs, O, discount, estimator=estimator))
        mu_runs.append(runs)
        mus.append(runs.mean(0))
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
    mus, ws, mu_runs = np.stack(mus), np.stack(ws), np.stack(mu_runs)  # mu_runs [J, M, O]
    distances = np.linalg.norm(mu_e[None] - mus, axis=1)
    best = int(np.argmin(distances))
    lam, _ = min_norm_point(mu_e[None] - mus)
    per_run = np.einsum("jo,kmo->jkm", ws, mu_runs)  # w_jᵀ μ̂_{k, m}
    if num_rollouts > 1:
        score_se = per_run.std(-1, ddof=1) / np.sqrt(num_rollouts)
    else:
        score_se = np.full(per_run.shape[:2], np.nan)
    return IRLResult(
        weights=w,
        policy=policies[-1],
        best_policy=policies[best],
        best_index=best,
        best_weights=ws[best],
        expert_mu=mu_e,
        mus=mus,
        weights_t=ws,
        margins=np.asarray(margins),
        distances=distances,
        policies=np.stack(policies),
        mixture_weights=lam,
        scores=ws @ mus.T,
        score_se=score_se,
    )


def policy_step_margins(result: IRLResult, *, z: float = 2.0):
    """How each policy update ``j ≥ 1`` fares on its own training reward against the earlier
    policies: ``(gap [J−1], floor [J−1])`` with
    ``gap_j = w_jᵀμ_j − max_{k<j} w_jᵀμ_k`` and ``floor_j = z · sqrt(se_jj² + se_jk*²)`` (k* the
    maximising k; the standard errors of :attr:`IRLResult.score_se`, NaN with one rollout).
    The update is near-optimal for its reward when ``gap_j ≥ −floor_j``: an optimal policy for
    ``w_j`` scores at least as well as every earlier one (by the max-margin step, by at least
    the margin when the expert's behaviour is available to the learner).

    Example:
      >>> r = IRLResult(*([None] * 12), scores=np.array([[1.0, 0.0], [0.2, 0.5]]),
      ...               score_se=np.full((2, 2), 0.1))
      >>> [np.round(x, 3).tolist() for x in policy_step_margins(r)]
      [[0.3], [0.283]]
    """
    scores, se = np.asarray(result.scores), np.asarray(result.score_se)
    J = scores.shape[0]
    gap, floor = np.empty(J - 1), np.empty(J - 1)
    for j in range(1, J):
        k = int(np.argmax(scores[j, :j]))
        gap[j - 1] = scores[j, j] - scores[j, k]
        floor[j - 1] = z * np.sqrt(se[j, j] ** 2 + se[j, k] ** 2)
    return gap, floor


def mixture_draws(rng_key, mixture_weights, num_runs: int) -> np.ndarray:
    """Which policy each of ``num_runs`` rollouts of Abbeel & Ng's mixture policy runs:
    ``[num_runs]`` indices drawn independently with probabilities ``mixture_weights [J]``."""
    lam = np.asarray(mixture_weights, dtype=float)
    if lam.ndim != 1 or np.any(lam < -1e-12) or abs(lam.sum() - 1.0) > 1e-6:
        raise ValueError(
            f"mixture_weights: expected a probability vector [J], got {np.round(lam, 4)}"
        )
    num_runs = integer("num_runs", num_runs, minimum=1)
    logits = jnp.log(jnp.clip(jnp.asarray(lam), 0.0, None))
    return np.asarray(jax.random.categorical(rng_key, logits, shape=(num_runs,)))
