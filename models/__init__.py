"""Declarative NumPyro programs, one module per thesis model family."""

from . import continuum, distributions, policy_recognition, reward, subgoal, swarm

__all__ = [
    "continuum",
    "distributions",
    "policy_recognition",
    "reward",
    "subgoal",
    "swarm",
]
