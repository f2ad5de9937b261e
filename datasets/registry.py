"""Bundled, deterministic datasets, known by short names (``behaviorzoo list``).

Each dataset ships its demonstrations as an ``.npz`` file under ``datasets/data``; the
environment is rebuilt by code, and :func:`regenerate` re-creates every file from its seed
(the tests check that the shipped files equal a fresh simulation).
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import jax

from . import environments as env
from . import subgoal_tasks
from .core import Trajectories
from .io import load_trajectories, save_trajectories
from .simulate import sample_trajectories


class Dataset(NamedTuple):
    """A bundled dataset: its environment, demonstrations and (when known) the true expert."""

    name: str
    description: str
    mdp: Any  # MDP or GaussianMotion
    demos: Trajectories
    expert_policy: Any  # [S, A] array, a callable, or None


class _Spec(NamedTuple):
    description: str
    make_env: Callable[[], Any]
    make_expert: Callable[[Any], Any]
    seed: int
    num_trajectories: int
    length: int
    keep_actions: bool
    #: Custom simulator ``(rng_key, env) -> Trajectories`` (e.g. a time-varying expert).
    simulate: Callable[[Any, Any], Trajectories] | None = None


_SPECS: dict[str, _Spec] = {
    "circular-grid": _Spec(
        "Finite circular task (21x21 grid, 8 actions, sigma=1; thesis ch. 6.2): 100 state "
        "trajectories of length 10 from the stochastic circling expert (kappa=2); actions latent.",
        env.circular_task_grid,
        env.circular_grid_expert,
        seed=0,
        num_trajectories=100,
        length=10,
        keep_actions=False,
    ),
    "circular-grid-actions": _Spec(
        "The same finite circular task with the expert's actions observed (50 trajectories).",
        env.circular_task_grid,
        env.circular_grid_expert,
        seed=1,
        num_trajectories=50,
        length=10,
        keep_actions=True,
    ),
    "circular-continuous": _Spec(
        "Continuous circular task (R^2, 16 directions, sigma=0.3; thesis ch. 6.1): 20 state "
        "trajectories of length 10 from uniform starts in [-10, 10]^2; actions latent.",
        env.circular_task_continuous,
        env.circular_continuous_expert,
        seed=2,
        num_trajectories=20,
        length=10,
        keep_actions=False,
    ),
    "subgoal-grid": _Spec(
        "Subgoal grid world (10x10, 4 actions, slip 0.1; thesis ch. 11): three regions with "
        "their own subgoal; 20 state-action trajectories of length 12.",
        lambda: subgoal_tasks.subgoal_gridworld().mdp,
        lambda mdp: subgoal_tasks.subgoal_gridworld().expert,
        seed=3,
        num_trajectories=20,
        length=12,
        keep_actions=True,
    ),
    "subgoal-loop": _Spec(
        "Loop task (9x3 corridor walked back and forth between its ends; thesis ch. 11): "
        "every state is passed with two intentions; 8 state-action trajectories of length 20.",
        lambda: subgoal_tasks.loop_task().mdp,
        lambda mdp: None,
        seed=4,
        num_trajectories=8,
        length=20,
        keep_actions=True,
        simulate=lambda key, mdp: subgoal_tasks.sample_intention_trajectories(
            key, subgoal_tasks.loop_task(), 8, 20
        )[0],
    ),
}


def dataset_names() -> list[str]:
    return sorted(_SPECS)


def describe_datasets() -> dict[str, str]:
    return {name: _SPECS[name].description for name in dataset_names()}


def _file(name: str) -> Path:
    return Path(
        str(resources.files("behaviorzoo.datasets") / "data" / f"{name.replace('-', '_')}.npz")
    )


def _simulate(name: str) -> Trajectories:
    spec = _SPECS[name]
    mdp = spec.make_env()
    if spec.simulate is not None:
        return spec.simulate(jax.random.PRNGKey(spec.seed), mdp)
    demos = sample_trajectories(
        jax.random.PRNGKey(spec.seed),
        mdp,
        spec.make_expert(mdp),
        spec.num_trajectories,
        spec.length,
    )
    return demos if spec.keep_actions else demos.replace(actions=None)


def load_dataset(name: str) -> Dataset:
    """Load the bundled dataset ``name`` (see :func:`dataset_names`)."""
    if name not in _SPECS:
        raise ValueError(f"dataset: unknown name {name!r}; expected one of {dataset_names()}")
    spec = _SPECS[name]
    mdp = spec.make_env()
    demos = load_trajectories(_file(name))
    return Dataset(name, spec.description, mdp, demos, spec.make_expert(mdp))


def regenerate(directory: str | Path | None = None) -> list[Path]:
    """Re-simulate every bundled dataset into ``directory`` (default: the package's data folder)."""
    out = []
    for name in dataset_names():
        path = _file(name) if directory is None else Path(directory) / _file(name).name
        save_trajectories(path, _simulate(name))
        out.append(path)
    return out


if __name__ == "__main__":
    for p in regenerate():
        print(p)
