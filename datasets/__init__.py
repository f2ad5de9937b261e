"""Environments, demonstration simulators, loaders and bundled datasets."""

from . import subgoal_tasks
from .core import (
    MDP,
    MISSING_ACTION,
    ImpossibleTransitionWarning,
    Trajectories,
    UninformativeDataWarning,
)
from .environments import (
    ACTION_NAMES,
    GaussianMotion,
    circular_continuous_expert,
    circular_expert_policy,
    circular_grid_expert,
    circular_task_continuous,
    circular_task_grid,
    grid_coords,
    gridworld,
    random_mdp,
)
from .gymnasium import GymnasiumMDP, from_gymnasium
from .io import atomic_path, load_mdp, load_trajectories, save_mdp, save_trajectories
from .registry import Dataset, dataset_names, describe_datasets, load_dataset
from .simulate import sample_trajectories

__all__ = [
    "ImpossibleTransitionWarning",
    "UninformativeDataWarning",
    "ACTION_NAMES",
    "MDP",
    "MISSING_ACTION",
    "Dataset",
    "GaussianMotion",
    "GymnasiumMDP",
    "Trajectories",
    "atomic_path",
    "circular_continuous_expert",
    "circular_expert_policy",
    "circular_grid_expert",
    "circular_task_continuous",
    "circular_task_grid",
    "dataset_names",
    "describe_datasets",
    "from_gymnasium",
    "grid_coords",
    "gridworld",
    "load_dataset",
    "load_mdp",
    "load_trajectories",
    "random_mdp",
    "sample_trajectories",
    "save_mdp",
    "save_trajectories",
    "subgoal_tasks",
]
