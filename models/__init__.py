"""Declarative NumPyro programs, one module per thesis model family."""

from . import distributions, policy_recognition, subgoal

__all__ = ["distributions", "policy_recognition", "subgoal"]
