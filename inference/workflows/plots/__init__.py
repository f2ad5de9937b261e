"""Pictures of posteriors and of collective behaviour, for notebooks and reports
(``behaviorzoo.plots``).

Every ``plot_*`` function draws one idea on ``ax`` (a new figure when ``ax`` is ``None``),
labels its axes, gives colour bars their quantity and unit, never calls ``pyplot.show``, and
returns the axes, as ArviZ's and dynamax's plotting functions do.  The posterior functions take
the ``arviz.InferenceData`` that :func:`behaviorzoo.inference.fit` returns or plain arrays; the
``animate_*`` functions save a GIF (Pillow) or an MP4 (ffmpeg) with ``matplotlib.animation``.
matplotlib is imported on first use.

Example:
  >>> # from behaviorzoo import plots
  >>> # ax = plots.plot_policy(idata, expert=dataset.expert_policy)
  >>> # ax.figure.savefig("policy.png")
"""

from .base import pyplot
from .calibration import plot_sbc
from .dynamics import (
    animate_density,
    animate_swarm,
    closed_circle_curve,
    plot_density,
    plot_order_parameter,
    plot_swarm,
)
from .posterior import (
    mean_move,
    plot_coclustering,
    plot_num_tables,
    plot_partition,
    plot_policy,
    plot_state_map,
    plot_subgoals,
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
