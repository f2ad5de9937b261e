"""Seeds to PRNG keys, honouring every bit of a seed up to 64 bits."""

from __future__ import annotations

import jax
import numpy as np

#: Seeds are integers in ``[0, MAX_SEED]``.
MAX_SEED = 2**64 - 1


def seed_key(seed) -> jax.Array:
    """The PRNG key of an integer seed in ``[0, 2**64)``.

    ``jax.random.PRNGKey`` keeps only 32 bits of a seed unless 64-bit mode is on, so seeds
    ``s`` and ``s + 2**32`` would give the same key.  The low 32 bits make the key (so every
    seed below ``2**32`` gives exactly ``PRNGKey(seed)``) and the high bits, when any are set,
    are folded in.

    Example:
      >>> bool((seed_key(7) == jax.random.PRNGKey(7)).all())
      True
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed: expected an integer, got {seed!r}")
    seed = int(seed)
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed: expected an integer in [0, 2**64 - 1], got {seed}")
    key = jax.random.PRNGKey(seed & 0xFFFFFFFF)
    high = seed >> 32
    return key if high == 0 else jax.random.fold_in(key, high)


def seed_of(key) -> int:
    """The integer seed in ``[0, 2**30)`` drawn from the PRNG key ``key``
    (``randint(key, (), 0, 2**30)``): a fit whose seed comes from its own key depends on that
    key only, never on the fits before it.

    Example:
      >>> seed_of(jax.random.PRNGKey(0)) == seed_of(jax.random.key(0))
      True
    """
    return int(jax.random.randint(key, (), 0, 2**30))
