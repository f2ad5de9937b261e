"""The topological Vicsek flock (Ballerini et al., PNAS 2008): every agent aligns with its k
nearest neighbours, however far they are.

Ballerini et al. measured starling flocks and found that a bird interacts with a fixed number
of nearest neighbours (6–7), not with every bird within a distance: the interaction is
*topological*, not metric.  This system is the Vicsek swarm of
:mod:`~behaviorzoo.datasets.swarm.vicsek` with that neighbourhood: agent n's neighbourhood is
n itself and the k other agents nearest to it in minimum-image distance on the periodic square
(:func:`nearest_neighbours`; equal distances are broken by the lower agent index), so it holds
``k + 1`` agents whatever the density.  Everything else is the metric system's (the shared
:class:`~behaviorzoo.datasets.swarm.HeadingSwarm`): the observation is the misalignment of
the neighbourhood's mean heading ``θ̄_n = atan2(Σ_m sin θ_m, Σ_m cos θ_m)`` with ``θ_n`` in 36
bins of 10°, the 13 actions turn by −60°, …, +60°, then Gaussian heading noise of
``noise_deg`` and a step of ``speed``; the expert turns towards the bin's misalignment
(clipped to ±60°), and the metric is the polar order parameter ``ω = ‖Σ_n v_n‖ / (N v)``.

The neighbour search is dense: all ``N²`` minimum-image distances, then the k smallest of each
row (``O(N²)`` per step, for swarms of up to a few thousand agents).  Rollouts take the
generic path of :func:`~behaviorzoo.datasets.swarm.simulate` (the system has no ``rollout``
of its own).

Example:
  >>> import jax
  >>> from behaviorzoo.datasets.swarm import simulate
  >>> system = topological_system(50)
  >>> traj = simulate(jax.random.key(0), system, system.expert_policy(), 20)
  >>> traj.observations.shape, traj.metric_t.shape
  ((21, 50), (21,))
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax import lax

from ..checks import integer, real
from .base import SwarmEntry
from .neighbours import fold
from .vicsek import HeadingSwarm, VicsekState

__all__ = ["TopologicalSystem", "nearest_neighbours", "topological_system"]


def nearest_neighbours(box, positions, k):
    """The ``k`` nearest other agents of every agent on a periodic square of side ``box``:
    indices ``[N, k]`` int32, nearest first, ties broken by the lower index.

    Distances are minimum-image distances ``‖(min(|Δx|, box − |Δx|), min(|Δy|, box − |Δy|))‖``
    of the positions reduced into the box (compared squared); an agent is never its own
    neighbour.  The k smallest of each row are ``lax.top_k`` of the negated squared distances,
    which puts the lower index first among equal values (at N = 200 under ``vmap`` over 100
    swarms, 4× faster than k passes of ``argmin`` and 13× faster than sorting the rows).

    Example:
      >>> p = jnp.array([[0.05, 0.5], [0.9, 0.5], [0.5, 0.5]])
      >>> nearest_neighbours(1.0, p, 1).ravel().tolist()  # 0 and 1 are 0.15 apart across the seam
      [1, 0, 1]
    """
    p = jnp.mod(positions, box)
    x, y = p[:, 0], p[:, 1]
    dx = fold(box, x[None, :] - x[:, None])
    dy = fold(box, y[None, :] - y[:, None])
    d2 = dx * dx + dy * dy
    d2 = jnp.where(jnp.eye(positions.shape[0], dtype=bool), jnp.inf, d2)
    return lax.top_k(-d2, k)[1].astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class TopologicalSystem(HeadingSwarm):
    """A topological Vicsek swarm (see the module docstring); build it with
    :func:`topological_system`."""

    num_agents: int
    box: float
    speed: float
    noise_deg: float
    num_neighbours: int  # k, the other agents in a neighbourhood
    num_observations: int = 36
    num_actions: int = 13
    max_turn_deg: float = 60.0

    title = "topological Vicsek"

    @property
    def mean_neighbours(self) -> float:
        """Every agent observes exactly k others."""
        return float(self.num_neighbours)

    def neighbour_indices(self, positions):
        """The k nearest other agents of every agent ``[N, k]`` (:func:`nearest_neighbours`)."""
        return nearest_neighbours(self.box, positions, self.num_neighbours)

    def observe(self, state: VicsekState):
        """Misalignment bins ``[N]`` int32 of the neighbourhoods' mean headings, and a False
        overflow flag (the dense search cannot overflow)."""
        c, s = jnp.cos(state.headings), jnp.sin(state.headings)
        idx = self.neighbour_indices(state.positions)
        sums = jnp.stack([c + jnp.sum(c[idx], 1), s + jnp.sum(s[idx], 1)], -1)
        return self.misalignment(sums, c, s), jnp.asarray(False)


def topological_system(
    num_agents: int = 200,
    *,
    num_neighbours: int = 6,
    box: float = 1.0,
    speed: float = 0.1,
    noise_deg: float = 10.0,
) -> TopologicalSystem:
    """A topological Vicsek swarm: each agent aligns with its ``num_neighbours`` nearest.

    Args:
      num_agents: N ≥ 2.
      num_neighbours: k, the other agents each agent observes, ``1 ≤ k ≤ N − 1`` (default 6,
        Ballerini et al.'s 6–7, and about the ≈ 6.3 others within ρ = 0.1 of the metric
        system at the paper's density).
      box: side of the periodic square.
      speed: distance travelled per step.
      noise_deg: standard deviation of the heading noise, degrees.

    Example:
      >>> topological_system(100, num_neighbours=4).mean_neighbours
      4.0
    """
    N = integer("num_agents", num_agents, minimum=2)
    k = integer("num_neighbours", num_neighbours, minimum=1, maximum=N - 1)
    box = real("box", box, positive=True)
    speed = real("speed", speed, nonnegative=True)
    noise_deg = real("noise_deg", noise_deg, nonnegative=True)
    return TopologicalSystem(N, box, speed, noise_deg, k)


def _experiment_settings(full: bool) -> dict:
    """The sizes of ``reproduce swarm-topological``: those of ``swarm-vicsek`` with k = 6."""
    return {
        "num_agents": 200,
        "num_neighbours": 6,
        "num_steps": 500,
        "demo_steps": 50,
        "irl_iterations": 20 if full else 8,
        "q_iterations": 200,
        "learning_runs": 100 if full else 4,
        "rollouts": 100 if full else 10,
        "record_times": "every 10" if full else "all",
    }


#: The registry line of the topological swarm.
ENTRY = SwarmEntry(
    factory=topological_system,
    system_keys=("num_agents", "num_neighbours"),
    settings=_experiment_settings,
    source="Part III, with the topological interaction of Ballerini et al. 2008",
    summary="swarm IRL on the topological Vicsek model (k nearest neighbours)",
    reference="Šošić et al.'s swarm IRL on the interaction of Ballerini et al., PNAS 2008",
    ranking="",
    quick_minutes=4,
    full_hours=None,
)
