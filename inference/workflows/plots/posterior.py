"""Pictures of a fitted posterior (Parts I and II): the predictive policy, the partition, the
co-clustering matrix, the subgoal posterior, and any per-state quantity.

Each function takes the ``arviz.InferenceData`` of :func:`behaviorzoo.inference.fit` or plain
arrays, draws on ``ax`` (a new figure when ``None``), labels its axes and colour bars, and
returns ``ax``.
"""

from __future__ import annotations

import numpy as np

from behaviorzoo.inference.numpyro.predict import (
    coclustering,
    predictive_policy,
    representative_partition,
)

from .base import (
    add_colorbar,
    as_matrix,
    grid_marker_size,
    grid_spacing,
    is_inference_data,
    new_axes,
    pyplot,
)

__all__ = [
    "mean_move",
    "plot_coclustering",
    "plot_num_tables",
    "plot_partition",
    "plot_policy",
    "plot_state_map",
    "plot_subgoals",
]


def _constant(idata, name):
    cd = getattr(idata, "constant_data", None)
    if cd is None or name not in cd:
        return None
    return np.asarray(cd[name].values)


def _check_coords(coords, num, what="states"):
    if coords is None:
        return None
    coords = as_matrix("coords", coords, ndim=2, what=f"coordinates [{num}, d] of the {what}")
    if coords.shape[0] != num:
        raise ValueError(
            f"coords: expected one row per {what[:-1]} ({num} rows), got shape {coords.shape}"
        )
    return coords


def _check_policy(name, policy):
    policy = as_matrix(name, policy, ndim=2, what="a policy [S, A] (rows sum to 1)")
    if np.any(policy < -1e-6) or not np.allclose(policy.sum(1), 1.0, atol=1e-3):
        raise ValueError(f"{name}: expected rows of probabilities that sum to 1, got {policy[:1]}")
    return policy


def mean_move(policy: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """The arrow of every state, ``Σ_a (π(a|s) − 1/A) E[x(s') − x(s) | s, a]`` ``[S, d]``: the
    mean displacement the policy produces through the known dynamics less the drift every
    action shares (walls pushing inwards), so a uniform policy draws no arrow."""
    A = policy.shape[1]
    return np.einsum("sa,sad->sd", policy - 1.0 / A, displacement)


def _is_lattice(coords: np.ndarray, spacing: float) -> bool:
    steps = (coords - coords.min(0)) / spacing
    return bool(np.allclose(steps, np.round(steps), atol=1e-6))


def _squares(ax, coords, values, *, cmap, spacing=None, **kw):
    """One filled square per grid cell, coloured by ``values``."""
    spacing = grid_spacing(coords) if spacing is None else spacing
    size = grid_marker_size(ax, coords, spacing)
    sc = ax.scatter(
        coords[:, 0], coords[:, 1], c=values, cmap=cmap, marker="s", s=size, linewidths=0, **kw
    )
    ax.set_aspect("equal")
    pad = 0.5 * spacing
    ax.set_xlim(coords[:, 0].min() - pad, coords[:, 0].max() + pad)
    ax.set_ylim(coords[:, 1].min() - pad, coords[:, 1].max() + pad)
    return sc


def plot_state_map(
    values,
    coords=None,
    *,
    label: str,
    cmap: str = "viridis",
    symmetric: bool = False,
    ax=None,
    title: str | None = None,
):
    """A per-state quantity ``values [S]``: coloured cells over a 2-D grid ``coords [S, 2]``
    (colour bar labelled ``label``, which should carry the unit), else bars over the states.
    ``symmetric`` centres the colour scale at 0 (signed quantities such as a reward)."""
    values = as_matrix("values", values, ndim=1, what="one value per state [S]")
    coords = _check_coords(coords, values.shape[0])
    ax = new_axes(ax)
    if coords is not None and coords.shape[1] == 2:
        lim = float(np.abs(values).max()) or 1.0
        kw = {"vmin": -lim, "vmax": lim} if symmetric else {}
        sc = _squares(ax, coords, values, cmap=cmap, **kw)
        add_colorbar(ax, sc, label)
        ax.set(xlabel="x", ylabel="y")
    else:
        x = np.arange(len(values)) if coords is None else coords[:, 0]
        ax.bar(x, values, color="0.35", width=0.8 * (grid_spacing(x[:, None]) if len(x) > 1 else 1))
        if symmetric:
            ax.axhline(0.0, color="k", lw=0.6)
        ax.set(xlabel="state" if coords is None else "x", ylabel=label)
    if title:
        ax.set_title(title)
    return ax


def plot_policy(
    policy,
    *,
    coords=None,
    displacement=None,
    expert=None,
    ax=None,
    title: str | None = "posterior predictive policy",
):
    """The policy ``π(a|s)`` of a fit (or an array ``[S, A]``), with the known expert's.

    Over a 2-D grid (``coords [S, 2]`` and ``displacement [S, A, 2]``, the mean move of every
    action; both read from the ``InferenceData`` when it holds them) one arrow per state,
    :func:`mean_move`, over the normalised entropy ``H(π(·|s)) / log A`` of the policy (0:
    one action, 1: uniform); ``expert [S, A]`` adds the expert's arrows in red.  Otherwise
    (a 1-D or coordinate-free MDP) grouped bars of ``π(a|s)`` per state, with the expert's
    probabilities as black ticks.
    """
    if is_inference_data(policy):
        idata = policy
        policy = predictive_policy(idata)
        coords = _constant(idata, "coords") if coords is None else coords
        if displacement is None:
            displacement = _constant(idata, "action_displacement")
    policy = _check_policy("policy", policy)
    S, A = policy.shape
    coords = _check_coords(coords, S)
    if expert is not None:
        expert = _check_policy("expert", expert)
        if expert.shape != policy.shape:
            raise ValueError(
                f"expert: expected a policy of the fit's shape {policy.shape}, got {expert.shape}"
            )
    arrows = coords is not None and coords.shape[1] == 2 and displacement is not None
    if arrows:
        displacement = as_matrix(
            "displacement", displacement, ndim=3, what="mean moves [S, A, 2] of the actions"
        )
        if displacement.shape != (S, A, 2):
            raise ValueError(f"displacement: expected shape {(S, A, 2)}, got {displacement.shape}")
    ax = new_axes(ax, figsize=(7.0, 5.5) if arrows else (9.0, 3.8))
    if arrows:
        _policy_arrows(ax, policy, coords, displacement, expert)
    else:
        _policy_bars(ax, policy, coords, expert)
    if title:
        ax.set_title(title)
    return ax


def _policy_arrows(ax, policy, coords, displacement, expert):
    A = policy.shape[1]
    entropy = -np.sum(policy * np.log(np.clip(policy, 1e-300, None)), -1) / np.log(max(A, 2))
    # a light background, so that black (posterior) and red (expert) arrows read on it
    sc = _squares(ax, coords, entropy, cmap="YlGnBu_r", vmin=0.0, vmax=1.0)
    add_colorbar(ax, sc, "normalised entropy H(π(·|s)) / log A (0 = one action, 1 = uniform)")
    spacing = grid_spacing(coords)
    moves = {"posterior predictive": (mean_move(policy, displacement), "black", 0.006)}
    if expert is not None:
        moves["expert"] = (mean_move(expert, displacement), "red", 0.003)
    longest = max(max(float(np.linalg.norm(m, axis=1).max()), 1e-12) for m, _, _ in moves.values())
    for name, (move, colour, width) in moves.items():
        ax.quiver(
            coords[:, 0],
            coords[:, 1],
            move[:, 0],
            move[:, 1],
            color=colour,
            angles="xy",
            scale_units="xy",
            scale=longest / (0.9 * spacing),
            width=width,
            pivot="middle",
            label=f"{name} mean move",
        )
    ax.set(xlabel="x", ylabel="y")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.08), ncol=2, fontsize=8, frameon=False)


def _policy_bars(ax, policy, coords, expert):
    S, A = policy.shape
    x = np.arange(S, dtype=float) if coords is None else coords[:, 0]
    step = grid_spacing(x[:, None]) if S > 1 else 1.0
    width = 0.8 * step / A
    colours = pyplot().get_cmap("tab10" if A <= 10 else "tab20")
    for a in range(A):
        offset = (a - (A - 1) / 2) * width
        ax.bar(x + offset, policy[:, a], width=width, color=colours(a % 20), label=f"action {a}")
        if expert is not None:
            ax.scatter(
                x + offset,
                expert[:, a],
                marker="_",
                s=max(30.0, 2000.0 * width / max(float(np.ptp(x)), step)),
                color="black",
                linewidths=1.5,
                zorder=3,
                label="expert" if a == 0 else None,
            )
    ax.set(xlabel="state" if coords is None else "x", ylabel="π(a | s)", ylim=(0, 1.02))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def _partition_layout(idata, z):
    """``(coords, kind)``: where the customers of a fit are drawn (states, data points, or
    the steps of the trajectories)."""
    M = len(z)
    coords = _constant(idata, "coords")
    cust, step_state = _constant(idata, "customer_index"), _constant(idata, "step_state")
    by_state = cust is not None and step_state is not None and np.array_equal(cust, step_state)
    if coords is not None and coords.shape[0] == M and (by_state or step_state is None):
        return coords, "states"
    points = _constant(idata, "customer_coords")
    if points is not None and points.shape[0] == M:
        return points, "points"
    mask = np.asarray(idata.observed_data["mask"].values).astype(bool)
    if int(mask.sum()) == M:
        return mask, "steps"
    if coords is not None and coords.shape[0] == M:
        return coords, "states"
    return None, "customers"


def _table_colours(z):
    """Table labels shuffled (fixed seed), so neighbouring tables get different colours."""
    z = np.asarray(z, dtype=int)
    return np.random.default_rng(0).permutation(max(int(z.max()) + 1, 1))[z] % 20


def _boundary_segments(coords, labels, spacing):
    """The cell edges between 4-neighbours of a grid whose ``labels`` differ."""
    steps = np.round((coords - coords.min(0)) / spacing).astype(int)
    index = {tuple(s): i for i, s in enumerate(steps)}
    half = 0.5 * spacing
    segments = []
    for i, (cx, cy) in enumerate(steps):
        for dx, dy in ((1, 0), (0, 1)):
            j = index.get((cx + dx, cy + dy))
            if j is None or labels[i] == labels[j]:
                continue
            mx, my = coords[i] + 0.5 * spacing * np.array([dx, dy])
            if dx:
                segments.append([(mx, my - half), (mx, my + half)])
            else:
                segments.append([(mx - half, my), (mx + half, my)])
    return segments


def plot_partition(partition, *, coords=None, truth=None, ax=None, title: str | None = None):
    """A partition of the customers (the best draw of a fit, :func:`representative_partition`,
    or labels ``[M]``), each table in its own colour.

    Customers with 2-D ``coords [M, 2]`` (grid states or data points) are drawn there; the
    steps of a fit whose customers are time steps as a trajectory × time image; others as
    table against customer.  ``truth [M]``, a known partition, is overlaid: black cell edges
    between neighbouring grid states of different true parts, rings coloured by the true part
    around data points, or a second row of dots.
    """
    kind = "customers"
    if is_inference_data(partition):
        idata = partition
        partition = representative_partition(idata)
        if coords is None:
            coords, kind = _partition_layout(idata, partition)
    z = as_matrix("partition", partition, ndim=1, what="table labels [M]").astype(int)
    M = len(z)
    if kind == "customers" and coords is not None:
        coords = _check_coords(coords, M, "customers")
        kind = "states" if _is_lattice(coords, grid_spacing(coords)) else "points"
    if truth is not None:
        truth = as_matrix("truth", truth, ndim=1, what=f"true labels [{M}]").astype(int)
        if len(truth) != M:
            raise ValueError(f"truth: expected {M} labels (one per customer), got {len(truth)}")
    colours = _table_colours(z)
    ax = new_axes(ax)
    if kind in ("states", "points") and coords.shape[1] == 2:
        if kind == "states":
            spacing = grid_spacing(coords)
            _squares(ax, coords, colours, cmap="tab20", vmin=0, vmax=19, spacing=spacing)
            if truth is not None:
                from matplotlib.collections import LineCollection

                edges = LineCollection(
                    _boundary_segments(coords, truth, spacing),
                    colors="black",
                    linewidths=2.0,
                    label="true partition boundary",
                )
                ax.add_collection(edges)
        else:
            ax.scatter(coords[:, 0], coords[:, 1], c=colours, cmap="tab20", vmin=0, vmax=19, s=14)
            if truth is not None:
                ring = pyplot().get_cmap("tab10")(truth % 10)
                ax.scatter(
                    coords[:, 0],
                    coords[:, 1],
                    s=60,
                    facecolors="none",
                    edgecolors=ring,
                    linewidths=1.0,
                    label="true part (ring colour)",
                )
            ax.set_aspect("equal")
        ax.set(xlabel="x", ylabel="y")
        if truth is not None:
            ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.08), fontsize=8, frameon=False)
    elif kind == "steps":
        mask = coords
        seg = np.full(mask.shape, np.nan)
        seg[mask] = colours
        ax.imshow(seg, aspect="auto", cmap="tab20", vmin=0, vmax=19, interpolation="nearest")
        ax.set(xlabel="time step", ylabel="trajectory")
    else:
        ax.scatter(np.arange(M), z, s=10, label="best draw")
        if truth is not None:
            ax.scatter(np.arange(M), truth, s=10, marker="x", color="black", label="true part")
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
        ax.set(xlabel="customer", ylabel="table")
    ax.set_title(title or f"partition: {len(np.unique(z))} tables")
    return ax


def plot_coclustering(matrix, *, order=None, ax=None, title: str | None = None):
    """The co-clustering matrix ``P(z_i = z_j | data)`` ``[M, M]`` of a fit (customers sorted
    by the tables of its best draw) or given; ``order`` permutes the customers."""
    if is_inference_data(matrix):
        idata = matrix
        matrix = coclustering(idata)
        if order is None:
            order = np.argsort(representative_partition(idata), kind="stable")
    co = as_matrix("matrix", matrix, ndim=2, what="a square matrix [M, M] of probabilities")
    if co.shape[0] != co.shape[1]:
        raise ValueError(f"matrix: expected a square matrix [M, M], got shape {co.shape}")
    if co.min() < -1e-9 or co.max() > 1 + 1e-9:
        raise ValueError(
            f"matrix: expected probabilities in [0, 1], got values in [{co.min()}, {co.max()}]"
        )
    if order is not None:
        order = np.asarray(order, dtype=int)
        if sorted(order.tolist()) != list(range(co.shape[0])):
            raise ValueError(f"order: expected a permutation of 0..{co.shape[0] - 1}")
        co = co[np.ix_(order, order)]
    ax = new_axes(ax)
    im = ax.imshow(co, cmap="Blues", vmin=0.0, vmax=1.0, interpolation="nearest")
    add_colorbar(ax, im, "posterior probability of sharing a table")
    sorted_by = " (sorted by the best draw's tables)" if order is not None else ""
    ax.set(xlabel=f"customer{sorted_by}", ylabel="customer")
    ax.set_title(title or "co-clustering P(z_i = z_j | data)")
    return ax


def _subgoal_mass(idata):
    pred = getattr(idata, "predictive", None)
    if pred is None or "subgoal_posterior" not in pred:
        raise ValueError("mass: the InferenceData has no subgoal posterior (not a subgoal model)")
    post = np.asarray(pred["subgoal_posterior"].values)
    cand = np.asarray(idata.constant_data["candidates"].values).astype(int)
    mass = np.zeros(pred["policy"].shape[0])
    np.add.at(mass, cand, post.mean(0))
    return mass


def plot_subgoals(mass, *, coords=None, true_subgoals=None, ax=None, title: str | None = None):
    """Posterior subgoal mass over the states: ``P(g)``, the customers' average of ``p(g |
    their table's data)`` (read from a fit's ``predictive`` group), or given ``[S]``.  Over a
    2-D grid as coloured cells, else bars; ``true_subgoals`` (state indices) as stars."""
    if is_inference_data(mass):
        idata = mass
        mass = _subgoal_mass(idata)
        coords = _constant(idata, "coords") if coords is None else coords
    mass = as_matrix("mass", mass, ndim=1, what="a subgoal mass per state [S]")
    if mass.min() < -1e-9:
        raise ValueError(f"mass: expected non-negative probabilities, got a minimum {mass.min()}")
    S = len(mass)
    coords = _check_coords(coords, S)
    goals = None
    if true_subgoals is not None:
        goals = np.atleast_1d(np.asarray(true_subgoals))
        if goals.ndim != 1 or not np.issubdtype(goals.dtype, np.integer):
            raise ValueError(f"true_subgoals: expected state indices, got {true_subgoals!r}")
        if goals.size and (goals.min() < 0 or goals.max() >= S):
            raise ValueError(f"true_subgoals: expected states in 0..{S - 1}, got {goals.tolist()}")
    ax = new_axes(ax)
    label = "posterior subgoal mass P(g) (probability)"
    if coords is not None and coords.shape[1] == 2:
        sc = _squares(ax, coords, mass, cmap="inferno", vmin=0.0)
        add_colorbar(ax, sc, label)
        if goals is not None:
            ax.scatter(
                coords[goals, 0],
                coords[goals, 1],
                marker="*",
                s=320,
                c="cyan",
                edgecolors="black",
                linewidths=1.0,
                label="true subgoal",
                zorder=3,
            )
        ax.set(xlabel="x", ylabel="y")
    else:
        x = np.arange(S) if coords is None else coords[:, 0]
        ax.bar(x, mass, color="0.35")
        if goals is not None:
            top = float(mass.max()) or 1.0
            ax.scatter(
                x[goals],
                np.full(goals.size, 1.05 * top),
                marker="*",
                s=200,
                c="red",
                edgecolors="black",
                label="true subgoal",
                zorder=3,
            )
        ax.set(xlabel="state" if coords is None else "x", ylabel=label)
    if goals is not None:
        ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.08), fontsize=8, frameon=False)
    ax.set_title(title or "subgoal posterior")
    return ax


def plot_num_tables(idata, *, ax=None, title: str | None = "posterior of the number of tables"):
    """Histogram of the number of occupied tables over all draws of a fit."""
    if not is_inference_data(idata) or "num_tables" not in idata.posterior:
        raise ValueError("idata: expected the InferenceData of a partition model (num_tables)")
    nt = np.asarray(idata.posterior["num_tables"].values).ravel()
    ax = new_axes(ax, figsize=(5.0, 4.0))
    ax.hist(nt, bins=np.arange(nt.min(), nt.max() + 2) - 0.5, color="0.4")
    ax.set(xlabel="number of tables", ylabel="draws")
    if title:
        ax.set_title(title)
    return ax
