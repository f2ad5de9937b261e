"""Pure JAX samplers (the algorithm layer: jax only, arrays and functions in, arrays out).

``partition`` (the partition sweeps, the prior protocol and the registry of prior classes),
``actions`` (latent actions), ``components`` (collapsed table likelihoods), ``collapsed`` (the
one kernel), ``split_merge``, ``slice``.
"""
