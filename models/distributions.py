"""Distributions the models share: the transition model of a finite MDP as a NumPyro site."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from numpyro.distributions import Distribution, constraints
from numpyro.distributions.util import promote_shapes

from behaviorzoo.datasets.core import MDP


class TransitionDistribution(Distribution):
    """``s' ~ T(· | s, a)`` of a finite (dense or sparse) MDP, batched over ``state``/``action``.

    ``log_prob(s') = log T(s' | s, a)``; sparse MDPs never build a dense row.
    """

    arg_constraints = {}
    pytree_data_fields = ("mdp", "state", "action")

    def __init__(self, mdp: MDP, state, action, *, validate_args=None):
        self.mdp = mdp
        self.state, self.action = promote_shapes(jnp.asarray(state), jnp.asarray(action))
        batch_shape = jax.lax.broadcast_shapes(jnp.shape(self.state), jnp.shape(self.action))
        super().__init__(batch_shape=batch_shape, validate_args=validate_args)

    @constraints.dependent_property(is_discrete=True, event_dim=0)
    def support(self):
        return constraints.integer_interval(0, self.mdp.num_states - 1)

    def sample(self, key, sample_shape=()):
        shape = sample_shape + self.batch_shape
        s = jnp.broadcast_to(self.state, shape)
        a = jnp.broadcast_to(self.action, shape)
        if self.mdp.is_sparse:
            k = jax.random.categorical(key, jnp.log(self.mdp.probs[s, a]))
            return jnp.take_along_axis(self.mdp.successors[s, a], k[..., None], -1)[..., 0]
        return jax.random.categorical(key, jnp.log(self.mdp.transitions[s, a]))

    def log_prob(self, value):
        return jnp.log(self.mdp.transition_prob(self.state, self.action, value))
