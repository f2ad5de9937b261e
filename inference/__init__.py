"""Algorithms: planning, samplers, the ``fit`` runner, diagnostics, reports and the CLI.

This package never imports :mod:`behaviorzoo.models`: models are found through the
``behaviorzoo.models`` entry-point group (:mod:`behaviorzoo.inference.registry`).
"""

from . import gibbs, partition, planning
from .active import active_learning
from .diagnostics import load_posterior, save_posterior, summary_table
from .mcmc import CollapsedActionGibbs, kernel_for
from .runner import coclustering, fit, predictive_policy, representative_partition
from .subgoal import SubgoalGibbs

__all__ = [
    "CollapsedActionGibbs",
    "SubgoalGibbs",
    "active_learning",
    "coclustering",
    "partition",
    "representative_partition",
    "fit",
    "gibbs",
    "kernel_for",
    "load_posterior",
    "planning",
    "predictive_policy",
    "save_posterior",
    "summary_table",
]
