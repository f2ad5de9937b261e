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


class StepsOfTrajectories(Distribution):
    """Base of the per-trajectory likelihood sites: one value ``[N, T, ...]`` per dataset,
    batch ``[N]`` (one term per trajectory), scored step by step.

    The steps are given flat (``trajectory [n]``, ``time [n]``: where each step sits in the
    grid); a subclass defines :meth:`step_log_prob` on the flat values ``value[trajectory,
    time]``, and ``log_prob(value) [N]`` adds each trajectory's steps.  The trajectory is the
    unit a leave-one-out estimate leaves out (``numpyro.infer.log_likelihood`` returns these
    ``N`` terms per draw).
    """

    arg_constraints = {}
    pytree_data_fields = ("trajectory", "time")
    pytree_aux_fields = ("grid_shape",)

    def __init__(self, trajectory, time, grid_shape, *, validate_args=None):
        self.trajectory = jnp.asarray(trajectory, jnp.int32)
        self.time = jnp.asarray(time, jnp.int32)
        self.grid_shape = tuple(int(n) for n in grid_shape)
        super().__init__(
            batch_shape=self.grid_shape[:1],
            event_shape=self.grid_shape[1:],
            validate_args=validate_args,
        )

    def step_values(self, value) -> jax.Array:
        """The flat per-step values ``[n, ...]`` of a grid value ``[N, T, ...]``."""
        return jnp.asarray(value)[self.trajectory, self.time]

    def step_log_prob(self, steps) -> jax.Array:  # pragma: no cover - abstract
        raise NotImplementedError

    def log_prob(self, value):
        lp = self.step_log_prob(self.step_values(value))
        return jax.ops.segment_sum(lp, self.trajectory, self.grid_shape[0])


class PolicyTrajectories(StepsOfTrajectories):
    """Part I's likelihood of each trajectory given the policy rows, the actions summed out.

    The value is the successor grid (``s_{t+1}`` at ``[n, t]``; a point ``[N, T, d]`` on a
    continuous space).  A step contributes

    * ``log π(a_t|s_t) + log T(s_{t+1}|s_t, a_t)`` where the action is observed (the second
      term only where a successor exists),
    * ``log Σ_a π(a|s_t) T(s_{t+1}|s_t, a)`` where it is latent and a successor exists,
    * nothing otherwise (padding, or a latent action at the last step).

    ``rows [n, A]`` are the steps' policy rows (or ``log_rows``, e.g. a log-softmax, with
    ``rows=None``); ``score_observed_moves=False`` leaves ``log T`` out where the action is
    observed (a model that scores actions, not moves); ``move_log_prob(successors [n, ...]) [n, A]``
    gives ``log T(s'|s_t, a)`` for every action (:func:`finite_move_log_prob`,
    :func:`gaussian_move_log_prob`).  The collapsed kernel reads ``move_log_prob`` at the
    observed value and the masks to integrate the rows out.
    """

    pytree_data_fields = (
        "rows",
        "log_rows",
        "observed",
        "observed_action",
        "latent",
        "has_next",
    )
    pytree_aux_fields = ("move_log_prob", "score_observed_moves")

    def __init__(
        self,
        rows,
        move_log_prob,
        *,
        observed,
        observed_action,
        latent,
        has_next,
        trajectory,
        time,
        grid_shape,
        support=None,
        log_rows=None,
        score_observed_moves: bool = True,
        validate_args=None,
    ):
        self.rows = jnp.exp(log_rows) if rows is None else jnp.asarray(rows)
        self.log_rows = jnp.log(self.rows) if log_rows is None else jnp.asarray(log_rows)
        self.score_observed_moves = bool(score_observed_moves)
        self.move_log_prob = move_log_prob
        self.observed = jnp.asarray(observed, bool)
        self.observed_action = jnp.asarray(observed_action, jnp.int32)
        self.latent = jnp.asarray(latent, bool)
        self.has_next = jnp.asarray(has_next, bool)
        self._support = constraints.real if support is None else support
        super().__init__(trajectory, time, grid_shape, validate_args=validate_args)

    @constraints.dependent_property
    def support(self):
        return constraints.independent(self._support, len(self.grid_shape) - 1)

    def move_log_lik(self, value) -> jax.Array:
        """``log T(s'|s_t, a)`` ``[n, A]`` at a grid value, 0 where no successor exists."""
        lp = self.move_log_prob(self.step_values(value))
        return jnp.where(self.has_next[:, None], lp, 0.0)

    def log_prob(self, value):
        moves = self.move_log_lik(value)
        log_rows = self.log_rows
        scored = moves if self.score_observed_moves else jnp.zeros_like(moves)
        seen = jnp.take_along_axis(log_rows + scored, self.observed_action[:, None], -1)[:, 0]
        summed = jax.nn.logsumexp(log_rows + moves, axis=-1)
        lp = jnp.where(self.observed, seen, jnp.where(self.latent, summed, 0.0))
        return jax.ops.segment_sum(lp, self.trajectory, self.grid_shape[0])

    def sample(self, key, sample_shape=()):
        raise NotImplementedError(
            "PolicyTrajectories scores observed successors; simulate trajectories with "
            "behaviorzoo.datasets.simulate instead"
        )


def finite_move_log_prob(mdp: MDP, state):
    """``successors [n] -> log T(s'|s_n, a) [n, A]`` on a finite MDP (sparse or dense)."""
    state = jnp.asarray(state, jnp.int32)
    actions = jnp.arange(mdp.num_actions, dtype=jnp.int32)

    def move_log_prob(successors):
        p = mdp.transition_prob(state[:, None], actions[None, :], jnp.asarray(successors)[:, None])
        return jnp.log(p)

    return move_log_prob


def gaussian_move_log_prob(env, points):
    """``successors [n, d] -> log N(s' | mean(x_n, a), σ²) [n, A]`` on a continuous space
    (``env`` a ``GaussianMotion``; ``points [n, d]`` the steps' positions)."""
    points = jnp.asarray(points)
    n = points.shape[0]
    means = jnp.stack(
        [env.mean(points, jnp.full(n, a, jnp.int32)) for a in range(env.num_actions)], axis=1
    )  # [n, A, d]

    def move_log_prob(successors):
        z = (jnp.asarray(successors)[:, None, :] - means) / env.noise_std
        return jnp.sum(-0.5 * z**2 - jnp.log(env.noise_std) - 0.5 * jnp.log(2 * jnp.pi), -1)

    return move_log_prob


class SubgoalTrajectories(StepsOfTrajectories):
    """Part II's likelihood of each trajectory: ``Π_t softmax(β · score_{g_t}(s_t, ·))[a_t]``.

    The value is the action grid ``[N, T]``; ``scores [G, S, A]``, ``state [n]`` and ``goal
    [n]`` (an index into the candidates) are per step, as in :class:`SubgoalPolicy`.
    """

    pytree_data_fields = ("scores", "beta", "state", "goal")

    def __init__(self, scores, beta, state, goal, trajectory, time, grid_shape, **kw):
        self.scores = jnp.asarray(scores)
        self.beta = beta
        self.state = jnp.asarray(state, jnp.int32)
        self.goal = jnp.asarray(goal, jnp.int32)
        super().__init__(trajectory, time, grid_shape, **kw)

    @constraints.dependent_property(is_discrete=True, event_dim=1)
    def support(self):
        return constraints.independent(
            constraints.integer_interval(0, self.scores.shape[-1] - 1), 1
        )

    def _steps(self) -> SubgoalPolicy:
        return SubgoalPolicy(self.scores, self.beta, self.state, self.goal)

    def step_log_prob(self, steps):
        return self._steps().log_prob(steps)

    def goal_log_prob(self, steps, beta=None) -> jax.Array:
        """``log p(a_n | s_n, g)`` for every step (flat values ``[n]``) and candidate:
        ``[n, G]`` (see :meth:`SubgoalPolicy.goal_log_prob`)."""
        return self._steps().goal_log_prob(steps, beta)

    def policy(self, beta=None) -> jax.Array:
        """``p(a | s, g)`` for every candidate and state: ``[G, S, A]``."""
        return self._steps().policy(beta)

    def sample(self, key, sample_shape=()):
        a = self._steps().sample(key, sample_shape)
        grid = jnp.zeros(sample_shape + self.grid_shape, jnp.int32)
        return grid.at[..., self.trajectory, self.time].set(a)
