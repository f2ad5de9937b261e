"""Pictures of collective behaviour (Parts III and IV): swarm snapshots and animations, agent
densities on the circle and their animation, and order-parameter curves with bands.

Each ``plot_*`` function draws on ``ax`` (a new figure when ``None``), labels its axes and
colour bars, and returns ``ax``; each ``animate_*`` function writes a GIF (Pillow) or, when
ffmpeg is installed, an MP4 and returns the path.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .base import add_colorbar, as_matrix, new_axes, pyplot

__all__ = [
    "animate_density",
    "animate_swarm",
    "closed_circle_curve",
    "plot_density",
    "plot_order_parameter",
    "plot_swarm",
]

TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- swarms


def _swarm_frames(swarm):
    """``("agents", positions [F, N, 2], headings [F, N])`` or ``("spins", spins [F, a, b])``
    from a swarm trajectory, a state, or a ``(positions, headings)`` pair."""
    states = getattr(swarm, "states", swarm)
    if hasattr(swarm, "metric_t") and states is None:
        raise ValueError(
            "swarm: the trajectory holds no states (simulate it with keep='all' to draw it)"
        )
    if isinstance(states, tuple) and not hasattr(states, "positions") and len(states) == 2:
        positions, headings = states
    elif hasattr(states, "positions") and hasattr(states, "headings"):
        positions, headings = states.positions, states.headings
    else:
        spins = np.asarray(states, dtype=float)
        if spins.ndim == 2:
            spins = spins[None]
        if spins.ndim != 3 or not np.all(np.isin(spins, (-1.0, 1.0))):
            raise ValueError(
                "swarm: expected a swarm trajectory, a state with positions and headings, a "
                f"(positions, headings) pair or spins of ±1, got {type(swarm).__name__}"
            )
        return "spins", spins, None
    positions = np.asarray(positions, dtype=float)
    headings = np.asarray(headings, dtype=float)
    if positions.ndim == 2:
        positions, headings = positions[None], headings[None]
    if positions.ndim != 3 or positions.shape[-1] != 2 or headings.shape != positions.shape[:2]:
        raise ValueError(
            "swarm: expected positions [T, N, 2] (or [N, 2]) and headings [T, N] (or [N]), got "
            f"shapes {positions.shape} and {headings.shape}"
        )
    return "agents", positions, headings


def _frame_index(t, num_frames):
    if not isinstance(t, int | np.integer) or not -num_frames <= t < num_frames:
        raise ValueError(f"t: expected a step in -{num_frames}..{num_frames - 1}, got {t!r}")
    return int(t) % num_frames


def _draw_agents(ax, positions, headings, box):
    quiver = ax.quiver(
        positions[:, 0],
        positions[:, 1],
        np.cos(headings),
        np.sin(headings),
        np.angle(np.exp(1j * headings)),
        cmap="twilight",
        clim=(-math.pi, math.pi),
        angles="xy",
        pivot="middle",
        width=0.006,
    )
    if box is not None:
        ax.set(xlim=(0.0, box), ylim=(0.0, box))
    ax.set_aspect("equal")
    ax.set(xlabel="x (box units)", ylabel="y (box units)")
    return quiver


def plot_swarm(swarm, *, t: int = -1, box: float | None = None, ax=None, title: str | None = None):
    """One snapshot of a swarm: agents as arrows along their headings (coloured by heading),
    or Ising spins as a black-and-white image.

    ``swarm`` is a :class:`~behaviorzoo.datasets.swarm.SwarmTrajectory` simulated with
    ``keep="all"`` (``t`` picks the step, default the last), one state (a
    :class:`~behaviorzoo.datasets.swarm.VicsekState` or spins ``[side, side]``), or a pair
    ``(positions [N, 2], headings [N])``; ``box`` is the side of the periodic square.
    """
    kind, first, headings = _swarm_frames(swarm)
    i = _frame_index(t, first.shape[0])
    ax = new_axes(ax)
    if kind == "agents":
        quiver = _draw_agents(ax, first[i], headings[i], box)
        add_colorbar(ax, quiver, "heading θ (rad)")
    else:
        im = ax.imshow(first[i], cmap="gray", vmin=-1, vmax=1, interpolation="nearest")
        add_colorbar(ax, im, "spin (−1 or +1)")
        ax.set(xlabel="column", ylabel="row")
    ax.set_title(title or f"swarm at step {i}")
    return ax


def _writer(path, fps):
    """``(path, writer)`` for an animation file: Pillow for ``.gif``, ffmpeg for ``.mp4``."""
    from matplotlib import animation

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        return path, animation.PillowWriter(fps=fps)
    if suffix == ".mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"path: {str(path)!r} asks for MP4, which needs ffmpeg; use .gif")
        return path, animation.FFMpegWriter(fps=fps)
    raise ValueError(f"path: expected a .gif or .mp4 file name, got {str(path)!r}")


def _save_animation(fig, update, num_frames, path, writer):
    from matplotlib import animation

    path.parent.mkdir(parents=True, exist_ok=True)
    anim = animation.FuncAnimation(fig, update, frames=num_frames, blit=False)
    try:
        anim.save(str(path), writer=writer)
    finally:
        pyplot().close(fig)
    return path


def _check_rate(fps, every):
    if not isinstance(fps, int | float) or not fps > 0:
        raise ValueError(f"fps: expected a positive number of frames per second, got {fps!r}")
    if not isinstance(every, int | np.integer) or every < 1:
        raise ValueError(f"every: expected a positive integer, got {every!r}")


def animate_swarm(
    swarm, path, *, box: float | None = None, fps: float = 10, every: int = 1, dpi: int = 72
):
    """Animate a swarm trajectory (as :func:`plot_swarm` draws each step, every ``every``-th
    step) and save it to ``path``: ``.gif`` (Pillow) or ``.mp4`` (needs ffmpeg).  Returns the
    path."""
    _check_rate(fps, every)
    path, writer = _writer(path, fps)
    kind, frames, headings = _swarm_frames(swarm)
    steps = np.arange(0, frames.shape[0], int(every))
    fig = pyplot().figure(figsize=(4.8, 4.2), dpi=dpi)
    ax = fig.add_subplot()
    if kind == "agents":
        artist = _draw_agents(ax, frames[0], headings[0], box)
        add_colorbar(ax, artist, "heading θ (rad)")
    else:
        artist = ax.imshow(frames[0], cmap="gray", vmin=-1, vmax=1, interpolation="nearest")
        add_colorbar(ax, artist, "spin (−1 or +1)")
        ax.set(xlabel="column", ylabel="row")

    def update(k):
        s = steps[k]
        if kind == "agents":
            artist.set_offsets(frames[s])
            h = headings[s]
            artist.set_UVC(np.cos(h), np.sin(h), np.angle(np.exp(1j * h)))
        else:
            artist.set_data(frames[s])
        ax.set_title(f"swarm at step {s}")
        return (artist,)

    return _save_animation(fig, update, len(steps), path, writer)


# --------------------------------------------------------------------------- densities


def closed_circle_curve(density: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell averages ``density [..., M]`` on ``[0, 2π)`` (cell ``k`` centred at ``2πk/M``)
    as a closed curve: angles ``[M + 1]`` from 0 to 2π and the values with the first cell
    repeated at the end, so nothing is cut at the 0/2π seam."""
    M = density.shape[-1]
    theta = np.arange(M + 1) * (TWO_PI / M)
    return theta, np.concatenate([density, density[..., :1]], axis=-1)


def _check_density(density, name="density"):
    p = np.asarray(density, dtype=float)
    if p.ndim not in (1, 2) or p.shape[-1] < 2:
        raise ValueError(
            f"{name}: expected cell averages [M] or [K, M] on the circle, got shape {p.shape}"
        )
    p = as_matrix(name, p, ndim=p.ndim, what="cell averages [M] or [K, M]")
    scale = float(np.abs(p).max()) or 1.0
    if p.min() < -1e-9 * scale:  # rounding of a non-negative solver may leave −1e-16
        raise ValueError(f"{name}: expected a non-negative density, got a minimum of {p.min():.3g}")
    return np.clip(p, 0.0, None)


def _angle_ticks(ax):
    ticks = np.arange(5) * (math.pi / 2)
    ax.set_xticks(ticks, ["0", "π/2", "π", "3π/2", "2π"])


def plot_density(
    density,
    *,
    labels=None,
    polar: bool = False,
    ax=None,
    title: str | None = "agent density on the circle",
):
    """Densities on the circle: ``density [M]`` or ``[K, M]`` (cell averages, cell ``k``
    centred at ``2πk/M``, as :mod:`behaviorzoo.inference.continuum` keeps them), each drawn
    as a closed curve (:func:`closed_circle_curve`).  ``polar`` draws the density as the
    radius around the circle (radial axis from 0, so no radius is negative); otherwise
    against the angle on ``[0, 2π]``.  ``labels`` names the ``K`` curves."""
    p = _check_density(density)
    rows = p[None] if p.ndim == 1 else p
    if labels is not None and len(labels) != len(rows):
        raise ValueError(f"labels: expected {len(rows)} names (one per curve), got {len(labels)}")
    ax = new_axes(ax, polar=polar)
    theta, closed = closed_circle_curve(rows)
    for k, r in enumerate(closed):
        ax.plot(theta, r, label=None if labels is None else str(labels[k]))
    top = float(rows.max()) * 1.1 or 1.0
    if polar:
        ax.set_rlim(0.0, top)
        ax.set_xlabel("angle x (rad)")
        ax.set_ylabel("density p(x) (1/rad)", labelpad=28)
    else:
        ax.set(xlim=(0.0, TWO_PI), ylim=(0.0, top))
        _angle_ticks(ax)
        ax.set(xlabel="angle x (rad)", ylabel="density p(x) (1/rad)")
    if labels is not None:
        ax.legend(loc="upper left", bbox_to_anchor=(1.05, 1.0), fontsize=8, frameon=False)
    if title:
        ax.set_title(title)
    return ax


def animate_density(
    density_t,
    path,
    *,
    times=None,
    polar: bool = False,
    fps: float = 10,
    every: int = 1,
    dpi: int = 72,
):
    """Animate densities on the circle ``density_t [T, M]`` (one frame per ``every``-th row,
    each a closed curve as in :func:`plot_density`; ``times [T]`` label the frames) and save
    to ``path`` (``.gif``, or ``.mp4`` with ffmpeg).  Returns the path."""
    _check_rate(fps, every)
    path, writer = _writer(path, fps)
    p = _check_density(density_t, "density_t")
    if p.ndim != 2:
        raise ValueError(f"density_t: expected densities over time [T, M], got shape {p.shape}")
    times = np.arange(len(p)) if times is None else np.asarray(times, dtype=float)
    if times.shape != (len(p),):
        raise ValueError(f"times: expected {len(p)} values (one per row), got shape {times.shape}")
    steps = np.arange(0, len(p), int(every))
    fig = pyplot().figure(figsize=(4.8, 4.2), dpi=dpi)
    ax = fig.add_subplot(projection="polar" if polar else None)
    plot_density(p[0], polar=polar, ax=ax, title=None)
    top = float(p.max()) * 1.1 or 1.0
    ax.set_ylim(0.0, top)
    (line,) = ax.lines
    theta, closed = closed_circle_curve(p)

    def update(k):
        line.set_data(theta, closed[steps[k]])
        ax.set_title(f"density at t = {times[steps[k]]:.3g}")
        return (line,)

    return _save_animation(fig, update, len(steps), path, writer)


# --------------------------------------------------------------------------- order parameters


def plot_order_parameter(
    curves,
    *,
    times=None,
    band=(0.1, 0.9),
    logx: bool = False,
    ylabel: str = "order parameter",
    ax=None,
    title: str | None = None,
):
    """Order parameter (or any swarm metric) over time: ``curves`` is ``[T]``, runs ``[R, T]``
    or a mapping name → either.  Each curve is its mean over runs with the ``band``
    quantiles shaded; the legend sits outside the axes, so it never covers a band.
    ``times [T]`` are the recorded steps (default ``0..T-1``); ``logx`` plots against
    ``t + 1`` on a log axis."""
    if not isinstance(curves, dict):
        curves = {None: curves}
    lo_q, hi_q = band
    if not 0.0 <= lo_q < hi_q <= 1.0:
        raise ValueError(f"band: expected quantiles 0 <= low < high <= 1, got {band!r}")
    ax = new_axes(ax, figsize=(8.0, 4.5))
    for name, values in curves.items():
        c = np.asarray(values, dtype=float)
        c = c[None] if c.ndim == 1 else c
        c = as_matrix(f"curves[{name!r}]" if name else "curves", c, ndim=2, what="[T] or [R, T]")
        t = np.arange(c.shape[1]) if times is None else np.asarray(times, dtype=float)
        if t.shape != (c.shape[1],):
            raise ValueError(f"times: expected {c.shape[1]} steps, got shape {t.shape}")
        x = t + 1 if logx else t
        (line,) = ax.plot(x, c.mean(0), label=name)
        if c.shape[0] > 1:
            q_lo, q_hi = np.quantile(c, [lo_q, hi_q], axis=0)
            ax.fill_between(x, q_lo, q_hi, color=line.get_color(), alpha=0.2, linewidth=0)
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel="t + 1 (steps)" if logx else "t (steps)", ylabel=ylabel)
    if any(name is not None for name in curves):
        pct = f"{round(100 * lo_q)}–{round(100 * hi_q)} % band over runs"
        ax.legend(
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            fontsize=8,
            frameon=False,
            title=pct,
            title_fontsize=8,
        )
    if title:
        ax.set_title(title)
    return ax
