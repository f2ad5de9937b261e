"""The swarm-system protocol (thesis Part III, the swarMDP), rollouts and policy tables.

A swarm is a *system*: a frozen (hashable, so it can be a static ``jit`` argument) description
with the pure functions an agent-based simulation needs::

    state = system.init(rng_key)
    observations, overflow = system.observe(state)     # [N] int32 in 0..num_observations-1
    state = system.transition(rng_key, state, actions)  # actions [N] int32 in 0..num_actions-1
    metric = system.metric(state)                       # the global order parameter
    table = system.expert_policy()                      # [O] actions (or [O, A] probabilities)

:class:`SwarmSystem` lists these members; :func:`check_system` checks an object for them at
run time, so an object that lacks one fails with the names of what it lacks.  A system may
also have ``rollout(rng_key, table, num_steps, initial, keep)``, a faster path than the
generic step-by-step rollout with the same start and per-step keys, and
``check_initial(initial)``, which validates a start state.  The experiments read more from a
system (:class:`DescribedSwarm`: figure labels, the hand-crafted baseline reward, how its
metric is reported), so they never ask which system they run.

Every agent shares one reactive policy ``π: O → A`` given as a table: ``[O]`` action indices
for a deterministic policy, ``[O, A]`` probabilities for a stochastic one
(:func:`policy_log_table`, :func:`policy_table`; both live in :mod:`behaviorzoo.datasets.checks`,
where the learning algorithms may use them).  :class:`SwarmEntry` is one line of the
registry of systems (``behaviorzoo.datasets.swarm.SYSTEMS``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from ..checks import policy_log_table, policy_table

__all__ = [
    "DESCRIPTION_MEMBERS",
    "KEEP",
    "SYSTEM_MEMBERS",
    "DescribedSwarm",
    "SwarmEntry",
    "SwarmSystem",
    "SwarmTrajectory",
    "check_keep",
    "check_overflow",
    "check_shape",
    "check_system",
    "lookup",
    "policy_log_table",
    "policy_table",
    "policy_tables",
    "random_policy",
    "with_initial",
]


class SwarmTrajectory(NamedTuple):
    """A rollout of ``T`` steps.

    Attributes:
      states: the states at t = 0…T (the system's state pytree with a leading axis ``T+1``,
        e.g. a :class:`~behaviorzoo.datasets.swarm.VicsekState` or spins
        ``[T+1, side, side]``); ``None`` unless ``keep="all"``.
      observations: ``[T+1, N]`` int32, the observation of every agent at every state
        (``None`` when ``keep="metric"``).
      actions: ``[T, N]`` int32, the actions taken at t = 0…T−1 (likewise).
      metric_t: ``[T+1]``, the system's metric (order parameter / global energy).
      overflow: bool scalar, True if a neighbour search overflowed anywhere in the rollout
        (the results are then incomplete; the public simulators raise instead).
    """

    states: Any
    observations: jax.Array
    actions: jax.Array
    metric_t: jax.Array
    overflow: jax.Array


class SwarmSystem(Protocol):
    """What the simulators and the swarm learners need of a system (module docstring)."""

    #: N, the number of agents.
    num_agents: int
    #: O, the number of observation classes of an agent's local observation.
    num_observations: int
    #: A, the number of actions of an agent.
    num_actions: int
    #: The name of :meth:`metric`, e.g. ``"order parameter ω"``.
    metric_name: str

    def init(self, rng_key) -> Any:
        """A random start state (a pytree)."""

    def observe(self, state) -> tuple[jax.Array, jax.Array]:
        """Every agent's observation ``[N]`` int32 in ``0..O−1``, and an overflow flag."""

    def transition(self, rng_key, state, actions) -> Any:
        """The next state after every agent took its action ``actions [N]`` int32."""

    def metric(self, state) -> jax.Array:
        """The global order parameter of a state (a scalar)."""

    def expert_policy(self) -> np.ndarray:
        """The expert's policy table: ``[O]`` actions or ``[O, A]`` probabilities."""


class DescribedSwarm(SwarmSystem, Protocol):
    """A :class:`SwarmSystem` that describes itself for the experiments' tables and figures."""

    #: A short name for titles, e.g. ``"Vicsek"``.
    title: str
    #: The axis label of the reported metric curve, e.g. ``"ω_t"`` or ``"E_t / E_0"``.
    metric_label: str
    #: The reported curve in words, e.g. ``"order parameter ω_t"``.
    metric_caption: str
    #: Whether the reported curve is ``metric_t / metric_0`` (else ``metric_t`` itself).
    normalise_metric: bool
    #: Whether a larger metric is better ordered (the rankings' direction).
    higher_is_better: bool
    #: Whether the curves are drawn against ``log(t + 1)``.
    log_time: bool
    #: The end of a run: the reported curve averaged over its last ``end_window`` steps.
    end_window: int
    #: The time steps of the snapshot figures.
    snapshot_times: tuple[int, ...]
    #: What an observation class means, for axis labels.
    observation_label: str
    #: Whether the observation classes lie on a circle (polar reward figures).
    circular_observations: bool
    #: The mean number of other agents an agent observes (the size of its coupling).
    mean_neighbours: float

    def observation_values(self) -> np.ndarray:
        """The value of each observation class on :attr:`observation_label`'s axis ``[O]``."""

    def handcrafted_reward(self) -> np.ndarray:
        """The hand-crafted baseline reward ``[O]`` of the experiments."""

    def draw_state(self, ax, state):
        """Draw one state (no leading time axis) on the matplotlib axes ``ax``; return ``ax``."""


#: The members :func:`check_system` requires of every system.
SYSTEM_MEMBERS = ("num_agents", "num_observations", "num_actions", "metric_name", "init",
                  "observe", "transition", "metric", "expert_policy")  # fmt: skip
#: The members the experiments also require (:class:`DescribedSwarm`).
DESCRIPTION_MEMBERS = ("title", "metric_label", "metric_caption", "normalise_metric",
                       "higher_is_better", "log_time", "end_window", "snapshot_times",
                       "observation_label", "circular_observations", "mean_neighbours",
                       "observation_values", "handcrafted_reward", "draw_state")  # fmt: skip
_METHODS = {"init", "observe", "transition", "metric", "expert_policy", "observation_values",
            "handcrafted_reward", "draw_state"}  # fmt: skip
_COUNTS = ("num_agents", "num_observations", "num_actions")


def check_system(system, *, described: bool = False):
    """Raise a ``ValueError`` unless ``system`` implements :class:`SwarmSystem` (and
    :class:`DescribedSwarm` with ``described``): every member present, the methods callable,
    the counts positive integers, the object hashable (it is a static ``jit`` argument).
    Returns ``system``.

    Example:
      >>> check_system(object())
      Traceback (most recent call last):
      ValueError: system: expected a swarm system (the SwarmSystem protocol), got object, which lacks num_agents, num_observations, num_actions, metric_name, init, observe, transition, metric, expert_policy
    """  # noqa: E501
    members = SYSTEM_MEMBERS + (DESCRIPTION_MEMBERS if described else ())
    kind = "DescribedSwarm" if described else "SwarmSystem"
    name = type(system).__name__
    missing = [m for m in members if not hasattr(system, m)]
    if missing:
        raise ValueError(
            f"system: expected a swarm system (the {kind} protocol), got {name}, which lacks "
            + ", ".join(missing)
        )
    not_callable = [m for m in members if m in _METHODS and not callable(getattr(system, m))]
    if not_callable:
        raise ValueError(
            f"system: expected methods {', '.join(not_callable)} of the {kind} protocol, "
            f"got attributes of {name} that are not callable"
        )
    for m in _COUNTS:
        v = getattr(system, m)
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"system.{m}: expected a positive integer, got {v!r}")
    try:
        hash(system)
    except TypeError as err:
        raise ValueError(
            f"system: expected a hashable (frozen) system, a static jit argument; {name} is "
            f"not hashable ({err})"
        ) from err
    return system


@dataclasses.dataclass(frozen=True)
class SwarmEntry:
    """One registered swarm system: its factory, its source, and how the swarm experiments
    run it (``reproduce swarm-<name>``).

    Attributes:
      factory: the public constructor, ``factory(**sizes) -> system`` (e.g.
        :func:`~behaviorzoo.datasets.swarm.vicsek_system`).
      system_keys: the experiment settings passed to ``factory`` as keywords (:meth:`build`).
      settings: ``settings(full) -> dict``, the experiment's default settings, quick
        (``full=False``) or the paper's sizes (``full=True``), in the order its cells' settings
        text names them.
      source: where the system comes from (the thesis part, a paper).
      summary: one line on what its experiment measures.
      reference: the experiment's reference, for report titles.
      ranking: the published ranking of the experiment's methods ("" when there is none).
      quick_minutes: wall time of the quick experiment on the 2-core development machine.
      full_hours: CPU time of the full experiment on one core (None: not measured).
      version: entries of the cells' settings text that name the simulator's version (cells
        of another version are never read).
    """

    factory: Callable[..., DescribedSwarm]
    system_keys: tuple[str, ...]
    settings: Callable[[bool], dict[str, Any]]
    source: str
    summary: str
    reference: str
    ranking: str
    quick_minutes: float
    full_hours: float | None
    version: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def build(self, settings: Mapping[str, Any]) -> DescribedSwarm:
        """The system of an experiment's ``settings``: ``factory(**{k: settings[k]})`` for the
        ``system_keys``."""
        return self.factory(**{k: settings[k] for k in self.system_keys})


def check_shape(name, x, shape):
    """Raise unless ``x.shape == shape``, naming ``name``."""
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(x.shape)}")


#: What a rollout may return besides the metric (``keep``).
KEEP = ("all", "observations", "metric")


def check_keep(keep):
    """``keep`` if it is one of :data:`KEEP`, else a ``ValueError``."""
    if keep not in KEEP:
        raise ValueError(f"keep: expected one of {KEEP}, got {keep!r}")
    return keep


def with_initial(first, rest):
    """``rest [T, ...]`` with ``first [...]`` prepended: ``[T+1, ...]``."""
    return jnp.concatenate([first[None], rest], 0)


def check_overflow(trajectory: SwarmTrajectory, system) -> None:
    """Raise if any neighbour search overflowed in ``trajectory`` (a concrete result); the
    message is the system's ``overflow_message`` when it has one."""
    if bool(np.any(np.asarray(trajectory.overflow))):
        default = (
            f"{type(system).__name__}: a neighbour search overflowed during the rollout "
            "(neighbours would have been dropped)"
        )
        raise ValueError(getattr(system, "overflow_message", default))


def random_policy(system) -> np.ndarray:
    """The uniform stochastic policy table ``[O, A]``."""
    return np.full((system.num_observations, system.num_actions), 1.0 / system.num_actions)


def policy_tables(system, policies) -> jax.Array:
    """Validate ``J`` policy tables and stack what their rollouts draw from: ``[J, O]`` actions
    when every one is deterministic, else ``[J, O, A]`` log-probabilities for all (a
    deterministic table's one-hot rows draw its actions whatever the key).

    ``policies`` is a stack ``[J, O]`` / ``[J, O, A]`` or a list of ``J`` tables of either
    kind."""
    O, A = system.num_observations, system.num_actions
    if isinstance(policies, list | tuple):
        rows = list(policies)
    else:
        stack = np.asarray(policies)
        if stack.ndim not in (2, 3) or stack.shape[1:] not in ((O,), (O, A)):
            raise ValueError(
                f"policies: expected a stack [J, {O}] of action tables or [J, {O}, {A}] of "
                f"probability tables (or a list of tables), got shape {stack.shape}"
            )
        rows = list(stack)
    if not rows:
        raise ValueError("policies: expected at least one policy table, got none")
    tables = []
    for j, policy in enumerate(rows):
        try:
            tables.append(policy_table(system, policy))
        except ValueError as err:
            raise ValueError(f"policies[{j}]: {err}") from err
    if any(t.ndim == 2 for t in tables):  # mixed kinds: one-hot rows draw their one action
        tables = [policy_log_table(system, p) for p in rows]
    return jnp.stack(tables)


#: Tables up to this many entries are read by a tree of selects (:func:`lookup`), not a gather.
_SELECT_TREE_MAX = 64


def lookup(values, index):
    """``values[index]`` for a small table ``values [O]`` and indices in ``0..O−1`` of any
    integer type.

    Up to ``_SELECT_TREE_MAX`` entries, a binary tree of selects on the bits of the index
    (``O − 1`` selects rounded up to a power of two), which XLA's CPU code vectorises;
    a gather (as ``values[index]`` gives) is an element-by-element loop, and it also keeps
    whatever it is fused with from vectorising (an Ising step with a stochastic table costs
    ≈ 1.4× as much with the gather as with the tree)."""
    O = values.shape[0]
    if O > _SELECT_TREE_MAX:
        return values[index]
    depth = max(1, (O - 1).bit_length())
    level = [values[min(k, O - 1)] for k in range(2**depth)]  # padding never selected
    bits = index.astype(jnp.uint8)
    for b in range(depth):
        bit = ((bits >> b) & 1) != 0
        level = [jnp.where(bit, hi, lo) for lo, hi in zip(level[::2], level[1::2], strict=True)]
    return level[0]
