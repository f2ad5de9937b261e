"""Part III, beyond the paper: a Bayesian posterior over a swarm's reward weights.

The swarm's agents share a reward on the local observation, ``R(o) = wᵀφ(o)`` (one-hot φ).
With successor features ``ψ(o, a)`` of the expert's swarm
(:func:`behaviorzoo.inference.swarm.successor_features`: the discounted feature counts after
taking ``a`` at ``o`` and following the expert), the action values are linear in the weights,
``Q_w(o, a) = wᵀψ(o, a)``.  The story: weights from a Gaussian prior, every observed expert
action Boltzmann-rational in them::

    w_k ~ N(0, σ²)                                 k = 1..K
    a_m | o_m, w ~ Categorical(softmax_a(β wᵀψ(o_m, a)))   m = 1..M

Only differences of ``Q`` between actions enter, so directions of ``w`` that leave every
``ψ(o, a) − ψ(o, a')`` unchanged (e.g. adding a constant to all ``w`` when ``ψ`` rows sum to
``1/(1−γ)``) are not identified by the data: there the posterior is the prior.  The likelihood
is log-concave in ``w``, so NUTS handles it well.

Several independent data sets can be fitted at once: ``observations``/``actions`` of shape
``[B, M]`` give weights ``[B, K]`` under a ``"datasets"`` plate (used to check calibration).

The likelihood depends on the data only through the action counts ``n(o, a)`` (how often the
expert took ``a`` at ``o``).  :func:`swarm_reward_count_model` tells the same story grouped by
observation -- the ``n(o) = Σ_a n(o, a)`` actions taken at ``o`` are multinomial,
``n(o, ·) | w ~ Multinomial(n(o), softmax(β wᵀψ(o, ·)))`` -- so its posterior is the same,
while one gradient costs ``O·A·K`` instead of ``M·A·K`` (a swarm run gives ``M = N·T``
actions: 1.25 · 10⁵ for a 50 × 50 Ising grid over 50 steps).  Its log density differs from the
per-step model's by the log multinomial coefficients, a constant in ``w``.

**The log density in float32.**  NumPyro's multinomial log probability with logits is
``Σ_a n(o, a) ℓ_a − n(o) logsumexp(ℓ) + log-coefficients``: terms of size ``n(o)·|ℓ|`` that
cancel.  A deterministic expert's counts sit on one action per observation, where the log
probability is nearly zero, so the sum is a small difference of large numbers: for the full
100 × 100 Ising demonstration (5 · 10⁵ actions, logits up to ≈ 15) its float32 round-off is
about ±1 (sd 0.9 along a line through the mode), enough to make NUTS's energy error random and
its step size adapt to zero.  :func:`count_log_joint` is the same log joint up to a constant in
``w``, summed as ``Σ n(o, a) log π_w(a|o)`` with each log probability computed to relative
precision (``log π = ℓ_a − ℓ_max − log1p(Σ_{a' ≠ argmax} exp(ℓ_{a'} − ℓ_max))``), so its
round-off is that of its value (≈ 10⁻³ there), not of the counts times the logits; and its
gradient is summed from the terms ``n(o)·π(a'|o)`` it is made of (error ≈ 10⁻⁴ there), not as
a difference of ``n(o)`` and ``n(o)·π(argmax|o)`` (error ≈ 0.05 there, and ≈ 4 at a hundred
times the counts, where NUTS's step size shrank tenfold again).
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from behaviorzoo.datasets.checks import is_concrete, real

__all__ = ["count_log_joint", "reward_policy", "swarm_reward_count_model", "swarm_reward_model"]


def reward_policy(psi, w, beta=1.0):
    """Boltzmann policy ``π(a|o) ∝ exp(β wᵀψ(o, a))``: ``psi [O, A, K]``, ``w [..., K]`` ->
    ``[..., O, A]``."""
    q = jnp.einsum("oak,...k->...oa", jnp.asarray(psi), jnp.asarray(w))
    return jax.nn.softmax(beta * q, axis=-1)


def _check(psi, observations, actions, beta, prior_scale):
    psi = np.asarray(psi)
    if psi.ndim != 3 or not np.all(np.isfinite(psi)):
        raise ValueError(f"psi: expected finite successor features [O, A, K], got {psi.shape}")
    obs = np.asarray(observations)
    if obs.ndim not in (1, 2) or not np.issubdtype(obs.dtype, np.integer):
        raise ValueError(f"observations: expected integers of shape [M] or [B, M], got {obs.shape}")
    if obs.size and (obs.min() < 0 or obs.max() >= psi.shape[0]):
        raise ValueError(f"observations: expected values in 0..{psi.shape[0] - 1}")
    if actions is not None:
        act = np.asarray(actions)
        if act.shape != obs.shape:
            raise ValueError(
                f"actions: expected the shape of observations {obs.shape}, got {act.shape}"
            )
        if act.size and (act.min() < 0 or act.max() >= psi.shape[1]):
            raise ValueError(f"actions: expected values in 0..{psi.shape[1] - 1}")
    real("beta", beta, positive=True)
    real("prior_scale", prior_scale, positive=True)


def _weights(num_features, num_datasets, prior_scale):
    """The weights' prior, shared by both models: ``w ~ N(0, σ²)`` per feature, ``[K]`` or,
    for ``num_datasets`` independent data sets, ``[B, K]`` under a ``"datasets"`` plate
    (returned too, for the likelihood).  The site ``"w"`` itself is ``[B, 1, K]`` batched."""
    if num_datasets is None:
        datasets = contextlib.nullcontext()
    else:
        datasets = numpyro.plate("datasets", num_datasets, dim=-2)
    with datasets:
        w = numpyro.sample("w", dist.Normal(0.0, prior_scale).expand((num_features,)).to_event(1))
    return datasets, (w if num_datasets is None else w[:, 0])


def swarm_reward_model(psi, observations, actions=None, *, beta=1.0, prior_scale=1.0):
    """NumPyro program: reward weights ``"w"`` and Boltzmann expert actions ``"actions"``.

    Args:
      psi: successor features ``[O, A, K]``.
      observations: ``[M]`` (or ``[B, M]``: B independent data sets) observation indices.
      actions: the expert's actions, same shape (None: sample them, e.g. for prior checks).
      beta: rationality (inverse temperature) β.
      prior_scale: σ of the Gaussian prior on each weight.

    Example:
      >>> import jax, numpy as np
      >>> from numpyro.infer import Predictive
      >>> psi = np.random.default_rng(0).normal(size=(4, 2, 3))
      >>> draws = Predictive(swarm_reward_model, num_samples=2)(
      ...     jax.random.key(0), psi, np.array([0, 1, 3]))
      >>> draws["w"].shape, draws["actions"].shape
      ((2, 3), (2, 3))
    """
    if is_concrete(observations):
        _check(psi, observations, actions, beta, prior_scale)
    psi = jnp.asarray(psi)
    obs = jnp.asarray(observations)
    batched = obs.ndim == 2
    datasets, w = _weights(psi.shape[-1], obs.shape[0] if batched else None, prior_scale)
    if batched:
        q = jnp.einsum("bmak,bk->bma", psi[obs], w)
    else:
        q = jnp.einsum("mak,k->ma", psi[obs], w)
    with datasets, numpyro.plate("steps", obs.shape[-1], dim=-1):
        numpyro.sample("actions", dist.Categorical(logits=beta * q), obs=actions)


def _check_counts(psi, action_counts, beta, prior_scale):
    psi = np.asarray(psi)
    if psi.ndim != 3 or not np.all(np.isfinite(psi)):
        raise ValueError(f"psi: expected finite successor features [O, A, K], got {psi.shape}")
    n = np.asarray(action_counts)
    if (
        n.ndim not in (2, 3)
        or n.shape[-2:] != psi.shape[:2]
        or not np.issubdtype(n.dtype, np.integer)
    ):
        raise ValueError(
            f"action_counts: expected integers of shape ({psi.shape[0]}, {psi.shape[1]}) or "
            f"(B, {psi.shape[0]}, {psi.shape[1]}) (one count per observation and action), "
            f"got {n.shape} {n.dtype}"
        )
    if n.size and n.min() < 0:
        raise ValueError("action_counts: expected non-negative counts")
    real("beta", beta, positive=True)
    real("prior_scale", prior_scale, positive=True)


def swarm_reward_count_model(psi, action_counts, *, beta=1.0, prior_scale=1.0):
    """The story of :func:`swarm_reward_model` grouped by observation (module docstring).

    Args:
      psi: successor features ``[O, A, K]``.
      action_counts: ``[O, A]`` (or ``[B, O, A]``: B independent data sets) integer counts
        ``n(o, a)`` of the expert's actions, the observed site ``"action_counts"``.
      beta: rationality (inverse temperature) β.
      prior_scale: σ of the Gaussian prior on each weight.

    The weights ``"w"`` have shape ``[K]`` (``[B, 1, K]`` batched, like the per-step model).

    Example:
      >>> import jax, numpy as np
      >>> from numpyro.infer.util import log_density
      >>> psi = np.random.default_rng(0).normal(size=(4, 2, 3))
      >>> counts = np.array([[3, 0], [1, 1], [0, 0], [0, 2]])
      >>> lp, _ = log_density(swarm_reward_count_model, (psi, counts), {}, {"w": np.zeros(3)})
      >>> bool(np.isfinite(lp))
      True
    """
    if is_concrete(action_counts):
        _check_counts(psi, action_counts, beta, prior_scale)
    psi = jnp.asarray(psi)
    counts = jnp.asarray(action_counts)
    batched = counts.ndim == 3
    datasets, w = _weights(psi.shape[-1], counts.shape[0] if batched else None, prior_scale)
    q = jnp.einsum("oak,bk->boa", psi, w) if batched else jnp.einsum("oak,k->oa", psi, w)
    with datasets, numpyro.plate("observations", psi.shape[0], dim=-1):
        numpyro.sample(
            "action_counts",
            dist.Multinomial(total_count=counts.sum(-1), logits=beta * q),
            obs=counts,
        )


def count_log_joint(psi, action_counts, w, *, beta=1.0, prior_scale=1.0):
    """The log joint of :func:`swarm_reward_count_model` (one data set) up to a constant in
    ``w``, accurate in float32 (module docstring):

        Σ_{o,a} n(o, a) log softmax_a(β wᵀψ(o, ·)) − ‖w‖² / (2σ²)

    (the constants left out: the log multinomial coefficients and the prior's normaliser).
    ``psi [O, A, K]``, ``action_counts [O, A]``, ``w [K]`` -> a scalar in ``psi``'s dtype.
    Internal: the inputs are trusted (validate with the model); used as NUTS's potential.

    Example:
      >>> import numpy as np
      >>> psi = np.random.default_rng(0).normal(size=(4, 2, 3))
      >>> counts = np.array([[3, 0], [1, 1], [0, 0], [0, 2]])
      >>> round(float(count_log_joint(psi, counts, np.zeros(3))), 4)  # 7 actions, π = 1/2
      -4.852
    """
    psi = jnp.asarray(psi)
    w = jnp.asarray(w, psi.dtype)
    logits = beta * jnp.einsum("oak,k->oa", psi, w)
    is_top = jax.nn.one_hot(jnp.argmax(logits, axis=-1), logits.shape[-1], dtype=bool)
    top = jnp.sum(jnp.where(is_top, logits, 0.0), axis=-1, keepdims=True)
    shifted = logits - top
    # log Σ_a exp(shifted_a) = log1p(Σ over all but one maximal a): for the expert's action,
    # nearly always the maximal one, log π is then a tiny number known to relative precision,
    # where jax.nn.log_softmax would round log(1 + tiny) to a multiple of float32's epsilon.
    # The maximal action's log π is -log_norm itself, not (its logit - top) - log_norm: that
    # zero would send n(o) and -n(o)(1 - π) through the gradient, which cancel to n(o)·ε
    # (4 at 5 · 10⁷ actions) where the gradient wants n(o)·Σ_{a' ≠ top} π(a'|o).
    others = jnp.where(is_top, 0.0, jnp.exp(shifted))
    log_norm = jnp.log1p(jnp.sum(others, axis=-1, keepdims=True))
    log_pi = jnp.where(is_top, 0.0, shifted) - log_norm
    counts = jnp.asarray(action_counts).astype(psi.dtype)
    return jnp.sum(counts * log_pi) - 0.5 * jnp.sum(w**2) / prior_scale**2
