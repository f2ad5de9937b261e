"""What every plotting function of :mod:`behaviorzoo.plots` shares: the Agg backend, new axes,
argument checks, and the geometry of a grid of states.

matplotlib is imported on first use, never when the module is imported.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "add_colorbar",
    "as_matrix",
    "grid_marker_size",
    "grid_spacing",
    "is_inference_data",
    "new_axes",
    "pyplot",
]


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (imported on first use; a
    backend the user chose before is kept)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def new_axes(ax=None, *, polar: bool = False, figsize=(6.0, 5.0)):
    """``ax`` itself, or the axes of a new figure (polar with ``polar``).

    A given ``ax`` must be polar exactly when ``polar`` is asked for: a polar picture drawn
    on Cartesian axes (or the reverse) would be silently wrong.
    """
    if ax is None:
        fig = pyplot().figure(figsize=figsize)
        return fig.add_subplot(projection="polar" if polar else None)
    if not hasattr(ax, "figure") or not hasattr(ax, "plot"):
        raise ValueError(f"ax: expected matplotlib axes or None, got {type(ax).__name__}")
    is_polar = getattr(ax, "name", "") == "polar"
    if is_polar != polar:
        want = "polar" if polar else "Cartesian"
        got = "polar" if is_polar else "Cartesian"
        raise ValueError(f"ax: expected {want} axes, got {got} axes")
    return ax


def add_colorbar(ax, mappable, label: str):
    """A colour bar beside ``ax`` for ``mappable``, its axis labelled ``label`` (with units)."""
    bar = ax.figure.colorbar(mappable, ax=ax, shrink=0.85)
    bar.set_label(label)
    return bar


def is_inference_data(data) -> bool:
    """Whether ``data`` looks like an ``arviz.InferenceData`` (duck-typed: ArviZ is imported by
    :mod:`behaviorzoo.inference.diagnostics` only)."""
    return hasattr(data, "posterior") and callable(getattr(data, "groups", None))


def as_matrix(name: str, value, *, ndim: int, what: str) -> np.ndarray:
    """``value`` as a finite float array of ``ndim`` dimensions, else a ``ValueError`` naming
    ``name``, ``what`` was expected, and what came."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}: expected {what}, got an object of type {type(value).__name__}"
        ) from None
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected {what}, got an array of shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: expected {what}, got an empty array of shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got NaN or infinity")
    return arr


def grid_spacing(coords: np.ndarray) -> float:
    """The smallest distance between distinct x (or y) coordinates of a grid (1 if none)."""
    gaps = [np.diff(np.unique(coords[:, d])) for d in range(coords.shape[1])]
    gaps = [g[g > 1e-12] for g in gaps if g.size]
    positive = [float(g.min()) for g in gaps if g.size]
    return min(positive) if positive else 1.0


def grid_marker_size(ax, coords: np.ndarray, spacing: float) -> float:
    """Marker area (points²) of a square that fills one grid cell of ``spacing`` on ``ax``,
    from the axes' size on its figure and the coordinate span (a guess before layout)."""
    fig = ax.figure
    width_in = fig.get_figwidth() * ax.get_position().width
    cells = max(
        float(np.ptp(coords[:, 0])) / spacing + 1.0, float(np.ptp(coords[:, 1])) / spacing + 1.0
    )
    return (0.92 * 72.0 * width_in / cells) ** 2
