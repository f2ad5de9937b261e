"""Environments of the thesis' experiments, and their experts.

Finite environments are :class:`~behaviorzoo.datasets.core.MDP` objects; the continuous
circular task is a :class:`GaussianMotion` model, which exposes its transition density so that
the same policy-recognition models run on it.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .checks import float_dtype
from .core import MDP

#: Unit moves of the compass action sets, as (dx, dy) with y pointing north.
MOVES = {
    4: [(0, 1), (1, 0), (0, -1), (-1, 0)],  # N, E, S, W
    5: [(0, 1), (1, 0), (0, -1), (-1, 0), (0, 0)],  # ... and stay
    8: [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)],
}
ACTION_NAMES = {
    4: ("N", "E", "S", "W"),
    5: ("N", "E", "S", "W", "stay"),
    8: ("N", "NE", "E", "SE", "S", "SW", "W", "NW"),
}


def grid_coords(width: int, height: int) -> np.ndarray:
    """Coordinates ``[S, 2]`` of a grid; state ``s = x + width * y``."""
    xs, ys = np.meshgrid(np.arange(width), np.arange(height), indexing="xy")
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)


def gridworld(width: int, height: int, actions: int = 4, slip: float = 0.0) -> MDP:
    """A grid world with compass moves; bumping into a wall leaves the agent in place.

    With probability ``1 - slip`` the intended move is made; with probability ``slip`` a
    uniformly random action (of the same action set) is executed instead.  The MDP is sparse
    with ``K = actions`` successor slots (one per possible move).

    Args:
      width, height: grid size (>= 1); state ``s = x + width * y``.
      actions: 4 (N, E, S, W), 5 (plus stay) or 8 (compass rose).
      slip: probability in [0, 1] of executing a random action.

    Example:
      >>> mdp = gridworld(3, 2, actions=4, slip=0.1)
      >>> mdp.num_states, mdp.num_actions
      (6, 4)
    """
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width, height: expected integers >= 1, got {width}, {height}")
    if actions not in MOVES:
        raise ValueError(f"actions: expected 4, 5 or 8, got {actions}")
    if not 0.0 <= float(slip) <= 1.0:
        raise ValueError(f"slip: expected a probability in [0, 1], got {slip}")
    moves = np.array(MOVES[actions])
    coords = grid_coords(width, height)
    S, A = width * height, actions
    xy = coords.astype(int)
    target = xy[:, None, :] + moves[None, :, :]  # [S, A, 2]
    inside = (
        (target[..., 0] >= 0)
        & (target[..., 0] < width)
        & (target[..., 1] >= 0)
        & (target[..., 1] < height)
    )
    dest = np.where(inside, target[..., 0] + width * target[..., 1], np.arange(S)[:, None])
    # Successor slot k is "the result of move k"; action a puts 1 - slip + slip/A on k = a.
    successors = np.broadcast_to(dest[:, None, :], (S, A, A)).copy()
    probs = np.full((S, A, A), slip / A)
    probs[:, np.arange(A), np.arange(A)] += 1.0 - slip
    return MDP(successors=successors, probs=probs, coords=coords)


def random_mdp(
    rng_key: jax.Array,
    num_states: int = 100,
    num_actions: int = 4,
    num_successors: int | tuple[int, int] = (3, 5),
    *,
    locality: int | None = None,
) -> MDP:
    """A sparse random MDP (thesis Part II): each ``(s, a)`` reaches a few random states.

    With uniformly random successors (``locality=None``) the state graph is an expander: the
    distance between states says little about where an expert goes, and no spatial prior can
    carry a region to unvisited states.  ``locality=r`` places the states on a ring and draws
    the successors of ``s`` among the ``2r + 1`` states within ``r`` steps of it (``s`` itself
    included), so nearby states have similar dynamics; the MDP then has ``coords`` on the unit
    circle for plots and geometric distances.

    Args:
      rng_key: JAX PRNG key.
      num_states, num_actions: sizes.
      num_successors: ``K`` distinct successors per ``(s, a)``, or a range ``(lo, hi)``
        (inclusive) from which each ``(s, a)`` draws its own count; the lists are padded to
        ``hi`` with probability-0 entries.  Weights are Dirichlet(1).
      locality: ring radius ``r >= 1`` of the successors (``2r + 1 >= hi``), or None.

    Example:
      >>> mdp = random_mdp(jax.random.PRNGKey(0), 50, 4, (3, 5), locality=4)
      >>> int(abs((mdp.successors - jnp.arange(50)[:, None, None] + 25) % 50 - 25).max()) <= 4
      True
    """
    lo, hi = (num_successors, num_successors) if np.isscalar(num_successors) else num_successors
    lo, hi = int(lo), int(hi)
    if num_states < 1 or num_actions < 1:
        raise ValueError(f"num_states, num_actions: expected >= 1, got {num_states}, {num_actions}")
    if not 1 <= lo <= hi <= num_states:
        raise ValueError(
            f"num_successors: expected 1 <= lo <= hi <= num_states={num_states}, got ({lo}, {hi})"
        )
    coords = None
    if locality is None:
        succ, w = _random_successors(rng_key, num_states, num_actions, lo, hi)
    else:
        if isinstance(locality, bool) or not isinstance(locality, int | np.integer):
            raise ValueError(f"locality: expected an integer ring radius >= 1, got {locality!r}")
        if not 1 <= locality or 2 * locality + 1 < hi or 2 * locality + 1 > num_states:
            raise ValueError(
                f"locality: expected a ring radius r >= 1 with hi <= 2r + 1 <= num_states "
                f"(hi = {hi}, num_states = {num_states}), got {locality}"
            )
        succ, w = _local_successors(rng_key, num_states, num_actions, lo, hi, int(locality))
        angle = 2 * np.pi * np.arange(num_states) / num_states
        coords = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    probs = np.asarray(w / w.sum(-1, keepdims=True), dtype=np.float64)
    probs = probs / probs.sum(-1, keepdims=True)
    return MDP(successors=np.asarray(succ), probs=probs, coords=coords)


@partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _random_successors(rng_key, S, A, lo, hi):
    k_perm, k_shift, k_count, k_w = jax.random.split(rng_key, 4)
    # Distinct successors without a permutation of all S states: sorted draws u_1 <= ... <=
    # u_hi from [0, S - hi] give distinct u_k + k; a random rotation makes every state an
    # equally likely successor in every slot.
    u = jnp.sort(jax.random.randint(k_perm, (S, A, hi), 0, S - hi + 1), axis=-1)
    shift = jax.random.randint(k_shift, (S, A, 1), 0, S)
    succ = (u + jnp.arange(hi) + shift) % S
    counts = jax.random.randint(k_count, (S, A), lo, hi + 1)
    gamma = jax.random.exponential(k_w, (S, A, hi))  # Gamma(1) draws: Dirichlet(1) weights
    active = jnp.arange(hi)[None, None, :] < counts[..., None]
    return succ, jnp.where(active, gamma, 0.0)


@partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def _local_successors(rng_key, S, A, lo, hi, radius):
    k_off, k_count, k_w = jax.random.split(rng_key, 3)
    width = 2 * radius + 1
    # Distinct offsets in [-r, r], by the same sorted-draws trick as _random_successors.
    u = jnp.sort(jax.random.randint(k_off, (S, A, hi), 0, width - hi + 1), axis=-1)
    offsets = u + jnp.arange(hi) - radius
    succ = (jnp.arange(S)[:, None, None] + offsets) % S
    counts = jax.random.randint(k_count, (S, A), lo, hi + 1)
    gamma = jax.random.exponential(k_w, (S, A, hi))
    active = jnp.arange(hi)[None, None, :] < counts[..., None]
    return succ, jnp.where(active, gamma, 0.0)


def _unit_directions(num_actions: int) -> np.ndarray:
    angles = 2 * np.pi * np.arange(num_actions) / num_actions
    # Action 0 points north, then clockwise, matching the compass order of `gridworld`.
    return np.stack([np.sin(angles), np.cos(angles)], axis=1)


def circular_expert_policy(coords, directions, concentration: float = 2.0) -> jax.Array:
    """The stochastic circling expert of the thesis, ch. 6.

    ``π(a|s) ∝ exp(κ cos(∠u_a − (φ(s) + π/2)))`` with ``φ(s)`` the polar angle of ``s``: the
    expert circles the origin counter-clockwise.  At the origin itself the policy is uniform.

    Args:
      coords: ``[..., 2]`` positions.
      directions: ``[A, 2]`` unit action directions.
      concentration: ``κ >= 0``.

    Returns:
      ``[..., A]`` action probabilities.
    """
    coords = jnp.asarray(coords)
    directions = jnp.asarray(directions, coords.dtype)
    phi = jnp.arctan2(coords[..., 1], coords[..., 0])
    tangent = jnp.stack([jnp.cos(phi + jnp.pi / 2), jnp.sin(phi + jnp.pi / 2)], axis=-1)
    cos = tangent @ directions.T  # cos of the angle between u_a and the tangent
    at_origin = jnp.all(coords == 0, axis=-1, keepdims=True)
    logits = jnp.where(at_origin, 0.0, concentration * cos)
    return jax.nn.softmax(logits, axis=-1)


def circular_task_grid(
    radius: int = 10, noise_std: float = 1.0, num_actions: int = 8, window: int | None = None
) -> MDP:
    """The finite circular task (thesis ch. 6.2).

    States are the grid points ``{(x, y) : |x|, |y| <= radius}`` (441 for the default); the
    8 compass actions move by the unit vector ``u_a`` (diagonals have length 1 as well,
    *(default)*).  ``T(s'|s, a)`` is proportional to the Gaussian density
    ``N(s'; s + u_a, σ² I)`` at the grid points; probability mass of points outside the grid
    is moved to the closest border state (coordinate-wise clipping).

    Args:
      radius: half-width of the grid.
      noise_std: ``σ`` of the motion noise.
      num_actions: number of unit directions (8 by default).
      window: half-width of the offset window used to discretise the Gaussian
        (default ``ceil(5σ) + 1``; mass beyond it is below 1e-6).
    """
    if radius < 1:
        raise ValueError(f"radius: expected >= 1, got {radius}")
    if noise_std <= 0:
        raise ValueError(f"noise_std: expected > 0, got {noise_std}")
    side = 2 * radius + 1
    coords = grid_coords(side, side) - radius
    S = side * side
    dirs = _unit_directions(num_actions)
    w = int(math.ceil(5 * noise_std)) + 1 if window is None else int(window)
    off = np.arange(-w, w + 1)
    ox, oy = np.meshgrid(off, off, indexing="xy")
    offsets = np.stack([ox.ravel(), oy.ravel()], axis=1)  # [O, 2]
    base = np.rint(coords).astype(int)
    points = base[:, None, :] + offsets[None, :, :]  # [S, O, 2] candidate landing points
    mean = coords[:, None, :] + dirs[None, :, :]  # [S, A, 2]
    d2 = np.sum((points[:, None, :, :] - mean[:, :, None, :]) ** 2, axis=-1)  # [S, A, O]
    dens = np.exp(-0.5 * d2 / noise_std**2)
    dens /= dens.sum(-1, keepdims=True)
    clipped = np.clip(points, -radius, radius) + radius
    dest = clipped[..., 0] + side * clipped[..., 1]  # [S, O]
    T = np.zeros((S, num_actions, S))
    rows = np.arange(S)[:, None, None]
    cols = np.arange(num_actions)[None, :, None]
    np.add.at(T, (rows, cols, np.broadcast_to(dest[:, None, :], dens.shape)), dens)
    return MDP(transitions=T, coords=coords)


def circular_grid_expert(mdp: MDP, concentration: float = 2.0) -> jax.Array:
    """The circling expert's policy ``[S, A]`` on :func:`circular_task_grid`."""
    return circular_expert_policy(mdp.coords, _unit_directions(mdp.num_actions), concentration)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class GaussianMotion:
    """Continuous motion model ``s' ~ N(s + δ u_a, σ² I)`` (thesis ch. 6.1).

    Args:
      directions: ``[A, d]`` unit action directions ``u_a``.
      step_size: ``δ``.
      noise_std: ``σ``.
      start_low, start_high: the box of uniform start positions.
    """

    directions: jax.Array
    step_size: float = 1.0
    noise_std: float = 0.3
    start_low: float = -10.0
    start_high: float = 10.0

    def tree_flatten(self):
        return (self.directions,), (self.step_size, self.noise_std, self.start_low, self.start_high)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0], *aux)

    @property
    def num_actions(self) -> int:
        return int(self.directions.shape[0])

    @property
    def dim(self) -> int:
        return int(self.directions.shape[1])

    def mean(self, state: jax.Array, action: jax.Array) -> jax.Array:
        return state + self.step_size * self.directions[action]

    def log_density(self, state, action, next_state) -> jax.Array:
        """``log N(next_state; state + δ u_action, σ² I)`` (broadcasting over leading axes)."""
        diff = next_state - self.mean(state, action)
        d = self.dim
        return -0.5 * jnp.sum(diff**2, -1) / self.noise_std**2 - d * (
            jnp.log(self.noise_std) + 0.5 * jnp.log(2 * jnp.pi)
        )

    def sample_next(self, rng_key, state, action) -> jax.Array:
        noise = jax.random.normal(rng_key, state.shape, state.dtype)
        return self.mean(state, action) + self.noise_std * noise

    def sample_initial(self, rng_key, num: int) -> jax.Array:
        return jax.random.uniform(
            rng_key, (num, self.dim), float_dtype(), self.start_low, self.start_high
        )


def circular_task_continuous(
    num_actions: int = 16, step_size: float = 1.0, noise_std: float = 0.3, extent: float = 10.0
) -> GaussianMotion:
    """The continuous circular task (thesis ch. 6.1): 16 unit directions, σ = 0.3."""
    dirs = jnp.asarray(_unit_directions(num_actions), float_dtype())
    return GaussianMotion(dirs, float(step_size), float(noise_std), -extent, extent)


def circular_continuous_expert(env: GaussianMotion, concentration: float = 2.0):
    """The circling expert as a callable ``policy(states [..., 2]) -> probs [..., A]``."""

    def policy_fn(states):
        return circular_expert_policy(states, env.directions, concentration)

    return policy_fn
