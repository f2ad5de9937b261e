"""The thesis experiments: one registry, read by ``behaviorzoo reproduce``, ``behaviorzoo
list``, the documentation and the tests.

Each entry is an :class:`Experiment`: the function that runs it (``run(out, *, full=False,
seed=0)`` writes ``results.csv``, a figure and a self-contained ``report.html`` in ``out``,
resumably), the part of the thesis it reproduces, and its run-time class.  One module per
family of experiments holds the runs; shared cell bookkeeping lives in
:mod:`~behaviorzoo.inference.workflows.results` and paired statistics in
:mod:`~behaviorzoo.inference.workflows.stats`.

Adding an experiment is one function in a family module and one entry here; the Part III
experiment of each registered swarm system (``swarm-<name>``) is generated from
:data:`behaviorzoo.datasets.swarm.SYSTEMS`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

from .continuum_sbc import reproduce_continuum_sbc
from .continuum_tasks import (
    reproduce_continuum_aggregation,
    reproduce_continuum_localization,
    reproduce_continuum_partial_observability,
)
from .em import reproduce_em_noisy_observations
from .model_comparison import reproduce_model_comparison
from .policy_recognition import reproduce_circular_continuous, reproduce_circular_grid
from .subgoal_active import reproduce_subgoal_active
from .subgoal_gridworld import reproduce_subgoal_gridworld
from .subgoal_random_mdp import reproduce_subgoal_random_mdp
from .subgoal_time_varying import reproduce_subgoal_loop, reproduce_subgoal_robot
from .swarm_coupling import reproduce_swarm_coupling
from .swarm_paper import registered_experiments as swarm_paper_experiments


@dataclass(frozen=True)
class Experiment:
    """One ``behaviorzoo reproduce`` experiment.

    Attributes:
      run: ``run(out, *, full=False, seed=0, **options)``; writes the run folder ``out``.
      source: the part and chapter of the thesis (or paper) it reproduces.
      summary: one line on what it measures.
      quick_minutes: wall time of the quick default on the 2-core development machine
        (rounded, from the committed quick runs).
      full_hours: CPU time of ``--full`` on one core of that machine (the sum of the committed
        full run's cell times), or ``None`` where no full run has been measured (no committed
        full run, or no separate full size).
    """

    run: Callable[..., object]
    source: str
    summary: str
    quick_minutes: float
    full_hours: float | None

    def __call__(self, out, **kwargs):
        return self.run(out, **kwargs)


EXPERIMENTS: dict[str, Experiment] = {
    "circular-grid": Experiment(
        reproduce_circular_grid,
        "Part I, ch. 6.2",
        "policy recognition on the circular grid task: EMD to the expert vs data size",
        15,
        9.4,
    ),
    "circular-continuous": Experiment(
        reproduce_circular_continuous,
        "Part I, ch. 6.1",
        "policy recognition in a continuous state space with the ddCRP",
        5,
        0.9,
    ),
    "em-noisy-observations": Experiment(
        reproduce_em_noisy_observations,
        "Part I, ch. 3.3",
        "EM policy estimation from noisy state observations",
        2,
        0.3,
    ),
    "subgoal-gridworld": Experiment(
        reproduce_subgoal_gridworld,
        "Part II, ch. 11",
        "BNIRL vs ddBNIRL-S on grid worlds, and the normalised subgoal likelihood",
        14,
        0.6,
    ),
    "model-comparison": Experiment(
        reproduce_model_comparison,
        "Part I, ch. 6.2 and Part II, ch. 11",
        "PSIS-LOO ranking of the priors (static/CRP/ddCRP/Potts; BNIRL/ddBNIRL-S/-T)",
        4,
        None,
    ),
    "subgoal-loop": Experiment(
        reproduce_subgoal_loop,
        "Part II, ch. 11",
        "time-varying subgoals on the loop task (ddBNIRL-T)",
        4,
        1.5,
    ),
    "subgoal-random-mdp": Experiment(
        reproduce_subgoal_random_mdp,
        "Part II, ch. 11",
        "subgoal IRL on random MDPs (expander family) vs MaxEnt and Bayesian IRL",
        5,
        1.2,
    ),
    "subgoal-random-mdp-local": Experiment(
        partial(reproduce_subgoal_random_mdp, locality=3),
        "Part II, ch. 11, random MDPs with locality",
        "subgoal IRL on random MDPs whose transitions are local",
        4,
        4.5,
    ),
    "subgoal-active": Experiment(
        reproduce_subgoal_active,
        "Part II, ch. 10.4 and 11.4",
        "active learning: information vs entropy vs random queries",
        4,
        2.9,
    ),
    "subgoal-robot": Experiment(
        reproduce_subgoal_robot,
        "Part II, ch. 11, synthetic stand-in for the robot data",
        "ddBNIRL-T on a synthetic stand-in for the robot demonstrations",
        17,
        1.0,
    ),
    # swarm-vicsek, swarm-ising, ...: one per system of behaviorzoo.datasets.swarm.SYSTEMS
    **{name: Experiment(**spec) for name, spec in swarm_paper_experiments().items()},
    "swarm-coupling": Experiment(
        reproduce_swarm_coupling,
        "Part III, coupling study (our design)",
        "how IRL performance depends on the interaction radius, noise and block size",
        6,
        1.2,
    ),
    "continuum-aggregation": Experiment(
        reproduce_continuum_aggregation,
        "Part IV, ch. 18-22",
        "reinforcement learning on the mean-field density: aggregation",
        13,
        None,
    ),
    "continuum-partial-observability": Experiment(
        reproduce_continuum_partial_observability,
        "Part IV, ch. 18-22",
        "the aggregation task under limited observability",
        11,
        None,
    ),
    "continuum-localization": Experiment(
        reproduce_continuum_localization,
        "Part IV, ch. 18-22",
        "reinforcement learning on the mean-field density: localization at a target",
        3,
        None,
    ),
    "continuum-sbc": Experiment(
        reproduce_continuum_sbc,
        "Part IV, calibration of the behavioural inference",
        "simulation-based calibration of the behavioural inference",
        3,
        0.2,
    ),
}

__all__ = ["EXPERIMENTS", "Experiment"]
