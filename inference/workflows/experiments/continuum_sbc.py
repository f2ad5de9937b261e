"""``behaviorzoo reproduce continuum-sbc`` (Part IV, beyond the paper, ours throughout):
simulation-based calibration of the behavioural-inference model
:func:`behaviorzoo.models.continuum.continuum_model`.

Gains ``K`` and noises ``D`` are drawn from the prior, snapshots from the model's own PDE
density (or, with ``simulator="agents"``, from agent simulations), every data set is fitted
by its own NUTS chain, and the rank of each planted parameter among its posterior draws is
tested for uniformity (:mod:`behaviorzoo.inference.workflows.sbc`, Talts et al. 2018).

What is the model's and lives here: the simulator of the data sets, the settings, and the
chart NUTS moves in.  The posterior of ``(K, D)`` has a ridge along ``K/2 − D ≈ const`` (the
growth rate of the first Fourier mode); in NumPyro's unconstrained chart (``logit K``,
``log D``) that ridge is a banana, so by default the sampler moves in ``K`` and ``D``
themselves, bent smoothly within ``chart_bend`` of their bounds (:func:`_linear_chart`), with
the chart's log-Jacobian added to the log joint.  The sampler itself is NumPyro's NUTS kernel,
one chain per data set, ``vmap``-ed over a chunk of data sets
(:func:`~behaviorzoo.inference.workflows.sbc.batched_nuts`).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from numpyro import handlers
from numpyro.distributions.transforms import biject_to
from numpyro.infer import Predictive, init_to_median
from numpyro.infer.util import initialize_model, log_density

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.datasets.checks import real
from behaviorzoo.inference import continuum as ic
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.models import continuum as mc

from .. import plots, sbc
from ..results import write_results

__all__ = ["reproduce_continuum_sbc", "run_sbc", "sbc_settings", "simulate_sbc_datasets"]

#: The parameters the recovery figure draws on log axes (``D`` spans decades under its
#: log-normal prior).
_LOG_SCALE = ("diffusion",)


def sbc_settings(full=False, **overrides):
    """Settings of :func:`run_sbc` (all ours): the quick or ``full`` number of data sets, the
    observation design, the model's priors, the NUTS run per data set and the rank binning.

    ``prior_width ≠ 1`` simulates from a deliberately wrong prior — gains from
    ``Uniform(0, w·gain_max)`` and ``log D`` with ``w`` times the model's scale — to show that
    the check can fail.  ``dt=None`` picks the CFL step at the largest simulated gain.
    ``chunk_size`` data sets share one vectorised NUTS program (``vmap`` over data sets)."""
    base = {
        "num_datasets": 100 if full else 20,
        "simulator": "pde",  # or "agents": N = num_points agents per swarm
        "num_cells": 32,
        "num_points": 500,  # angles per snapshot
        "snapshot_times": (0.5, 1.0, 2.0),
        "start_concentration": 1.0,  # von Mises start at angle 0, r_G(0) = 0.45
        "gain_max": 3.0,
        "diffusion_loc": 0.3,
        "diffusion_scale": 0.75,
        "infer_diffusion": True,
        "prior_width": 1.0,
        "dt": None,
        # ESS is about a third of the draws on the ridge of (K, D): thin to near independence
        "num_warmup": 300 if full else 200,
        "num_samples": 600 if full else 400,
        "thinning": 6 if full else 4,  # L = num_samples / thinning = 100 draws enter a rank
        "max_tree_depth": (8, 10),  # (warmup, sampling)
        "chart": "linear",  # NUTS's coordinates: "linear" (K, D bent near bounds) or "numpyro"
        "chart_bend": 0.1,
        "chart_jacobian": True,  # False: a deliberately broken sampler (_sampler_target)
        "chunk_size": 10,  # measured best of 1, 5, 10, 25 (vmap lanes wait for the longest tree)
        "num_bins": 10,
    }
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"overrides: unknown settings {sorted(unknown)}; known {sorted(base)}")
    base.update(overrides)
    if base["simulator"] not in ("pde", "agents"):
        raise ValueError(f"simulator: expected 'pde' or 'agents', got {base['simulator']!r}")
    if base["chart"] not in ("linear", "numpyro"):
        raise ValueError(f"chart: expected 'linear' or 'numpyro', got {base['chart']!r}")
    real("prior_width", base["prior_width"], positive=True)
    if base["num_samples"] % base["thinning"]:
        raise ValueError(
            f"thinning: expected a divisor of num_samples={base['num_samples']}, "
            f"got {base['thinning']}"
        )
    base["snapshot_times"] = tuple(float(t) for t in base["snapshot_times"])
    if base["dt"] is None:  # the CFL step at the largest simulated gain
        system = dc.circle_system(num_cells=base["num_cells"], diffusion=base["diffusion_loc"])
        widest = base["gain_max"] * max(1.0, base["prior_width"])
        base["dt"] = mc.model_dt(system, max_speed=widest)
    if isinstance(base["max_tree_depth"], list):
        base["max_tree_depth"] = tuple(base["max_tree_depth"])
    return base


def _sbc_params(cfg):
    return ("gain", "diffusion") if cfg["infer_diffusion"] else ("gain",)


def _sbc_model_kwargs(cfg):
    """The model's keyword arguments: system, known start, snapshot steps, step, priors."""
    m = cfg["num_cells"]
    system = dc.circle_system(num_cells=m, diffusion=cfg["diffusion_loc"])
    dt = cfg["dt"]
    return {
        "system": system,
        "density0": ic.von_mises_density(m, 0.0, cfg["start_concentration"]),
        "snapshot_steps": tuple(round(t / dt) for t in cfg["snapshot_times"]),
        "dt": dt,
        "gain_max": cfg["gain_max"],
        "diffusion_loc": cfg["diffusion_loc"],
        "diffusion_scale": cfg["diffusion_scale"],
        "infer_diffusion": cfg["infer_diffusion"],
    }


#: the settings that shape the compiled simulation
_SIMULATION_KEYS = ("num_datasets", "num_cells", "num_points", "snapshot_times",
                    "start_concentration", "gain_max", "diffusion_loc", "diffusion_scale",
                    "infer_diffusion", "dt", "prior_width")  # fmt: skip
#: the settings that shape the compiled NUTS program (the rest only choose data)
_FIT_KEYS = ("num_cells", "num_points", "snapshot_times", "start_concentration", "gain_max",
             "diffusion_loc", "diffusion_scale", "infer_diffusion", "dt",
             "num_warmup", "num_samples", "max_tree_depth", "chunk_size", "chart",
             "chart_bend", "chart_jacobian")  # fmt: skip


@functools.lru_cache(maxsize=4)
def _prior_predictive_program(sim_key):
    """``key -> {site: [1, B, ...]}``: the model's prior predictive under the simulation prior,
    compiled once per setting (run eagerly, each of its many small operations would compile
    on its own)."""
    cfg = dict(sim_key)
    w = cfg["prior_width"]
    sim_kw = {
        **_sbc_model_kwargs(cfg),
        "gain_max": w * cfg["gain_max"],
        "diffusion_scale": w * cfg["diffusion_scale"],
    }
    model = functools.partial(
        mc.continuum_model, num_points=cfg["num_points"], num_swarms=cfg["num_datasets"], **sim_kw
    )
    return jax.jit(Predictive(model, num_samples=1))


def simulate_sbc_datasets(key, cfg):
    """Parameters from the (simulation) prior and snapshots ``[B, K, n]`` given them.

    ``simulator="pde"``: the model's own prior predictive, angles i.i.d. from the PDE density
    at each snapshot time (what calibration of the model as written needs).  ``"agents"``: the
    same parameters, snapshots of an ``n``-agent swarm started from an ``n``-sample of
    ``p_0`` (the model is then only the ``N → ∞`` approximation of the data).

    Args:
      key: PRNG key.
      cfg: :func:`sbc_settings`.

    Returns:
      ``(truth, snapshots)``: ``{name: [B]}`` and ``[B, K, n]``.
    """
    kw = _sbc_model_kwargs(cfg)
    k_prior, k_agents = jax.random.split(key)
    draws = _prior_predictive_program(tuple((k, cfg[k]) for k in _SIMULATION_KEYS))(k_prior)
    truth = {name: np.asarray(draws[name][0]) for name in _sbc_params(cfg)}
    if cfg["simulator"] == "pde":
        return truth, jnp.asarray(draws["snapshots"][0])
    steps = jnp.array(kw["snapshot_steps"])
    snaps = []
    for b, k in enumerate(jax.random.split(k_agents, cfg["num_datasets"])):
        d = truth["diffusion"][b] if cfg["infer_diffusion"] else cfg["diffusion_loc"]
        traj = dc.simulate_agents(
            k, kw["system"].replace(diffusion=jnp.asarray(d)),
            dc.linear_policy(jnp.asarray(truth["gain"][b])), cfg["num_points"],
            kw["snapshot_steps"][-1], kw["dt"], initial_density=kw["density0"],
        )  # fmt: skip
        snaps.append(traj.positions_t[steps])
    return truth, jnp.stack(snaps)


# --------------------------------------------------------------------------- the chart


def _soft_interval(w, low, high, bend):
    """A smooth bijection ``ℝ → (low, high)`` that is the identity to within ``e^{−d/bend}`` at
    a distance ``d`` from both ends, and its log-derivative
    ``log σ((w − low)/bend) + log σ((high − w)/bend) + log(1 − e^{−(high − low)/bend})``."""
    a, b = (w - low) / bend, (w - high) / bend
    value = low + bend * (jax.nn.softplus(a) - jax.nn.softplus(b))
    log_slope = (
        jax.nn.log_sigmoid(a) + jax.nn.log_sigmoid(-b) + jnp.log1p(-jnp.exp(-(high - low) / bend))
    )
    return value, log_slope


def _soft_positive(w, bend):
    """``ℝ → (0, ∞)``: ``bend · softplus(w / bend)`` (the identity for ``w ≫ bend``), and its
    log-derivative ``log σ(w / bend)``."""
    return bend * jax.nn.softplus(w / bend), jax.nn.log_sigmoid(w / bend)


def _linear_chart(cfg):
    """The sampler's coordinates ``w`` for ``chart="linear"``: ``K`` and ``D`` themselves away
    from their bounds (bent within ``chart_bend`` of them), so that the posterior ridge along
    ``K/2 − D ≈ const`` (the growth rate of the first mode) stays straight; in NumPyro's own
    chart (``logit K``, ``log D``) it is a banana.  Returns ``to_params(w) -> (params,
    log|∂params/∂w|)`` and the starting point (the prior median, mapped)."""
    bend, gain_max = cfg["chart_bend"], cfg["gain_max"]

    def to_params(w):
        gain, log_jac = _soft_interval(w["gain"], 0.0, gain_max, bend)
        params = {"gain": gain}
        if cfg["infer_diffusion"]:
            params["diffusion"], log_jac_d = _soft_positive(w["diffusion"], bend)
            log_jac = log_jac + log_jac_d
        return params, log_jac

    start = {"gain": jnp.asarray(0.5 * gain_max)}  # the chart is the identity there
    if cfg["infer_diffusion"]:  # the inverse of bend·softplus(w/bend) at the median D
        start["diffusion"] = jnp.asarray(bend * math.log(math.expm1(cfg["diffusion_loc"] / bend)))
    return to_params, start


def _sampler_target(cfg):
    """``(potential_fn_gen, init, constrain)`` of NUTS in the chart ``cfg["chart"]``:
    ``potential_fn_gen(snapshots)(w)`` is the negative log joint density of the model in the
    sampler's coordinates ``w``, ``init`` the prior median in them and ``constrain(w)`` the
    parameters ``{name: value}``.

    ``"numpyro"``: NumPyro's unconstrained ``logit``/``log`` coordinates and their
    log-Jacobian (``numpyro.infer.util.initialize_model``).  ``"linear"``: :func:`_linear_chart`
    and its log-Jacobian added to ``numpyro.infer.util.log_density``.  The posterior of
    ``(K, D)`` is the same in both, only NUTS's geometry differs."""
    kw = _sbc_model_kwargs(cfg)
    model = functools.partial(mc.continuum_model, **kw)
    names = _sbc_params(cfg)
    if cfg["chart"] == "linear":
        to_params, w_init = _linear_chart(cfg)
        bend = cfg["chart_bend"]

        def potential_fn_gen(snapshots):
            def potential(w):
                params, log_jac = to_params(w)
                if not cfg["chart_jacobian"] and cfg["infer_diffusion"]:
                    # deliberately broken: D's log-Jacobian dropped (K's kept, or the target
                    # would be improper beyond K's bounds), a wrong but proper density
                    log_jac = log_jac - jax.nn.log_sigmoid(w["diffusion"] / bend)
                log_joint, _ = log_density(model, (snapshots,), {}, params)
                return -(log_joint + log_jac)

            return potential

        def constrain(w):
            return to_params(w)[0]

        return potential_fn_gen, w_init, constrain

    dummy = jnp.zeros((len(kw["snapshot_steps"]), cfg["num_points"]))
    info = initialize_model(
        seed_key(0), model, init_strategy=init_to_median(num_samples=101),
        model_args=(dummy,), dynamic_args=True,
    )  # fmt: skip
    trace = handlers.trace(handlers.seed(model, seed_key(0))).get_trace(dummy)
    bijections = {n: biject_to(trace[n]["fn"].support) for n in names}

    def constrain(z):
        return {n: bijections[n](z[n]) for n in names}

    return info.potential_fn, info.param_info.z, constrain


@functools.lru_cache(maxsize=4)
def _nuts_program(fit_key):
    """``(keys [C], snapshots [C, K, n]) -> per-iteration draws and statistics``: ``C``
    independent single-chain NUTS runs on :func:`_sampler_target` (dense mass matrix, started
    at the prior median; :func:`~behaviorzoo.inference.workflows.sbc.batched_nuts`),
    compiled once per setting (``lru_cache``) and reused for every chunk."""
    cfg = dict(fit_key)
    potential_fn_gen, init, constrain = _sampler_target(cfg)
    return sbc.batched_nuts(
        potential_fn_gen, init, constrain, num_warmup=cfg["num_warmup"],
        num_samples=cfg["num_samples"], max_tree_depth=cfg["max_tree_depth"], dense_mass=True,
    )  # fmt: skip


def run_sbc(key, cfg, log=print) -> sbc.SBCResult:
    """Simulate ``cfg["num_datasets"]`` data sets (:func:`simulate_sbc_datasets`), fit each with
    its own NUTS chain (dense mass matrix, started at the prior median), and rank every true
    parameter among ``L = num_samples / thinning`` thinned draws of its posterior.

    If the model, the sampler and the simulator agree, each rank is uniform on ``0..L``
    (Talts et al. 2018, Theorem 1).

    Args:
      key: PRNG key (split into the simulation's and the fits' keys).
      cfg: :func:`sbc_settings`.
      log: where progress lines go.

    Returns:
      :class:`~behaviorzoo.inference.workflows.sbc.SBCResult`.

    Example (small):
      >>> result = run_sbc(jax.random.key(0), sbc_settings(num_datasets=4))  # doctest: +SKIP
    """
    k_sim, k_fit = jax.random.split(key)
    truth, snapshots = simulate_sbc_datasets(k_sim, cfg)
    program = _nuts_program(tuple((k, cfg[k]) for k in _FIT_KEYS))
    keys = jax.random.split(k_fit, cfg["num_datasets"])
    (params_t, diverging_t, num_steps_t), seconds = sbc.fit_in_chunks(
        program, keys, snapshots, chunk_size=cfg["chunk_size"], log=log
    )
    return sbc.sbc_result(
        truth, params_t, diverging_t, num_steps_t, num_warmup=cfg["num_warmup"],
        thinning=cfg["thinning"], seconds=seconds,
    )  # fmt: skip


def _rank_figure(result, summary, num_bins, kind):
    """One :func:`behaviorzoo.plots.plot_sbc` panel per parameter, titled with the χ² p-value
    and the coverage of :func:`~behaviorzoo.inference.workflows.sbc.sbc_summary`'s rows."""
    names = list(result.ranks)
    fig, axes = plots.pyplot().subplots(
        1, len(names), figsize=(5.5 * len(names), 4.2), squeeze=False, layout="constrained"
    )
    for ax, name, row in zip(axes[0], names, summary, strict=True):
        coverage = next(k for k in row if k.startswith("coverage_") and k[9:].isdigit())
        interval = f"[{row['coverage_ci_low']:.2f}, {row['coverage_ci_high']:.2f}]"
        title = (
            f"{name}: χ² p = {row['uniformity_pvalue']:.3f}, {coverage[9:]} % coverage "
            f"{row[coverage]:.2f} {interval}"
        )
        plots.plot_sbc(result, parameter=name, kind=kind, num_bins=num_bins, ax=ax, title=title)
    return fig


def reproduce_continuum_sbc(out, *, full=False, seed=0, log=print, **overrides):
    """Simulation-based calibration of the behavioural-inference model (``--full``: 100 data
    sets, quick: 20): rank histograms with χ² uniformity p-values, coverage of 90 % posterior
    intervals with a Clopper–Pearson interval, recovery of the planted gains and noises, and
    ArviZ diagnostics (split R-hat, bulk / tail ESS) and divergences of every NUTS fit.
    ``overrides`` are :func:`sbc_settings`.  Writes ``results.csv`` (per parameter),
    ``datasets.csv`` (per data set and parameter), ``figure.png`` (rank histograms) and
    ``report.html``."""
    cfg = sbc_settings(full, **overrides)
    t0 = time.perf_counter()
    result = run_sbc(seed_key(seed), cfg, log=log)
    summary, per_dataset = sbc.sbc_summary(result, num_bins=cfg["num_bins"])
    for row in summary:
        row["fit_seconds"] = result.seconds
        row["total_seconds"] = time.perf_counter() - t0
        row["seed"] = seed
        log(f"SBC {row['parameter']}: χ² p = {row['uniformity_pvalue']:.3f}, 90 % coverage "
            f"{row['coverage_90']:.2f} [{row['coverage_ci_low']:.2f}, "
            f"{row['coverage_ci_high']:.2f}], max R-hat {row['max_r_hat']:.3f}, min bulk ESS "
            f"{row['min_ess_bulk']:.0f}, divergences {row['divergences']}")  # fmt: skip
    kw = _sbc_model_kwargs(cfg)
    wrong = "" if cfg["prior_width"] == 1 else (
        f" <b>Deliberately wrong:</b> the data sets come from a prior {cfg['prior_width']} "
        "times as wide as the model's.")  # fmt: skip
    source = ("the model's own PDE density (i.i.d. angles per snapshot)"
              if cfg["simulator"] == "pde" else
              f"simulations of {cfg['num_points']} agents per swarm")  # fmt: skip
    intro = (
        f"{cfg['num_datasets']} data sets: K ~ Uniform(0, {cfg['gain_max']}), "
        + (f"D ~ LogNormal(log {cfg['diffusion_loc']}, {cfg['diffusion_scale']}²)"
           if cfg["infer_diffusion"] else f"D = {cfg['diffusion_loc']} known")
        + f"; {cfg['num_points']} angles at t = {cfg['snapshot_times']} from {source}, "
        f"von Mises start (κ = {cfg['start_concentration']}), {cfg['num_cells']} cells, "
        f"dt = {kw['dt']:.4g}. One NUTS chain per data set (dense mass matrix, start at the "
        f"prior median, {cfg['num_warmup']} warmup + {cfg['num_samples']} draws, tree depth "
        f"{cfg['max_tree_depth']} in warmup / sampling), ranks among every "
        f"{cfg['thinning']}-th draw; {cfg['chunk_size']} data sets per vectorised NUTS "
        f"program; fits {result.seconds:.0f} s. R-hat compares each chain's halves. "
        f"Per-data-set numbers: datasets.csv.{wrong}"
    )  # fmt: skip
    sections = [
        ("Rank histograms (uniform if the inference is calibrated)",
         _rank_figure(result, summary, cfg["num_bins"], "hist")),
        ("Recovery of the planted parameters",
         sbc.recovery_figure(result, log_scale=_LOG_SCALE)),
    ]  # fmt: skip
    write_results(out, title="Continuum: simulation-based calibration of behavioural inference",
                  full=full, table=summary,
                  csvs={"results.csv": summary, "datasets.csv": per_dataset},
                  sections=sections, intro=intro)  # fmt: skip
    return summary
