"""Distributions the models share: the transition model of a finite MDP as a NumPyro site."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.distributions import Distribution, constraints
from numpyro.distributions.util import promote_shapes

from behaviorzoo.datasets.core import MDP
from behaviorzoo.inference.samplers.components import subgoal_log_lik


class InferArray:
    """An array a model states in a site's ``infer`` dict (e.g. every step's customer).

    NumPyro treats ``infer`` as static pytree metadata (``arviz.from_numpyro`` traces the model
    with ``jax.eval_shape``), which must be hashable and never holds arrays; this box compares
    by identity and gives the array back through ``numpy.asarray`` / ``jnp.asarray``.
    """

    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.value, dtype=dtype)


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


class SubgoalPolicy(Distribution):
    """``a ~ softmax(β · score_g(s, ·))``: the action of a step pursuing subgoal ``g``.

    ``scores [G, S, A]`` holds one score table per candidate subgoal (the normalised ``Q•_g``
    of thesis §10.1, or BNIRL's ``Q*_g``); ``state [N]`` and ``goal [N]`` (an index into the
    candidates) are per step.  Besides ``log_prob``, the samplers use
    :meth:`goal_log_prob`, the log-likelihood of every step under *every* candidate, and
    :meth:`policy`, the policy field of every candidate over all states.
    """

    arg_constraints = {}
    pytree_data_fields = ("scores", "beta", "state", "goal")

    def __init__(self, scores, beta, state, goal, *, validate_args=None):
        self.scores = jnp.asarray(scores)
        self.beta = beta
        self.state, self.goal = promote_shapes(jnp.asarray(state), jnp.asarray(goal))
        batch_shape = jax.lax.broadcast_shapes(jnp.shape(self.state), jnp.shape(self.goal))
        super().__init__(batch_shape=batch_shape, validate_args=validate_args)

    @constraints.dependent_property(is_discrete=True, event_dim=0)
    def support(self):
        return constraints.integer_interval(0, self.scores.shape[-1] - 1)

    def _logits(self):
        return jax.nn.log_softmax(self.beta * self.scores[self.goal, self.state], axis=-1)

    def sample(self, key, sample_shape=()):
        return jax.random.categorical(key, self._logits(), shape=sample_shape + self.batch_shape)

    def log_prob(self, value):
        logits = jnp.broadcast_to(self._logits(), jnp.shape(value) + self.scores.shape[-1:])
        return jnp.take_along_axis(logits, jnp.asarray(value)[..., None], -1)[..., 0]

    def goal_log_prob(self, value, beta=None) -> jax.Array:
        """``log p(a_n | s_n, g)`` for every step and every candidate: ``[N, G]``."""
        beta = self.beta if beta is None else beta
        return subgoal_log_lik(self.scores, beta, self.state, value)

    def policy(self, beta=None) -> jax.Array:
        """``p(a | s, g)`` for every candidate and state: ``[G, S, A]``."""
        beta = self.beta if beta is None else beta
        return jax.nn.softmax(beta * self.scores, axis=-1)
