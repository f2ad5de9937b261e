"""Declarative NumPyro programs, one module per thesis model family."""

from . import distributions, policy_recognition, reward, subgoal, swarm

__all__ = ["distributions", "policy_recognition", "reward", "subgoal", "swarm"]
