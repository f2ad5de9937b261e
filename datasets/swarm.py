"""The two swarms of Part III (Šošić et al., AAMAS 2017): a Vicsek flock and an Ising grid.

A swarm is a *system*: a frozen (hashable, so it can be a static ``jit`` argument) description
with the pure functions an agent-based simulation needs (thesis Part III, the swarMDP)::

    state = system.init(rng_key)
    observations, overflow = system.observe(state)     # [N] int32 in 0..num_observations-1
    state = system.transition(rng_key, state, actions)  # actions [N] int32 in 0..num_actions-1
    metric = system.metric(state)                       # order parameter / global energy

Every agent shares one reactive policy ``π: O → A`` given as a table (``[O]`` ints for a
deterministic policy, ``[O, A]`` probabilities for a stochastic one).  :func:`simulate` rolls a
swarm out with ``lax.scan``; it is jit-compiled and ``vmap``-able over Monte Carlo runs
(:func:`simulate_runs` does the ``vmap`` and checks the overflow flag).

**Vicsek** (:func:`vicsek_system`): N agents on a periodic square of side ``box`` with speed
``v``; the neighbourhood of agent n is ``{m : ‖x_m − x_n‖ ≤ ρ}`` in minimum-image distance (n
itself included); the neighbourhood's mean heading is ``θ̄_n = atan2(Σ_m sin θ_m, Σ_m cos θ_m)``;
the observation is the misalignment ``δ_n = wrap(θ̄_n − θ_n)`` in 36 bins of 10° centred on
multiples of 10° (bin k ↔ k·10°, bin 18 ↔ 180°); the 13 actions turn the heading by
−60°, −50°, …, +60°; then ``θ_n ← θ_n + Δ_a + ε``, ``ε ~ N(0, σ²)`` (σ = ``noise_deg``), and
``x_n ← x_n + v (cos θ_n, sin θ_n)`` (mod box), headings wrapped into ``[−π, π]``.  Metric:
``ω = ‖Σ_n v_n‖ / (N v)``.

The neighbour sums use cell lists: the box is cut into ``M × M`` cells of side ``≥ ρ`` (with a
small margin against float32 rounding at cell borders) and the agents are sorted by cell (one
sort of packed ``cell · N + agent`` integer keys per step).  In that order, with a ghost copy of
the last column before each row and of the first after it, the cells ``(i', j−1), (i', j),
(i', j+1)`` of a row are consecutive, so the candidates of a *block* of 16 consecutive agents
are three ranges of the order (one when the block spans a whole row).  Each block is compared
with its ranges 16 candidates at a time, a dense 16 × 16 distance test with contiguous reads
only; the (block, chunk) items form one flat list, so the cost follows the candidates actually
present (a dense cluster costs where it is, not everywhere) and nothing is padded to a
capacity.  The static ``cell_capacity`` bounds the agents in the 3 × 3 cells around any
agent: more raises the overflow flag, and the public wrappers turn it into an error.
The dense ``O(N²)`` path (``neighbours="dense"``, :func:`_dense_sums`): the ``[N, N]`` relation
from ``min(|Δ|, box − |Δ|)`` per axis (the minimum image without a division) times the vectors,
one matrix product; its pairs are the oracle's (:func:`_dense_within`, pairwise minimum-image
distances, which :func:`neighbour_mask` returns).  ``"auto"`` uses it up to 1024 agents: at
N = 200 it is ≈ 2.5× faster than the cell lists under ``vmap`` over 100 rollouts and in a
single one; from N ≈ 1000 on, the cell lists are faster in a single rollout (2.4× at
N = 1000, 4× at 2000).

Vicsek rollouts have their own path (:func:`_simulate_vicsek`, simulator version
:data:`VICSEK_SIMULATOR` = 2): the heading vectors of each state are computed once (for the
move, the neighbour sums, the observations and the metric), headings are wrapped by rounding
(not ``atan2``), positions by selects (not ``mod``), the noise is ``jax.random.normal`` bit for
bit from :func:`_random_words` (:func:`_normal`), a deterministic table is read by a select
tree, and a stochastic one draws one uniform word per agent and step and inverts the table's
cumulative probabilities (:func:`_action_thresholds`) instead of a categorical draw (the same
distribution, another random stream).  A deterministic rollout steps exactly as
``system.transition`` and ``system.observe`` do.

**Ising** (:func:`ising_system`): a periodic ``side × side`` grid of spins ±1; agent n's
neighbours are the other 24 cells of the 5 × 5 block around it; the observation is the number
of disagreeing neighbours ``d_n = (24 − s_n S_n) / 2`` (0…24), ``S_n`` the neighbours' spin sum
(separable box sums of shifted slices, in int8); actions keep (0) or flip (1), applied
synchronously.  Metric: the global energy ``E = Σ_n d_n`` (= the Hamiltonian
``−Σ_{pairs} s_i s_j`` + 12 N, so the ground state has E = 0).  Ising rollouts have their own
path (:func:`_simulate_ising`): the same deterministic rollouts, and for a stochastic table one
uniform 32-bit word per agent and step compared with an integer threshold of ``p(flip | o)``
instead of a categorical draw (the same distribution, another random stream).

Experts (:func:`vicsek_expert`, :func:`ising_expert`) are policy tables: align with the
neighbourhood (the turn nearest the observed misalignment, clipped to ±60°) and the synchronous
local majority vote (flip when more than half of the neighbours disagree; ties keep).

Example:
  >>> import jax
  >>> system = vicsek_system(50)
  >>> traj = simulate(jax.random.key(0), system, vicsek_expert(system), 20)
  >>> traj.observations.shape, traj.actions.shape, traj.metric_t.shape
  ((21, 50), (20, 50), (21,))
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "VICSEK_SIMULATOR",
    "IsingSystem",
    "SwarmTrajectory",
    "VicsekState",
    "VicsekSystem",
    "check_overflow",
    "ising_energy",
    "ising_expert",
    "ising_system",
    "neighbour_mask",
    "order_parameter",
    "random_policy",
    "simulate",
    "simulate_policies",
    "simulate_runs",
    "vicsek_expert",
    "vicsek_system",
]

#: Cells are at least ``radius * (1 + _CELL_MARGIN)`` wide, so float32 rounding at a cell border
#: cannot move a neighbour two cells away.
_CELL_MARGIN = 1e-3
#: ``neighbours="auto"`` uses the dense path up to this many agents (see the module docstring).
_AUTO_DENSE_MAX = 1024
#: The cell lists compare blocks of ``_BLOCK`` consecutive agents (in cell order) with
#: ``_CHUNK`` consecutive candidates at a time, ``_BATCH`` such items per loop step (see
#: ``_cell_layout`` and ``_cell_sums``).
_BLOCK = 16
_CHUNK = 16
_BATCH = 256
#: The extended column of an unused slot / a padding agent: never within ±1 of a real one.
_NO_COL = -4
#: The version of the Vicsek rollouts (their random stream and rounding), for stores of results
#: computed with them: 1 drew the actions by ``jax.random.categorical``, wrapped headings by
#: ``atan2`` and positions by ``mod``; 2 (:func:`_simulate_vicsek`) draws them by inverse CDF
#: from one word per agent, wraps by rounding / selects and sums dense neighbourhoods by
#: :func:`_dense_sums`.
VICSEK_SIMULATOR = 2


class VicsekState(NamedTuple):
    """Positions ``[N, 2]`` on the torus and headings ``[N]`` (radians)."""

    positions: jax.Array
    headings: jax.Array


class SwarmTrajectory(NamedTuple):
    """A rollout of ``T`` steps.

    Attributes:
      states: the states at t = 0…T (a :class:`VicsekState` with leading axis ``T+1``, or
        spins ``[T+1, side, side]``); ``None`` unless ``keep="all"``.
      observations: ``[T+1, N]`` int32, the observation of every agent at every state
        (``None`` when ``keep="metric"``).
      actions: ``[T, N]`` int32, the actions taken at t = 0…T−1 (likewise).
      metric_t: ``[T+1]``, the system's metric (order parameter / global energy).
      overflow: bool scalar, True if a cell list overflowed anywhere in the rollout (the
        results are then incomplete; :func:`simulate` raises instead of returning them).
    """

    states: Any
    observations: jax.Array
    actions: jax.Array
    metric_t: jax.Array
    overflow: jax.Array


def _finite(name, value, *, positive=False, nonnegative=False):
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a real number, got {value!r}") from err
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if positive and v <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if nonnegative and v < 0:
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
    return v


def _int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value}")
    return int(value)


def _wrap_angle(x):
    """``x`` shifted by a multiple of 2π into ``[−π, π]`` (up to rounding): one rounding and
    one multiply-add, where ``atan2(sin x, cos x)`` costs three transcendental functions."""
    return x - (2.0 * math.pi) * jnp.round(x * (0.5 / math.pi))


def _min_image(box, pi, pj):
    d = pj - pi
    return d - box * jnp.round(d / box)


def _fold(box, d):
    """The minimum-image distance ``|d − box · round(d / box)|`` of a difference ``|d| ≤ box``
    without its division: ``min(|d|, box − |d|)``, the same value (both subtractions are
    exact) except within rounding of ``|d| = box / 2``, where the distance is ``≈ box/2 ≥ ρ``."""
    a = jnp.abs(d)
    return jnp.minimum(a, box - a)


def _wrap_positions(box, speed, x):
    """``x mod box`` for positions one step of ``speed ≤ box`` from ``[0, box]``: a select
    each way instead of the floating-point remainder (``jnp.mod`` for faster swarms)."""
    if speed > box:
        return jnp.mod(x, box)
    return jnp.where(x < 0, x + box, jnp.where(x >= box, x - box, x))


# --------------------------------------------------------------------------- Vicsek


@dataclasses.dataclass(frozen=True)
class VicsekSystem:
    """A Vicsek swarm (see the module docstring); build it with :func:`vicsek_system`."""

    num_agents: int
    box: float
    radius: float
    speed: float
    noise_deg: float
    num_cells: int  # M, cells per side (0: no cell list possible, dense only)
    cell_capacity: int  # K, the most agents in the 3 x 3 cells around an agent
    neighbours: str  # "cells" or "dense" (resolved)
    num_observations: int = 36
    num_actions: int = 13
    max_turn_deg: float = 60.0

    @property
    def bin_width(self) -> float:
        return 2.0 * math.pi / self.num_observations

    @property
    def turns(self) -> np.ndarray:
        """Heading change of each action, radians ``[A]``."""
        half = (self.num_actions - 1) // 2
        return np.deg2rad(np.linspace(-self.max_turn_deg, self.max_turn_deg, 2 * half + 1))

    def init(self, rng_key) -> VicsekState:
        """Uniform positions on the torus and uniform headings."""
        kp, kh = jax.random.split(rng_key)
        pos = jax.random.uniform(kp, (self.num_agents, 2), maxval=self.box)
        head = jax.random.uniform(kh, (self.num_agents,), minval=-jnp.pi, maxval=jnp.pi)
        return VicsekState(pos, head)

    def heading_sums(self, positions, headings):
        """``(Σ_m cos θ_m, Σ_m sin θ_m)`` over each neighbourhood ``[N, 2]``, overflow flag."""
        return self.vector_sums(positions, jnp.stack([jnp.cos(headings), jnp.sin(headings)], -1))

    def vector_sums(self, positions, vectors):
        """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} vectors_m`` ``[N, V]`` for every agent n, overflow flag."""
        if self.neighbours == "dense":
            return _dense_sums(self.box, self.radius, positions, vectors), jnp.asarray(False)
        return _cell_sums(
            self.box, self.radius, self.num_cells, self.cell_capacity, positions, vectors
        )

    def observe(self, state: VicsekState):
        """Misalignment bins ``[N]`` int32 and the overflow flag."""
        c, s = jnp.cos(state.headings), jnp.sin(state.headings)
        return self._observe(state.positions, c, s)

    def _observe(self, positions, c, s):
        """:meth:`observe` given the heading vectors ``c = cos θ, s = sin θ``."""
        sums, overflow = self.vector_sums(positions, jnp.stack([c, s], -1))
        # rotate the summed vector by −θ_n: its angle is the misalignment
        along = sums[:, 0] * c + sums[:, 1] * s
        across = -sums[:, 0] * s + sums[:, 1] * c
        k = jnp.round(jnp.arctan2(across, along) / self.bin_width).astype(jnp.int32)
        O = self.num_observations  # k in -O/2 ... O/2 (atan2 in [-π, π]): mod O by a select
        return jnp.where(k < 0, k + O, jnp.where(k >= O, k - O, k)), overflow

    def transition(self, rng_key, state: VicsekState, actions) -> VicsekState:
        turns = jnp.asarray(self.turns, state.headings.dtype)
        return self._move(rng_key, state, turns[actions])[0]

    def _move(self, rng_key, state: VicsekState, turn):
        """:meth:`transition` given each agent's turn ``[N]``: the new state and its heading
        vectors ``(cos θ, sin θ)``."""
        dtype = state.headings.dtype
        noise = jnp.deg2rad(self.noise_deg) * _normal(rng_key, (self.num_agents,), dtype)
        head = _wrap_angle(state.headings + turn + noise)
        c, s = jnp.cos(head), jnp.sin(head)
        step = self.speed * jnp.stack([c, s], -1)
        pos = _wrap_positions(self.box, self.speed, state.positions + step)
        return VicsekState(pos, head), (c, s)

    def metric(self, state: VicsekState):
        return order_parameter(state.headings)


def _dense_within(box, radius, positions):
    """The neighbour relation ``[N, N]`` from minimum-image distances (the oracle)."""
    d = _min_image(box, positions[:, None, :], positions[None, :, :])
    return jnp.sum(d * d, -1) <= radius * radius


def _dense_sums(box, radius, positions, values):
    """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} values_m`` ``[N, V]`` by all pairs: the relation of
    :func:`_dense_within` (the same pairs, up to rounding at ``|d| = box/2``, by
    :func:`_fold` on the positions reduced into the box) times ``values``.

    The reads are kept out of the ``[N, N]`` loop (XLA would otherwise fuse the heading
    vectors' sines and cosines, or the positions' update, into it and repeat them per pair:
    ≈ 7× slower under ``vmap`` at N = 200), and the product is a matrix product (a fused
    select-and-sum over the pairs does not vectorise on CPU: ≈ 20× slower)."""
    p = jnp.mod(positions, box)  # a no-op inside the box; |difference| <= box after it
    x, y, values = lax.optimization_barrier((p[:, 0], p[:, 1], values))
    dx = _fold(box, x[None, :] - x[:, None])
    dy = _fold(box, y[None, :] - y[:, None])
    within = dx * dx + dy * dy <= radius * radius
    return within.astype(values.dtype) @ values


def _sort_packed(key, num_keys):
    """The permutation sorting ``key`` (ints in ``0..num_keys−1``, ``[N]``), int32 ``[N]``.

    One single-operand sort of packed ``key · N + index`` integers when they fit 32 bits (or
    64 under x64): XLA's CPU sort is several times faster on one integer operand than on a
    key-value pair (``argsort``).
    """
    N = key.shape[0]
    n = jnp.arange(N, dtype=jnp.int32)
    if num_keys * N <= 2**31:
        dtype = jnp.int32
    elif num_keys * N <= 2**32:
        dtype = jnp.uint32
    elif jax.config.read("jax_enable_x64"):
        dtype = jnp.int64
    else:
        return lax.sort((key.astype(jnp.int32), n), num_keys=1)[1]
    packed = jnp.sort(key.astype(dtype) * dtype(N) + n.astype(dtype))
    return (packed % dtype(N)).astype(jnp.int32)


class _CellLayout(NamedTuple):
    """One step's cell lists (see ``_cell_layout``); ``nb`` blocks of ``_BLOCK`` sorted agents,
    ``S = 2N + _CHUNK`` slots of the extended order."""

    order: jax.Array  # [N] sorted slot -> agent
    own_col: jax.Array  # [nb * B] extended column of each sorted agent (padding: _NO_COL)
    src: jax.Array  # [S] the sorted slot held by each slot of the extended order
    ext_col: jax.Array  # [S] its extended column (unused slots: _NO_COL)
    win_start: jax.Array  # [nb * 6] first slot of each window piece of each block
    win_len: jax.Array  # [nb * 6] its length
    item_count: jax.Array  # [nb * 6] chunks of _CHUNK slots per piece
    item_end: jax.Array  # [nb * 6] their cumulative sum
    overflow: jax.Array  # bool: some agent has more than K agents in its 3 x 3 cells


def _cell_layout(box, M, K, positions):
    """Sort the agents by cell and lay out the candidate windows of every block of them.

    Cells are numbered row-major, ``c = i·M + j``.  The *extended order* lists, row by row,
    the ``W = M + 2`` columns ``M−1, 0, 1, …, M−1, 0`` of cells (the two outer ones are ghost
    copies of the opposite columns), so that the columns ``j−1, j, j+1`` of any row are
    consecutive there; rows wrap by reading the extended order as a ring.  Each block of
    ``B = _BLOCK`` consecutive sorted agents spans the extended cells ``s ≤ … ≤ e``; its
    candidates are the ring ranges ``[s + aW − 1, e + aW + 1]`` for the rows ``a = −1, 0, 1``
    (one range ``[s − W − 1, e + W + 1]`` when these overlap, the whole ring at most), each
    cut into at most two pieces at the ring's end: ``nb × 6`` pieces, ``⌈len / _CHUNK⌉``
    chunks each.  A ghost copy keeps its agent's coordinates; an agent accepts a candidate
    only from its own extended column ±1, which keeps exactly one copy of each neighbour
    (M ≥ 3) and drops none (a neighbour within ρ lies in the 3 × 3 cells around it).
    """
    N = positions.shape[0]
    B, C, W = _BLOCK, _CHUNK, M + 2
    ring = M * W
    ij = jnp.floor(positions / (box / M)).astype(jnp.int32) % M  # mod: x == box after rounding
    cell = ij[:, 0] * M + ij[:, 1]
    order = _sort_packed(cell, M * M)
    sorted_cell = cell[order]
    si, sj = sorted_cell // M, sorted_cell % M
    counts = jnp.zeros(M * M, jnp.int32).at[sorted_cell].add(1, indices_are_sorted=True)
    grid = counts.reshape(M, M)
    around = sum(jnp.roll(grid, (a, b), (0, 1)) for a in (-1, 0, 1) for b in (-1, 0, 1))
    overflow = jnp.max(around[si, sj]) > K
    ext = jnp.concatenate([grid[:, -1:], grid, grid[:, :1]], 1).reshape(ring)
    ext_cum = jnp.concatenate([jnp.zeros(1, jnp.int32), _cumsum(ext)])  # [ring + 1]
    num_ext = ext_cum[-1]
    slot = jnp.arange(N, dtype=jnp.int32)
    first = jnp.full(M * M, N, jnp.int32).at[sorted_cell].min(slot, indices_are_sorted=True)
    rank = slot - first[sorted_cell]  # place within its cell
    ecell = si * W + sj + 1
    ghost_col = jnp.where(sj == 0, M + 1, 0)
    S = 2 * N + C
    main = ext_cum[ecell] + rank
    ghost = jnp.where((sj == 0) | (sj == M - 1), ext_cum[si * W + ghost_col] + rank, S)
    src = jnp.zeros(S, jnp.int32).at[main].set(slot, unique_indices=True)
    src = src.at[ghost].set(slot, mode="drop", unique_indices=True)
    ext_col = jnp.full(S, _NO_COL, jnp.int32).at[main].set(sj + 1, unique_indices=True)
    ext_col = ext_col.at[ghost].set(ghost_col, mode="drop", unique_indices=True)
    # windows of each block, in extended cells
    nb = -(-N // B)
    pad = nb * B - N
    span = jnp.concatenate([ecell, jnp.full(pad, ecell[-1])]).reshape(nb, B)
    s, e = span[:, :1], span[:, -1:]
    rows = jnp.arange(-1, 2, dtype=jnp.int32) * W
    merged = e - s + 3 > W
    lo = jnp.where(merged, jnp.concatenate([s - W - 1, s, s], 1), s + rows - 1)
    hi = jnp.where(merged, jnp.concatenate([e + W + 1, s - 1, s - 1], 1), e + rows + 1)
    full = hi - lo + 1 >= ring
    lo, hi = jnp.where(full, 0, lo), jnp.where(full, ring - 1, hi)

    def slot_of(x):  # first slot of extended cell x of the periodic extension of the ring
        return (x // ring) * num_ext + ext_cum[x % ring]

    first, last = slot_of(lo), jnp.maximum(slot_of(hi + 1), slot_of(lo))
    wrap = (first // num_ext) * num_ext
    first, last = first - wrap, last - wrap  # first in [0, num_ext), length <= num_ext
    win_start = jnp.concatenate([first, jnp.zeros_like(first)], 1).reshape(-1)
    win_len = jnp.concatenate(
        [jnp.minimum(last, num_ext) - first, jnp.maximum(last - num_ext, 0)], 1
    ).reshape(-1)
    item_count = (win_len + C - 1) // C
    # the item count is int32: a swarm so crowded that it would not fit raises, never wraps
    too_many = jnp.sum(item_count.astype(jnp.float32)) > 2.0**31 - 2.0**26
    own_col = jnp.concatenate([sj + 1, jnp.full(pad, _NO_COL, jnp.int32)])
    return _CellLayout(
        order,
        own_col,
        src,
        ext_col,
        win_start,
        win_len,
        item_count,
        _cumsum(item_count),
        overflow | too_many,
    )


def _cumsum(x):
    """Inclusive prefix sums of a 1-d array in ``O(n log n)`` work: ``jnp.cumsum`` becomes a
    ``reduce_window`` that XLA:CPU runs in ``O(n²)`` (0.7 ms for the 5 000 cells at N = 10⁴)."""
    return lax.associative_scan(jnp.add, x)


def _slices(x, starts, size):
    """``x[starts[g] : starts[g] + size]`` for every g, ``[G, size]`` (contiguous reads)."""
    return jax.vmap(lambda t: lax.dynamic_slice_in_dim(x, t, size))(starts)


def _seam_image(box, d):
    """``_min_image`` of a difference ``|d| ≤ box`` without its division: the same value
    wherever the two pick the same image, i.e. except within rounding of ``|d| = box/2``,
    where both are far beyond the radius (the cell lists need ρ < box/3)."""
    half = 0.5 * box
    return d - jnp.where(d > half, box, 0.0) + jnp.where(d < -half, box, 0.0)


def _cell_items(box, radius, layout, own_xy, ext_xy, q):
    """The items ``q [G]`` (block × chunk of one of its window pieces): block index ``[G]``
    (``nb`` for items past the end), the chunks' first extended slots ``[G]`` and the
    neighbour relation ``[G, B, C]`` of the block's agents with the chunk's candidates."""
    B, C = _BLOCK, _CHUNK
    num_items = layout.item_end[-1]
    live = q < num_items
    k = jnp.searchsorted(layout.item_end, q, side="right").astype(jnp.int32)
    k = jnp.where(live, k, 0)
    c = q - (layout.item_end[k] - layout.item_count[k])
    start = layout.win_start[k] + c * C
    b = k // 6
    offsets = jnp.arange(C, dtype=jnp.int32)
    valid = (offsets < (layout.win_len[k] - c * C)[:, None]) & live[:, None]
    ext_col = jnp.where(valid, _slices(layout.ext_col, start, C), _NO_COL)
    ex, ey = (_slices(x, start, C) for x in ext_xy)
    own_col = _slices(layout.own_col, b * B, B)
    ox, oy = (_slices(x, b * B, B) for x in own_xy)
    # keep the reads out of the [G, B, C] loop (XLA would otherwise repeat them per pair)
    ex, ey, ext_col, ox, oy, own_col = lax.optimization_barrier((ex, ey, ext_col, ox, oy, own_col))
    dx = _seam_image(box, ex[:, None, :] - ox[:, :, None])
    dy = _seam_image(box, ey[:, None, :] - oy[:, :, None])
    same = jnp.abs(ext_col[:, None, :] - own_col[:, :, None]) <= 1
    within = same & (dx * dx + dy * dy <= radius * radius)
    return jnp.where(live, b, layout.own_col.shape[0] // B), start, within


def _cell_loop(num_items, body, init):
    """``body(q, carry)`` over the items ``q = 0…num_items−1``, ``_BATCH`` at a time."""

    def step(state):
        q0, carry = state
        return q0 + _BATCH, body(q0 + jnp.arange(_BATCH, dtype=jnp.int32), carry)

    return lax.while_loop(lambda s: s[0] < num_items, step, (jnp.int32(0), init))[1]


def _own_xy(layout, p):
    pad = layout.own_col.shape[0] - p.shape[0]
    return tuple(jnp.concatenate([p[:, i], jnp.full(pad, p[-1, i])]) for i in range(2))


def _cell_sums(box, radius, M, K, positions, values):
    """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} values_m`` for every agent n ``[N, V]`` and the overflow flag.

    Blocks of ``_BLOCK`` consecutive sorted agents are compared with the ``_CHUNK``
    consecutive candidates of one chunk of their windows at a time (``_cell_layout``): a
    dense ``[B, C]`` distance test and a ``[B, C] @ [C]`` product per value column, with
    contiguous reads only.  The items (block × chunk) form one flat list, run ``_BATCH`` at a
    time, so the cost follows the candidates actually present (a dense cluster costs where it
    is, not everywhere) and nothing depends on the capacity ``K``, which is only checked.
    """
    N = positions.shape[0]
    layout = _cell_layout(box, M, K, positions)
    p, v = positions[layout.order], values[layout.order]
    own_xy = _own_xy(layout, p)
    ext_xy = (p[layout.src, 0], p[layout.src, 1])
    ext_v = tuple(v[layout.src, i] for i in range(v.shape[1]))
    num_blocks = layout.own_col.shape[0] // _BLOCK

    def body(q, acc):
        b, start, within = _cell_items(box, radius, layout, own_xy, ext_xy, q)
        w = within.astype(v.dtype)
        cols = lax.optimization_barrier(tuple(_slices(x, start, _CHUNK) for x in ext_v))
        return tuple(
            a.at[b].add(jnp.einsum("gbc,gc->gb", w, x), mode="drop")
            for a, x in zip(acc, cols, strict=True)
        )

    acc = tuple(jnp.zeros((num_blocks, _BLOCK), v.dtype) for _ in ext_v)
    acc = _cell_loop(layout.item_end[-1], body, acc)
    sums = jnp.stack([a.reshape(-1)[:N] for a in acc], -1)
    return jnp.zeros_like(sums).at[layout.order].set(sums), layout.overflow


def neighbour_mask(system: VicsekSystem, positions, *, method: str | None = None):
    """The neighbourhood relation as a dense ``[N, N]`` bool matrix, and the overflow flag.

    ``method`` is ``"dense"`` (pairwise minimum-image distances, the oracle) or ``"cells"``
    (the cell lists, scattered into a matrix); default: the system's own.  For tests and
    small swarms (both build an ``[N, N]`` matrix).
    """
    method = method or system.neighbours
    positions = jnp.asarray(positions)
    _check_shape("positions", positions, (system.num_agents, 2))
    if method == "dense":
        return _dense_mask(system.box, system.radius, positions), jnp.asarray(False)
    if method != "cells":
        raise ValueError(f"method: expected 'dense' or 'cells', got {method!r}")
    if system.num_cells < 3:
        raise ValueError(
            f"method: 'cells' needs at least 3 cells per side, the box {system.box} holds "
            f"{system.num_cells} of side >= radius {system.radius}"
        )
    return _cell_mask(system.box, system.radius, system.num_cells, system.cell_capacity, positions)


_dense_mask = jax.jit(_dense_within, static_argnums=(0, 1))


@partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _cell_mask(box, radius, M, K, positions):
    """The neighbour relation from the items of ``_cell_sums`` (the same pairs), ``[N, N]``."""
    N = positions.shape[0]
    layout = _cell_layout(box, M, K, positions)
    p = positions[layout.order]
    own_xy = _own_xy(layout, p)
    ext_xy = (p[layout.src, 0], p[layout.src, 1])
    agent = jnp.concatenate([layout.order, jnp.full(layout.own_col.shape[0] - N + _BLOCK, N)])
    ext_agent = jnp.concatenate([layout.order[layout.src], jnp.zeros(_CHUNK, jnp.int32)])

    def body(q, hits):
        b, start, within = _cell_items(box, radius, layout, own_xy, ext_xy, q)
        rows = _slices(agent, b * _BLOCK, _BLOCK)[:, :, None]
        cols = _slices(ext_agent, start, _CHUNK)[:, None, :]
        rows, cols = jnp.broadcast_arrays(rows, cols)
        return hits.at[rows, cols].add(within.astype(jnp.int32), mode="drop")

    hits = _cell_loop(layout.item_end[-1], body, jnp.zeros((N, N), jnp.int32))
    return hits > 0, layout.overflow


def order_parameter(headings):
    """``ω = ‖Σ_n (cos θ_n, sin θ_n)‖ / N`` over the last axis (speed cancels)."""
    return _order(jnp.cos(headings), jnp.sin(headings))


def _order(c, s):
    """:func:`order_parameter` of the heading vectors ``(cos θ, sin θ)``."""
    return jnp.hypot(jnp.mean(c, -1), jnp.mean(s, -1))


def _num_cells(N, box, radius):
    """Cells per side: as many as fit with side ``≥ ρ (1 + margin)``, a few fewer for large
    swarms so that ``cell · N + agent`` still packs into a 32-bit sort key (at most ~23 %
    more area per cell; at N = 10⁵ and density 200: 207 instead of 223 per side)."""
    M = int(math.floor(box / (radius * (1.0 + _CELL_MARGIN))))
    fit = math.isqrt(2**32 // N)
    return fit if M > fit >= max(3, 0.9 * M) else M


def vicsek_system(
    num_agents: int = 200,
    *,
    box: float = 1.0,
    radius: float = 0.1,
    speed: float = 0.1,
    noise_deg: float = 10.0,
    neighbours: str = "auto",
    cell_capacity: int | None = None,
) -> VicsekSystem:
    """A Vicsek swarm (thesis Part III; the paper's sizes are the defaults).

    Args:
      num_agents: N ≥ 2.
      box: side of the periodic square.
      radius: neighbourhood radius ρ, at most ``box / 2`` (minimum-image distances).
      speed: distance travelled per step.
      noise_deg: standard deviation of the heading noise, degrees.
      neighbours: ``"cells"`` (cell lists), ``"dense"`` (all pairs) or ``"auto"`` (dense up to
        1024 agents or when fewer than 3 cells fit per side, else cells).
      cell_capacity: the most agents the 3 × 3 cells around an agent may hold (static); more
        raises an overflow error.  Default N, which cannot overflow; the cost follows the
        agents actually there whatever the capacity, so a smaller value is only a check.

    Example:
      >>> vicsek_system(2000, box=(2000 / 200) ** 0.5).neighbours
      'cells'
    """
    N = _int("num_agents", num_agents, 2)
    box = _finite("box", box, positive=True)
    radius = _finite("radius", radius, positive=True)
    speed = _finite("speed", speed, nonnegative=True)
    noise_deg = _finite("noise_deg", noise_deg, nonnegative=True)
    if radius > box / 2:
        raise ValueError(
            f"radius: expected at most half the box ({box / 2}) for minimum-image distances, "
            f"got {radius}"
        )
    M = _num_cells(N, box, radius)
    if neighbours not in ("auto", "cells", "dense"):
        raise ValueError(f"neighbours: expected 'auto', 'cells' or 'dense', got {neighbours!r}")
    if neighbours == "cells" and M < 3:
        raise ValueError(
            f"neighbours: 'cells' needs at least 3 cells of side >= radius per box side, "
            f"box {box} / radius {radius} gives {M}; use 'dense'"
        )
    if neighbours == "auto":
        neighbours = "dense" if (N <= _AUTO_DENSE_MAX or M < 3) else "cells"
    cell_capacity = _int("cell_capacity", N if cell_capacity is None else cell_capacity, 1)
    return VicsekSystem(N, box, radius, speed, noise_deg, M, min(cell_capacity, N), neighbours)


def vicsek_expert(system: VicsekSystem) -> np.ndarray:
    """Align with the neighbourhood: for misalignment bin k, the turn nearest k·10°, clipped.

    Returns a deterministic policy table ``[36]`` of action indices.  (The continuous Vicsek
    rule ``θ ← θ̄ + ε`` differs from this by at most half a bin, 5°, below the 10° noise.)
    """
    _check_system(system, VicsekSystem)
    delta = np.deg2rad(np.arange(system.num_observations) * 360.0 / system.num_observations)
    delta = np.arctan2(np.sin(delta), np.cos(delta))
    return np.argmin(np.abs(delta[:, None] - system.turns[None, :]), axis=1).astype(np.int32)


# --------------------------------------------------------------------------- Ising


@dataclasses.dataclass(frozen=True)
class IsingSystem:
    """An Ising swarm (see the module docstring); build it with :func:`ising_system`."""

    side: int
    block: int
    num_actions: int = 2

    @property
    def num_agents(self) -> int:
        return self.side * self.side

    @property
    def num_neighbours(self) -> int:
        return self.block * self.block - 1

    @property
    def num_observations(self) -> int:
        return self.num_neighbours + 1

    def init(self, rng_key):
        """Independent fair ±1 spins ``[side, side]`` (int32)."""
        return jnp.where(jax.random.bernoulli(rng_key, 0.5, (self.side, self.side)), 1, -1)

    def disagreements(self, spins):
        """Disagreeing neighbours of every cell ``[side, side]`` (int32)."""
        return _ising_disagreements(spins, self.block).astype(jnp.int32)

    def observe(self, spins):
        return self.disagreements(spins).reshape(-1), jnp.asarray(False)

    def transition(self, rng_key, spins, actions):
        del rng_key  # deterministic
        return spins * (1 - 2 * actions.reshape(spins.shape).astype(spins.dtype))

    def metric(self, spins):
        return ising_energy(self, spins)


#: Box sums of blocks up to this width add shifted slices (``width − 1`` additions a cell
#: per axis); wider ones take differences of cumulative sums.
_SHIFTED_MAX_WIDTH = 15


def _ising_int(block):
    """The narrowest signed integer type that holds ``2 · block²`` (the largest intermediate of
    :func:`_ising_disagreements`): int8 up to block 7, so a vector register holds 4× as many
    cells as int32."""
    for dtype in (jnp.int8, jnp.int16):
        if 2 * block * block <= jnp.iinfo(dtype).max:
            return dtype
    return jnp.int32


def _ising_disagreements(spins, block):
    """Disagreeing neighbours ``[..., side, side]`` of ±1 spins of any integer type, in the
    type :func:`_ising_int` gives (exact: every intermediate fits it).

    The spins are padded by wrapping once (``block // 2`` cells on each side of both axes);
    the box sums add ``block`` shifted slices along one axis, then along the other.  (At
    block 5 on 100 × 100 grids, the cumulative sums of :func:`_box_sum`, used above
    ``_SHIFTED_MAX_WIDTH``, cost ≈ 4× as much on CPU as the slices in the same int32, and
    int8 slices ≈ 4× less again.)  ``d = (b² − 1 − s·S) / 2`` is a non-negative integer,
    halved by a shift.
    """
    dtype = _ising_int(block)
    s = spins.astype(dtype)
    ax0, ax1 = s.ndim - 2, s.ndim - 1
    if block > _SHIFTED_MAX_WIDTH:
        total = _box_sum(_box_sum(s, block, ax0), block, ax1) - s
    else:
        h, (n0, n1) = block // 2, s.shape[-2:]
        padded = jnp.pad(s, [(0, 0)] * ax0 + [(h, h), (h, h)], mode="wrap")
        rows = sum(lax.slice_in_dim(padded, k, k + n0, axis=ax0) for k in range(block))
        total = sum(lax.slice_in_dim(rows, k, k + n1, axis=ax1) for k in range(block)) - s
    return (block * block - 1 - s * total) >> 1


def _box_sum(x, width, axis):
    """Periodic moving sum of ``width`` (odd) cells centred on each cell, along ``axis``."""
    half = width // 2
    n = x.shape[axis]
    padded = jnp.concatenate(
        [lax.slice_in_dim(x, n - half, n, axis=axis), x, lax.slice_in_dim(x, 0, half, axis=axis)],
        axis=axis,
    )
    c = jnp.cumsum(padded, axis=axis)
    zero = jnp.zeros_like(lax.slice_in_dim(c, 0, 1, axis=axis))
    c = jnp.concatenate([zero, c], axis=axis)
    return lax.slice_in_dim(c, width, width + n, axis=axis) - lax.slice_in_dim(c, 0, n, axis=axis)


def ising_energy(system: IsingSystem, spins):
    """Global energy ``E = Σ_n d_n`` (disagreeing neighbour pairs, counted from both ends)."""
    return jnp.sum(system.disagreements(spins), axis=(-2, -1))


def ising_system(side: int = 100, *, block: int = 5) -> IsingSystem:
    """A periodic ``side × side`` Ising swarm with a ``block × block`` neighbourhood.

    Example:
      >>> ising_system(20).num_observations
      25
    """
    block = _int("block", block, 3)
    if block % 2 == 0:
        raise ValueError(f"block: expected an odd block width, got {block}")
    side = _int("side", side, block)
    return IsingSystem(side, block)


def ising_expert(system: IsingSystem) -> np.ndarray:
    """Synchronous local majority vote: flip (1) iff more than half the neighbours disagree."""
    _check_system(system, IsingSystem)
    d = np.arange(system.num_observations)
    return (2 * d > system.num_neighbours).astype(np.int32)


# --------------------------------------------------------------------------- rollouts


def random_policy(system) -> np.ndarray:
    """The uniform stochastic policy table ``[O, A]``."""
    return np.full((system.num_observations, system.num_actions), 1.0 / system.num_actions)


def _check_system(system, kind=(VicsekSystem, IsingSystem)):
    if not isinstance(system, kind):
        names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise ValueError(f"system: expected a {names}, got {type(system).__name__}")


def _check_shape(name, x, shape):
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(x.shape)}")


def policy_log_table(system, policy) -> jax.Array:
    """Validate a policy table and return log-probabilities ``[O, A]``."""
    O, A = system.num_observations, system.num_actions
    p = np.asarray(policy)
    if p.ndim == 1:
        if p.shape != (O,):
            raise ValueError(
                f"policy: expected a table of {O} actions (one per observation) or "
                f"[{O}, {A}] probabilities, got shape {p.shape}"
            )
        if not np.issubdtype(p.dtype, np.integer) or p.min() < 0 or p.max() >= A:
            raise ValueError(f"policy: expected integer actions in 0..{A - 1}, got {p}")
        p = np.eye(A)[p]
    elif p.shape == (O, A):
        p = p.astype(float)
        if not np.all(np.isfinite(p)) or p.min() < 0 or np.abs(p.sum(1) - 1).max() > 1e-5:
            raise ValueError("policy: expected non-negative rows summing to one")
    else:
        raise ValueError(
            f"policy: expected shape ({O},) or ({O}, {A}) for this system, got {p.shape}"
        )
    with np.errstate(divide="ignore"):
        return jnp.asarray(np.log(p), jnp.float32)


def _policy_table(system, policy) -> jax.Array:
    """What a rollout draws actions from: ``[O]`` int32 actions for a deterministic policy
    (a table of actions, or 0/1 probability rows), else ``[O, A]`` log-probabilities.

    The two give the same actions for a deterministic policy (the draw of a one-hot row is its
    one action, whatever the key: every threshold of :func:`_action_thresholds` is 0 or
    2³¹, and a uniform word is below 2³¹); the table skips the draw.
    """
    log_p = policy_log_table(system, policy)
    p = np.asarray(policy)
    if p.ndim == 2 and np.all((p == 0) | (p == 1)):
        p = np.argmax(p, 1)
    if p.ndim == 1:
        return jnp.asarray(p, jnp.int32)
    return log_p


_KEEP = ("all", "observations", "metric")


#: The rotations of the Threefry-2x32 rounds (Salmon et al., SC 2011, Table 4), four rounds
#: each, alternating.
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 block function with 20 rounds (the hash of ``jax.random``'s default
    PRNG), written out round by round: two uint32 words per counter pair ``(x1, x2)`` under
    the key ``(k1, k2)``."""
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = ((x2 << np.uint32(r)) | (x2 >> np.uint32(32 - r))) ^ x1
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


def _random_words(rng_key, shape):
    """``jax.random.bits(rng_key, shape)`` (uint32), bit for bit, computed faster on CPU.

    For a threefry key (and ``jax_threefry_partitionable``, JAX's default) those bits are the
    xor of the two words of Threefry-2x32 under the key's data of the counters ``(0, i)``,
    ``i`` the flat index.  ``jax.random.bits`` runs the hash on CPU as a loop of 5
    iterations, each writing its arrays to memory; :func:`_threefry2x32` written out fuses
    into one pass, ≈ 10× faster.  Other keys use ``jax.random.bits`` itself.
    """
    size = math.prod(shape)
    if jnp.issubdtype(rng_key.dtype, jax.dtypes.prng_key):
        impl, data = str(jax.random.key_impl(rng_key)), jax.random.key_data(rng_key)
    else:  # a legacy uint32 key of the default implementation
        impl, data = jax.config.jax_default_prng_impl, rng_key
    if impl != "threefry2x32" or not jax.config.jax_threefry_partitionable or size >= 2**32:
        return jax.random.bits(rng_key, shape, jnp.uint32)
    count = lax.iota(jnp.uint32, size)
    y1, y2 = _threefry2x32(data[0], data[1], jnp.zeros_like(count), count)
    return (y1 ^ y2).reshape(shape)


#: A flip threshold that means "always" (see ``_flip_thresholds``).
_ALWAYS = np.uint32(2**32 - 1)


def _flip_thresholds(log_policy):
    """Integer thresholds ``t [O]`` uint32 of a two-action table of log-probabilities: an agent
    that sees o flips iff its uniform word ``u < t[o]`` or ``t[o] = _ALWAYS``, so with
    probability ``t[o] / 2³²``, ``p(flip | o)`` up to 2⁻³² (the rows are normalised as the
    categorical draw normalises them).  ``p = 1`` (whose ``2³² p`` does not fit 32 bits) maps
    to ``_ALWAYS``; no ``p < 1`` does (in float32, ``2³² p ≤ 2³² − 2⁸`` for those)."""
    p = jax.nn.softmax(log_policy.astype(jnp.float32), axis=-1)[..., 1]
    return jnp.where(p >= 1, _ALWAYS, (p * np.float32(2.0**32)).astype(jnp.uint32))


#: Tables up to this many entries are read by a tree of selects (``_lookup``), not a gather.
_SELECT_TREE_MAX = 64


def _lookup(values, index):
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


def _normal(rng_key, shape, dtype):
    """``jax.random.normal(rng_key, shape, dtype)``, bit for bit; float32 from the words of
    :func:`_random_words` by the same transform (a uniform on ``(−1, 1)`` from the top 23
    bits, ``√2 · erf⁻¹``), ≈ 2× faster; other types by ``jax.random.normal`` itself."""
    if jnp.dtype(dtype) != jnp.float32:
        return jax.random.normal(rng_key, shape, dtype)
    one = np.float32(1.0)
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    bits = (_random_words(rng_key, shape) >> np.uint32(9)) | np.uint32(0x3F800000)
    u = lax.bitcast_convert_type(bits, jnp.float32) - one
    u = jnp.maximum(lo, u * (one - lo) + lo)
    return np.float32(np.sqrt(2.0)) * lax.erf_inv(u)


#: The uniform words of a stochastic Vicsek draw keep their top 31 bits (``_action_thresholds``).
_DRAW_BITS = 31


def _action_thresholds(log_policy):
    """Integer thresholds ``t [O, A − 1]`` uint32 of a table of log-probabilities: the
    cumulative probabilities ``F(a | o) = Σ_{b ≤ a} p(b | o)`` (rows normalised as the
    categorical draw normalises them) times ``2³¹``, rounded down and at most ``2³¹``.  An
    agent that sees o and draws a uniform 31-bit integer u takes the action
    ``#{a : u ≥ t[o, a]}`` (:func:`_draw_actions`), so action a with probability
    ``(t[o, a] − t[o, a − 1]) / 2³¹`` = ``p(a | o)`` up to 2⁻³¹ and float32 rounding; an
    action of probability 0 adds nothing to the sum, so it is never taken."""
    p = jax.nn.softmax(log_policy.astype(jnp.float32), axis=-1)
    cum = jnp.minimum(jnp.cumsum(p, axis=-1)[..., :-1], np.float32(1.0))
    return (cum * np.float32(2.0**_DRAW_BITS)).astype(jnp.uint32)


def _draw_actions(thresholds, obs, words):
    """Inverse-CDF draw: ``#{a : u_n ≥ t[o_n, a]}`` ``[N]`` int32 for the observations
    ``obs [N]`` and uniform words ``[N]`` uint32 (their top ``_DRAW_BITS`` bits ``u_n``):
    one word per agent instead of the categorical draw's ``A`` Gumbel variates (a uniform
    word and two logarithms each)."""
    u = words >> np.uint32(32 - _DRAW_BITS)
    return jnp.sum(u[:, None] >= thresholds[obs], axis=-1, dtype=jnp.int32)


def _simulate_vicsek(rng_key, system, table, num_steps, initial, keep):
    """:func:`_simulate` for a :class:`VicsekSystem`: the same start and per-step keys (an
    action key and a noise key per step).

    A deterministic table steps exactly as ``system.transition`` and ``system.observe``
    do (its turns read by a select tree, :func:`_lookup`); a stochastic one draws one
    uniform word per agent and step from the action key (:func:`_random_words`) and
    inverts the table's cumulative probabilities (:func:`_action_thresholds`,
    :func:`_draw_actions`) instead of a categorical draw (the same distribution, another
    random stream).  The heading vectors of each state are computed once for its
    displacement, its observations and its order parameter.
    """
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0) if initial is None else initial
    turns = jnp.asarray(system.turns, state.headings.dtype)
    keep_obs = keep != "metric"
    stochastic = table.ndim == 2
    if stochastic:
        thresholds = _action_thresholds(table)
    else:
        turn_of_obs = turns[table]
    c, s = jnp.cos(state.headings), jnp.sin(state.headings)
    obs, overflow = system._observe(state.positions, c, s)

    def body(carry, key):
        state, obs, overflow = carry
        ka, kt = jax.random.split(key)
        if stochastic:
            actions = _draw_actions(thresholds, obs, _random_words(ka, obs.shape))
            turn = _lookup(turns, actions)
        else:
            actions = _lookup(table, obs) if keep_obs else None
            turn = _lookup(turn_of_obs, obs)
        state, (c, s) = system._move(kt, state, turn)
        new_obs, flag = system._observe(state.positions, c, s)
        out = (
            state if keep == "all" else None,
            new_obs if keep_obs else None,
            actions if keep_obs else None,
            _order(c, s),
        )
        return (state, new_obs, overflow | flag), out

    (_, _, overflow), (states, obs_t, act_t, metric_t) = lax.scan(
        body, (state, obs, overflow), jax.random.split(krun, num_steps)
    )

    def prepend(first, rest):
        return jnp.concatenate([first[None], rest], 0)

    return SwarmTrajectory(
        jax.tree.map(prepend, state, states) if keep == "all" else None,
        prepend(obs, obs_t) if keep_obs else None,
        act_t,
        prepend(_order(c, s), metric_t),
        overflow,
    )


def _simulate_ising(rng_key, system, table, num_steps, initial, keep):
    """:func:`_simulate` for an :class:`IsingSystem`: the same start and per-step keys, the
    same deterministic rollouts, and a cheaper draw for a stochastic table.

    The spins are carried in the narrow type of :func:`_ising_disagreements` (int8 for blocks
    up to 7), the disagreements of each state are computed once for the next observations
    and the metric, and a stochastic table draws one uniform word per agent and step
    (``jax.random.bits`` of the step's action key, by :func:`_random_words`) compared with
    its flip threshold (:func:`_flip_thresholds`) instead of a categorical draw (two Gumbel
    variates and their logarithms per agent).  The actions have the same distribution given
    the observations (a different random stream than the categorical draw's).  What is
    returned is what :func:`_simulate` returns.
    """
    if system.num_actions != 2:
        raise ValueError(f"Ising spins keep or flip: expected 2 actions, got {system.num_actions}")
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0) if initial is None else initial
    state_dtype = state.dtype
    spins = state.astype(_ising_int(system.block))
    d = _ising_disagreements(spins, system.block)
    keep_obs = keep != "metric"
    stochastic = table.ndim == 2
    thresholds = _flip_thresholds(table) if stochastic else None

    exact_float = system.num_agents * system.num_neighbours < 2**24
    energy_dtype = jax.dtypes.canonicalize_dtype(jnp.int64)  # a sum of int32 (ising_energy)

    def energy(d):
        if exact_float:  # every partial sum an integer below 2^24: exact, and 4x faster on CPU
            return jnp.sum(d.astype(jnp.float32), axis=(-2, -1)).astype(energy_dtype)
        return jnp.sum(d.astype(energy_dtype), axis=(-2, -1))

    def body(carry, key):
        spins, d = carry
        if stochastic:
            ka, _ = jax.random.split(key)
            t = _lookup(thresholds, d)
            u = _random_words(ka, spins.shape)
            flip = (u < t) | (t == _ALWAYS)
        else:
            flip = _lookup(table != 0, d)
        spins = jnp.where(flip, -spins, spins)
        d = _ising_disagreements(spins, system.block)
        out = (
            spins.astype(state_dtype) if keep == "all" else None,
            d.astype(jnp.int32).reshape(-1) if keep_obs else None,
            flip.astype(jnp.int32).reshape(-1) if keep_obs else None,
            energy(d),
        )
        return (spins, d), out

    _, (states, obs_t, act_t, metric_t) = lax.scan(
        body, (spins, d), jax.random.split(krun, num_steps)
    )

    def prepend(first, rest):
        return jnp.concatenate([first[None], rest], 0)

    return SwarmTrajectory(
        prepend(state, states) if keep == "all" else None,
        prepend(d.astype(jnp.int32).reshape(-1), obs_t) if keep_obs else None,
        act_t,
        prepend(energy(d), metric_t),
        jnp.asarray(False),
    )


def _simulate(rng_key, system, log_policy, num_steps, initial, keep="all"):
    if isinstance(system, IsingSystem):
        return _simulate_ising(rng_key, system, log_policy, num_steps, initial, keep)
    return _simulate_vicsek(rng_key, system, log_policy, num_steps, initial, keep)


_simulate_one = jax.jit(_simulate, static_argnames=("system", "num_steps", "keep"))
#: Monte Carlo runs: one compiled program per (system, T, keep), whatever the policy values.
_simulate_many = jax.jit(
    jax.vmap(_simulate, in_axes=(0, None, None, None, None, None)),
    static_argnums=(1, 3, 5),
)
#: One rollout per policy table: the tables are an array argument, so a new set of policies of
#: the same kind and number reuses the compiled program.
_simulate_tables = jax.jit(
    jax.vmap(_simulate, in_axes=(0, None, 0, None, None, None)),
    static_argnums=(1, 3, 5),
)


def _check_keep(keep):
    if keep not in _KEEP:
        raise ValueError(f"keep: expected one of {_KEEP}, got {keep!r}")
    return keep


def check_overflow(trajectory: SwarmTrajectory, system) -> None:
    """Raise if any cell list overflowed in ``trajectory`` (a concrete result)."""
    if bool(np.any(np.asarray(trajectory.overflow))):
        raise ValueError(
            f"cell list overflow: the 3 x 3 cells around an agent held more than "
            f"cell_capacity={system.cell_capacity} agents, so neighbours would have been "
            "dropped; pass a larger cell_capacity (at most num_agents, which cannot "
            "overflow) to "
            "vicsek_system or neighbours='dense'"
        )


def _check_initial(system, initial):
    if initial is None:
        return None
    if isinstance(system, VicsekSystem):
        if not isinstance(initial, VicsekState):
            raise ValueError(f"initial: expected a VicsekState, got {type(initial).__name__}")
        pos, head = jnp.asarray(initial.positions), jnp.asarray(initial.headings)
        _check_shape("initial.positions", pos, (system.num_agents, 2))
        _check_shape("initial.headings", head, (system.num_agents,))
        for name, x in (("initial.positions", pos), ("initial.headings", head)):
            if not isinstance(x, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(x))):
                raise ValueError(f"{name}: expected finite values, got NaN or infinity")
        dtype = jnp.result_type(float)  # float64 when jax_enable_x64, like system.init
        # into the box: a step wraps positions by one box at most (_wrap_positions)
        return VicsekState(jnp.mod(pos.astype(dtype), system.box), head.astype(dtype))
    spins = jnp.asarray(initial)
    _check_shape("initial", spins, (system.side, system.side))
    if not isinstance(spins, jax.core.Tracer):
        values = np.unique(np.asarray(spins))
        bad = values[np.abs(values) != 1][:5]
        if bad.size:
            raise ValueError(
                f"initial: expected spins of -1 and +1 only, got values {bad.tolist()}"
            )
    return spins.astype(jnp.int32)


def simulate(
    rng_key, system, policy, num_steps: int, *, initial=None, keep: str = "all"
) -> SwarmTrajectory:
    """Roll a swarm out for ``num_steps`` under a shared reactive policy table.

    Args:
      rng_key: a JAX PRNG key (may be traced: ``jax.vmap`` over keys for Monte Carlo runs).
      system: a :class:`VicsekSystem` or :class:`IsingSystem`.
      policy: ``[O]`` action indices or ``[O, A]`` action probabilities.
      num_steps: T ≥ 1.
      initial: optional start state (default: ``system.init``, uniform/random).
      keep: what to return besides the metric: ``"all"``, ``"observations"`` (observations
        and actions, ``states`` None) or ``"metric"`` (``states``, ``observations`` and
        ``actions`` None: long runs of big swarms).

    Returns:
      a :class:`SwarmTrajectory`.  When the result is concrete, a cell-list overflow raises a
      ``ValueError``; under a caller's ``vmap`` check ``trajectory.overflow`` with
      :func:`check_overflow` (or use :func:`simulate_runs`).

    Example:
      >>> import jax
      >>> s = ising_system(10)
      >>> simulate(jax.random.key(1), s, ising_expert(s), 5).metric_t.shape
      (6,)
    """
    _check_system(system)
    log_policy = _policy_table(system, policy)
    num_steps = _int("num_steps", num_steps, 1)
    keep = _check_keep(keep)
    traj = _simulate_one(
        rng_key, system, log_policy, num_steps, _check_initial(system, initial), keep
    )
    if not isinstance(traj.overflow, jax.core.Tracer):
        check_overflow(traj, system)
    return traj


def simulate_runs(
    rng_key, system, policy, num_steps: int, num_runs: int, *, keep: str = "metric"
) -> SwarmTrajectory:
    """``num_runs`` independent rollouts (``vmap`` over keys); leading axis ``num_runs``."""
    _check_system(system)
    log_policy = _policy_table(system, policy)
    num_steps = _int("num_steps", num_steps, 1)
    num_runs = _int("num_runs", num_runs, 1)
    keys = jax.random.split(rng_key, num_runs)
    traj = _simulate_many(keys, system, log_policy, num_steps, None, _check_keep(keep))
    check_overflow(traj, system)
    return traj


def _policy_tables(system, policies) -> jax.Array:
    """Validate ``J`` policy tables and stack what their rollouts draw from: ``[J, O]`` actions
    when every one is deterministic, else ``[J, O, A]`` log-probabilities for all."""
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
            tables.append(_policy_table(system, policy))
        except ValueError as err:
            raise ValueError(f"policies[{j}]: {err}") from err
    if any(t.ndim == 2 for t in tables):  # mixed kinds: one-hot rows draw their one action
        tables = [policy_log_table(system, p) for p in rows]
    return jnp.stack(tables)


def simulate_policies(
    rng_key, system, policies, num_steps: int, *, keep: str = "metric"
) -> SwarmTrajectory:
    """One rollout per policy table, all ``J`` in one ``vmap``; leading axis ``J``.

    Args:
      rng_key: a JAX PRNG key; rollout j uses ``jax.random.split(rng_key, J)[j]``.
      system: a :class:`VicsekSystem` or :class:`IsingSystem`.
      policies: a stack ``[J, O]`` of action tables or ``[J, O, A]`` of probability tables, or
        a list of ``J`` tables of either kind (mixed kinds run as probability tables: a
        deterministic table's one-hot rows draw its actions whatever the key).
      num_steps: T ≥ 1.
      keep: as for :func:`simulate` (default ``"metric"``).

    Returns:
      a :class:`SwarmTrajectory` whose row j is what
      ``simulate(jax.random.split(rng_key, J)[j], system, policies[j], num_steps, keep=keep)``
      returns.  A cell-list overflow in any rollout raises a ``ValueError``.

    Example:
      >>> import jax
      >>> s = vicsek_system(40)
      >>> traj = simulate_policies(jax.random.key(0), s, [vicsek_expert(s), random_policy(s)], 5)
      >>> traj.metric_t.shape
      (2, 6)
    """
    _check_system(system)
    tables = _policy_tables(system, policies)
    num_steps = _int("num_steps", num_steps, 1)
    keys = jax.random.split(rng_key, tables.shape[0])
    traj = _simulate_tables(keys, system, tables, num_steps, None, _check_keep(keep))
    check_overflow(traj, system)
    return traj
