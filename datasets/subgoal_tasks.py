"""Subgoal tasks and simulated experts of Part II (thesis ch. 11).

An expert pursuing subgoal ``g`` acts by the normalised subgoal likelihood
``p(a | s, g) ∝ exp(β Q•_g(s, a))`` (thesis §10.1).  Time-invariant experts assign every state
one subgoal; time-varying experts (the loop task, the robot stand-in) switch to the next
subgoal of a recurring sequence when they reach the current one, so the same state is passed
with different intentions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from .core import MDP, Trajectories
from .environments import gridworld, random_mdp

#: The expert's rationality: the best action is chosen 100 times as often as the worst.
EXPERT_BETA = math.log(100.0)


class SubgoalTask(NamedTuple):
    """An MDP, its subgoal states ``[K]``, and the expert.

    ``assignment [S]`` (index into ``goals``) for a time-invariant expert, else ``None``;
    ``policies [K, S, A]`` the policy of each subgoal; ``expert [S, A]`` the time-invariant
    expert's policy (``None`` for a time-varying one).
    """

    mdp: MDP
    goals: np.ndarray
    assignment: np.ndarray | None
    policies: np.ndarray
    expert: np.ndarray | None
    description: str


def subgoal_policies(mdp: MDP, goals, *, beta: float = EXPERT_BETA, discount: float = 0.9):
    """``p(a | s, g) = softmax(β Q•_g(s, ·))`` for every goal: ``[K, S, A]`` (NumPy)."""
    from behaviorzoo.inference import planning

    q = planning.subgoal_q_values(mdp, np.asarray(goals, np.int32), discount)
    return np.asarray(jax.nn.softmax(beta * planning.normalized_q(q), axis=-1))


def nearest_subgoal(mdp: MDP, goals) -> np.ndarray:
    """Index of the nearest goal of every state under the hitting-time distance ``[S]``."""
    from behaviorzoo.inference import planning

    d = np.asarray(planning.hitting_time_distance(mdp))[:, np.asarray(goals)]
    return np.argmin(d, axis=1).astype(np.int32)


def _task(mdp, goals, assignment, description, **kw):
    goals = np.asarray(goals, np.int32)
    pol = subgoal_policies(mdp, goals, **kw)
    expert = None if assignment is None else pol[assignment, np.arange(mdp.num_states)]
    return SubgoalTask(mdp, goals, assignment, pol, expert, description)


def subgoal_gridworld(width: int = 10, height: int = 10, slip: float = 0.1) -> SubgoalTask:
    """Proof of concept: three regions of a grid world, each with its own subgoal.

    Left half: subgoal near the top-left corner; right half, top: near the top-right; right
    half, bottom: near the bottom-right.  Four compass actions with slip.
    """
    mdp = gridworld(width, height, actions=4, slip=slip)
    xy = np.asarray(mdp.coords).astype(int)
    goals = [1 + width * (height - 2), (width - 2) + width * (height - 2), (width - 2) + width]
    assign = np.where(xy[:, 0] < width // 2, 0, np.where(xy[:, 1] >= height // 2, 1, 2))
    return _task(mdp, goals, assign.astype(np.int32), "three-region subgoal grid world")


def wall_task(width: int = 10, height: int = 7, slip: float = 0.1) -> SubgoalTask:
    """The likelihood comparison of §10.1: a subgoal one cell off the middle of the east wall.

    Demonstrations start at the west edge (:func:`west_edge_start`) and flow east.  Under
    BNIRL's ``exp(α Q*_g)`` a candidate *at* the wall has larger Q-values (an agent there
    keeps collecting the reward by bumping into the wall), so it explains the eastward flow
    more confidently than the true subgoal; the normalised ``Q•`` removes that scale.
    """
    mdp = gridworld(width, height, actions=4, slip=slip)
    goal = (width - 2) + width * (height // 2)
    return _task(mdp, [goal], np.zeros(mdp.num_states, np.int32), "subgoal next to the east wall")


def west_edge_start(mdp: MDP) -> np.ndarray:
    """Start distribution ``[S]``: uniform over the west column of a grid world."""
    west = np.asarray(mdp.coords)[:, 0] == 0
    return west / west.sum()


def loop_task(length: int = 9, slip: float = 0.05) -> SubgoalTask:
    """A corridor ``length × 3`` walked back and forth: subgoals at the west and east ends.

    Every corridor state is passed heading east (pursuing the east end) and heading west
    (pursuing the west end): intentions change over time, not over space.
    """
    mdp = gridworld(length, 3, actions=4, slip=slip)
    goals = [0 + length * 1, (length - 1) + length * 1]
    return _task(mdp, goals, None, "loop (back-and-forth corridor)")


def random_subgoal_task(
    rng_key,
    num_states: int = 100,
    num_actions: int = 4,
    num_subgoals: int = 3,
    *,
    locality: int | None = None,
) -> SubgoalTask:
    """Random MDP (3-5 successors, Dirichlet(1) weights) with a K-subgoal expert.

    Subgoals are distinct random states; each state pursues the nearest subgoal by the
    hitting-time distance (ties to the first), so the regions follow the dynamics.
    ``locality=r`` draws the successors within ``r`` steps on a ring (see
    :func:`~behaviorzoo.datasets.environments.random_mdp`); None gives the expander family.
    """
    k_mdp, k_goal = jax.random.split(rng_key)
    mdp = random_mdp(k_mdp, num_states, num_actions, (3, 5), locality=locality)
    goals = np.asarray(jax.random.choice(k_goal, num_states, (num_subgoals,), replace=False))
    kind = "random MDP" if locality is None else f"local random MDP (ring radius {locality})"
    return _task(mdp, goals, nearest_subgoal(mdp, goals), f"{kind}, {num_subgoals} subgoals")


def robot_standin(size: int = 10, slip: float = 0.1) -> SubgoalTask:
    """SYNTHETIC stand-in for the thesis' KUKA robot data (not the recorded demonstrations).

    A planar end-effector on a ``size × size`` grid (8 compass moves, slip), visiting three
    targets in a fixed, recurring order A → B → C → A → ...
    """
    mdp = gridworld(size, size, actions=8, slip=slip)
    s = size
    goals = [1 + s * 1, (s - 2) + s * (s // 2), 2 + s * (s - 2)]
    return _task(mdp, goals, None, "synthetic planar robot stand-in (3 recurring targets)")


def sample_intention_trajectories(
    rng_key,
    task: SubgoalTask,
    num_trajectories: int,
    length: int,
    *,
    order=None,
    dwell: int = 1,
) -> tuple[Trajectories, np.ndarray]:
    """Roll out a time-varying expert that cycles through ``task.goals`` in ``order``.

    Each trajectory starts at a random state with a random position in the cycle; after
    reaching the current subgoal it stays ``dwell`` steps, then pursues the next one.

    Returns:
      demonstrations (states and actions ``[N, T]``) and the intention of every step
      ``[N, T]`` (index into ``task.goals``).
    """
    mdp = task.mdp
    T = np.asarray(mdp.to_dense())
    K = len(task.goals)
    order = np.arange(K) if order is None else np.asarray(order)
    seed = int(jax.random.randint(rng_key, (), 0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    S = mdp.num_states
    states = np.zeros((num_trajectories, length), np.int32)
    actions = np.zeros((num_trajectories, length), np.int32)
    intent = np.zeros((num_trajectories, length), np.int32)
    for n in range(num_trajectories):
        s = int(rng.integers(S))
        pos = int(rng.integers(len(order)))
        stay = 0
        for t in range(length):
            g = int(order[pos])
            states[n, t], intent[n, t] = s, g
            a = int(rng.choice(mdp.num_actions, p=task.policies[g, s]))
            actions[n, t] = a
            s = int(rng.choice(S, p=T[s, a]))
            if s == task.goals[g]:
                stay += 1
                if stay >= dwell:
                    pos, stay = (pos + 1) % len(order), 0
    return Trajectories(states=states, actions=actions), intent
