"""Core data types: the reward-free MDP and a batch of demonstration trajectories.

Both are JAX pytrees with fixed shapes.  They validate their contents when a user constructs
them; pytree reconstruction inside ``jit``/``vmap`` bypasses validation (the values are
tracers there, and were already checked).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .checks import as_array, float_dtype, is_concrete


class ImpossibleTransitionWarning(UserWarning):
    """Demonstrations contain a move the MDP gives probability zero (see
    :meth:`Trajectories.check_transitions`).  Silence it with
    ``warnings.simplefilter("ignore", ImpossibleTransitionWarning)``."""


class UninformativeDataWarning(UserWarning):
    """The demonstrations carry no information for the model: its posterior is its prior."""


#: Sentinel for an action that was not observed (in ``Trajectories.actions``).
MISSING_ACTION = -1
#: Padding of fixed-width neighbour lists ``[S, K]``: no neighbour in this slot.
NO_NEIGHBOUR = -1

_ROW_SUM_TOL = 1e-5
#: Sparse backups unroll over successor slots up to this many (beyond, one big gather).
_UNROLL_SUCCESSORS = 16


class _Validated:
    """Mixin: dataclass pytree whose unflatten skips ``__post_init__`` validation."""

    _fields: tuple[str, ...] = ()

    def tree_flatten(self):
        return tuple(getattr(self, f) for f in self._fields), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        for f, v in zip(cls._fields, children, strict=True):
            object.__setattr__(obj, f, v)
        return obj

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class MDP(_Validated):
    """A finite MDP without reward, ``(S, A, T)`` plus an initial distribution.

    Exactly one representation of the transition model is given:

    * dense:  ``transitions[s, a, s'] = T(s' | s, a)``, shape ``[S, A, S]``;
    * sparse: padded successor lists ``successors[s, a, k]`` (int) with probabilities
      ``probs[s, a, k]``, shapes ``[S, A, K]``; padding entries have probability 0.

    Args:
      transitions: dense transition tensor ``[S, A, S]`` (rows sum to one).
      successors: sparse successor indices ``[S, A, K]``.
      probs: sparse successor probabilities ``[S, A, K]``.
      initial: initial state distribution ``[S]`` (default uniform).
      coords: optional state coordinates ``[S, d]`` for plots and geometric distances.

    Example:
      >>> import numpy as np
      >>> T = np.zeros((2, 1, 2)); T[0, 0, 1] = T[1, 0, 0] = 1.0
      >>> mdp = MDP(transitions=T)
      >>> mdp.num_states, mdp.num_actions
      (2, 1)
    """

    transitions: Any = None
    successors: Any = None
    probs: Any = None
    initial: Any = None
    coords: Any = None

    _fields = ("transitions", "successors", "probs", "initial", "coords")

    def __post_init__(self):
        dense = self.transitions is not None
        sparse = self.successors is not None or self.probs is not None
        if dense == sparse:
            raise ValueError(
                "MDP: give either `transitions` [S, A, S] or both `successors` and `probs` "
                f"[S, A, K]; got transitions={'set' if dense else 'None'}, "
                f"successors/probs={'set' if sparse else 'None'}"
            )
        if dense:
            T = as_array("transitions", self.transitions)
            if T.ndim != 3 or T.shape[0] != T.shape[2]:
                raise ValueError(f"transitions: expected shape [S, A, S], got {T.shape}")
            _check_sizes("transitions", T.shape)
            _check_probabilities("transitions", T, axis=-1)
            num_states = T.shape[0]
            object.__setattr__(self, "transitions", jnp.asarray(T, dtype=float_dtype()))
        else:
            if self.successors is None or self.probs is None:
                raise ValueError("MDP: a sparse MDP needs both `successors` and `probs`")
            succ = as_array("successors", self.successors)
            p = as_array("probs", self.probs)
            if succ.ndim != 3 or succ.shape != p.shape:
                raise ValueError(
                    f"successors/probs: expected equal shapes [S, A, K], got {succ.shape} "
                    f"and {p.shape}"
                )
            _check_sizes("successors", succ.shape)
            if not np.issubdtype(succ.dtype, np.integer):
                raise ValueError(f"successors: expected integers, got dtype {succ.dtype}")
            num_states = succ.shape[0]
            if succ.size and (succ.min() < 0 or succ.max() >= num_states):
                raise ValueError(
                    f"successors: expected indices in [0, {num_states}), got range "
                    f"[{succ.min()}, {succ.max()}]"
                )
            _check_probabilities("probs", p, axis=-1)
            object.__setattr__(self, "successors", jnp.asarray(succ, dtype=jnp.int32))
            object.__setattr__(self, "probs", jnp.asarray(p, dtype=float_dtype()))
        if self.initial is None:
            init = np.full(num_states, 1.0 / num_states)
        else:
            init = as_array("initial", self.initial)
            if init.shape != (num_states,):
                raise ValueError(f"initial: expected shape [{num_states}], got {init.shape}")
            _check_probabilities("initial", init, axis=0)
        object.__setattr__(self, "initial", jnp.asarray(init, dtype=float_dtype()))
        if self.coords is not None:
            c = as_array("coords", self.coords)
            if c.ndim != 2 or c.shape[0] != num_states:
                raise ValueError(f"coords: expected shape [{num_states}, d], got {c.shape}")
            if c.dtype == np.bool_ or not (
                np.issubdtype(c.dtype, np.floating) or np.issubdtype(c.dtype, np.integer)
            ):
                raise ValueError(f"coords: expected real numbers, got dtype {c.dtype}")
            if not np.all(np.isfinite(c)):
                raise ValueError("coords: expected finite values, found NaN or inf")
            object.__setattr__(self, "coords", jnp.asarray(c, dtype=float_dtype()))

    # -- sizes ---------------------------------------------------------------------------
    @property
    def is_sparse(self) -> bool:
        return self.transitions is None

    @property
    def num_states(self) -> int:
        arr = self.successors if self.is_sparse else self.transitions
        return int(arr.shape[0])

    @property
    def num_actions(self) -> int:
        arr = self.successors if self.is_sparse else self.transitions
        return int(arr.shape[1])

    @property
    def num_successors(self) -> int:
        """``K`` for a sparse MDP, ``S`` for a dense one."""
        return int(self.successors.shape[2]) if self.is_sparse else self.num_states

    # -- conversions and queries ----------------------------------------------------------
    def to_dense(self) -> jax.Array:
        """The dense transition tensor ``[S, A, S]`` (duplicates in sparse lists add up)."""
        if not self.is_sparse:
            return self.transitions
        S, A, _ = self.successors.shape
        out = jnp.zeros((S, A, S), self.probs.dtype)
        s_idx = jnp.arange(S)[:, None, None]
        a_idx = jnp.arange(A)[None, :, None]
        return out.at[s_idx, a_idx, self.successors].add(self.probs)

    def expected_next(self, values: jax.Array) -> jax.Array:
        """``E[values[s'] | s, a]`` for every ``(s, a)``: ``[S, A, ...]`` from ``[S, ...]``."""
        if self.is_sparse:
            trailing = (1,) * (values.ndim - 1)
            K = self.num_successors
            if K <= _UNROLL_SUCCESSORS:
                # One gather per successor slot: XLA's CPU gather is ~2.5x faster on [S, A]
                # index arrays than on the full [S, A, K] block (benchmarks/planning.py).
                total = 0.0
                for k in range(K):
                    w = self.probs[:, :, k].reshape(self.probs.shape[:2] + trailing)
                    total = total + w * values[self.successors[:, :, k]]
                return total
            gathered = values[self.successors]  # [S, A, K, ...]
            weights = self.probs.reshape(self.probs.shape + trailing)
            return jnp.sum(weights * gathered, axis=2)
        return jnp.tensordot(self.transitions, values, axes=([2], [0]))

    def transition_prob(self, state, action, next_state) -> jax.Array:
        """``T(next_state | state, action)``, elementwise over broadcastable index arrays."""
        if self.is_sparse:
            succ = self.successors[state, action]  # [..., K]
            p = self.probs[state, action]
            hit = succ == jnp.expand_dims(next_state, -1)
            return jnp.sum(jnp.where(hit, p, 0.0), axis=-1)
        return self.transitions[state, action, next_state]

    def action_displacement(self) -> jax.Array | None:
        """Expected displacement ``E[x(s') - x(s) | s, a]`` ``[S, A, d]``, if coords exist."""
        if self.coords is None:
            return None
        return self.expected_next(self.coords) - self.coords[:, None, :]


#: Largest id a state or action may have (ids are stored as int32 on the device).
MAX_ID = int(np.iinfo(np.int32).max) - 1


def _trajectory_rows(index, num: int) -> np.ndarray:
    """Row numbers ``[K]`` in ``[0, num)`` that ``index`` selects (see
    :meth:`Trajectories.__getitem__`).  An integer out of range raises ``IndexError`` (so that
    iteration stops there); other bad indices raise ``IndexError`` or ``TypeError`` naming
    what was given."""
    expected = (
        "an integer, a slice, a sequence of integers or a boolean mask of length "
        f"{num} (trajectories are selected by row only)"
    )
    if isinstance(index, slice):
        return np.arange(num)[index]
    if isinstance(index, tuple) or index is None or index is Ellipsis:
        raise TypeError(f"index: expected {expected}, got {index!r}")
    try:
        rows = np.asarray(index)
    except Exception:  # e.g. a traced value: the selection must be known when it is made
        raise TypeError(f"index: expected {expected}, got {type(index).__name__}") from None
    if rows.dtype == bool:
        if rows.shape != (num,):
            raise IndexError(
                f"index: a boolean mask must have shape ({num},) (one entry per trajectory), "
                f"got shape {rows.shape}"
            )
        return np.flatnonzero(rows)
    if rows.size == 0 and rows.ndim == 1:
        return rows.astype(np.int64)
    if not np.issubdtype(rows.dtype, np.integer) or rows.ndim > 1:
        raise TypeError(f"index: expected {expected}, got {index!r}")
    out_of_range = (rows < -num) | (rows >= num)
    if np.any(out_of_range):
        bad = int(np.atleast_1d(rows)[np.atleast_1d(out_of_range)][0])
        raise IndexError(f"index: trajectory {bad} is out of range for {num} trajectories")
    return np.atleast_1d(rows % num).astype(np.int64)


def _check_ids(name: str, values: np.ndarray, mask: np.ndarray, *, minimum: int) -> None:
    """Integer ids in ``[minimum, MAX_ID]`` at the valid steps, checked on the values as given
    (before any cast, so a large id can never wrap around to a small one)."""
    valid = values[mask]
    what = "state indices" if name == "states" else "action indices"
    if np.issubdtype(values.dtype, np.bool_) or not (
        np.issubdtype(values.dtype, np.integer) or np.issubdtype(values.dtype, np.floating)
    ):
        extra = " (or [N, T, d] coordinates for a continuous space)" if name == "states" else ""
        raise ValueError(f"{name}: expected integer {what}{extra}, got dtype {values.dtype}")
    if np.issubdtype(values.dtype, np.floating):
        bad = ~np.isfinite(valid) | (valid != np.round(valid))
        if np.any(bad):
            raise ValueError(
                f"{name}: expected integer {what}, found {float(valid[bad][0])!r} at step "
                f"{_step_of(mask, np.flatnonzero(bad)[0])}"
            )
    low = valid < minimum
    high = valid > MAX_ID
    lowest = "0 (or -1 for a missing action)" if name == "actions" else str(minimum)
    for bad, bound in ((low, f">= {lowest}"), (high, f"<= {MAX_ID}")):
        if np.any(bad):
            first = np.flatnonzero(bad)[0]
            given = valid[first]
            given = int(given) if np.issubdtype(values.dtype, np.integer) else float(given)
            raise ValueError(
                f"{name}: expected {what} {bound}, found {given!r} at step {_step_of(mask, first)}"
            )


def _step_of(mask: np.ndarray, flat_valid_index: int) -> str:
    """``(trajectory, t)`` of the ``i``-th valid step, for error messages."""
    n, t = np.argwhere(mask)[flat_valid_index]
    return f"(trajectory {int(n)}, t = {int(t)})"


def _check_sizes(name: str, shape: tuple[int, ...]) -> None:
    labels = ("state", "action", "successor slot" if name == "successors" else "state")
    for size, label in zip(shape, labels, strict=True):
        if size == 0:
            raise ValueError(f"{name}: expected at least one {label}, got shape {shape}")


def _check_probabilities(name: str, p: np.ndarray, axis: int) -> None:
    if p.dtype == np.bool_ or not (
        np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer)
    ):
        raise ValueError(f"{name}: expected probabilities (real numbers), got dtype {p.dtype}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: expected finite probabilities, found NaN or inf")
    if p.size and p.min() < 0:
        raise ValueError(f"{name}: expected non-negative probabilities, found {p.min():.3g}")
    sums = p.sum(axis=axis)
    bad = np.abs(sums - 1.0) > _ROW_SUM_TOL
    if np.any(bad):
        where = np.argwhere(bad)[0]
        raise ValueError(
            f"{name}: expected rows that sum to 1, but the row at index {tuple(where.tolist())} "
            f"sums to {sums[tuple(where)]:.6g} ({int(bad.sum())} such rows)"
        )


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True, eq=False)
class Trajectories(_Validated):
    """A batch of (possibly ragged) demonstration trajectories.

    Args:
      states: ``[N, T]`` integer states of a finite MDP, or ``[N, T, d]`` float coordinates
        of a continuous space.
      actions: optional ``[N, T]`` integer actions; ``MISSING_ACTION`` (-1) marks a step
        whose action was not observed.
      mask: ``[N, T]`` booleans, True where the step exists (default: all True).  Valid steps
        of each trajectory must form a prefix.

    Padding entries (where ``mask`` is False) are replaced by 0 so that they index safely.

    Example:
      >>> demos = Trajectories(states=[[0, 1, 2], [2, 1, 0]])
      >>> demos.num_trajectories, demos.max_length, demos.is_continuous
      (2, 3, False)
    """

    states: Any = None
    actions: Any = None
    mask: Any = None

    _fields = ("states", "actions", "mask")

    def __post_init__(self):
        if self.states is None:
            raise ValueError("states: expected an array [N, T] or [N, T, d], got None")
        if isinstance(self.states, list | tuple) and self.mask is None:
            lengths = {len(np.atleast_1d(row)) for row in self.states}
            if len(lengths) > 1:
                raise ValueError(
                    f"states: rows have different lengths {sorted(lengths)}; pass a `mask` "
                    "for ragged trajectories, or build them with Trajectories.from_sequences"
                )
        states = as_array("states", self.states)
        if states.dtype == object:
            raise ValueError("states: rows have different lengths; pass a `mask`")
        if states.ndim not in (2, 3):
            raise ValueError(f"states: expected shape [N, T] or [N, T, d], got {states.shape}")
        if states.shape[0] == 0 or states.shape[1] == 0:
            raise ValueError(f"states: expected at least one step, got shape {states.shape}")
        N, T = states.shape[:2]
        if self.mask is None:
            mask = np.ones((N, T), bool)
        else:
            mask = as_array("mask", self.mask)
            if mask.shape != (N, T):
                raise ValueError(f"mask: expected shape [{N}, {T}], got {mask.shape}")
            mask = mask.astype(bool)
        if not mask.any():
            raise ValueError("mask: the dataset is empty (no valid step)")
        # Valid steps must be a prefix of each row: ragged trajectories are right-padded.
        if np.any(mask[:, 1:] & ~mask[:, :-1]):
            raise ValueError(
                "mask: valid steps of each trajectory must form a prefix (right padding)"
            )
        continuous = states.ndim == 3
        if continuous:
            if not np.issubdtype(states.dtype, np.floating):
                states = states.astype(float)
            if not np.all(np.isfinite(states[mask])):
                raise ValueError("states: continuous coordinates contain NaN or inf")
            states = np.where(mask[..., None], states, 0.0)
            states = jnp.asarray(states, dtype=float_dtype())
        else:
            _check_ids("states", states, mask, minimum=0)
            states = jnp.asarray(np.where(mask, states, 0).astype(np.int64), dtype=jnp.int32)
        if self.actions is not None:
            actions = as_array("actions", self.actions)
            if actions.shape != (N, T):
                raise ValueError(f"actions: expected shape [{N}, {T}], got {actions.shape}")
            _check_ids("actions", actions, mask, minimum=MISSING_ACTION)
            actions = jnp.asarray(
                np.where(mask, actions, MISSING_ACTION).astype(np.int64), dtype=jnp.int32
            )
            object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "mask", jnp.asarray(mask))

    @classmethod
    def from_sequences(cls, states, actions=None) -> Trajectories:
        """Pad a list of variable-length sequences into a batch with a mask."""
        if len(states) == 0:
            raise ValueError("states: the dataset is empty (no trajectory)")
        seqs = [np.asarray(s) for s in states]
        N, T = len(seqs), max(len(s) for s in seqs)
        tail = seqs[0].shape[1:]
        dtype = np.result_type(*[s.dtype for s in seqs])
        out = np.zeros((N, T) + tail, dtype)
        mask = np.zeros((N, T), bool)
        for i, s in enumerate(seqs):
            out[i, : len(s)] = s
            mask[i, : len(s)] = True
        acts = None
        if actions is not None:
            acts = np.full((N, T), MISSING_ACTION, np.int64)
            for i, a in enumerate(actions):
                acts[i, : len(a)] = a
        return cls(states=out, actions=acts, mask=mask)

    # -- sizes ---------------------------------------------------------------------------
    @property
    def num_trajectories(self) -> int:
        return int(self.states.shape[0])

    @property
    def max_length(self) -> int:
        return int(self.states.shape[1])

    @property
    def is_continuous(self) -> bool:
        return self.states.ndim == 3

    @property
    def lengths(self) -> jax.Array:
        return jnp.sum(self.mask, axis=1)

    @property
    def num_steps(self) -> int:
        return int(np.asarray(self.mask).sum())

    # -- selecting trajectories ----------------------------------------------------------
    def __len__(self) -> int:
        """The number of trajectories ``N`` (not of steps: see :attr:`num_steps`)."""
        return self.num_trajectories

    def __getitem__(self, index) -> Trajectories:
        """The trajectories that ``index`` selects, as a :class:`Trajectories`.

        ``index`` picks rows (trajectories) only, as NumPy picks the first axis: an integer
        (``demos[1]``: one trajectory, ``N = 1``), a slice (``demos[2:5]``), a sequence or
        array of integers (``demos[[0, 3]]``, repeats allowed) or a boolean mask of length
        ``N``.  ``states``, ``actions`` and ``mask`` are indexed together, so the result is as
        valid as the original; the time axis keeps its length ``T``.

        Example:
          >>> demos = Trajectories.from_sequences([[0, 1], [1, 2, 3], [3]])
          >>> len(demos), len(demos[1:]), demos[1].num_steps, demos[[True, False, True]].num_steps
          (3, 2, 3, 3)
        """
        rows = _trajectory_rows(index, self.num_trajectories)
        if rows.size == 0:
            raise ValueError(
                f"index: {index!r} selects no trajectory of the {self.num_trajectories}; "
                "a Trajectories holds at least one"
            )
        mask = np.asarray(self.mask)[rows]
        if not mask.any():
            raise ValueError(
                f"index: the trajectories {rows.tolist()} have no valid step (their mask is "
                "all False); a Trajectories holds at least one step"
            )
        # Rows of validated arrays are valid: rebuild without re-running the checks, keeping
        # each field's dtype and array type.
        fields = (self.states[rows], None if self.actions is None else self.actions[rows])
        return self.tree_unflatten(None, (*fields, jnp.asarray(mask)))

    def validate_for(self, mdp: MDP, *, argument: str = "demos") -> None:
        """Check that these trajectories live on ``mdp``'s finite state and action spaces."""
        if self.is_continuous:
            raise ValueError(
                f"{argument}: continuous-state trajectories ([N, T, d] coordinates) were given "
                "for a finite MDP, which needs integer state indices [N, T]"
            )
        if not is_concrete(self.states):
            return
        mask = np.asarray(self.mask)
        states = np.asarray(self.states)[mask]
        if states.max() >= mdp.num_states:
            raise ValueError(
                f"{argument}.states: expected indices in [0, {mdp.num_states}), found "
                f"{states.max()}"
            )
        if self.actions is not None:
            actions = np.asarray(self.actions)[mask]
            if actions.size and actions.max() >= mdp.num_actions:
                raise ValueError(
                    f"{argument}.actions: expected indices in [0, {mdp.num_actions}), found "
                    f"{actions.max()}"
                )

    def impossible_steps(self, mdp: MDP) -> np.ndarray:
        """The steps ``(trajectory, t)`` whose observed move ``s_t -> s_{t+1}`` has probability
        zero under ``mdp``: under the observed action, or under every action when it is
        missing.  ``[K, 2]`` integers (empty if the data are possible)."""
        self.validate_for(mdp)
        mask = np.asarray(self.mask)
        moved = mask[:, :-1] & mask[:, 1:]
        n, t = np.nonzero(moved)
        if n.size == 0:
            return np.zeros((0, 2), np.int64)
        states = np.asarray(self.states)
        s, s_next = states[n, t], states[n, t + 1]
        # T(s' | s, a) for all a: [K, A], in NumPy (this runs at set-up time, never traced).
        if mdp.is_sparse:
            succ, probs = np.asarray(mdp.successors)[s], np.asarray(mdp.probs)[s]
            p = np.sum(np.where(succ == s_next[:, None, None], probs, 0.0), axis=-1)
        else:
            p = np.asarray(mdp.transitions)[s, :, s_next]
        if self.actions is None:
            possible = p.max(axis=1) > 0
        else:
            a = np.asarray(self.actions)[n, t]
            observed = a != MISSING_ACTION
            possible = np.where(
                observed, p[np.arange(a.size), np.maximum(a, 0)] > 0, p.max(axis=1) > 0
            )
        return np.stack([n[~possible], t[~possible]], axis=1).astype(np.int64)

    def check_transitions(
        self, mdp: MDP, *, argument: str = "demos", scored: str = "all", warn: bool = False
    ):
        """Raise if a step of these trajectories is impossible under ``mdp`` (see
        :meth:`impossible_steps`) and the model scores that move; warn with
        :class:`ImpossibleTransitionWarning` where it does not.

        Args:
          scored: which moves the model scores -- ``"all"`` (Part I's policy models),
            ``"state-only"`` (only steps whose action is missing, e.g. a Boltzmann expert
            that scores observed actions by ``π(a|s)`` alone) or ``"none"`` (subgoal models).
          warn: warn instead of raising even for scored moves.

        A scored impossible move has probability zero, so the posterior would be ``-inf``
        everywhere and a sampler could not move; an unscored one leaves the posterior defined
        but means the data disagree with the MDP the model plans in.
        """
        if scored not in ("all", "state-only", "none"):
            raise ValueError(f"scored: expected 'all', 'state-only' or 'none', got {scored!r}")
        arrays = (mdp.successors, mdp.probs) if mdp.is_sparse else (mdp.transitions,)
        traced = (self.states, self.actions, self.mask, *arrays)  # any leaf may be a tracer
        if self.is_continuous or not all(is_concrete(x) for x in traced):
            return
        bad = self.impossible_steps(mdp)
        if bad.size == 0:
            return
        actions = (
            np.full(len(bad), MISSING_ACTION)
            if self.actions is None
            else np.asarray(self.actions)[bad[:, 0], bad[:, 1]]
        )
        fatal = {"all": np.ones(len(bad), bool), "none": np.zeros(len(bad), bool)}.get(
            scored, actions == MISSING_ACTION
        )
        if warn:
            fatal[:] = False
        group = bad[fatal] if fatal.any() else bad
        n, t = (int(v) for v in group[0])
        # NumPy indexing: inside a jax trace, indexing a jax array gives a tracer even when the
        # array itself is concrete.
        states = np.asarray(self.states)
        s, s_next = int(states[n, t]), int(states[n, t + 1])
        a = MISSING_ACTION if self.actions is None else int(np.asarray(self.actions)[n, t])
        if a == MISSING_ACTION:
            what = f"no action can produce it (T({s_next} | {s}, a) = 0 for every action a)"
        else:
            what = f"the observed action {a} cannot produce it (T({s_next} | {s}, {a}) = 0)"
        more = f"; {len(group)} such steps in all" if len(group) > 1 else ""
        where = (
            f"{argument}: trajectory {n} moves from state {s} at t = {t} to state {s_next} at "
            f"t = {t + 1}, but {what}{more}"
        )
        fix = (
            "Fix the data (drop the step or split the trajectory there) or give the MDP a "
            "noise/slip model that allows the move"
        )
        if fatal.any():
            raise ValueError(
                f"{where}; the model would give these data probability 0 (a posterior of -inf "
                f"everywhere). {fix}"
            )
        import warnings

        warnings.warn(
            f"{where}. This model does not score such moves, so the fit goes on, but the data "
            f"disagree with the MDP its plans are made in. {fix}",
            ImpossibleTransitionWarning,
            stacklevel=3,
        )

    def __repr__(self) -> str:
        kind = "continuous" if self.is_continuous else "finite"
        acts = "none" if self.actions is None else "observed"
        return (
            f"Trajectories({self.num_trajectories} trajectories, max length {self.max_length}, "
            f"{kind} states, actions {acts})"
        )
