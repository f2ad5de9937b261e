"""Random numbers of the swarm rollouts: ``jax.random``'s stream, computed faster on CPU.

:func:`random_words` is ``jax.random.bits(key, shape)`` (uint32) bit for bit for a Threefry
key, with the Threefry-2x32 hash (Salmon et al., SC 2011) written out round by round so that
XLA fuses it into one pass; :func:`normal` turns those words into
``jax.random.normal(key, shape)`` bit for bit.  Two integer draws from a policy table use one
uniform word per agent instead of a categorical draw's ``A`` Gumbel variates (the same
distribution, another random stream):

* :func:`action_thresholds` / :func:`draw_actions`: the inverse cumulative distribution of a
  table ``[O, A]`` on the top :data:`DRAW_BITS` bits of a word;
* :func:`flip_thresholds`: ``p(flip | o)`` of a two-action table as a 32-bit threshold (a word
  below it flips; :data:`ALWAYS` flips whatever the word).

Knows no swarm system: keys, shapes and tables in, arrays out.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "ALWAYS",
    "DRAW_BITS",
    "action_thresholds",
    "draw_actions",
    "flip_thresholds",
    "normal",
    "random_words",
]

#: The rotations of the Threefry-2x32 rounds (Salmon et al., SC 2011, Table 4), four rounds
#: each, alternating.
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 block function with 20 rounds (the hash of ``jax.random``'s default
    PRNG), written out round by round: two uint32 words per counter pair ``(x1, x2)`` under
    the key ``(k1, k2)``."""
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = ((x2 << np.uint32(r)) | (x2 >> np.uint32(32 - r))) ^ x1
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


def random_words(rng_key, shape):
    """``jax.random.bits(rng_key, shape)`` (uint32), bit for bit, computed faster on CPU.

    For a threefry key (and ``jax_threefry_partitionable``, JAX's default) those bits are the
    xor of the two words of Threefry-2x32 under the key's data of the counters ``(0, i)``,
    ``i`` the flat index.  ``jax.random.bits`` runs the hash on CPU as a loop of 5
    iterations, each writing its arrays to memory; the hash written out fuses into one pass,
    ≈ 10× faster.  Other keys use ``jax.random.bits`` itself.  Typed keys
    (``jax.random.key``) and raw ``uint32 [2]`` keys (``jax.random.PRNGKey``) of one seed give
    the same words.

    Example:
      >>> key = jax.random.key(0)
      >>> bool((random_words(key, (3,)) == jax.random.bits(key, (3,), jnp.uint32)).all())
      True
    """
    size = math.prod(shape)
    if jnp.issubdtype(rng_key.dtype, jax.dtypes.prng_key):
        impl, data = str(jax.random.key_impl(rng_key)), jax.random.key_data(rng_key)
    else:  # a legacy uint32 key of the default implementation
        impl, data = jax.config.jax_default_prng_impl, rng_key
    if impl != "threefry2x32" or not jax.config.jax_threefry_partitionable or size >= 2**32:
        return jax.random.bits(rng_key, shape, jnp.uint32)
    count = lax.iota(jnp.uint32, size)
    y1, y2 = _threefry2x32(data[0], data[1], jnp.zeros_like(count), count)
    return (y1 ^ y2).reshape(shape)


def normal(rng_key, shape, dtype):
    """``jax.random.normal(rng_key, shape, dtype)``, bit for bit; float32 from the words of
    :func:`random_words` by the same transform (a uniform on ``(−1, 1)`` from the top 23
    bits, ``√2 · erf⁻¹``), ≈ 2× faster; other types by ``jax.random.normal`` itself."""
    if jnp.dtype(dtype) != jnp.float32:
        return jax.random.normal(rng_key, shape, dtype)
    one = np.float32(1.0)
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    bits = (random_words(rng_key, shape) >> np.uint32(9)) | np.uint32(0x3F800000)
    u = lax.bitcast_convert_type(bits, jnp.float32) - one
    u = jnp.maximum(lo, u * (one - lo) + lo)
    return np.float32(np.sqrt(2.0)) * lax.erf_inv(u)


#: The uniform words of an inverse-CDF action draw keep their top 31 bits
#: (:func:`action_thresholds`).
DRAW_BITS = 31


def action_thresholds(log_policy):
    """Integer thresholds ``t [O, A − 1]`` uint32 of a table of log-probabilities: the
    cumulative probabilities ``F(a | o) = Σ_{b ≤ a} p(b | o)`` (rows normalised as the
    categorical draw normalises them) times ``2³¹``, rounded down and at most ``2³¹``.  An
    agent that sees o and draws a uniform 31-bit integer u takes the action
    ``#{a : u ≥ t[o, a]}`` (:func:`draw_actions`), so action a with probability
    ``(t[o, a] − t[o, a − 1]) / 2³¹`` = ``p(a | o)`` up to 2⁻³¹ and float32 rounding; an
    action of probability 0 adds nothing to the sum, so it is never taken, and a one-hot row
    gives its one action whatever the word (every threshold is 0 or 2³¹)."""
    p = jax.nn.softmax(log_policy.astype(jnp.float32), axis=-1)
    cum = jnp.minimum(jnp.cumsum(p, axis=-1)[..., :-1], np.float32(1.0))
    return (cum * np.float32(2.0**DRAW_BITS)).astype(jnp.uint32)


def draw_actions(thresholds, obs, words):
    """Inverse-CDF draw: ``#{a : u_n ≥ t[o_n, a]}`` ``[N]`` int32 for the observations
    ``obs [N]`` and uniform words ``[N]`` uint32 (their top :data:`DRAW_BITS` bits ``u_n``):
    one word per agent instead of the categorical draw's ``A`` Gumbel variates (a uniform
    word and two logarithms each)."""
    u = words >> np.uint32(32 - DRAW_BITS)
    return jnp.sum(u[:, None] >= thresholds[obs], axis=-1, dtype=jnp.int32)


#: A flip threshold that means "always" (see :func:`flip_thresholds`).
ALWAYS = np.uint32(2**32 - 1)


def flip_thresholds(log_policy):
    """Integer thresholds ``t [O]`` uint32 of a two-action table of log-probabilities: an agent
    that sees o flips iff its uniform word ``u < t[o]`` or ``t[o] =`` :data:`ALWAYS`, so with
    probability ``t[o] / 2³²``, ``p(flip | o)`` up to 2⁻³² (the rows are normalised as the
    categorical draw normalises them).  ``p = 1`` (whose ``2³² p`` does not fit 32 bits) maps
    to :data:`ALWAYS`; no ``p < 1`` does (in float32, ``2³² p ≤ 2³² − 2⁸`` for those)."""
    p = jax.nn.softmax(log_policy.astype(jnp.float32), axis=-1)[..., 1]
    return jnp.where(p >= 1, ALWAYS, (p * np.float32(2.0**32)).astype(jnp.uint32))
