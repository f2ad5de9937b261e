"""Neighbour search on a periodic square: all pairs within a radius, for any values.

Knows no swarm system: a box side, a radius, positions ``[N, 2]`` in ``[0, box)`` and values
``[N, V]`` in; the sums ``Σ_{m: ‖x_m − x_n‖ ≤ ρ} values_m`` ``[N, V]`` (n itself included) in
minimum-image distance out.

**Dense** (:func:`dense_sums`): the ``[N, N]`` relation from ``min(|Δ|, box − |Δ|)`` per axis
(the minimum image without a division, :func:`fold`) times the values, one matrix product;
its pairs are the oracle's (:func:`dense_within`, pairwise minimum-image distances by
:func:`min_image`).

**Cell lists** (:func:`cell_sums`): the box is cut into ``M × M`` cells of side ``≥ ρ``
(:func:`num_cells`, with a small margin against float32 rounding at cell borders) and the
agents are sorted by cell (one sort of packed ``cell · N + agent`` integer keys per step,
:func:`sort_packed`).  In that order, with a ghost copy of the last column before each row
and of the first after it, the cells ``(i', j−1), (i', j), (i', j+1)`` of a row are
consecutive, so the candidates of a *block* of 16 consecutive agents are three ranges of the
order (one when the block spans a whole row).  Each block is compared with its ranges 16
candidates at a time, a dense 16 × 16 distance test with contiguous reads only; the (block,
chunk) items form one flat list, so the cost follows the candidates actually present (a dense
cluster costs where it is, not everywhere) and nothing is padded to a capacity.  The static
capacity ``K`` bounds the agents in the 3 × 3 cells around any agent: more raises the
overflow flag returned beside the sums.  :func:`cell_mask` and :func:`dense_mask` return the
relation itself as an ``[N, N]`` matrix (tests, small swarms).

:func:`box_sum` is the periodic moving sum of a grid along one axis (the Ising
neighbourhoods' fallback for wide blocks).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "box_sum",
    "cell_mask",
    "cell_sums",
    "dense_mask",
    "dense_sums",
    "dense_within",
    "fold",
    "min_image",
    "num_cells",
    "sort_packed",
]

#: Cells are at least ``radius * (1 + _CELL_MARGIN)`` wide, so float32 rounding at a cell border
#: cannot move a neighbour two cells away.
_CELL_MARGIN = 1e-3
#: The cell lists compare blocks of ``_BLOCK`` consecutive agents (in cell order) with
#: ``_CHUNK`` consecutive candidates at a time, ``_BATCH`` such items per loop step (see
#: ``_cell_layout`` and :func:`cell_sums`).
_BLOCK = 16
_CHUNK = 16
_BATCH = 256
#: The extended column of an unused slot / a padding agent: never within ±1 of a real one.
_NO_COL = -4


def min_image(box, pi, pj):
    """The minimum-image difference ``pj − pi`` on a periodic square of side ``box``."""
    d = pj - pi
    return d - box * jnp.round(d / box)


def fold(box, d):
    """The minimum-image distance ``|d − box · round(d / box)|`` of a difference ``|d| ≤ box``
    without its division: ``min(|d|, box − |d|)``, the same value (both subtractions are
    exact) except within rounding of ``|d| = box / 2``, where the distance is ``≈ box/2 ≥ ρ``."""
    a = jnp.abs(d)
    return jnp.minimum(a, box - a)


def dense_within(box, radius, positions):
    """The neighbour relation ``[N, N]`` bool from minimum-image distances (the oracle):
    ``‖min_image(x_n, x_m)‖ ≤ ρ``, the diagonal included."""
    d = min_image(box, positions[:, None, :], positions[None, :, :])
    return jnp.sum(d * d, -1) <= radius * radius


def dense_sums(box, radius, positions, values):
    """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} values_m`` ``[N, V]`` by all pairs: the relation of
    :func:`dense_within` (the same pairs, up to rounding at ``|d| = box/2``, by
    :func:`fold` on the positions reduced into the box) times ``values``.

    The reads are kept out of the ``[N, N]`` loop (XLA would otherwise fuse the heading
    vectors' sines and cosines, or the positions' update, into it and repeat them per pair:
    ≈ 7× slower under ``vmap`` at N = 200), and the product is a matrix product (a fused
    select-and-sum over the pairs does not vectorise on CPU: ≈ 20× slower)."""
    p = jnp.mod(positions, box)  # a no-op inside the box; |difference| <= box after it
    x, y, values = lax.optimization_barrier((p[:, 0], p[:, 1], values))
    dx = fold(box, x[None, :] - x[:, None])
    dy = fold(box, y[None, :] - y[:, None])
    within = dx * dx + dy * dy <= radius * radius
    return within.astype(values.dtype) @ values


def sort_packed(key, num_keys):
    """The permutation sorting ``key`` (ints in ``0..num_keys−1``, ``[N]``), int32 ``[N]``.

    One single-operand sort of packed ``key · N + index`` integers when they fit 32 bits (or
    64 under x64): XLA's CPU sort is several times faster on one integer operand than on a
    key-value pair (``argsort``).  Equal keys keep their index order.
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
    order = sort_packed(cell, M * M)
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
    """``min_image`` of a difference ``|d| ≤ box`` without its division: the same value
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


def cell_sums(box, radius, M, K, positions, values):
    """``Σ_{m: ‖x_m − x_n‖ ≤ ρ} values_m`` for every agent n ``[N, V]`` and the overflow flag,
    with ``M ≥ 3`` cells per side (:func:`num_cells`) and the capacity ``K`` (both static;
    ``ρ < box / 3``).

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


#: :func:`dense_within`, compiled once per (box, radius): ``dense_mask(box, radius, positions)``.
dense_mask = jax.jit(dense_within, static_argnums=(0, 1))


@partial(jax.jit, static_argnums=(0, 1, 2, 3))
def cell_mask(box, radius, M, K, positions):
    """The neighbour relation from the items of :func:`cell_sums` (the same pairs), ``[N, N]``
    bool, and the overflow flag (``M`` cells per side, capacity ``K``, both static)."""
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


def num_cells(num_agents, box, radius):
    """Cells per side of the cell lists: as many as fit with side ``≥ ρ (1 + margin)``, a few
    fewer for large swarms so that ``cell · N + agent`` still packs into a 32-bit sort key (at
    most ~23 % more area per cell; at N = 10⁵ and density 200: 207 instead of 223 per side).
    Fewer than 3 means no cell list is possible."""
    M = int(math.floor(box / (radius * (1.0 + _CELL_MARGIN))))
    fit = math.isqrt(2**32 // num_agents)
    return fit if M > fit >= max(3, 0.9 * M) else M


def box_sum(x, width, axis):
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
