"""Tabular Gymnasium environments (FrozenLake, CliffWalking, Taxi, ...) as finite MDPs.

Gymnasium is an optional extra (``pip install behaviorzoo[gym]``); it is imported only when
:func:`from_gymnasium` runs, so ``import behaviorzoo.datasets`` never loads it.

A tabular Gymnasium environment describes its dynamics in ``env.unwrapped.P``:
``P[s][a]`` is a list of ``(prob, next_state, reward, terminated)``.  An episode ends on a
transition flagged ``terminated``; an :class:`~behaviorzoo.datasets.MDP` has no episodes, so
termination becomes one shared absorbing state, appended after the environment's states,
whose actions loop to itself with reward 0.  Planning in the MDP then gives the episodic
values ``Q(s, a) = Σ p (r + γ (1 − terminated) V(s'))`` at every state Gymnasium acts in.
"""

from __future__ import annotations

from collections import deque
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .checks import float_dtype, integer, real
from .core import MDP

#: How a terminating transition is represented (see :func:`from_gymnasium`).
TERMINAL_MODES = ("keep", "absorb")

_SUM_TOL = 1e-6


class GymnasiumMDP(NamedTuple):
    """A tabular Gymnasium environment as an MDP, with its rewards (passed separately, as
    everywhere in the package: the :class:`MDP` itself carries none).

    Attributes:
      mdp: the :class:`MDP`; states ``0 .. S_env - 1`` are the environment's observations,
        ``absorbing`` (if any) comes after them.
      reward: ``[S, A]`` expected immediate reward, ``R(s, a) = Σ p · r`` over the entries
        of ``P[s][a]`` (0 at the absorbing state and at kept terminal states); it goes into
        :func:`behaviorzoo.inference.planning.value_iteration` and the other planners.
      absorbing: index of the absorbing state (``S_env``), or None when no transition of
        the environment terminates.
      terminal: the environment states kept as terminal observations (``terminal="keep"``):
        an episode's last state; each of their actions leads to ``absorbing`` with reward 0.
        Empty with ``terminal="absorb"``.
    """

    mdp: MDP
    reward: jax.Array
    absorbing: int | None
    terminal: np.ndarray


def from_gymnasium(
    env: Any,
    *,
    terminal: str = "keep",
    initial=None,
    coords="auto",
    dense: bool = False,
    **make_kwargs,
) -> GymnasiumMDP:
    """Turn a tabular Gymnasium environment into an :class:`MDP` and its reward.

    The transition model is read from ``env.unwrapped.P`` (``P[s][a]`` = list of
    ``(prob, next_state, reward, terminated)``; entries with the same next state and flag
    add up), so wrappers (time limits, observation wrappers) play no part.  A terminating
    transition leads to one shared absorbing state ``S_env`` (zero reward, every action
    loops), in one of two ways:

    * ``terminal="keep"`` (default): the transition enters its ``next_state``, the
      episode's final observation as Gymnasium reports it (FrozenLake's goal or a hole,
      CliffWalking's goal, Taxi's delivered state), and every action there leads to the
      absorbing state with reward 0 (Gymnasium never acts there, so those states' own ``P``
      rows are ignored).  Recorded episodes are then paths of the MDP, and a goal is a state
      that subgoal models can choose.  A terminating transition into a state that an episode
      can also occupy mid-way (one that non-terminating transitions reach from the start
      states) goes straight to the absorbing state instead.
    * ``terminal="absorb"``: every terminating transition goes straight to the absorbing
      state (the final observation is not a state the chain visits).

    Both give the same episodic values at every state Gymnasium acts in.  Truncation (a time
    limit) is not part of ``P`` and is not modelled.

    Args:
      env: a Gymnasium environment (wrapped or not) with ``Discrete`` observation and action
        spaces and a ``P`` table, or a registered id such as ``"FrozenLake-v1"`` (then
        ``gymnasium.make(env, **make_kwargs)``).
      terminal: ``"keep"`` or ``"absorb"`` (above).
      initial: start distribution ``[S_env]`` or ``[S]``.  Default: the environment's
        ``initial_state_distrib`` (FrozenLake, CliffWalking, Taxi have one), else a point
        mass on the state ``env.reset(seed=0)`` returns -- exact only for an environment whose
        start is fixed; pass ``initial`` for any other.
      coords: ``"auto"`` (grid coordinates ``(column, nrow - 1 - row)`` for an environment with
        ``nrow``/``ncol`` like FrozenLake or a ``shape = (rows, cols)`` like CliffWalking,
        y pointing up as rendered; none otherwise, e.g. Taxi, whose states are not places),
        None, or an array ``[S_env, d]`` / ``[S, d]``.  The absorbing state, when not given,
        sits at the mean position of the states whose transitions enter it.
      dense: build ``transitions [S, A, S]`` instead of sparse successor lists (the default;
        ``K`` = the most distinct successors of any ``(s, a)``).
      make_kwargs: keyword arguments of ``gymnasium.make`` when ``env`` is an id.

    Returns:
      :class:`GymnasiumMDP` ``(mdp, reward [S, A], absorbing, terminal)``.

    Example:
      >>> import gymnasium as gym
      >>> from behaviorzoo.inference import planning
      >>> lake = from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False))
      >>> lake.mdp.num_states, lake.absorbing, lake.terminal.tolist()  # holes, goal
      (17, 16, [5, 7, 11, 12, 15])
      >>> V, Q = planning.value_iteration(lake.mdp, lake.reward, 0.9)
      >>> round(float(V[14]), 3)  # next to the goal: reward 1 for stepping onto it
      1.0
    """
    if terminal not in TERMINAL_MODES:
        raise ValueError(f"terminal: expected 'keep' or 'absorb', got {terminal!r}")
    env = _make(env, make_kwargs)
    base = getattr(env, "unwrapped", env)
    name = type(base).__name__
    S = _discrete_size("observation_space", base, name)
    A = _discrete_size("action_space", base, name)
    table = _read_table(base, name, S, A)

    init = _initial(initial, env, base, S)
    done_any = any(p > 0 and d for row in table for entries in row for p, _, _, d in entries)
    absorbing = S if done_any else None
    num_states = S + 1 if done_any else S

    kept = _terminal_states(table, init[:S], S) if terminal == "keep" else set()
    # One {next state: probability} per (s, a): no [S, A, S] array unless asked for (a large
    # FrozenLake map has 10^4 states).
    rows: list[dict[int, float]] = []
    reward = np.zeros((num_states, A))
    for s in range(S):
        for a in range(A):
            if s in kept:  # the episode is over: Gymnasium never acts here
                rows.append({absorbing: 1.0})
                continue
            row: dict[int, float] = {}
            for p, s_next, r, d in table[s][a]:
                target = s_next if (not d or s_next in kept) else absorbing
                row[target] = row.get(target, 0.0) + p
                reward[s, a] += p * r
            rows.append(row)
    if done_any:
        rows.extend({absorbing: 1.0} for _ in range(A))
    if init.shape[0] < num_states:
        init = np.concatenate([init, np.zeros(num_states - init.shape[0])])

    into = np.array([any(absorbing in rows[s * A + a] for a in range(A)) for s in range(S)])
    xy = _coords(coords, base, S, num_states, into)
    successors, probs = _successor_lists(rows, num_states, A)
    if dense:
        transitions = np.zeros((num_states, A, num_states))
        np.add.at(
            transitions,
            (np.arange(num_states)[:, None, None], np.arange(A)[None, :, None], successors),
            probs,
        )
        mdp = MDP(transitions=transitions, initial=init, coords=xy)
    else:
        mdp = MDP(successors=successors, probs=probs, initial=init, coords=xy)
    return GymnasiumMDP(
        mdp, jnp.asarray(reward, float_dtype()), absorbing, np.array(sorted(kept), dtype=np.int64)
    )


def _import_gymnasium():
    try:
        import gymnasium
    except ImportError as err:
        raise ImportError(
            "from_gymnasium needs Gymnasium, an optional extra: pip install 'behaviorzoo[gym]' "
            "(or pip install 'gymnasium>=1.0')"
        ) from err
    return gymnasium


def _make(env, make_kwargs):
    if isinstance(env, str):
        return _import_gymnasium().make(env, **make_kwargs)
    if make_kwargs:
        raise ValueError(
            f"{', '.join(sorted(make_kwargs))}: keyword arguments of gymnasium.make are taken "
            f"only with an environment id (a str), but env is a {type(env).__name__}"
        )
    return env


def _discrete_size(attribute: str, base, name: str) -> int:
    space = getattr(base, attribute, None)
    Discrete = _import_gymnasium().spaces.Discrete
    if not isinstance(space, Discrete):
        raise ValueError(
            f"env: expected a tabular environment with a Discrete {attribute}, but {name} has "
            f"{attribute}={space!r}; from_gymnasium reads finite environments such as "
            "FrozenLake, CliffWalking or Taxi"
        )
    if int(space.start) != 0:
        raise ValueError(
            f"env: expected a Discrete {attribute} whose values start at 0, but {name} has "
            f"{space!r}"
        )
    return int(space.n)


def _scalar(value):
    """A 0-d NumPy array as its Python scalar (environments written with NumPy return them);
    anything else unchanged."""
    return value.item() if isinstance(value, np.ndarray) and value.ndim == 0 else value


def _field(where: str, expected: str, check, value, **bounds):
    """``check(where, value, **bounds)``, one of :mod:`.checks`; a refusal is reworded as
    ``"{where}: expected {expected}, got {value!r}"``, which says what the field is for."""
    try:
        return check(where, _scalar(value), **bounds)
    except ValueError as err:
        raise ValueError(f"{where}: expected {expected}, got {value!r}") from err


def _read_table(base, name: str, S: int, A: int) -> list[list[list[tuple]]]:
    """``P`` as ``table[s][a] = [(prob, next_state, reward, terminated), ...]`` of plain Python
    numbers, entries of probability 0 dropped, every field checked."""
    P = getattr(base, "P", None)
    if P is None:
        raise ValueError(
            f"env: expected a tabular Gymnasium environment whose env.unwrapped.P holds the "
            f"transition model (P[s][a] = [(prob, next_state, reward, terminated), ...]), but "
            f"{name} has no attribute P"
        )
    try:
        size = len(P)
    except TypeError:
        size = None
    if size != S:
        raise ValueError(
            f"env.unwrapped.P: expected one entry per state of observation_space "
            f"Discrete({S}), got {'an object without a length' if size is None else size}"
        )
    table = []
    for s in range(S):
        try:
            row = P[s]
        except (KeyError, IndexError, TypeError) as err:
            raise ValueError(
                f"env.unwrapped.P: expected an entry for every state 0..{S - 1}, state {s} is "
                "missing"
            ) from err
        if len(row) != A:
            raise ValueError(
                f"env.unwrapped.P[{s}]: expected one entry per action of action_space "
                f"Discrete({A}), got {len(row)}"
            )
        out_row = []
        for a in range(A):
            where = f"env.unwrapped.P[{s}][{a}]"
            try:
                entries = list(row[a])
            except (KeyError, IndexError, TypeError) as err:
                raise ValueError(f"{where}: expected a list of transitions, got none") from err
            merged: dict[tuple[int, bool], list[float]] = {}
            total = 0.0
            for k, entry in enumerate(entries):
                if not isinstance(entry, tuple | list) or len(entry) != 4:
                    raise ValueError(
                        f"{where}[{k}]: expected (prob, next_state, reward, terminated), "
                        f"got {entry!r}"
                    )
                p, s_next, r, d = entry
                at = f"{where}[{k}]"
                p_val = _field(at, "a probability >= 0 first", real, p, nonnegative=True)
                s_val = _field(
                    at, f"a next state in [0, {S})", integer, s_next, minimum=0, maximum=S - 1
                )
                r_val = _field(at, "a finite real reward", real, r)
                if not isinstance(d, bool | np.bool_):
                    raise ValueError(f"{where}[{k}]: expected a bool terminated flag, got {d!r}")
                total += p_val
                if p_val > 0:
                    # Duplicates add up; their reward is the probability-weighted mean.
                    acc = merged.setdefault((s_val, bool(d)), [0.0, 0.0])
                    acc[0] += p_val
                    acc[1] += p_val * r_val
            if abs(total - 1.0) > _SUM_TOL:
                raise ValueError(
                    f"{where}: expected transition probabilities that sum to 1, got {total:.9g}"
                )
            out_row.append([(p, s2, pr / p, d) for (s2, d), (p, pr) in sorted(merged.items())])
        table.append(out_row)
    return table


def _initial(initial, env, base, S: int) -> np.ndarray:
    if initial is not None:
        init = np.asarray(initial, dtype=float)
        if init.shape not in ((S,), (S + 1,)):
            raise ValueError(
                f"initial: expected a distribution [{S}] over the environment's states (or "
                f"[{S + 1}] with the absorbing state), got shape {init.shape}"
            )
        if init.shape == (S + 1,) and init[S] > 0:
            raise ValueError("initial: expected no start probability on the absorbing state")
        return init
    isd = getattr(base, "initial_state_distrib", None)
    if isd is not None:
        init = np.asarray(isd, dtype=float)
        if init.shape != (S,):
            raise ValueError(
                f"env.unwrapped.initial_state_distrib: expected shape [{S}], got {init.shape}"
            )
        return init
    obs = env.reset(seed=0)[0]
    s0 = _field("env.reset()", f"a state in [0, {S})", integer, obs, minimum=0, maximum=S - 1)
    return np.eye(S)[s0]


def _terminal_states(table, init: np.ndarray, S: int) -> set[int]:
    """Next states of terminating transitions that an episode never occupies mid-way: not
    reachable from the start states by non-terminating transitions."""
    live = np.zeros(S, bool)
    queue = deque(int(s) for s in np.flatnonzero(init > 0))
    live[list(queue)] = True
    ends = set()
    while queue:
        s = queue.popleft()
        for entries in table[s]:
            for _, s_next, _, d in entries:
                if d:
                    ends.add(s_next)
                elif not live[s_next]:
                    live[s_next] = True
                    queue.append(s_next)
    return {s for s in ends if not live[s]}


def _grid_shape(base, S: int) -> tuple[int, int] | None:
    """``(rows, cols)`` of a grid world with ``rows * cols == S``, read from ``nrow``/``ncol``
    (FrozenLake) or ``shape`` (CliffWalking); ``None`` where the environment has neither."""
    candidates = [(getattr(base, "nrow", None), getattr(base, "ncol", None))]
    shape = getattr(base, "shape", None)
    if isinstance(shape, tuple) and len(shape) == 2:
        candidates.append(shape)
    for rows, cols in candidates:
        try:
            rows = integer("rows", _scalar(rows), minimum=1)
            cols = integer("cols", _scalar(cols), minimum=1)
        except ValueError:
            continue  # optional attributes: without them coords="auto" has no grid to read
        if rows * cols == S:
            return rows, cols
    return None


def _coords(coords, base, S: int, num_states: int, into: np.ndarray):
    if coords is None:
        return None
    if isinstance(coords, str):
        if coords != "auto":
            raise ValueError(f"coords: expected 'auto', None or an array, got {coords!r}")
        shape = _grid_shape(base, S)
        if shape is None:
            return None
        rows, cols = shape
        s = np.arange(S)  # row-major, as FrozenLake and CliffWalking number their cells
        xy = np.stack([s % cols, rows - 1 - s // cols], axis=1).astype(float)
    else:
        xy = np.asarray(coords, dtype=float)
        if xy.ndim != 2 or xy.shape[0] not in (S, num_states):
            raise ValueError(
                f"coords: expected shape [{S}, d] (or [{num_states}, d]), got {xy.shape}"
            )
    if xy.shape[0] < num_states:
        xy = np.concatenate([xy, xy[into].mean(axis=0, keepdims=True)])
    return xy


def _successor_lists(rows, num_states: int, A: int) -> tuple[np.ndarray, np.ndarray]:
    """Successor lists ``[S, A, K]`` in increasing state order, padded with probability 0
    (padding points at the row's first successor)."""
    K = max(len(row) for row in rows)
    successors = np.zeros((num_states * A, K), np.int64)
    probs = np.zeros((num_states * A, K))
    for i, row in enumerate(rows):
        items = sorted(row.items())
        successors[i] = items[0][0]
        successors[i, : len(items)] = [s for s, _ in items]
        probs[i, : len(items)] = [p for _, p in items]
    return successors.reshape(num_states, A, K), probs.reshape(num_states, A, K)
