"""The two swarms of Part III (Šošić et al., AAMAS 2017): a Vicsek flock and an Ising grid.

A swarm is a *system*: a frozen (hashable, so it can be a static ``jit`` argument) description
with the pure functions an agent-based simulation needs (MODELS.md, Part III, "swarMDP")::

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
``x_n ← x_n + v (cos θ_n, sin θ_n)`` (mod box).  Metric: ``ω = ‖Σ_n v_n‖ / (N v)``.

The neighbour sums use cell lists: the box is cut into ``M × M`` cells of side ``≥ ρ`` (with a
small margin against float32 rounding at cell borders) and the agents are sorted by cell (one
sort of packed ``cell · N + agent`` integer keys per step).  In that order the cells
``(i', j−1), (i', j), (i', j+1)`` of a row are consecutive, so the 3 × 3 cells around an agent
are three runs of the sorted order (two pieces each across the seam); the agent checks those
``need`` candidates, at most the static ``cell_capacity``: an agent with more raises the
overflow flag, and the public wrappers turn it into an error (an agent is never silently
dropped).  There is no per-cell padding: agents are processed in blocks sorted by ``need``,
each block for as many chunks of 16 candidates as its own largest ``need``, so the cost
follows the candidates actually present (a dense cluster costs where it is, not everywhere).
The dense ``O(N²)`` path (``neighbours="dense"``) is the test oracle; ``"auto"`` uses it up to
1024 agents (the cell lists are faster from N = 200 on, but summing in another order changes
the last bits of the heading sums, and the small-swarm experiments were made with the dense
path).

**Ising** (:func:`ising_system`): a periodic ``side × side`` grid of spins ±1; agent n's
neighbours are the other 24 cells of the 5 × 5 block around it; the observation is the number
of disagreeing neighbours ``d_n = (24 − s_n S_n) / 2`` (0…24), ``S_n`` the neighbours' spin sum
(box sums by separable cumulative sums); actions keep (0) or flip (1), applied synchronously.
Metric: the global energy ``E = Σ_n d_n`` (= the Hamiltonian ``−Σ_{pairs} s_i s_j`` + 12 N, so
the ground state has E = 0).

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
    "simulate_runs",
    "vicsek_expert",
    "vicsek_system",
]

#: Cells are at least ``radius * (1 + _CELL_MARGIN)`` wide, so float32 rounding at a cell border
#: cannot move a neighbour two cells away.
_CELL_MARGIN = 1e-3
#: ``neighbours="auto"`` uses the dense path up to this many agents (see the module docstring).
_AUTO_DENSE_MAX = 1024
#: The cell lists read each agent's candidates this many slots at a time, for blocks of this
#: many agents (see ``_cell_sums``).
_CHUNK = 16
_BLOCK = 512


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
    return jnp.arctan2(jnp.sin(x), jnp.cos(x))


def _min_image(box, pi, pj):
    d = pj - pi
    return d - box * jnp.round(d / box)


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
        vec = jnp.stack([jnp.cos(headings), jnp.sin(headings)], -1)
        if self.neighbours == "dense":
            within = _dense_within(self.box, self.radius, positions)
            return within.astype(vec.dtype) @ vec, jnp.asarray(False)
        return _cell_sums(self.box, self.radius, self.num_cells, self.cell_capacity, positions, vec)

    def observe(self, state: VicsekState):
        """Misalignment bins ``[N]`` int32 and the overflow flag."""
        sums, overflow = self.heading_sums(state.positions, state.headings)
        c, s = jnp.cos(state.headings), jnp.sin(state.headings)
        # rotate the summed vector by −θ_n: its angle is the misalignment
        along = sums[:, 0] * c + sums[:, 1] * s
        across = -sums[:, 0] * s + sums[:, 1] * c
        delta = jnp.arctan2(across, along)
        bins = jnp.round(delta / self.bin_width).astype(jnp.int32) % self.num_observations
        return bins, overflow

    def transition(self, rng_key, state: VicsekState, actions) -> VicsekState:
        noise = jnp.deg2rad(self.noise_deg) * jax.random.normal(rng_key, (self.num_agents,))
        turns = jnp.asarray(self.turns, state.headings.dtype)
        head = _wrap_angle(state.headings + turns[actions] + noise)
        step = self.speed * jnp.stack([jnp.cos(head), jnp.sin(head)], -1)
        return VicsekState(jnp.mod(state.positions + step, self.box), head)

    def metric(self, state: VicsekState):
        return order_parameter(state.headings)


def _dense_within(box, radius, positions):
    d = _min_image(box, positions[:, None, :], positions[None, :, :])
    return jnp.sum(d * d, -1) <= radius * radius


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


def _cell_runs(box, M, positions):
    """Sort agents by cell and find, for each sorted agent, the runs of the sorted order it scans.

    Cells are numbered row-major, ``c = i·M + j``; agent k in cell (i, j) scans, for each row
    ``i' ∈ {i−1, i, i+1}`` (mod M), the cells ``(i', j−1), (i', j), (i', j+1)``: one
    contiguous run of the sorted order, or two pieces across the seam ``j = 0`` / ``j = M−1``.
    Returns ``order [N]`` (sorted slot → agent) and ``(lo1, len1, lo2, len2)``, each ``[N, 3]``
    (per sorted agent and row: start and length of the two pieces; ``len2 = 0`` off the seam).
    """
    N = positions.shape[0]
    ij = jnp.floor(positions / (box / M)).astype(jnp.int32) % M  # mod: x == box after rounding
    cell = ij[:, 0] * M + ij[:, 1]
    order = _sort_packed(cell, M * M)
    sorted_cell = cell[order]
    slot = jnp.arange(N, dtype=jnp.int32)
    # first and one-past-last sorted slot of every cell (empty: N and 0, so that min/max over
    # a run of cells ignores them and an empty run has a negative length)
    first = jnp.full(M * M, N, jnp.int32).at[sorted_cell].min(slot).reshape(M, M)
    last = jnp.zeros(M * M, jnp.int32).at[sorted_cell].max(slot + 1).reshape(M, M)
    col = jnp.arange(M)[None, :]
    seam_lo, seam_hi = col == 0, col == M - 1
    runs = []
    for a in (-1, 0, 1):
        f, e = jnp.roll(first, -a, 0), jnp.roll(last, -a, 0)  # [i, :] = row i + a
        fm, f0, fp = jnp.roll(f, 1, 1), f, jnp.roll(f, -1, 1)  # columns j − 1, j, j + 1
        em, e0, ep = jnp.roll(e, 1, 1), e, jnp.roll(e, -1, 1)
        lo1 = jnp.where(seam_lo, fm, jnp.minimum(jnp.minimum(fm, f0), jnp.where(seam_hi, N, fp)))
        hi1 = jnp.where(seam_lo, em, jnp.maximum(jnp.maximum(em, e0), jnp.where(seam_hi, 0, ep)))
        lo2 = jnp.where(seam_lo, jnp.minimum(f0, fp), jnp.where(seam_hi, fp, N))
        hi2 = jnp.where(seam_lo, jnp.maximum(e0, ep), jnp.where(seam_hi, ep, 0))
        runs.append(jnp.stack([lo1, jnp.maximum(hi1 - lo1, 0), lo2, jnp.maximum(hi2 - lo2, 0)]))
    runs = jnp.stack(runs, -1).reshape(4, M * M, 3).transpose(1, 0, 2)[sorted_cell]  # [N, 4, 3]
    return order, tuple(runs[:, i] for i in range(4))


def _window(runs, w):
    """Sorted slots ``[N, 3, len(w)]`` at offsets ``w`` into each agent's runs (0 past the
    end) and their validity."""
    lo1, len1, lo2, len2 = (r[..., None] for r in runs)
    valid = w < len1 + len2
    return jnp.where(valid, jnp.where(w < len1, lo1 + w, lo2 + (w - len1)), 0), valid


def _add_tuples(a, b):
    return tuple(x + y for x, y in zip(a, b, strict=True))


def _cell_sums(box, radius, M, K, positions, values):
    """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} values_m`` for every agent n ``[N, V]`` and the overflow flag.

    Each agent's candidates are its six pieces of runs (three rows, two pieces at the seam)
    read as one list of ``need ≤ K`` slots.  Agents are processed in blocks of ``_BLOCK``,
    sorted by ``need`` (largest first), ``_CHUNK`` slots at a time, each block only for as many
    chunks as its own largest ``need``: the cost follows the candidates actually present
    (dense clusters cost only where they are), not the capacity ``K`` everywhere.
    """
    N = positions.shape[0]
    order, (lo1, len1, lo2, len2) = _cell_runs(box, M, positions)
    lens = jnp.concatenate([len1, len2], -1)  # [N, 6] pieces
    cum = jnp.cumsum(lens, -1) - lens  # offset of each piece in the agent's list
    base = jnp.concatenate([lo1, lo2], -1) - cum  # slot = base_p + offset within piece p
    need = jnp.sum(lens, -1)
    overflow = jnp.max(need) > K
    need = jnp.minimum(need, K)
    # processing order: by need, largest first, padded to whole blocks
    B = min(_BLOCK, N)
    num_blocks = -(-N // B)
    pad = num_blocks * B - N
    rank = _sort_packed(K - need, K + 1)
    proc = jnp.concatenate([rank, jnp.zeros(pad, jnp.int32)])
    q_need = jnp.concatenate([need[rank], jnp.zeros(pad, need.dtype)])
    q_cum, q_base = cum[proc], base[proc]
    p, v = positions[order], values[order]
    px, py = p[:, 0], p[:, 1]
    cols = tuple(v[:, i] for i in range(v.shape[1]))
    own_x, own_y = px[proc], py[proc]
    width = min(_CHUNK, K)
    chunks = (q_need[::B] + width - 1) // width  # per block: its first agent needs the most
    offsets = jnp.arange(width, dtype=jnp.int32)

    def block(b, c, acc):
        s = b * B
        sl = partial(lax.dynamic_slice_in_dim, start_index=s, slice_size=B)
        w = c * width + offsets
        qc, qb = sl(q_cum), sl(q_base)
        slot = w + qb[:, :1]
        for piece in range(1, 6):
            slot = jnp.where(w >= qc[:, piece : piece + 1], w + qb[:, piece : piece + 1], slot)
        valid = w < sl(q_need)[:, None]
        slot = jnp.where(valid, slot, 0)
        dx = _min_image(box, sl(own_x)[:, None], px[slot])
        dy = _min_image(box, sl(own_y)[:, None], py[slot])
        within = valid & (dx * dx + dy * dy <= radius * radius)
        terms = tuple(jnp.where(within, x[slot], 0) for x in cols)
        zeros = tuple(jnp.zeros((), x.dtype) for x in cols)
        # one variadic reduction: separate sums of the columns fuse badly on XLA:CPU (~8x)
        sums = lax.reduce(terms, zeros, _add_tuples, (1,))
        return tuple(
            lax.dynamic_update_slice_in_dim(a, sl(a) + t, s, 0)
            for a, t in zip(acc, sums, strict=True)
        )

    def chunk(state):
        c, acc = state
        acc = lax.fori_loop(0, jnp.sum(chunks > c), lambda b, a: block(b, c, a), acc)
        return c + 1, acc

    acc = tuple(jnp.zeros(num_blocks * B, x.dtype) for x in cols)
    _, acc = lax.while_loop(lambda s: jnp.any(chunks > s[0]), chunk, (jnp.int32(0), acc))
    sums = jnp.stack([a[:N] for a in acc], -1)
    return jnp.zeros_like(sums).at[order[rank]].set(sums), overflow


def neighbour_mask(system: VicsekSystem, positions, *, method: str | None = None):
    """The neighbourhood relation as a dense ``[N, N]`` bool matrix, and the overflow flag.

    ``method`` is ``"dense"`` (pairwise minimum-image distances, the oracle) or ``"cells"``
    (the cell lists, scattered into a matrix); default: the system's own.  For tests and
    small swarms (the cell path holds ``[N, 3, cell_capacity]`` candidate slots).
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
    order, runs = _cell_runs(box, M, positions)
    slots, valid = _window(runs, jnp.arange(K, dtype=jnp.int32))  # each row's run is <= need
    overflow = jnp.max(jnp.sum(runs[1] + runs[3], -1)) > K
    p = positions[order]
    d = _min_image(box, p[:, None, None, :], p[slots])
    within = valid & (jnp.sum(d * d, -1) <= radius * radius)
    N = positions.shape[0]
    rows = jnp.broadcast_to(order[:, None, None], slots.shape)
    hits = jnp.zeros((N, N), jnp.int32).at[rows, order[slots]].add(within.astype(jnp.int32))
    return hits > 0, overflow


def order_parameter(headings):
    """``ω = ‖Σ_n (cos θ_n, sin θ_n)‖ / N`` over the last axis (speed cancels)."""
    return jnp.hypot(jnp.mean(jnp.cos(headings), -1), jnp.mean(jnp.sin(headings), -1))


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
    """A Vicsek swarm (MODELS.md Part III; the paper's sizes are the defaults).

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
        agents actually there, so a smaller value only caps the work per step.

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
        spins = spins.astype(jnp.int32)
        total = _box_sum(_box_sum(spins, self.block, 0), self.block, 1) - spins
        return (self.num_neighbours - spins * total) // 2

    def observe(self, spins):
        return self.disagreements(spins).reshape(-1), jnp.asarray(False)

    def transition(self, rng_key, spins, actions):
        del rng_key  # deterministic
        return spins * (1 - 2 * actions.reshape(spins.shape).astype(spins.dtype))

    def metric(self, spins):
        return ising_energy(self, spins)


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

    The two give the same actions for a deterministic policy (the categorical draw of a
    one-hot row is its one action, whatever the key); the table skips the ``O × A`` Gumbel
    draws per agent and step, the bulk of a step's cost for a large swarm.
    """
    log_p = policy_log_table(system, policy)
    p = np.asarray(policy)
    if p.ndim == 2 and np.all((p == 0) | (p == 1)):
        p = np.argmax(p, 1)
    if p.ndim == 1:
        return jnp.asarray(p, jnp.int32)
    return log_p


_KEEP = ("all", "observations", "metric")


def _simulate(rng_key, system, log_policy, num_steps, initial, keep="all"):
    k0, krun = jax.random.split(rng_key)
    state = system.init(k0) if initial is None else initial
    obs, overflow = system.observe(state)
    keep_obs = keep != "metric"

    def body(carry, key):
        state, obs, overflow = carry
        ka, kt = jax.random.split(key)
        if log_policy.ndim == 1:  # deterministic: the draw below would return the table
            actions = log_policy[obs]
        else:
            actions = jax.random.categorical(ka, log_policy[obs]).astype(jnp.int32)
        state = system.transition(kt, state, actions)
        new_obs, flag = system.observe(state)
        out = (
            state if keep == "all" else None,
            new_obs if keep_obs else None,
            actions if keep_obs else None,
            system.metric(state),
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
        prepend(system.metric(state), metric_t),
        overflow,
    )


_simulate_one = jax.jit(_simulate, static_argnames=("system", "num_steps", "keep"))
#: Monte Carlo runs: one compiled program per (system, T, keep), whatever the policy values.
_simulate_many = jax.jit(
    jax.vmap(_simulate, in_axes=(0, None, None, None, None, None)),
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
        dtype = jnp.result_type(float)  # float64 when jax_enable_x64, like system.init
        return VicsekState(pos.astype(dtype), head.astype(dtype))
    spins = jnp.asarray(initial)
    _check_shape("initial", spins, (system.side, system.side))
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
