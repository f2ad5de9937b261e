"""Simulation-based calibration pictures (Talts et al. 2018; Säilynoja et al. 2022): the rank
histogram with its band under uniform ranks, or the ECDF difference of the fractional ranks.
"""

from __future__ import annotations

import numpy as np

from .base import new_axes, pyplot

__all__ = ["plot_sbc"]


def _ranks_of(result, parameter):
    """``(name, ranks [B], num_ranks)`` of an SBC result (``.ranks``, ``.num_ranks``)."""
    names = list(result.ranks)
    if parameter is None:
        if len(names) != 1:
            raise ValueError(f"parameter: expected one of {names} (the result has several)")
        parameter = names[0]
    if parameter not in result.ranks:
        raise ValueError(f"parameter: expected one of {names}, got {parameter!r}")
    return parameter, np.asarray(result.ranks[parameter]), int(result.num_ranks)


def plot_sbc(
    ranks,
    num_ranks: int | None = None,
    *,
    parameter: str | None = None,
    kind: str = "hist",
    num_bins: int = 20,
    level: float = 0.99,
    ax=None,
    title: str | None = None,
):
    """The SBC ranks of one parameter: ``ranks [B]`` in ``0..num_ranks − 1`` (the rank of the
    planted value among ``num_ranks − 1`` posterior draws, one per simulated data set), or an
    :class:`~behaviorzoo.inference.workflows.sbc.SBCResult` and the ``parameter`` to show.

    With every posterior calibrated the ranks are uniform.  ``kind="hist"``: counts in
    ``num_bins`` bins of consecutive ranks, the expected count and each bin's central
    ``level`` binomial band.  ``kind="ecdf"``: ``F̂(z) − z`` of the fractional ranks
    ``(r + ½) / num_ranks`` with the pointwise ``level`` band ``Binomial(B, z) / B − z``.
    Given an ``SBCResult`` with several parameters and neither ``parameter`` nor ``ax``,
    one panel per parameter; the array of axes is returned.
    """
    from scipy import stats

    if kind not in ("hist", "ecdf"):
        raise ValueError(f"kind: expected 'hist' or 'ecdf', got {kind!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected a probability in (0, 1), got {level!r}")
    if hasattr(ranks, "ranks") and hasattr(ranks, "num_ranks"):
        names = list(ranks.ranks)
        if parameter is None and ax is None and len(names) > 1:
            fig, axes = pyplot().subplots(1, len(names), figsize=(5.0 * len(names), 3.8))
            for a, name in zip(axes, names, strict=True):
                plot_sbc(ranks, parameter=name, kind=kind, num_bins=num_bins, level=level, ax=a)
            return axes
        parameter, ranks, num_ranks = _ranks_of(ranks, parameter)
    if num_ranks is None or int(num_ranks) < 2:
        raise ValueError(f"num_ranks: expected an integer >= 2, got {num_ranks!r}")
    r = np.asarray(ranks)
    if r.ndim != 1 or r.size == 0 or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"ranks: expected integer ranks [B], got {r.dtype} of shape {r.shape}")
    if r.min() < 0 or r.max() >= num_ranks:
        raise ValueError(f"ranks: expected values in 0..{num_ranks - 1}, got {r.min()}..{r.max()}")
    B = r.size
    name = parameter or "the parameter"
    ax = new_axes(ax, figsize=(5.5, 3.8))
    lo_q, hi_q = (1 - level) / 2, (1 + level) / 2
    pct = f"{100 * level:g} %"
    if kind == "hist":
        if not isinstance(num_bins, int) or not 1 <= num_bins <= num_ranks:
            raise ValueError(f"num_bins: expected an integer in 1..{num_ranks}, got {num_bins!r}")
        bin_of = np.arange(num_ranks) * num_bins // num_ranks
        probs = np.bincount(bin_of, minlength=num_bins) / num_ranks
        counts = np.bincount(bin_of[r], minlength=num_bins)
        edges = np.searchsorted(bin_of, np.arange(num_bins + 1))
        lo, hi = stats.binom.ppf(lo_q, B, probs), stats.binom.ppf(hi_q, B, probs)
        ax.stairs(
            hi,
            edges,
            baseline=lo,
            fill=True,
            color="grey",
            alpha=0.35,
            zorder=0,
            label=f"{pct} band per bin if uniform",
        )
        ax.bar(
            edges[:-1],
            counts,
            width=np.diff(edges),
            align="edge",
            color="C0",
            edgecolor="white",
            alpha=0.85,
            zorder=1,
            label="data sets per rank bin",
        )
        ax.stairs(B * probs, edges, color="black", lw=1, zorder=2, label="expected")
        ax.set(
            xlabel=f"rank of the planted {name} among {num_ranks - 1} draws",
            ylabel="data sets (count)",
        )
    else:
        z = np.linspace(0.0, 1.0, 201)
        u = (r + 0.5) / num_ranks
        ecdf = np.searchsorted(np.sort(u), z, side="right") / B
        lo, hi = stats.binom.ppf(lo_q, B, z) / B - z, stats.binom.ppf(hi_q, B, z) / B - z
        ax.fill_between(
            z,
            lo,
            hi,
            color="grey",
            alpha=0.35,
            linewidth=0,
            label=f"pointwise {pct} band if uniform",
        )
        ax.plot(z, ecdf - z, color="C0", label="ECDF − uniform CDF")
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set(xlabel=f"fractional rank of the planted {name}", ylabel="ECDF difference F̂(z) − z")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.18), ncol=3, fontsize=7, frameon=False)
    ax.set_title(title or f"SBC ranks of {name} ({B} data sets)")
    return ax
