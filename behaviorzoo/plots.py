"""``behaviorzoo.plots``: the plotting functions of
:mod:`behaviorzoo.inference.workflows.plots`, under a short name for notebooks.

Each takes ``ax=`` (a new figure when ``None``), labels its axes and colour bars, and returns
the axes.  Importing it does not import matplotlib (that happens on the first plot).
"""

from behaviorzoo.inference.workflows.plots import (
    animate_density,
    animate_swarm,
    closed_circle_curve,
    mean_move,
    plot_coclustering,
    plot_density,
    plot_num_tables,
    plot_order_parameter,
    plot_partition,
    plot_policy,
    plot_sbc,
    plot_state_map,
    plot_subgoals,
    plot_swarm,
    pyplot,
)

__all__ = [
    "animate_density",
    "animate_swarm",
    "closed_circle_curve",
    "mean_move",
    "plot_coclustering",
    "plot_density",
    "plot_num_tables",
    "plot_order_parameter",
    "plot_partition",
    "plot_policy",
    "plot_sbc",
    "plot_state_map",
    "plot_subgoals",
    "plot_swarm",
    "pyplot",
]
