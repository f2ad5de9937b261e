"""The swarms of Part III (Šošić et al., AAMAS 2017) and a registry of swarm systems.

A swarm system implements one protocol (:class:`SwarmSystem`, :mod:`.base`): its agents'
local observations and their number of classes, its actions, its expert policy and its metric
(the global order parameter the experiments report, with its name); :func:`simulate` rolls any
such system out under a shared policy table, through the system's own fast ``rollout`` when it
has one.  The systems:

* ``"vicsek"`` (:func:`vicsek_system`, :mod:`.vicsek`): agents align with every neighbour
  within a radius (cell lists or all pairs, :mod:`.neighbours`);
* ``"ising"`` (:func:`ising_system`, :mod:`.ising`): spins on a grid follow their block's
  majority;
* ``"topological"`` (:func:`topological_system`, :mod:`.topological`): agents align with their
  k nearest neighbours (Ballerini et al., PNAS 2008).

:data:`SYSTEMS` maps each name to its :class:`SwarmEntry` (factory, source, the experiment's
default sizes); ``behaviorzoo reproduce swarm-<name>`` runs the Part III experiment on it.
Adding a system is one module (a class implementing the protocol, its factory and its
``ENTRY``) and one line of :data:`SYSTEMS`.

Example:
  >>> import jax
  >>> system = SYSTEMS["ising"].factory(side=10)
  >>> simulate(jax.random.key(0), system, system.expert_policy(), 3).metric_t.shape
  (4,)
"""

from . import ising, topological, vicsek
from .base import (
    DescribedSwarm,
    SwarmEntry,
    SwarmSystem,
    SwarmTrajectory,
    check_overflow,
    check_system,
    policy_log_table,
    policy_table,
    policy_tables,
    random_policy,
)
from .ising import IsingSystem, ising_energy, ising_expert, ising_system
from .simulation import simulate, simulate_each, simulate_policies, simulate_runs
from .topological import TopologicalSystem, nearest_neighbours, topological_system
from .vicsek import (
    VICSEK_SIMULATOR,
    HeadingSwarm,
    VicsekState,
    VicsekSystem,
    neighbour_mask,
    order_parameter,
    vicsek_expert,
    vicsek_system,
)

#: The registered swarm systems: name -> :class:`SwarmEntry` (``reproduce swarm-<name>``).
SYSTEMS: dict[str, SwarmEntry] = {
    "vicsek": vicsek.ENTRY,
    "ising": ising.ENTRY,
    "topological": topological.ENTRY,
}

__all__ = [
    "SYSTEMS",
    "VICSEK_SIMULATOR",
    "DescribedSwarm",
    "HeadingSwarm",
    "IsingSystem",
    "SwarmEntry",
    "SwarmSystem",
    "SwarmTrajectory",
    "TopologicalSystem",
    "VicsekState",
    "VicsekSystem",
    "check_overflow",
    "check_system",
    "ising_energy",
    "ising_expert",
    "ising_system",
    "nearest_neighbours",
    "neighbour_mask",
    "order_parameter",
    "policy_log_table",
    "policy_table",
    "policy_tables",
    "random_policy",
    "simulate",
    "simulate_each",
    "simulate_policies",
    "simulate_runs",
    "topological_system",
    "vicsek_expert",
    "vicsek_system",
]
