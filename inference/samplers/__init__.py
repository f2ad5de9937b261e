"""Pure JAX samplers (the algorithm layer: jax only, arrays and functions in, arrays out).

``partition`` (the partition sweeps and the prior protocol), ``actions`` (latent actions),
``components`` (collapsed table likelihoods), ``collapsed`` (the one kernel), ``slice``.
"""
