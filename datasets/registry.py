"""Bundled, deterministic datasets, known by short names (``behaviorzoo list``).

Each dataset ships its demonstrations as an ``.npz`` file under ``datasets/data``; the
environment is rebuilt by code, and :func:`regenerate` re-creates every file from its seed
(the tests check that the shipped files equal a fresh simulation).
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import environments as env
from . import subgoal_tasks
from .core import MDP, NO_NEIGHBOUR, Trajectories
from .io import load_trajectories, save_trajectories
from .simulate import sample_trajectories


class Dataset(NamedTuple):
    """A bundled dataset: its environment, demonstrations and (when known) the true expert."""

    name: str
    description: str
    mdp: Any  # MDP or GaussianMotion
    demos: Trajectories
    expert_policy: Any  # [S, A] array, a callable, or None
    source: str = ""
    used_by: str = ""


class DatasetSpec(NamedTuple):
    """How a bundled dataset is made: its environment, its expert and the simulation that
    drew the shipped file (from ``seed``), with the thesis section it comes from and the
    models or experiment it is meant for.

    ``only_for`` names the one ``behaviorzoo reproduce`` experiment that can use the dataset
    when none of the ``fit`` models can (``""`` when they can); ``behaviorzoo list`` says so
    and ``behaviorzoo fit`` refuses it with ``used_by`` as the reason.
    """

    description: str
    make_env: Callable[[], Any]
    make_expert: Callable[[Any], Any]
    seed: int
    num_trajectories: int
    length: int
    keep_actions: bool
    #: Custom simulator ``(rng_key, env) -> Trajectories`` (e.g. a time-varying expert).
    simulate: Callable[[Any, Any], Trajectories] | None = None
    source: str = ""
    used_by: str = ""
    only_for: str = ""


class NoisyGridTask(NamedTuple):
    """The noisy-observation task of thesis ch. 3.3 (a grid world, a deterministic expert and
    a noisy channel on its states); built by :func:`noisy_grid_task`."""

    mdp: MDP
    expert: np.ndarray  # [S] the expert's action μ(s)
    neighbours: np.ndarray  # [S, 4] 4-neighbour lists padded with NO_NEIGHBOUR
    observation: np.ndarray  # [S, S] O(y | s)
    epsilon: float


def noisy_grid_task(epsilon: float = 0.2, size: int = 10, slip: float = 0.1) -> NoisyGridTask:
    """A ``size × size`` grid world (4 compass actions, slip ``slip``), the circling expert
    made deterministic, and a channel that reports the true cell with probability ``1 - ε``
    and otherwise a uniformly random 4-neighbour of it.

    The expert takes the compass move closest to the counter-clockwise tangent about the
    grid's centre (ties: the first of N, E, S, W), a spatially smooth policy of four
    sectors, so that a Potts prior over the 4-neighbourhood fits it.
    """
    if not 0.0 <= float(epsilon) <= 1.0:
        raise ValueError(f"epsilon: expected a probability in [0, 1], got {epsilon}")
    mdp = env.gridworld(size, size, actions=4, slip=slip)
    xy = np.asarray(mdp.coords)
    c = (size - 1) / 2
    tangent = np.stack([-(xy[:, 1] - c), xy[:, 0] - c], axis=1)
    expert = np.argmax(tangent @ np.array(env.MOVES[4], float).T, axis=1)
    d = np.abs(xy[:, None, :] - xy[None, :, :]).sum(-1)
    adj = d == 1
    neighbours = np.full((len(xy), 4), NO_NEIGHBOUR, np.int32)
    for i in range(len(xy)):
        nb = np.flatnonzero(adj[i])
        neighbours[i, : len(nb)] = nb
    observation = (1 - epsilon) * np.eye(len(xy)) + epsilon * adj / adj.sum(1, keepdims=True)
    return NoisyGridTask(mdp, expert, neighbours, observation, float(epsilon))


def noisy_observations(
    rng_key, task: NoisyGridTask, num_trajectories: int, length: int, epsilons=None
) -> tuple[Trajectories, list[Trajectories]]:
    """Expert state-action trajectories and their observations through the channel.

    Returns ``(truth, observed)``: ``truth`` holds the true states and actions, ``observed``
    one state-only :class:`Trajectories` of observations per noise level of ``epsilons``
    (default ``[task.epsilon]``).  The levels share their random numbers: a step corrupted
    at ``ε`` is corrupted (to the same neighbour) at every larger ``ε``.
    """
    k_run, k_flip, k_pick = jax.random.split(rng_key, 3)
    A = task.mdp.num_actions
    policy = np.eye(A, dtype=np.float32)[task.expert]
    truth = sample_trajectories(k_run, task.mdp, policy, num_trajectories, length)
    s = np.asarray(truth.states)
    u = np.asarray(jax.random.uniform(k_flip, s.shape))
    pick = np.asarray(jax.random.uniform(k_pick, s.shape))
    degree = (task.neighbours != NO_NEIGHBOUR).sum(1)
    slot = np.minimum((pick * degree[s]).astype(int), degree[s] - 1)
    moved = task.neighbours[s, slot]
    levels = [task.epsilon] if epsilons is None else list(epsilons)
    observed = [
        Trajectories(states=jnp.asarray(np.where(u < eps, moved, s)), mask=truth.mask)
        for eps in levels
    ]
    return truth, observed


#: Noise level, seed and size of the bundled ``noisy-grid`` dataset.
NOISY_GRID = {"epsilon": 0.2, "seed": 5, "num_trajectories": 20, "length": 20}


#: The bundled datasets by short name (``behaviorzoo list`` and ``--data NAME`` read it).
DATASETS: dict[str, DatasetSpec] = {
    "circular-grid": DatasetSpec(
        "Finite circular task (21x21 grid, 8 actions, sigma=1; thesis ch. 6.2): 100 state "
        "trajectories of length 10 from the stochastic circling expert (kappa=2); actions latent.",
        env.circular_task_grid,
        env.circular_grid_expert,
        seed=0,
        num_trajectories=100,
        length=10,
        keep_actions=False,
        source="Part I, ch. 6.2",
        used_by="the Part I models (static, clustering, dpmm, ddcrp); `make demo`",
    ),
    "circular-grid-actions": DatasetSpec(
        "The same finite circular task with the expert's actions observed (50 trajectories).",
        env.circular_task_grid,
        env.circular_grid_expert,
        seed=1,
        num_trajectories=50,
        length=10,
        keep_actions=True,
        source="Part I, ch. 6.2",
        used_by="the Part I models, with observed actions",
    ),
    "circular-continuous": DatasetSpec(
        "Continuous circular task (R^2, 16 directions, sigma=0.3; thesis ch. 6.1): 20 state "
        "trajectories of length 10 from uniform starts in [-10, 10]^2; actions latent.",
        env.circular_task_continuous,
        env.circular_continuous_expert,
        seed=2,
        num_trajectories=20,
        length=10,
        keep_actions=False,
        source="Part I, ch. 6.1",
        used_by="the Part I models in a continuous state space (dpmm, ddcrp)",
    ),
    "subgoal-grid": DatasetSpec(
        "Subgoal grid world (10x10, 4 actions, slip 0.1; thesis ch. 11): three regions with "
        "their own subgoal; 20 state-action trajectories of length 12.",
        lambda: subgoal_tasks.subgoal_gridworld().mdp,
        lambda mdp: subgoal_tasks.subgoal_gridworld().expert,
        seed=3,
        num_trajectories=20,
        length=12,
        keep_actions=True,
        source="Part II, ch. 11",
        used_by="the Part II models (bnirl, ddbnirl-s) and boltzmann-irl",
    ),
    "subgoal-loop": DatasetSpec(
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
        source="Part II, ch. 11",
        used_by="ddbnirl-t (time-varying subgoals)",
    ),
    "noisy-grid": DatasetSpec(
        "Noisy observations (10x10 grid world, 4 actions, slip 0.1; thesis ch. 3.3): 20 "
        "trajectories of length 20 of a deterministic circling expert, each state observed "
        "through a channel that reports a random 4-neighbour with probability 0.2; the "
        "demonstrations are the observations (actions latent).  noisy_grid_task(0.2) gives "
        "the channel O(y|s) and the expert; noisy_observations(PRNGKey(5), that task, 20, 20) "
        "the true states.",
        lambda: noisy_grid_task(NOISY_GRID["epsilon"]).mdp,
        lambda mdp: np.eye(4)[noisy_grid_task(NOISY_GRID["epsilon"]).expert],
        seed=NOISY_GRID["seed"],
        num_trajectories=NOISY_GRID["num_trajectories"],
        length=NOISY_GRID["length"],
        keep_actions=False,
        simulate=lambda key, mdp: noisy_observations(
            key,
            noisy_grid_task(NOISY_GRID["epsilon"]),
            NOISY_GRID["num_trajectories"],
            NOISY_GRID["length"],
        )[1][0],
        source="Part I, ch. 3.3",
        used_by=(
            "the EM experiment (`reproduce em-noisy-observations`), which models the channel: "
            "some observed moves are impossible under the MDP, and the `fit` models take "
            "states as exact"
        ),
        only_for="em-noisy-observations",
    ),
}


def dataset_names() -> list[str]:
    return sorted(DATASETS)


def describe_datasets() -> dict[str, str]:
    """Short name -> description, with the thesis source and what the dataset is for."""
    out = {}
    for name in dataset_names():
        spec = DATASETS[name]
        only = f"only for `reproduce {spec.only_for}`: " if spec.only_for else ""
        out[name] = f"{spec.description} [{spec.source}; {only or 'for '}{spec.used_by}]"
    return out


def did_you_mean(name: str, choices) -> str:
    """`` (did you mean 'x'?)`` for the choice closest to ``name``, or ``""`` if none is close."""
    close = difflib.get_close_matches(str(name), list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _file(name: str) -> Path:
    return Path(
        str(resources.files("behaviorzoo.datasets") / "data" / f"{name.replace('-', '_')}.npz")
    )


def simulate_dataset(name: str) -> Trajectories:
    """Draw dataset ``name`` afresh from its seed (the shipped file equals this draw)."""
    spec = DATASETS[name]
    mdp = spec.make_env()
    # ``PRNGKey(seed)`` equals ``behaviorzoo.inference.keys.seed_key(seed)`` for seeds below
    # 2**32, as every seed here is; datasets sit below the glue and do not import ``keys``.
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
    if name not in DATASETS:
        raise ValueError(
            f"dataset: unknown name {name!r}{did_you_mean(name, dataset_names())}; expected "
            f"one of {dataset_names()}"
        )
    spec = DATASETS[name]
    mdp = spec.make_env()
    demos = load_trajectories(_file(name))
    expert = spec.make_expert(mdp)
    return Dataset(name, spec.description, mdp, demos, expert, spec.source, spec.used_by)


def regenerate(directory: str | Path | None = None) -> list[Path]:
    """Re-simulate every bundled dataset into ``directory`` (default: the package's data folder)."""
    out = []
    for name in dataset_names():
        path = _file(name) if directory is None else Path(directory) / _file(name).name
        save_trajectories(path, simulate_dataset(name))
        out.append(path)
    return out


if __name__ == "__main__":
    for p in regenerate():
        print(p)
