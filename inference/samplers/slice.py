"""Univariate slice sampling (Neal 2003) for positive hyperparameters, on the log scale."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def slice_step_positive(
    rng_key, x, log_density_fn, *, width: float = 1.0, max_steps: int = 32, max_shrink: int = 200
):
    """One slice-sampling update of ``x > 0`` targeting ``log_density_fn(x)``.

    Works on ``u = log x`` (density ``p(e^u) e^u``) with stepping out and shrinkage (Neal 2003,
    figs. 3 and 5).  Stepping out takes at most ``max_steps`` steps of ``width`` in all, split
    at random between the two sides (``J = ⌊m V⌋`` to the left, ``m − 1 − J`` to the right,
    ``V ~ U(0, 1)``): that random split is what keeps the update exact when the limit is
    reached (a fixed limit per side is not, for slices wider than it).

    Returns NaN when no point of the slice is found: when the log density at ``x`` is not
    finite (NaN, ``±inf``), the shrinkage, which closes in on ``x``, may never accept (it
    accepts only points of finite density, and only if the shrinking bracket still holds
    some), so it stops after ``max_shrink`` proposals.  With a finite density at ``x`` the
    bracket shrinks onto ``x``, which is always accepted, long before that (float32 has 24 bits
    to halve).  Callers turn the NaN into an error (``fit`` names the parameter).
    """

    def logp_u(u):
        lp = log_density_fn(jnp.exp(u)) + u
        # A NaN density (e.g. a prior evaluated outside its support) counts as zero density,
        # so the slice never contains it and the shrinkage loop ends.
        return jnp.where(jnp.isnan(lp), -jnp.inf, lp)

    k_level, k_pos, k_split, k_shrink = jax.random.split(rng_key, 4)
    u0 = jnp.log(x)
    level = logp_u(u0) + jnp.log(jax.random.uniform(k_level, dtype=u0.dtype))
    left = u0 - width * jax.random.uniform(k_pos, dtype=u0.dtype)
    right = left + width
    steps_left = jnp.floor(max_steps * jax.random.uniform(k_split, dtype=u0.dtype))
    steps_left = steps_left.astype(jnp.int32)
    steps_right = max_steps - 1 - steps_left

    def step_left(carry):
        lo, n = carry
        return lo - width, n - 1

    def more_left(carry):
        lo, n = carry
        return (n > 0) & (logp_u(lo) > level)

    left, _ = lax.while_loop(more_left, step_left, (left, steps_left))

    def step_right(carry):
        hi, n = carry
        return hi + width, n - 1

    def more_right(carry):
        hi, n = carry
        return (n > 0) & (logp_u(hi) > level)

    right, _ = lax.while_loop(more_right, step_right, (right, steps_right))

    def shrink(carry):
        lo, hi, _, key, _, n = carry
        key, sub = jax.random.split(key)
        u = jax.random.uniform(sub, minval=lo, maxval=hi, dtype=u0.dtype)
        accept = logp_u(u) > level
        lo = jnp.where(~accept & (u < u0), u, lo)
        hi = jnp.where(~accept & (u >= u0), u, hi)
        return lo, hi, u, key, accept, n + 1

    def not_accepted(carry):
        return ~carry[4] & (carry[5] < max_shrink)

    init = (left, right, u0, k_shrink, jnp.asarray(False), jnp.int32(0))
    _, _, u, _, accepted, _ = lax.while_loop(not_accepted, shrink, init)
    return jnp.where(accepted, jnp.exp(u), jnp.nan)
