"""Univariate slice sampling (Neal 2003) for positive hyperparameters, on the log scale."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def slice_step_positive(rng_key, x, log_density_fn, *, width: float = 1.0, max_steps: int = 16):
    """One slice-sampling update of ``x > 0`` targeting ``log_density_fn(x)``.

    Works on ``u = log x`` (density ``p(e^u) e^u``) with stepping out (at most ``max_steps``
    steps each way) and shrinkage; the update leaves the target invariant.
    """

    def logp_u(u):
        lp = log_density_fn(jnp.exp(u)) + u
        # A NaN density (e.g. a prior evaluated outside its support) counts as zero density,
        # so the slice never contains it and the shrinkage loop ends.
        return jnp.where(jnp.isnan(lp), -jnp.inf, lp)

    k_level, k_pos, k_shrink = jax.random.split(rng_key, 3)
    u0 = jnp.log(x)
    level = logp_u(u0) + jnp.log(jax.random.uniform(k_level, dtype=u0.dtype))
    left = u0 - width * jax.random.uniform(k_pos, dtype=u0.dtype)
    right = left + width

    def step_out(carry):
        lo, hi, n = carry
        lo = jnp.where(logp_u(lo) > level, lo - width, lo)
        hi = jnp.where(logp_u(hi) > level, hi + width, hi)
        return lo, hi, n + 1

    def keep_stepping(carry):
        lo, hi, n = carry
        return ((logp_u(lo) > level) | (logp_u(hi) > level)) & (n < max_steps)

    left, right, _ = lax.while_loop(keep_stepping, step_out, (left, right, 0))

    def shrink(carry):
        lo, hi, _, key, _ = carry
        key, sub = jax.random.split(key)
        u = jax.random.uniform(sub, minval=lo, maxval=hi, dtype=u0.dtype)
        accept = logp_u(u) > level
        lo = jnp.where(~accept & (u < u0), u, lo)
        hi = jnp.where(~accept & (u >= u0), u, hi)
        return lo, hi, u, key, accept

    def not_accepted(carry):
        return ~carry[4]

    _, _, u, _, _ = lax.while_loop(not_accepted, shrink, (left, right, u0, k_shrink, False))
    return jnp.exp(u)
