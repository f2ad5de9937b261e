"""The Ising swarm of Part III (Šošić et al., AAMAS 2017): spins on a grid that agree with
their neighbourhood.

A periodic ``side × side`` grid of spins ±1; agent n's neighbours are the other ``b² − 1``
cells of the ``b × b`` block around it (b = 5: 24); the observation is the number of
disagreeing neighbours ``d_n = (b² − 1 − s_n S_n) / 2`` (0…24), ``S_n`` the neighbours' spin
sum (separable box sums of shifted slices, in int8); actions keep (0) or flip (1), applied
synchronously.  Metric: the global energy ``E = Σ_n d_n`` (= the Hamiltonian
``−Σ_{pairs} s_i s_j`` + 12 N, so the ground state has E = 0).  The expert
(:func:`ising_expert`) is the synchronous local majority vote: flip when more than half of the
neighbours disagree, keep when fewer do, and on a tie (half of them) flip with probability ½
(a stochastic table ``[O, 2]``); ``ties="keep"`` gives the deterministic vote that keeps the
spin on a tie.

Rollouts have their own path (:meth:`IsingSystem.rollout`): the same deterministic rollouts,
and for a stochastic table one uniform 32-bit word per agent and step compared with an
integer threshold of ``p(flip | o)``
(:func:`~behaviorzoo.datasets.swarm.random.flip_thresholds`) instead of a categorical draw
(the same distribution, another random stream).

Example:
  >>> import jax
  >>> from behaviorzoo.datasets.swarm import simulate
  >>> s = ising_system(10)
  >>> simulate(jax.random.key(1), s, ising_expert(s), 5).metric_t.shape
  (6,)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..checks import integer, is_concrete
from .base import SwarmEntry, SwarmTrajectory, check_shape, lookup, with_initial
from .neighbours import box_sum
from .random import ALWAYS, flip_thresholds, random_words

__all__ = ["IsingSystem", "ising_energy", "ising_expert", "ising_system"]

#: Box sums of blocks up to this width add shifted slices (``width − 1`` additions a cell
#: per axis); wider ones take differences of cumulative sums.
_SHIFTED_MAX_WIDTH = 15


def _ising_int(block):
    """The narrowest signed integer type that holds ``2 · block²`` (the largest intermediate of
    :func:`_ising_disagreements`): int8 up to block 7, so a vector register holds 4× as many
    cells as int32."""
    for dtype in (jnp.int8, jnp.int16):
        if 2 * block * block <= jnp.iinfo(dtype).max:
            return dtype
    return jnp.int32


def _ising_disagreements(spins, block):
    """Disagreeing neighbours ``[..., side, side]`` of ±1 spins of any integer type, in the
    type :func:`_ising_int` gives (exact: every intermediate fits it).

    The spins are padded by wrapping once (``block // 2`` cells on each side of both axes);
    the box sums add ``block`` shifted slices along one axis, then along the other.  (At
    block 5 on 100 × 100 grids, the cumulative sums of
    :func:`~behaviorzoo.datasets.swarm.neighbours.box_sum`, used above
    ``_SHIFTED_MAX_WIDTH``, cost ≈ 4× as much on CPU as the slices in the same int32, and
    int8 slices ≈ 4× less again.)  ``d = (b² − 1 − s·S) / 2`` is a non-negative integer,
    halved by a shift.
    """
    dtype = _ising_int(block)
    s = spins.astype(dtype)
    ax0, ax1 = s.ndim - 2, s.ndim - 1
    if block > _SHIFTED_MAX_WIDTH:
        total = box_sum(box_sum(s, block, ax0), block, ax1) - s
    else:
        h, (n0, n1) = block // 2, s.shape[-2:]
        padded = jnp.pad(s, [(0, 0)] * ax0 + [(h, h), (h, h)], mode="wrap")
        rows = sum(lax.slice_in_dim(padded, k, k + n0, axis=ax0) for k in range(block))
        total = sum(lax.slice_in_dim(rows, k, k + n1, axis=ax1) for k in range(block)) - s
    return (block * block - 1 - s * total) >> 1


@dataclasses.dataclass(frozen=True)
class IsingSystem:
    """An Ising swarm (see the module docstring); build it with :func:`ising_system`."""

    side: int
    block: int
    num_actions: int = 2

    title = "Ising"
    metric_name = "global energy E"
    metric_label = "E_t / E_0"
    metric_caption = "global energy / energy at t = 0"
    normalise_metric = True
    higher_is_better = False
    log_time = True
    end_window = 1
    snapshot_times = (0, 1, 5, 50)
    observation_label = "local energy (disagreeing neighbours)"
    circular_observations = False

    @property
    def num_agents(self) -> int:
        return self.side * self.side

    @property
    def num_neighbours(self) -> int:
        return self.block * self.block - 1

    @property
    def num_observations(self) -> int:
        return self.num_neighbours + 1

    @property
    def mean_neighbours(self) -> float:
        """Every agent observes its ``b² − 1`` neighbours."""
        return float(self.num_neighbours)

    def init(self, rng_key):
        """Independent fair ±1 spins ``[side, side]`` (int32)."""
        return jnp.where(jax.random.bernoulli(rng_key, 0.5, (self.side, self.side)), 1, -1)

    def disagreements(self, spins):
        """Disagreeing neighbours of every cell ``[side, side]`` (int32)."""
        return _ising_disagreements(spins, self.block).astype(jnp.int32)

    def observe(self, spins):
        return self.disagreements(spins).reshape(-1), jnp.asarray(False)

    def transition(self, rng_key, spins, actions):
        del rng_key  # deterministic
        return spins * (1 - 2 * actions.reshape(spins.shape).astype(spins.dtype))

    def metric(self, spins):
        return ising_energy(self, spins)

    def expert_policy(self) -> np.ndarray:
        """Synchronous local majority vote, ties broken at random: ``p(flip | d) = 1`` for
        ``2d > b² − 1``, ``0`` for ``2d < b² − 1`` and ``½`` at the tie ``2d = b² − 1``; a
        stochastic table ``[O, 2]`` (columns keep, flip)."""
        return ising_expert(self)

    def handcrafted_reward(self) -> np.ndarray:
        """The paper's: positive only at zero local energy (no disagreeing neighbour).

        Q-learning cannot learn from it on a random start: a cell sees local energy 0 only
        when all ``b² − 1`` neighbours agree with it (probability ``2^−24`` per fair random
        cell at b = 5), and until one does every reward is 0, so the Q table stays 0 and the
        greedy policy is an arbitrary tie-break."""
        reward = np.zeros(self.num_observations)
        reward[0] = 1.0
        return reward

    def signal_reward(self) -> np.ndarray:
        """A hand-crafted reward with a learning signal (ours, not the paper's): the negative
        normalised local energy ``R(d) = −d / (b² − 1)``."""
        return -np.arange(self.num_observations) / self.num_neighbours

    def observation_values(self) -> np.ndarray:
        """The number of disagreeing neighbours of each observation, ``0 … b² − 1``."""
        return np.arange(self.num_observations)

    def draw_state(self, ax, spins):
        """The spins as a black-and-white image."""
        ax.imshow(np.asarray(spins), cmap="gray", vmin=-1, vmax=1)
        return ax

    def check_initial(self, initial):
        """A validated start state: spins ``[side, side]`` of ±1 (int32)."""
        spins = jnp.asarray(initial)
        check_shape("initial", spins, (self.side, self.side))
        if is_concrete(spins):
            values = np.unique(np.asarray(spins))
            bad = values[np.abs(values) != 1][:5]
            if bad.size:
                raise ValueError(
                    f"initial: expected spins of -1 and +1 only, got values {bad.tolist()}"
                )
        return spins.astype(jnp.int32)

    def rollout(self, rng_key, table, num_steps, initial, keep):
        """The rollout of :func:`~behaviorzoo.datasets.swarm.simulate`: the same start and
        per-step keys, the same deterministic rollouts, and a cheaper draw for a stochastic
        table.

        The spins are carried in the narrow type of :func:`_ising_disagreements` (int8 for
        blocks up to 7), the disagreements of each state are computed once for the next
        observations and the metric, and a stochastic table draws one uniform word per agent
        and step (``jax.random.bits`` of the step's action key) compared with its flip
        threshold instead of a categorical draw (two Gumbel variates and their logarithms per
        agent).  The actions have the same distribution given the observations (a different
        random stream than the categorical draw's).
        """
        if self.num_actions != 2:
            raise ValueError(
                f"Ising spins keep or flip: expected 2 actions, got {self.num_actions}"
            )
        k0, krun = jax.random.split(rng_key)
        state = self.init(k0) if initial is None else initial
        state_dtype = state.dtype
        spins = state.astype(_ising_int(self.block))
        d = _ising_disagreements(spins, self.block)
        keep_obs = keep != "metric"
        stochastic = table.ndim == 2
        thresholds = flip_thresholds(table) if stochastic else None

        exact_float = self.num_agents * self.num_neighbours < 2**24
        energy_dtype = jax.dtypes.canonicalize_dtype(jnp.int64)  # a sum of int32 (ising_energy)

        def energy(d):
            if exact_float:  # every partial sum an integer below 2^24: exact, and 4x faster
                return jnp.sum(d.astype(jnp.float32), axis=(-2, -1)).astype(energy_dtype)
            return jnp.sum(d.astype(energy_dtype), axis=(-2, -1))

        def body(carry, key):
            spins, d = carry
            if stochastic:
                ka, _ = jax.random.split(key)
                t = lookup(thresholds, d)
                u = random_words(ka, spins.shape)
                flip = (u < t) | (t == ALWAYS)
            else:
                flip = lookup(table != 0, d)
            spins = jnp.where(flip, -spins, spins)
            d = _ising_disagreements(spins, self.block)
            out = (
                spins.astype(state_dtype) if keep == "all" else None,
                d.astype(jnp.int32).reshape(-1) if keep_obs else None,
                flip.astype(jnp.int32).reshape(-1) if keep_obs else None,
                energy(d),
            )
            return (spins, d), out

        _, (states, obs_t, act_t, metric_t) = lax.scan(
            body, (spins, d), jax.random.split(krun, num_steps)
        )
        return SwarmTrajectory(
            with_initial(state, states) if keep == "all" else None,
            with_initial(d.astype(jnp.int32).reshape(-1), obs_t) if keep_obs else None,
            act_t,
            with_initial(energy(d), metric_t),
            jnp.asarray(False),
        )


def ising_energy(system: IsingSystem, spins):
    """Global energy ``E = Σ_n d_n`` (disagreeing neighbour pairs, counted from both ends)."""
    return jnp.sum(system.disagreements(spins), axis=(-2, -1))


def ising_system(side: int = 100, *, block: int = 5) -> IsingSystem:
    """A periodic ``side × side`` Ising swarm with a ``block × block`` neighbourhood.

    Example:
      >>> ising_system(20).num_observations
      25
    """
    block = integer("block", block, minimum=3)
    if block % 2 == 0:
        raise ValueError(f"block: expected an odd block width, got {block}")
    side = integer("side", side, minimum=block)
    return IsingSystem(side, block)


def ising_expert(system: IsingSystem, *, ties: str = "random") -> np.ndarray:
    """Synchronous local majority vote: flip iff more than half the neighbours disagree.

    ``ties="random"`` (the paper's expert, :meth:`IsingSystem.expert_policy`): on a tie
    (``2d = b² − 1``) flip with probability ½, a stochastic table ``[O, 2]`` of
    ``(p(keep | d), p(flip | d))``; ``ties="keep"``: keep the spin on a tie, a deterministic
    table ``[O]`` of actions (this rule freezes a 100 × 100 grid at about an eighth of its
    starting energy).

    Example:
      >>> s = ising_system(10, block=3)
      >>> ising_expert(s)[3:6].tolist(), ising_expert(s, ties="keep")[3:6].tolist()
      ([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]], [0, 0, 1])
    """
    if not isinstance(system, IsingSystem):
        raise ValueError(f"system: expected an IsingSystem, got {type(system).__name__}")
    d = np.arange(system.num_observations)
    flip = (2 * d > system.num_neighbours).astype(np.int32)
    if ties == "keep":
        return flip
    if ties != "random":
        raise ValueError(f"ties: expected 'random' or 'keep', got {ties!r}")
    p_flip = np.where(2 * d == system.num_neighbours, 0.5, flip.astype(float))
    return np.stack([1.0 - p_flip, p_flip], axis=1)


def _experiment_settings(full: bool) -> dict:
    """The sizes of ``reproduce swarm-ising`` (quick, or the paper's with ``full``)."""
    return {
        "side": 100 if full else 50,
        "num_steps": 1000,
        "demo_steps": 50,
        "irl_iterations": 20 if full else 8,
        "q_iterations": 2000,
        "q_learning_rate": 0.1,
        "q_episode_length": 50,
        "warm_start": False,
        "mu_rollouts": 8,
        "learning_runs": 100 if full else 20,
        "rollouts": 100 if full else 4,
        "record_times": "log 60" if full else "all",  # the figure's log time axis
    }


#: The registry line of the Ising swarm (``behaviorzoo.datasets.swarm.SYSTEMS["ising"]``).
ENTRY = SwarmEntry(
    factory=ising_system,
    system_keys=("side",),
    settings=_experiment_settings,
    source="Part III",
    summary="swarm IRL on the Ising model",
    reference="Šošić et al., AAMAS 2017",
    ranking="expert ≳ irl_swarm ≫ irl_single ≫ handcrafted > random",
    quick_minutes=12,
    full_hours=None,  # not measured since the learning settings changed
)
