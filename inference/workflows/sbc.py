"""Simulation-based calibration (Talts, Betancourt, Simpson, Vehtari & Gelman 2018), for any
model: fit many simulated data sets at once, rank each planted parameter among its posterior
draws, and test the ranks and the interval coverage.

The check.  Draw ``θ_b ~ p(θ)`` and data ``y_b ~ p(y | θ_b)`` for ``b = 1..B``, fit each
``y_b``, keep ``L`` (thinned) posterior draws ``θ_b^(1..L)`` and count

    r_b = #{ l : θ_b^(l) < θ_b }  ∈ {0, …, L}.

If the simulator, the model and the sampler agree, every ``r_b`` is uniform on ``0..L``
(Talts et al. 2018, Theorem 1), and the central ``level`` posterior interval covers ``θ_b``
with probability ``level``.  Two tests follow, each at a stated false-alarm rate:

* Pearson's χ² of the ranks binned into ``J`` bins of consecutive values against their exact
  uniform probabilities (``J − 1`` degrees of freedom; :func:`rank_uniformity_pvalue`);
* the number of covered ``θ_b``, binomial with ``level``, with its exact Clopper–Pearson
  interval (:func:`clopper_pearson`).

The fits.  Calibration needs one posterior per data set, many of them small.
:func:`batched_nuts` runs NumPyro's own NUTS kernel (``numpyro.infer.hmc.hmc(algo="NUTS")``:
multinomial trajectories, dual-averaging step size, dense or diagonal mass-matrix
adaptation) as one chain per data set, a ``lax.scan`` over iterations ``vmap``-ed over data
sets, so that ``C`` fits share every vectorised operation of their potential (a PDE solve,
say) in one compiled program; :func:`fit_in_chunks` feeds it the data sets ``C`` at a time.

Contract and place.  The sampler here is not a new NUTS: it is NumPyro's kernel, so it needs
NumPyro and cannot live among the jax-only algorithms (``inference/samplers``); it takes any
``potential_fn_gen`` (as ``hmc`` does) and knows no model, so it is not the model's either.
It sits with the rest of the calibration machinery, whose only use it is (it imports no
model, so a second user would move it into the NumPyro glue unchanged).  What is
model-specific (the chart the sampler moves in, the simulator, the parameters' names) is the
caller's: ``experiments/continuum_sbc.py`` is one.

Everything after the fits is NumPy and the standard library (no SciPy at run time); the
figures go through :func:`~behaviorzoo.inference.workflows.report.pyplot`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np
from jax import lax
from numpyro.infer.hmc import hmc

from behaviorzoo.inference import diagnostics

from . import report

__all__ = [
    "SBCResult",
    "batched_nuts",
    "binomial_quantile",
    "clopper_pearson",
    "fit_in_chunks",
    "rank_figure",
    "rank_histogram",
    "rank_uniformity_pvalue",
    "recovery_figure",
    "sbc_ranks",
    "sbc_result",
    "sbc_summary",
]


# --------------------------------------------------------------------------- fitting


def batched_nuts(
    potential_fn_gen: Callable,
    init_params,
    constrain_fn: Callable,
    *,
    num_warmup: int,
    num_samples: int,
    max_tree_depth=10,
    dense_mass: bool = True,
) -> Callable:
    """One NUTS chain per data set, ``vmap``-ed over data sets and compiled once.

    Args:
      potential_fn_gen: ``potential_fn_gen(data) -> potential(z)``, the negative log density
        of the sampler's coordinates ``z`` given one data set (NumPyro's ``hmc`` convention).
      init_params: the starting point ``z_0`` (a pytree), the same for every chain.
      constrain_fn: ``z -> {name: value}``, the parameters recorded at each iteration.
      num_warmup, num_samples: iterations of adaptation and of sampling (static).
      max_tree_depth: an int, or ``(warmup, sampling)`` depths (NumPyro's convention).
      dense_mass: adapt a dense (else diagonal) mass matrix in the warm-up.

    Returns:
      ``program(keys [C], data [C, ...]) -> (params_t {name: [C, W + S]}, diverging_t
      [C, W + S], num_steps_t [C, W + S])``, jitted: the parameters, the divergence flag and
      the number of leapfrog steps of every iteration, warm-up included.  The step size
      starts from NumPyro's heuristic search.

    Example (the mean of five unit-variance observations under a standard normal prior):
      >>> import jax.numpy as jnp
      >>> def potential_fn_gen(y):
      ...     return lambda z: 0.5 * z["m"] ** 2 + 0.5 * jnp.sum((y - z["m"]) ** 2)
      >>> program = batched_nuts(potential_fn_gen, {"m": jnp.asarray(0.0)}, lambda z: z,
      ...                        num_warmup=50, num_samples=50)
      >>> keys = jax.random.split(jax.random.PRNGKey(0), 3)
      >>> params_t, diverging_t, num_steps_t = program(keys, jnp.ones((3, 5)))
      >>> params_t["m"].shape
      (3, 100)
    """
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_fn_gen, algo="NUTS")

    def fit_one(key, data):
        state = init_kernel(
            init_params, num_warmup, dense_mass=dense_mass, max_tree_depth=max_tree_depth,
            find_heuristic_step_size=True, model_args=(data,), rng_key=key,
        )  # fmt: skip

        def body(state, _):
            state = sample_kernel(state, model_args=(data,))
            return state, (constrain_fn(state.z), state.diverging, state.num_steps)

        _, out = lax.scan(body, state, None, length=num_warmup + num_samples)
        return out

    return jax.jit(jax.vmap(fit_one))


def fit_in_chunks(program: Callable, keys, data, *, chunk_size: int, log=print):
    """``program`` (a :func:`batched_nuts` program) over ``B`` data sets, ``chunk_size`` at a
    time; the outputs concatenated over data sets, in order.

    The last chunk is padded with copies of data set 0 (so one compiled shape serves every
    chunk) and the copies are dropped.  Returns ``(outputs, seconds)``: the program's output
    pytree with a leading ``[B]`` axis (NumPy arrays) and the wall time of the fits.
    """
    num = int(np.shape(keys)[0])
    if num < 1:
        raise ValueError(f"keys: expected at least one data set, got {num}")
    chunk = min(int(chunk_size), num)
    index = np.concatenate([np.arange(num), np.zeros(-num % chunk, int)])
    outs = []
    t0 = time.perf_counter()
    for start in range(0, index.size, chunk):
        sel = index[start : start + chunk]
        outs.append(jax.device_get(program(keys[sel], data[sel])))
        log(f"SBC: fitted {min(start + chunk, num)} of {num} data sets "
            f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
    seconds = time.perf_counter() - t0
    return jax.tree.map(lambda *a: np.concatenate(a)[:num], *outs), seconds


class SBCResult(NamedTuple):
    """One calibration run over ``B`` data sets: ``truth {name: [B]}``, post-warmup draws
    ``{name: [B, S]}``, ranks ``{name: [B]}`` in ``0..L`` (``L`` thinned draws below the
    truth), ``divergences [B]`` after warmup, ``leapfrogs [B, W + S]`` per iteration,
    ``diagnostics {name: {"r_hat", "ess_bulk", "ess_tail": [B]}}`` and the fit's wall time."""

    truth: dict
    draws: dict
    ranks: dict
    num_ranks: int  # L + 1 possible rank values
    divergences: np.ndarray
    leapfrogs: np.ndarray
    diagnostics: dict
    seconds: float


def sbc_ranks(truth, draws, thinning: int) -> np.ndarray:
    """``r_b = #{l : θ_b^(l) < θ_b}`` over every ``thinning``-th draw: ``truth [B]`` and
    ``draws [B, S]`` give ranks ``[B]`` in ``0..⌈S / thinning⌉``."""
    draws = np.asarray(draws)
    return np.sum(draws[:, ::thinning] < np.asarray(truth)[:, None], axis=1)


def sbc_result(truth, params_t, diverging_t, num_steps_t, *, num_warmup, thinning, seconds):
    """The :class:`SBCResult` of per-iteration fit outputs (a :func:`batched_nuts` program's,
    through :func:`fit_in_chunks`): the warm-up dropped, the ranks of ``truth`` among every
    ``thinning``-th draw (which must divide the number of draws), and each chain's split
    R-hat and bulk / tail ESS (one chain per data set: R-hat compares its two halves)."""
    w = int(num_warmup)
    draws = {n: np.asarray(params_t[n][:, w:], dtype=float) for n in truth}
    num_samples = next(iter(draws.values())).shape[1]
    if thinning < 1 or num_samples % thinning:
        raise ValueError(
            f"thinning: expected a positive divisor of the {num_samples} draws, got {thinning}"
        )
    ranks = {n: sbc_ranks(truth[n], v, thinning) for n, v in draws.items()}
    diag = {n: diagnostics.draw_diagnostics(v.T[None]) for n, v in draws.items()}
    return SBCResult(
        truth, draws, ranks, num_samples // thinning + 1,
        np.asarray(diverging_t[:, w:]).sum(1), np.asarray(num_steps_t), diag, seconds,
    )  # fmt: skip


# --------------------------------------------------------------------------- tests


def _chi2_sf(x, dof):
    """``P(χ²_dof > x)`` for an integer ``dof`` ≥ 1, in closed form (no SciPy at run time)."""
    x = max(float(x), 0.0)
    if dof % 2 == 0:  # exp(−x/2) Σ_{i<dof/2} (x/2)^i / i!
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= (x / 2) / i
            total += term
        return math.exp(-x / 2) * total
    total = math.erfc(math.sqrt(x / 2))  # odd: erfc + √(2x/π) e^{−x/2} Σ x^{i−1}/(2i−1)!!
    term = math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
    for i in range(1, (dof + 1) // 2):
        total += term
        term *= x / (2 * i + 1)
    return min(total, 1.0)


def rank_histogram(ranks, num_ranks, num_bins):
    """Counts of ``ranks`` (values ``0..num_ranks − 1``) in ``num_bins`` bins of consecutive
    values, and each bin's probability under uniform ranks (exact when bins are unequal)."""
    ranks = np.asarray(ranks, dtype=int)
    if ranks.size and (ranks.min() < 0 or ranks.max() >= num_ranks):
        raise ValueError(f"ranks: expected values in 0..{num_ranks - 1}, got {ranks.min()}..")
    bin_of = np.arange(num_ranks) * num_bins // num_ranks
    probs = np.bincount(bin_of, minlength=num_bins) / num_ranks
    return np.bincount(bin_of[ranks], minlength=num_bins), probs


def rank_uniformity_pvalue(ranks, num_ranks, num_bins) -> float:
    """Pearson χ² p-value of the binned ranks against uniform (``num_bins − 1`` degrees of
    freedom; keep ``len(ranks)·p_bin ≥ 5``)."""
    counts, probs = rank_histogram(ranks, num_ranks, num_bins)
    expected = probs * counts.sum()
    return _chi2_sf(float(np.sum((counts - expected) ** 2 / expected)), num_bins - 1)


def _binom_cdf(k, n, p):
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


def _bisect(f, lo=0.0, hi=1.0):
    """The root of ``f`` increasing on ``[lo, hi]``."""
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return 0.5 * (lo + hi)


def clopper_pearson(k, n, level=0.95):
    """The exact (Clopper–Pearson) ``level`` interval of a binomial proportion ``k / n``:
    the ``p`` with ``P(X ≥ k | p) = (1 − level)/2`` and ``P(X ≤ k | p) = (1 − level)/2``."""
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else _bisect(lambda p: (1 - _binom_cdf(k - 1, n, p)) - a)
    hi = 1.0 if k == n else _bisect(lambda p: a - _binom_cdf(k, n, p))
    return lo, hi


def binomial_quantile(q, n, p) -> int:
    """The smallest ``k`` with ``P(X ≤ k) ≥ q`` for ``X ~ Binomial(n, p)``."""
    k = 0
    while _binom_cdf(k, n, p) < q:
        k += 1
    return k


def _percent(level) -> int:
    return round(100 * level)


def sbc_summary(result: SBCResult, *, num_bins: int, level=0.9):
    """Per parameter: the χ² uniformity p-value of the ranks over ``num_bins`` bins, the
    coverage of the central ``level`` posterior intervals with its 95 % Clopper–Pearson
    interval, and the sampler diagnostics over data sets; and per data set: truth, posterior
    summaries, rank, coverage, R-hat, ESS and divergences.

    Column names carry the level in percent (``coverage_90``, ``covered_90``, ``q05`` and
    ``q95`` at ``level=0.9``)."""
    lo_q, hi_q = (1 - level) / 2, (1 + level) / 2
    pct = _percent(level)
    q_lo_name, q_hi_name = f"q{_percent(lo_q):02d}", f"q{_percent(hi_q):02d}"
    summary, per_dataset = [], []
    num = len(result.divergences)
    min_ess = diagnostics.MIN_ESS_PER_CHAIN
    for name, draws in result.draws.items():
        t = result.truth[name]
        q_lo, q_hi = np.quantile(draws, [lo_q, hi_q], axis=1)
        covered = (q_lo <= t) & (t <= q_hi)
        k = int(covered.sum())
        c_lo, c_hi = clopper_pearson(k, num)
        d = result.diagnostics[name]
        summary.append({
            "parameter": name,
            "num_datasets": num,
            "num_ranks": result.num_ranks,
            "uniformity_pvalue": rank_uniformity_pvalue(
                result.ranks[name], result.num_ranks, num_bins),
            f"coverage_{pct}": k / num,
            "coverage_ci_low": c_lo,
            "coverage_ci_high": c_hi,
            "median_r_hat": float(np.nanmedian(d["r_hat"])),
            "max_r_hat": float(np.nanmax(d["r_hat"])),
            "num_r_hat_above_1.01": int(np.sum(~(d["r_hat"] <= diagnostics.RHAT_THRESHOLD))),
            "min_ess_bulk": float(np.nanmin(d["ess_bulk"])),
            "median_ess_bulk": float(np.nanmedian(d["ess_bulk"])),
            "min_ess_tail": float(np.nanmin(d["ess_tail"])),
            f"num_ess_below_{min_ess}": int(np.sum(~(np.minimum(d["ess_bulk"], d["ess_tail"])
                                                     >= min_ess))),
            "divergences": int(result.divergences.sum()),
            "num_datasets_with_divergences": int(np.sum(result.divergences > 0)),
        })  # fmt: skip
        for b in range(num):
            per_dataset.append({
                "dataset": b, "parameter": name, "truth": float(t[b]),
                "posterior_mean": float(draws[b].mean()), "posterior_sd": float(draws[b].std()),
                q_lo_name: float(q_lo[b]), q_hi_name: float(q_hi[b]),
                "rank": int(result.ranks[name][b]),
                f"covered_{pct}": bool(covered[b]), "r_hat": float(d["r_hat"][b]),
                "ess_bulk": float(d["ess_bulk"][b]), "ess_tail": float(d["ess_tail"][b]),
                "divergences": int(result.divergences[b]),
                "leapfrogs_per_iteration": float(result.leapfrogs[b].mean()),
            })  # fmt: skip
    return summary, per_dataset


# --------------------------------------------------------------------------- figures


def rank_figure(result: SBCResult, summary, *, num_bins: int, level=0.9):
    """One panel per parameter: the rank histogram over ``num_bins`` bins, the expected
    counts and each bin's central 99 % binomial band under uniform ranks, titled with the χ²
    p-value and the ``level`` coverage of :func:`sbc_summary`'s ``summary`` rows."""
    plt = report.pyplot()
    names = list(result.ranks)
    pct = _percent(level)
    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 3.8), squeeze=False)
    num, nb = len(result.divergences), num_bins
    for ax, name, row in zip(axes[0], names, summary, strict=True):
        counts, probs = rank_histogram(result.ranks[name], result.num_ranks, nb)
        edges = np.searchsorted(np.arange(result.num_ranks) * nb // result.num_ranks,
                                np.arange(nb + 1))  # fmt: skip
        widths = np.diff(edges)
        lo = [binomial_quantile(0.005, num, p) for p in probs]
        hi = [binomial_quantile(0.995, num, p) for p in probs]
        ax.stairs(hi, edges, baseline=lo, fill=True, color="grey", alpha=0.35, zorder=0,
                  label="99 % band per bin if uniform")  # fmt: skip
        ax.bar(edges[:-1], counts, width=widths, align="edge", color="C0", edgecolor="w",
               alpha=0.8, zorder=1, label="data sets per rank bin")  # fmt: skip
        ax.stairs(num * probs, edges, color="k", lw=1, zorder=2, label="expected")
        ax.set(xlabel=f"rank of the true {name} among {result.num_ranks - 1} draws",
               ylabel="data sets", title=f"{name}: χ² p = {row['uniformity_pvalue']:.3f}, "
               f"{pct} % coverage {row[f'coverage_{pct}']:.2f} "
               f"[{row['coverage_ci_low']:.2f}, {row['coverage_ci_high']:.2f}]")  # fmt: skip
        ax.legend(fontsize=7)
    return fig


def recovery_figure(result: SBCResult, *, log_scale=(), interval=(0.05, 0.95)):
    """One panel per parameter: the posterior median and the ``interval`` quantiles of every
    data set against its planted value, intervals that miss it in red; the parameters named
    in ``log_scale`` on log axes."""
    plt = report.pyplot()
    names = list(result.draws)
    pct = _percent(interval[1] - interval[0])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        t, d = result.truth[name], result.draws[name]
        mid = np.median(d, 1)
        lo, hi = np.quantile(d, list(interval), axis=1)
        inside = (lo <= t) & (t <= hi)
        for mask, colour, label in ((inside, "C0", f"{pct} % interval covers"),
                                    (~inside, "C3", "misses")):  # fmt: skip
            ax.errorbar(t[mask], mid[mask], yerr=[mid[mask] - lo[mask], hi[mask] - mid[mask]],
                        fmt="o", ms=3, color=colour, elinewidth=0.8, label=label)  # fmt: skip
        span = [min(t.min(), lo.min()), max(t.max(), hi.max())]
        ax.plot(span, span, "k--", lw=0.8)
        ax.set(
            xlabel=f"planted {name}",
            ylabel=f"posterior median, {pct} % interval",
            title=f"recovery of the planted {name}",
        )
        if name in log_scale:
            ax.set(xscale="log", yscale="log")
        ax.legend(fontsize=7)
    return fig
