"""The slice step on the log scale stays exact when its stepping-out limit is reached.

Target: ``log x`` uniform on [−40, 0] (density ``1/x`` on ``[e^−40, 1]``), a slice 40 widths
wide, stepped out at most 8 widths in all.  With a fixed limit per side (the earlier code) the
stationary histogram bulged in the middle (0.09 at the ends against 0.157 in the centre, exact
0.125); Neal's random split of the limit between the sides keeps it uniform.
"""

import jax
import jax.numpy as jnp
import numpy as np
from stats_helpers import chi_square_pvalue

from behaviorzoo.inference.samplers.slice import slice_step_positive

FALSE_ALARM = 1e-3
LOW = -40.0


def log_density(x):
    u = jnp.log(x)
    return jnp.where((u > LOW) & (u < 0.0), -u, -jnp.inf)


def test_slice_step_is_exact_when_the_stepping_out_limit_binds():
    def chain(key):
        def body(x, k):
            x = slice_step_positive(k, x, log_density, max_steps=8)
            return x, jnp.log(x)

        return jax.lax.scan(body, jnp.exp(jnp.asarray(-20.0)), jax.random.split(key, 6000))[1]

    u = np.asarray(jax.jit(jax.vmap(chain))(jax.random.split(jax.random.PRNGKey(0), 32)))
    draws = u[:, 1000::25].ravel()  # thinned well past the chain's autocorrelation
    counts, _ = np.histogram(draws, bins=8, range=(LOW, 0.0))
    assert chi_square_pvalue(counts, np.full(8, 1 / 8)) > FALSE_ALARM, counts


def test_slice_step_returns_nan_instead_of_looping_when_no_point_has_finite_density():
    """A NaN density everywhere, ``−inf`` everywhere, or ``+inf`` at the current point: the
    shrinkage can never accept, so the step stops after ``max_shrink`` proposals with NaN
    (the earlier loop never ended)."""
    step = jax.jit(slice_step_positive, static_argnums=2)
    x = jnp.asarray(0.5)
    for bad in (
        lambda v: jnp.full_like(v, jnp.nan),
        lambda v: jnp.full_like(v, -jnp.inf),
        lambda v: jnp.where(v == x, jnp.inf, 0.0),
    ):
        assert np.isnan(step(jax.random.PRNGKey(0), x, bad))
