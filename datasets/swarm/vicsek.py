"""The Vicsek flock of Part III (Šošić et al., AAMAS 2017): agents align with every neighbour
within a radius.

N agents on a periodic square of side ``box`` with speed ``v``; the neighbourhood of agent n is
``{m : ‖x_m − x_n‖ ≤ ρ}`` in minimum-image distance (n itself included); the neighbourhood's
mean heading is ``θ̄_n = atan2(Σ_m sin θ_m, Σ_m cos θ_m)``; the observation is the misalignment
``δ_n = wrap(θ̄_n − θ_n)`` in 36 bins of 10° centred on multiples of 10° (bin k ↔ k·10°, bin 18
↔ 180°); the 13 actions turn the heading by −60°, −50°, …, +60°; then
``θ_n ← θ_n + Δ_a + ε``, ``ε ~ N(0, σ²)`` (σ = ``noise_deg``), and
``x_n ← x_n + v (cos θ_n, sin θ_n)`` (mod box), headings wrapped into ``[−π, π]``.  Metric:
the polar order parameter ``ω = ‖Σ_n v_n‖ / (N v)``.  The expert (:func:`vicsek_expert`)
aligns with the neighbourhood: the turn nearest the observed misalignment, clipped to ±60°.

:class:`HeadingSwarm` holds what every such heading swarm shares (the start, the move, the
misalignment bins, the expert, the metric); :class:`VicsekSystem` adds the metric
neighbourhood, summed by the cell lists or the dense path of
:mod:`~behaviorzoo.datasets.swarm.neighbours` (``neighbours="auto"``: dense up to 1024 agents:
at N = 200 it is ≈ 2.5× faster than the cell lists under ``vmap`` over 100 rollouts and in a
single one; from N ≈ 1000 on, the cell lists are faster in a single rollout, 2.4× at N = 1000,
4× at 2000).

Rollouts have their own path (:meth:`VicsekSystem.rollout`, simulator version
:data:`VICSEK_SIMULATOR` = 2): the heading vectors of each state are computed once (for the
move, the neighbour sums, the observations and the metric), headings are wrapped by rounding
(not ``atan2``), positions by selects (not ``mod``), the noise is ``jax.random.normal`` bit for
bit (:func:`~behaviorzoo.datasets.swarm.random.normal`), a deterministic table is read by a
select tree, and a stochastic one draws one uniform word per agent and step and inverts the
table's cumulative probabilities
(:func:`~behaviorzoo.datasets.swarm.random.action_thresholds`) instead of a categorical draw.
A rollout steps exactly as ``system.transition`` and ``system.observe`` do.

Example:
  >>> import jax
  >>> from behaviorzoo.datasets.swarm import simulate
  >>> system = vicsek_system(50)
  >>> traj = simulate(jax.random.key(0), system, vicsek_expert(system), 20)
  >>> traj.observations.shape, traj.actions.shape, traj.metric_t.shape
  ((21, 50), (20, 50), (21,))
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..checks import integer, is_concrete, real
from .base import SwarmEntry, SwarmTrajectory, check_shape, lookup, with_initial
from .neighbours import cell_mask, cell_sums, dense_mask, dense_sums, num_cells
from .random import action_thresholds, draw_actions, normal, random_words

__all__ = [
    "VICSEK_SIMULATOR",
    "HeadingSwarm",
    "VicsekState",
    "VicsekSystem",
    "neighbour_mask",
    "order_parameter",
    "vicsek_expert",
    "vicsek_system",
]

#: ``neighbours="auto"`` uses the dense path up to this many agents (see the module docstring).
_AUTO_DENSE_MAX = 1024
#: The version of the Vicsek rollouts (their random stream and rounding), for stores of results
#: computed with them: 1 drew the actions by ``jax.random.categorical``, wrapped headings by
#: ``atan2`` and positions by ``mod``; 2 (:meth:`VicsekSystem.rollout`) draws them by inverse
#: CDF from one word per agent, wraps by rounding / selects and sums dense neighbourhoods by
#: :func:`~behaviorzoo.datasets.swarm.neighbours.dense_sums`.
VICSEK_SIMULATOR = 2


class VicsekState(NamedTuple):
    """Positions ``[N, 2]`` on the torus and headings ``[N]`` (radians)."""

    positions: jax.Array
    headings: jax.Array


def _wrap_angle(x):
    """``x`` shifted by a multiple of 2π into ``[−π, π]`` (up to rounding): one rounding and
    one multiply-add, where ``atan2(sin x, cos x)`` costs three transcendental functions."""
    return x - (2.0 * math.pi) * jnp.round(x * (0.5 / math.pi))


def _wrap_positions(box, speed, x):
    """``x mod box`` for positions one step of ``speed ≤ box`` from ``[0, box]``: a select
    each way instead of the floating-point remainder (``jnp.mod`` for faster swarms)."""
    if speed > box:
        return jnp.mod(x, box)
    return jnp.where(x < 0, x + box, jnp.where(x >= box, x - box, x))


def order_parameter(headings):
    """``ω = ‖Σ_n (cos θ_n, sin θ_n)‖ / N`` over the last axis (speed cancels)."""
    return _order(jnp.cos(headings), jnp.sin(headings))


def _order(c, s):
    """:func:`order_parameter` of the heading vectors ``(cos θ, sin θ)``."""
    return jnp.hypot(jnp.mean(c, -1), jnp.mean(s, -1))


class HeadingSwarm:
    """What a swarm of heading agents on a periodic square shares (module docstring): the
    uniform start, the turn-noise-move step, the misalignment bins of a summed neighbourhood
    vector, the aligning expert and the polar order parameter, and how the experiments report
    them.  A subclass is a frozen dataclass with the fields ``num_agents, box, speed,
    noise_deg, num_observations, num_actions, max_turn_deg``, and adds its neighbourhood: an
    ``observe`` method (typically :meth:`misalignment` of summed heading vectors), a ``title``
    and ``mean_neighbours``."""

    metric_name = "order parameter ω"
    metric_label = "ω_t"
    metric_caption = "order parameter ω_t"
    normalise_metric = False
    higher_is_better = True
    log_time = False
    end_window = 100
    snapshot_times = (0, 10, 50, 200)
    observation_label = "misalignment (degrees)"
    circular_observations = True

    @property
    def bin_width(self) -> float:
        return 2.0 * math.pi / self.num_observations

    @property
    def turns(self) -> np.ndarray:
        """Heading change of each action, radians ``[A]``."""
        half = (self.num_actions - 1) // 2
        return np.deg2rad(np.linspace(-self.max_turn_deg, self.max_turn_deg, 2 * half + 1))

    def init(self, rng_key) -> VicsekState:
        """Uniform positions on the torus and uniform headings."""
        kp, kh = jax.random.split(rng_key)
        pos = jax.random.uniform(kp, (self.num_agents, 2), maxval=self.box)
        head = jax.random.uniform(kh, (self.num_agents,), minval=-jnp.pi, maxval=jnp.pi)
        return VicsekState(pos, head)

    def misalignment(self, sums, c, s):
        """The misalignment bins ``[N]`` int32 of agents with heading vectors ``c = cos θ``,
        ``s = sin θ`` ``[N]`` whose neighbourhoods' heading vectors sum to ``sums [N, 2]``:
        the angle of the sum after rotating it by ``−θ_n``, rounded to a bin, mod O."""
        along = sums[:, 0] * c + sums[:, 1] * s
        across = -sums[:, 0] * s + sums[:, 1] * c
        k = jnp.round(jnp.arctan2(across, along) / self.bin_width).astype(jnp.int32)
        O = self.num_observations  # k in -O/2 ... O/2 (atan2 in [-π, π]): mod O by a select
        return jnp.where(k < 0, k + O, jnp.where(k >= O, k - O, k))

    def transition(self, rng_key, state: VicsekState, actions) -> VicsekState:
        turns = jnp.asarray(self.turns, state.headings.dtype)
        return self._move(rng_key, state, turns[actions])[0]

    def _move(self, rng_key, state: VicsekState, turn):
        """:meth:`transition` given each agent's turn ``[N]``: the new state and its heading
        vectors ``(cos θ, sin θ)``."""
        dtype = state.headings.dtype
        noise = jnp.deg2rad(self.noise_deg) * normal(rng_key, (self.num_agents,), dtype)
        head = _wrap_angle(state.headings + turn + noise)
        c, s = jnp.cos(head), jnp.sin(head)
        step = self.speed * jnp.stack([c, s], -1)
        pos = _wrap_positions(self.box, self.speed, state.positions + step)
        return VicsekState(pos, head), (c, s)

    def metric(self, state: VicsekState):
        return order_parameter(state.headings)

    def expert_policy(self) -> np.ndarray:
        """Align with the neighbourhood: for misalignment bin k, the turn nearest k·10°,
        clipped; a deterministic table ``[O]`` of action indices.  (The continuous Vicsek rule
        ``θ ← θ̄ + ε`` differs from this by at most half a bin, 5°, below the 10° noise.)"""
        delta = np.deg2rad(np.arange(self.num_observations) * 360.0 / self.num_observations)
        delta = np.arctan2(np.sin(delta), np.cos(delta))
        return np.argmin(np.abs(delta[:, None] - self.turns[None, :]), axis=1).astype(np.int32)

    def handcrafted_reward(self) -> np.ndarray:
        """The paper's: positive only in the 0° misalignment bin."""
        reward = np.zeros(self.num_observations)
        reward[0] = 1.0
        return reward

    def signal_reward(self) -> np.ndarray:
        """A hand-crafted reward with a graded signal (ours, not the paper's): the cosine of
        the misalignment, ``R(k) = cos(k · 360° / O)``."""
        return np.cos(np.deg2rad(np.arange(self.num_observations) * 360.0 / self.num_observations))

    def observation_values(self) -> np.ndarray:
        """The misalignment of each bin in degrees, in ``(−180, 180]``."""
        x = np.arange(self.num_observations) * 360.0 / self.num_observations
        return np.where(x > 180.0, x - 360.0, x)

    def draw_state(self, ax, state: VicsekState):
        """The agents as arrows along their headings."""
        pos, head = np.asarray(state.positions), np.asarray(state.headings)
        ax.quiver(pos[:, 0], pos[:, 1], np.cos(head), np.sin(head), angles="xy", width=0.006)
        ax.set(xlim=(0, self.box), ylim=(0, self.box))
        return ax

    def check_initial(self, initial) -> VicsekState:
        """A validated start state: a :class:`VicsekState` of the system's shapes and finite
        values, in JAX's float type, positions reduced into the box."""
        if not isinstance(initial, VicsekState):
            raise ValueError(f"initial: expected a VicsekState, got {type(initial).__name__}")
        pos, head = jnp.asarray(initial.positions), jnp.asarray(initial.headings)
        check_shape("initial.positions", pos, (self.num_agents, 2))
        check_shape("initial.headings", head, (self.num_agents,))
        for name, x in (("initial.positions", pos), ("initial.headings", head)):
            if is_concrete(x) and not bool(jnp.all(jnp.isfinite(x))):
                raise ValueError(f"{name}: expected finite values, got NaN or infinity")
        dtype = jnp.result_type(float)  # float64 when jax_enable_x64, like system.init
        # into the box: a step wraps positions by one box at most (_wrap_positions)
        return VicsekState(jnp.mod(pos.astype(dtype), self.box), head.astype(dtype))


@dataclasses.dataclass(frozen=True)
class VicsekSystem(HeadingSwarm):
    """A Vicsek swarm (see the module docstring); build it with :func:`vicsek_system`."""

    num_agents: int
    box: float
    radius: float
    speed: float
    noise_deg: float
    num_cells: int  # M, cells per side (0: no cell list possible, dense only)
    cell_capacity: int  # K, the most agents in the 3 x 3 cells around an agent
    neighbours: str  # "cells" or "dense" (resolved)
    num_observations: int = 36
    num_actions: int = 13
    max_turn_deg: float = 60.0

    title = "Vicsek"

    @property
    def mean_neighbours(self) -> float:
        """The expected number of other agents within ρ, ``(N − 1) π ρ² / box²``."""
        return (self.num_agents - 1) * math.pi * self.radius**2 / self.box**2

    @property
    def overflow_message(self) -> str:
        return (
            f"cell list overflow: the 3 x 3 cells around an agent held more than "
            f"cell_capacity={self.cell_capacity} agents, so neighbours would have been "
            "dropped; pass a larger cell_capacity (at most num_agents, which cannot "
            "overflow) to "
            "vicsek_system or neighbours='dense'"
        )

    def heading_sums(self, positions, headings):
        """``(Σ_m cos θ_m, Σ_m sin θ_m)`` over each neighbourhood ``[N, 2]``, overflow flag."""
        return self.vector_sums(positions, jnp.stack([jnp.cos(headings), jnp.sin(headings)], -1))

    def vector_sums(self, positions, vectors):
        """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} vectors_m`` ``[N, V]`` for every agent n, overflow flag."""
        if self.neighbours == "dense":
            return dense_sums(self.box, self.radius, positions, vectors), jnp.asarray(False)
        return cell_sums(
            self.box, self.radius, self.num_cells, self.cell_capacity, positions, vectors
        )

    def observe(self, state: VicsekState):
        """Misalignment bins ``[N]`` int32 and the overflow flag."""
        c, s = jnp.cos(state.headings), jnp.sin(state.headings)
        return self._observe(state.positions, c, s)

    def _observe(self, positions, c, s):
        """:meth:`observe` given the heading vectors ``c = cos θ, s = sin θ``."""
        sums, overflow = self.vector_sums(positions, jnp.stack([c, s], -1))
        return self.misalignment(sums, c, s), overflow

    def rollout(self, rng_key, table, num_steps, initial, keep):
        """The rollout of :func:`~behaviorzoo.datasets.swarm.simulate` (the same start and
        per-step keys: an action key and a noise key per step).

        A deterministic table ``[O]`` steps exactly as :meth:`transition` and :meth:`observe`
        do (its turns read by a select tree); a stochastic one ``[O, A]`` (log-probabilities)
        draws one uniform word per agent and step from the action key and inverts the table's
        cumulative probabilities instead of a categorical draw (the same distribution,
        another random stream).  The heading vectors of each state are computed once for its
        displacement, its observations and its order parameter.
        """
        k0, krun = jax.random.split(rng_key)
        state = self.init(k0) if initial is None else initial
        turns = jnp.asarray(self.turns, state.headings.dtype)
        keep_obs = keep != "metric"
        stochastic = table.ndim == 2
        if stochastic:
            thresholds = action_thresholds(table)
        else:
            turn_of_obs = turns[table]
        c, s = jnp.cos(state.headings), jnp.sin(state.headings)
        obs, overflow = self._observe(state.positions, c, s)

        def body(carry, key):
            state, obs, overflow = carry
            ka, kt = jax.random.split(key)
            if stochastic:
                actions = draw_actions(thresholds, obs, random_words(ka, obs.shape))
                turn = lookup(turns, actions)
            else:
                actions = lookup(table, obs) if keep_obs else None
                turn = lookup(turn_of_obs, obs)
            state, (c, s) = self._move(kt, state, turn)
            new_obs, flag = self._observe(state.positions, c, s)
            out = (
                state if keep == "all" else None,
                new_obs if keep_obs else None,
                actions if keep_obs else None,
                _order(c, s),
            )
            return (state, new_obs, overflow | flag), out

        (_, _, overflow), (states, obs_t, act_t, metric_t) = lax.scan(
            body, (state, obs, overflow), jax.random.split(krun, num_steps)
        )
        return SwarmTrajectory(
            jax.tree.map(with_initial, state, states) if keep == "all" else None,
            with_initial(obs, obs_t) if keep_obs else None,
            act_t,
            with_initial(_order(c, s), metric_t),
            overflow,
        )


def vicsek_system(
    num_agents: int = 200,
    *,
    box: float = 1.0,
    radius: float = 0.1,
    speed: float = 0.1,
    noise_deg: float = 10.0,
    neighbours: str = "auto",
    cell_capacity: int | None = None,
) -> VicsekSystem:
    """A Vicsek swarm (thesis Part III; the paper's sizes are the defaults).

    Args:
      num_agents: N ≥ 2.
      box: side of the periodic square.
      radius: neighbourhood radius ρ, at most ``box / 2`` (minimum-image distances).
      speed: distance travelled per step.
      noise_deg: standard deviation of the heading noise, degrees.
      neighbours: ``"cells"`` (cell lists), ``"dense"`` (all pairs) or ``"auto"`` (dense up to
        1024 agents or when fewer than 3 cells fit per side, else cells).
      cell_capacity: the most agents the 3 × 3 cells around an agent may hold (static); more
        raises an overflow error.  Default N, which cannot overflow; the cost follows the
        agents actually there whatever the capacity, so a smaller value is only a check.

    Example:
      >>> vicsek_system(2000, box=(2000 / 200) ** 0.5).neighbours
      'cells'
    """
    N = integer("num_agents", num_agents, minimum=2)
    box = real("box", box, positive=True)
    radius = real("radius", radius, positive=True)
    speed = real("speed", speed, nonnegative=True)
    noise_deg = real("noise_deg", noise_deg, nonnegative=True)
    if radius > box / 2:
        raise ValueError(
            f"radius: expected at most half the box ({box / 2}) for minimum-image distances, "
            f"got {radius}"
        )
    M = num_cells(N, box, radius)
    if neighbours not in ("auto", "cells", "dense"):
        raise ValueError(f"neighbours: expected 'auto', 'cells' or 'dense', got {neighbours!r}")
    if neighbours == "cells" and M < 3:
        raise ValueError(
            f"neighbours: 'cells' needs at least 3 cells of side >= radius per box side, "
            f"box {box} / radius {radius} gives {M}; use 'dense'"
        )
    if neighbours == "auto":
        neighbours = "dense" if (N <= _AUTO_DENSE_MAX or M < 3) else "cells"
    capacity = integer("cell_capacity", N if cell_capacity is None else cell_capacity, minimum=1)
    return VicsekSystem(N, box, radius, speed, noise_deg, M, min(capacity, N), neighbours)


def neighbour_mask(system: VicsekSystem, positions, *, method: str | None = None):
    """The neighbourhood relation of a Vicsek swarm as a dense ``[N, N]`` bool matrix, and the
    overflow flag.

    ``method`` is ``"dense"`` (pairwise minimum-image distances, the oracle) or ``"cells"``
    (the cell lists, scattered into a matrix); default: the system's own.  For tests and
    small swarms (both build an ``[N, N]`` matrix).
    """
    method = method or system.neighbours
    positions = jnp.asarray(positions)
    check_shape("positions", positions, (system.num_agents, 2))
    if method == "dense":
        return dense_mask(system.box, system.radius, positions), jnp.asarray(False)
    if method != "cells":
        raise ValueError(f"method: expected 'dense' or 'cells', got {method!r}")
    if system.num_cells < 3:
        raise ValueError(
            f"method: 'cells' needs at least 3 cells per side, the box {system.box} holds "
            f"{system.num_cells} of side >= radius {system.radius}"
        )
    M, K = system.num_cells, system.cell_capacity
    return cell_mask(system.box, system.radius, M, K, positions)


def vicsek_expert(system: VicsekSystem) -> np.ndarray:
    """Align with the neighbourhood (:meth:`HeadingSwarm.expert_policy`): for misalignment bin
    k, the turn nearest k·10°, clipped; a deterministic policy table ``[36]``."""
    if not isinstance(system, VicsekSystem):
        raise ValueError(f"system: expected a VicsekSystem, got {type(system).__name__}")
    return system.expert_policy()


def _experiment_settings(full: bool) -> dict:
    """The sizes of ``reproduce swarm-vicsek`` (quick, or the paper's with ``full``)."""
    return {
        "num_agents": 200,
        "num_steps": 500,
        "demo_steps": 50,
        "irl_iterations": 20 if full else 8,
        "q_iterations": 2000,
        "q_learning_rate": 0.1,
        "q_episode_length": None,
        "warm_start": False,
        "mu_rollouts": 8,
        "learning_runs": 100 if full else 20,
        "rollouts": 100 if full else 4,
        # the dense search in both settings: at N = 200 under vmap ≈ 2.5x faster than the
        # cell lists since the rollouts' own path (simulator 2)
        "neighbours": "dense" if full else "auto",
        "record_times": "every 10" if full else "all",
    }


#: The registry line of the Vicsek swarm (``behaviorzoo.datasets.swarm.SYSTEMS["vicsek"]``).
ENTRY = SwarmEntry(
    factory=vicsek_system,
    system_keys=("num_agents", "neighbours"),
    settings=_experiment_settings,
    source="Part III",
    summary="swarm IRL on the Vicsek model: learned vs expert vs hand-crafted policies",
    reference="Šošić et al., AAMAS 2017",
    ranking="expert ≳ irl_swarm ≫ irl_single ≫ handcrafted > random",
    quick_minutes=9,
    full_hours=None,  # not measured since the learning settings changed
    version={"simulator": VICSEK_SIMULATOR},
)
