"""The baselines of thesis ch. 3 and ch. 6: ML-/MAP-EM policy recognition and two IRL methods.

* :func:`em_policy` -- a *deterministic* policy ``μ: S → A`` from (noisy) state observations
  by expectation maximisation in the HMM with transition matrix ``P_μ(i, j) = T(j | i, μ(i))``
  (thesis ch. 3): forward-backward E-step, per-state M-step
  ``μ(i) = argmax_a Σ_t Σ_j ξ_t(i, j) log T(j | i, a)``, optionally with a Potts smoothness
  prior solved by ICM sweeps (MAP-EM); restarts from random policies, the best by the
  objective each one maximises (the likelihood for ML-EM, the posterior for MAP-EM).
* :func:`maxent_irl` -- maximum-entropy IRL (Ziebart et al. 2008) with a linear state reward
  ``R(s) = w·φ(s)``; the expert acts by the soft-optimal policy
  ``π(a|s) = exp((Q(s, a) − V(s)) / τ)`` of soft value iteration, and ``w`` maximises the
  likelihood of the demonstrated actions ``Π_t π(a_t|s_t)`` and, where an action is missing,
  of the move with the action summed out, ``Σ_a π(a|s_t) T(s_{t+1}|s_t, a)``, by Adam (optax)
  through the differentiable planner.
* :func:`max_margin_irl` -- apprenticeship learning by the projection method (Abbeel & Ng
  2004): feature expectations ``μ = E[Σ_t γ^t φ(s_t)]`` of the expert are matched by greedy
  policies of rewards ``w·φ``.

All take :class:`~behaviorzoo.datasets.Trajectories` on a finite :class:`MDP` and return a
stochastic policy ``[S, A]`` (deterministic ones as one-hot rows) plus diagnostics.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from behaviorzoo.datasets.core import MDP, MISSING_ACTION, NO_NEIGHBOUR, Trajectories

from . import planning

#: ICM's mark for a state whose action no data and no decided neighbour has fixed yet.
UNDECIDED = -1


class EMResult(NamedTuple):
    policy: jax.Array  # [S, A] one-hot rows of the deterministic policy μ
    actions: jax.Array  # [S] μ
    log_likelihood: jax.Array  # of the best restart
    history: jax.Array  # [num_restarts, num_iterations] log-likelihood per iteration
    log_objective: jax.Array  # of the best restart: log-likelihood (+ log prior for MAP-EM)


def _transition_pairs(demos: Trajectories):
    mask = np.asarray(demos.mask)
    states = np.asarray(demos.states)
    valid = mask[:, :-1] & mask[:, 1:]
    return jnp.asarray(states[:, :-1]), jnp.asarray(states[:, 1:]), jnp.asarray(valid)


def _check(demos, mdp):
    if not isinstance(mdp, MDP):
        raise ValueError(f"mdp: expected a finite MDP, got {type(mdp).__name__}")
    if not isinstance(demos, Trajectories):
        raise ValueError(f"demos: expected Trajectories, got {type(demos).__name__}")
    demos.validate_for(mdp)


def expected_transitions(P, emission, initial, mask):
    """Expected transition counts ``Σ_t ξ_t(i, j)`` of one HMM sequence (forward-backward).

    ``ξ_t(i, j) = p(s_t = i, s_{t+1} = j | y) ∝ α_t(i) P(i, j) O(y_{t+1} | j) β_{t+1}(j)``.
    The sum over t is formed as ``P ⊙ (Σ_t α̃_t ⊗ b̃_t)`` -- one outer-product sum instead of
    ``T`` matrices of size ``S × S``.

    Args:
      P: ``[S, S]`` transition matrix; emission: ``[T, S]`` likelihoods ``O(y_t | s)``;
      initial: ``[S]``; mask: ``[T]`` valid steps (a prefix).

    Returns:
      ``(counts [S, S], log_likelihood)``.
    """

    def fwd(carry, inp):
        alpha, ll = carry
        e, m = inp
        a = (alpha @ P) * e
        c = jnp.sum(a)
        a_new = jnp.where(m, a / jnp.where(m, c, 1.0), alpha)
        return (a_new, ll + jnp.where(m, jnp.log(c), 0.0)), a_new

    a0 = initial * emission[0]
    c0 = jnp.sum(a0)
    (_, ll), alphas = lax.scan(fwd, (a0 / c0, jnp.log(c0)), (emission[1:], mask[1:]))
    alphas = jnp.concatenate([(a0 / c0)[None], alphas], 0)  # [T, S]

    def bwd(beta, inp):
        e, m = inp
        b = P @ (e * beta)
        b = b / jnp.sum(b)
        b_new = jnp.where(m, b, beta)
        return b_new, b_new

    S = P.shape[0]
    _, betas = lax.scan(bwd, jnp.ones(S), (emission[1:], mask[1:]), reverse=True)
    betas = jnp.concatenate([betas, jnp.ones((1, S))], 0)
    left = alphas[:-1]  # α_t
    right = emission[1:] * betas[1:]  # O(y_{t+1} | j) β_{t+1}(j)
    norm = jnp.einsum("ti,ij,tj->t", left, P, right)
    weight = jnp.where(mask[1:], 1.0 / jnp.where(mask[1:], norm, 1.0), 0.0)
    counts = P * ((left * weight[:, None]).T @ right)
    return counts, ll


def em_policy(
    rng_key: jax.Array,
    demos: Trajectories,
    mdp: MDP,
    *,
    observation: jax.Array | None = None,
    coupling: float = 0.0,
    neighbours: jax.Array | None = None,
    action_prior: jax.Array | None = None,
    num_restarts: int = 5,
    num_iterations: int = 30,
    icm_sweeps: int = 10,
) -> EMResult:
    """ML-EM (``coupling = 0``) or MAP-EM with a Potts prior (``coupling > 0``), thesis ch. 3.

    Args:
      rng_key: PRNG key for the random initial policies of the restarts.
      demos: observed trajectories; ``demos.states`` are observations ``y_t``.
      mdp: the known transition model.
      observation: ``[S, Y]`` observation model ``O(y | s)`` (default: identity, the states
        are observed and the E-step is exact counting).
      coupling: Potts strength ``J >= 0`` of ``p(μ) ∝ exp(J Σ_{i~j} 1[μ(i) = μ(j)])``.
      neighbours: ``[S, D]`` padded neighbour lists (-1) for the Potts prior.
      action_prior: ``[A]`` prior probabilities ``ρ(a)`` added to the M-step (optional).
    """
    _check(demos, mdp)
    if coupling < 0:
        raise ValueError(f"coupling: expected >= 0, got {coupling}")
    if coupling > 0 and neighbours is None:
        raise ValueError("neighbours: a Potts prior (coupling > 0) needs neighbour lists")
    T = mdp.to_dense()
    S, A = mdp.num_states, mdp.num_actions
    O = jnp.eye(S, dtype=T.dtype) if observation is None else jnp.asarray(observation, T.dtype)
    if O.shape[0] != S:
        raise ValueError(f"observation: expected shape [{S}, Y], got {O.shape}")
    y = jnp.asarray(demos.states)
    mask = jnp.asarray(demos.mask)
    emission = O[:, y].transpose(1, 2, 0)  # [N, T, S]
    logT = jnp.log(jnp.maximum(T, jnp.finfo(T.dtype).tiny))
    log_rho = jnp.zeros(A) if action_prior is None else jnp.log(jnp.asarray(action_prior))
    nb = (
        jnp.full((S, 1), NO_NEIGHBOUR, jnp.int32) if neighbours is None else jnp.asarray(neighbours)
    )
    mus, lls, hist, objectives = _em_restarts(
        jax.random.split(rng_key, num_restarts),
        T,
        logT,
        emission,
        mask,
        jnp.asarray(mdp.initial, T.dtype),
        log_rho,
        nb,
        jnp.asarray(coupling, T.dtype),
        num_iterations=num_iterations,
        icm_sweeps=icm_sweeps,
        icm=coupling > 0,
        with_prior=coupling > 0 or action_prior is not None,
    )
    best = int(jnp.argmax(objectives))
    mu = mus[best]
    return EMResult(jax.nn.one_hot(mu, A), mu, lls[best], hist, objectives[best])


# One compiled program per shape and option set, the data as arguments (not constants): the
# restarts of a new data set of the same shapes reuse it.
@partial(jax.jit, static_argnames=("num_iterations", "icm_sweeps", "icm", "with_prior"))
def _em_restarts(
    keys,
    T,
    logT,
    emission,
    mask,
    initial,
    log_rho,
    nb,
    coupling,
    *,
    num_iterations,
    icm_sweeps,
    icm,
    with_prior,
):
    """The EM restarts of :func:`em_policy`, one per key: ``(μ, ll, history, objective)``."""
    S, A = T.shape[0], T.shape[1]

    def e_step(mu):
        # A floor keeps transitions that μ deems impossible (deterministic dynamics, a random
        # start) from zeroing the likelihood; it perturbs P by at most 1e-6.
        P = (1 - 1e-6) * T[jnp.arange(S), mu] + 1e-6 / S  # [S, S]
        xi, ll = jax.vmap(lambda e, m: expected_transitions(P, e, initial, m))(emission, mask)
        return jnp.sum(xi, axis=0), jnp.sum(ll)

    def log_prior(mu):
        """``log p(μ)`` up to a constant: Potts agreements over neighbour pairs + ``Σ log ρ``."""
        nbv = jnp.where(nb != NO_NEIGHBOUR, mu[jnp.clip(nb, 0)], UNDECIDED)
        agree = jnp.sum((nbv == mu[:, None]) & (nb != NO_NEIGHBOUR)) / 2  # each pair counted twice
        return coupling * agree + jnp.sum(log_rho[mu])

    def icm_order(visited):
        """Visited states first, then the others by graph distance from them: ICM then
        carries the data outwards instead of freezing the random start at unvisited states."""

        def grow(reached, _):
            nbr = jnp.where(nb != NO_NEIGHBOUR, reached[jnp.clip(nb, 0)], False)
            return reached | jnp.any(nbr, axis=1), reached

        _, layers = lax.scan(grow, visited, None, length=S)
        dist = S - jnp.sum(layers, axis=0)  # steps until reached (S if never)
        return jnp.argsort(dist, stable=True)

    def m_step(key, xi, mu):
        score = jnp.einsum("ij,iaj->ia", xi, logT) + log_rho  # [S, A]
        if not icm:
            return jnp.argmax(score, -1)
        visited = jnp.sum(xi, axis=1) > 0
        order = icm_order(visited)
        mu = jnp.where(visited, mu, UNDECIDED)
        noise = jax.random.uniform(key, (icm_sweeps, S, A)) * 1e-6  # random tie-breaking

        def sweep(mu, tie):
            def site(mu, i):
                decided = jnp.where(nb[i] != NO_NEIGHBOUR, mu[jnp.clip(nb[i], 0)], UNDECIDED)
                votes = jnp.sum(jax.nn.one_hot(decided, A), 0)  # UNDECIDED votes for nothing
                best = jnp.argmax(score[i] + coupling * votes + tie[i])
                # An unvisited state with no decided neighbour stays undecided.
                keep = ~visited[i] & (jnp.sum(votes) == 0)
                return mu.at[i].set(jnp.where(keep, mu[i], best)), None

            return lax.scan(site, mu, order)[0], None

        mu = lax.scan(sweep, mu, noise)[0]
        # States cut off from every visited one: any action is a mode; take ρ's.
        return jnp.where(mu == UNDECIDED, jnp.argmax(log_rho), mu)

    def run(key):
        k0, k_it = jax.random.split(key)
        mu0 = jax.random.randint(k0, (S,), 0, A)

        def it(mu, k):
            xi, ll = e_step(mu)
            return m_step(k, xi, mu), ll

        mu, lls = lax.scan(it, mu0, jax.random.split(k_it, num_iterations))
        ll = e_step(mu)[1]
        objective = ll + log_prior(mu) if with_prior else ll
        return mu, ll, lls, objective

    return jax.vmap(run)(keys)


class IRLResult(NamedTuple):
    policy: jax.Array  # [S, A]
    reward: jax.Array  # [S]
    weights: jax.Array  # [F]
    history: jax.Array  # objective per iteration


def _features(mdp: MDP, features) -> jax.Array:
    """State features ``[S, F]`` (default one-hot: a free reward per state)."""
    S = mdp.num_states
    phi = jnp.eye(S) if features is None else jnp.asarray(features)
    if phi.ndim != 2 or phi.shape[0] != S:
        raise ValueError(f"features: expected shape [{S}, F], got {phi.shape}")
    return phi


def maxent_irl(
    demos: Trajectories,
    mdp: MDP,
    *,
    features: jax.Array | None = None,
    discount: float = 0.9,
    temperature: float = 1.0,
    learning_rate: float = 0.1,
    num_steps: int = 300,
    l2: float = 1e-3,
    use_actions: bool = True,
) -> IRLResult:
    """Maximum-entropy IRL with a linear state reward, fitted by optax Adam.

    Objective (to maximise), per observed step, normalised by the number of terms:
    ``log π_w(a_t | s_t)`` where the action ``a_t`` is observed (Ziebart et al.'s likelihood
    of the demonstrated actions; ``log T(s_{t+1} | s_t, a_t)`` does not depend on ``w`` and is
    left out), and ``log Σ_a π_w(a | s_t) T(s_{t+1} | s_t, a)`` for a move whose action is
    missing (state-only steps, actions summed out), minus ``l2 ‖w‖²``; ``π_w`` is the
    soft-optimal policy of ``R = φ w`` (discounted soft value iteration).

    Args:
      features: ``[S, F]`` state features (default: one-hot, a free reward per state).
      use_actions: score the observed actions (default True); False treats every step as
        state-only (the transitions alone), e.g. as an ablation.
    """
    _check(demos, mdp)
    phi = _features(mdp, features)
    s, s_next, moved = _transition_pairs(demos)
    mask = jnp.asarray(demos.mask)
    states = jnp.asarray(demos.states)
    if demos.actions is None or not use_actions:
        actions = jnp.full(states.shape, MISSING_ACTION, jnp.int32)
    else:
        actions = jnp.asarray(demos.actions)
    observed = mask & (actions != MISSING_ACTION)  # [N, T]
    summed = moved & ~observed[:, :-1]  # moves scored with the action summed out
    num_terms = jnp.maximum(jnp.sum(observed) + jnp.sum(summed), 1)
    num_iter = planning.default_num_iterations(discount, 1e-6)
    data = (states, actions, observed, s, s_next, summed, num_terms)
    w, hist, pi = _maxent_train(
        mdp,
        phi,
        data,
        discount=float(discount),
        temperature=float(temperature),
        learning_rate=float(learning_rate),
        l2=float(l2),
        num_steps=int(num_steps),
        num_iter=int(num_iter),
    )
    return IRLResult(pi, phi @ w, w, hist)


@partial(
    jax.jit,
    static_argnames=("discount", "temperature", "learning_rate", "l2", "num_steps", "num_iter"),
)
def _maxent_train(
    mdp,
    phi,
    data,
    *,
    discount,
    temperature,
    learning_rate,
    l2,
    num_steps,
    num_iter,
):
    """Adam on the MaxEnt IRL objective of :func:`maxent_irl`: ``(w, loss history, π_w)``.

    One compiled program per shapes and settings; the data are arguments, so a new data set of
    the same shapes (the next repetition of an experiment) reuses it."""
    states, actions, observed, s, s_next, summed, num_terms = data

    def policy_of(w):
        _, Q = planning.soft_value_iteration(
            mdp, phi @ w, discount, temperature=temperature, num_iterations=num_iter
        )
        return jax.nn.softmax(Q / temperature, axis=-1)

    def loss(w):
        pi = policy_of(w)
        log_pi_a = jnp.log(jnp.take_along_axis(pi[states], jnp.maximum(actions, 0)[..., None], -1))
        lik = jnp.sum(
            pi[s]
            * mdp.transition_prob(s[..., None], jnp.arange(mdp.num_actions), s_next[..., None]),
            -1,
        )
        total = jnp.sum(jnp.where(observed, log_pi_a[..., 0], 0.0))
        total = total + jnp.sum(jnp.where(summed, jnp.log(jnp.where(summed, lik, 1.0)), 0.0))
        return -total / num_terms + l2 * jnp.sum(w**2)

    opt = optax.adam(learning_rate)

    def step(carry, _):
        w, st = carry
        value, g = jax.value_and_grad(loss)(w)
        upd, st = opt.update(g, st, w)
        return (optax.apply_updates(w, upd), st), value

    w0 = jnp.zeros(phi.shape[1])
    (w, _), hist = lax.scan(step, (w0, opt.init(w0)), None, length=num_steps)
    return w, hist, policy_of(w)


def max_margin_irl(
    demos: Trajectories,
    mdp: MDP,
    *,
    features: jax.Array | None = None,
    discount: float = 0.9,
    num_iterations: int = 30,
    tol: float = 1e-4,
) -> IRLResult:
    """Apprenticeship learning via the projection method (Abbeel & Ng 2004).

    ``μ_E = (1/N) Σ_n Σ_t γ^t φ(s_{n,t})``; start from a random greedy policy; repeat:
    project ``μ_E`` onto the line through the previous projection ``μ̄`` and the newest
    policy's feature expectation, set ``w = μ_E − μ̄``, and add the greedy (hard-VI) policy of
    ``R = φ w``.  Feature expectations of a policy are discounted state occupancies from the
    demonstrations' empirical start distribution over their horizon.

    Returns the visited greedy policy (ties split uniformly) whose feature expectations are
    closest to the expert's, with its reward.
    """
    _check(demos, mdp)
    S, A = mdp.num_states, mdp.num_actions
    phi = _features(mdp, features)
    states, mask = np.asarray(demos.states), np.asarray(demos.mask)
    H = states.shape[1]
    disc = discount ** np.arange(H)
    mu_E = np.zeros(phi.shape[1])
    for n in range(states.shape[0]):
        mu_E += (np.asarray(phi)[states[n]] * (disc * mask[n])[:, None]).sum(0)
    mu_E /= states.shape[0]
    start = np.bincount(states[:, 0], minlength=S) / states.shape[0]

    def greedy(w):
        _, Q = planning.value_iteration(mdp, phi @ w, discount)
        best = Q >= Q.max(-1, keepdims=True) - 1e-9
        return best / best.sum(-1, keepdims=True)

    def feature_expectation(pi):
        occ = planning.state_occupancy(mdp, pi, H, initial=jnp.asarray(start), discount=discount)
        return np.asarray(occ @ phi)

    pi = jnp.full((S, A), 1.0 / A)
    mu_bar = feature_expectation(pi)
    hist = []
    w = mu_E - mu_bar
    best = (np.inf, pi, w)
    for _ in range(num_iterations):
        margin = float(np.linalg.norm(w))
        hist.append(margin)
        if margin < tol:
            break
        pi = greedy(jnp.asarray(w))
        mu = feature_expectation(pi)
        gap = float(np.linalg.norm(mu_E - mu))
        if gap < best[0]:
            best = (gap, pi, w)
        d = mu - mu_bar
        denom = float(d @ d)
        if denom > 0:
            mu_bar = mu_bar + (d @ (mu_E - mu_bar)) / denom * d
        w = mu_E - mu_bar
    # The policy whose feature expectations come closest to the expert's (Abbeel & Ng pick
    # among the visited policies; the final w itself can be ~0 and carry no policy).
    _, pi, w = best
    return IRLResult(pi, phi @ jnp.asarray(w), jnp.asarray(w), jnp.asarray(hist))
