"""What the Part I and Part II experiments share: the method table, sampler settings, fit
seeds, NUTS convergence records and the policy-error tables and curves.

Seeds.  Every experiment derives its keys from ``seed_key(seed)`` by ``split`` and
``fold_in``; a fit that takes an integer seed (the numpyro glue's ``fit``) gets
:func:`seed_of` its key, a uniform integer in ``[0, 2**30)`` drawn with that key, so the fit's
seed depends on its cell's key alone.

Policy error.  The error of a predicted policy ``π̂`` against the expert's ``π`` is the mean
total variation distance ``(1/|S'|) Σ_{s ∈ S'} ½ Σ_a |π̂(a|s) − π(a|s)|`` over all states
(``error_all``) and over the states no demonstration visited (``error_unvisited``);
:func:`summarise_errors` averages both over the repetitions of a cell.
"""

from __future__ import annotations

import json

import numpy as np

from behaviorzoo.inference.keys import seed_of
from behaviorzoo.inference.numpyro.fit import fit

from .. import report
from ..registry import get_model
from ..stats import mean_se

#: Method name -> (registered model, its settings).  ``bnirl`` is Michini & How's original:
#: likelihood ``exp(α Q*)``, candidate subgoals = the visited states, a CRP over the
#: observations.  ``bnirl_normalized`` is the ablation "CRP, normalised likelihood" (the
#: thesis' normalised subgoal likelihood with all states as candidates, on BNIRL's CRP).
MODEL_OF = {
    "bnirl": ("bnirl", {"likelihood": "bnirl", "candidates": "visited"}),
    "bnirl_normalized": ("bnirl", {}),
    "ddbnirl_s": ("ddbnirl-s", {}),
    "ddbnirl_t": ("ddbnirl-t", {}),
    "ddbnirl_s_bnirl_likelihood": ("ddbnirl-s", {"likelihood": "bnirl"}),
    # Bayesian IRL: a N(0, 1) prior on a free reward per state (one-hot state features, the
    # hypothesis class of the MaxEnt IRL baseline), soft value iteration, a Boltzmann expert
    # (β = 1); fitted by NUTS with BAYESIAN_IRL_SAMPLING.
    "bayesian_irl": ("boltzmann-irl", {"features": "one-hot"}),
}

#: NUTS settings of the ``bayesian_irl`` rows when an experiment's ``nuts_sampling`` is None.
#: Two chains, so that R-hat compares chains; NUTS adapts its step size and mass matrix in the
#: warm-up, so it gets more of it than the collapsed Gibbs samplers' 50 / 200.
BAYESIAN_IRL_SAMPLING = {
    "quick": {"num_samples": 150, "num_warmup": 150, "num_chains": 2},
    "full": {"num_samples": 1000, "num_warmup": 500, "num_chains": 2},
}


def collapsed_sampling(full: bool, sampling: dict | None, vectorized: bool = False) -> dict:
    """The collapsed Gibbs samplers' ``fit`` settings: ``sampling`` if given, else quick (150
    draws after 50 warm-up, 1 chain) or full (1000 after 200, 2 chains).  ``vectorized``: the
    full setting's two chains run as one batched chain (``chain_method="vectorized"``; on one
    CPU device that costs about 5 ms per sweep of both at 10 demonstrations of a 100-state
    random MDP, against 8 ms for one chain after the other)."""
    if sampling is not None:
        return sampling
    if full:
        chains = {"chain_method": "vectorized"} if vectorized else {}
        return {"num_samples": 1000, "num_warmup": 200, "num_chains": 2, **chains}
    return {"num_samples": 150, "num_warmup": 50, "num_chains": 1}


def bayesian_irl_sampling(full: bool, nuts_sampling: dict | None) -> dict:
    """The NUTS settings of the ``bayesian_irl`` rows: ``nuts_sampling`` if given, else a copy
    of :data:`BAYESIAN_IRL_SAMPLING`'s quick or full entry."""
    if nuts_sampling is not None:
        return nuts_sampling
    return dict(BAYESIAN_IRL_SAMPLING["full" if full else "quick"])


def sampling_text(sampling: dict, prefix: str = "") -> str:
    """A sampler settings dict as ``cells.csv``'s settings text: ``prefix + key=value`` for
    each key, sorted, separated by spaces.

    Example:
      >>> sampling_text({"num_warmup": 5, "num_chains": 1}, "nuts_")
      'nuts_num_chains=1 nuts_num_warmup=5'
    """
    return " ".join(f"{prefix}{k}={v}" for k, v in sorted(sampling.items()))


def fit_method(method: str, key, demos, mdp, sampling: dict, **extra):
    """Fit ``method``'s model (:data:`MODEL_OF`; ``extra`` adds to or overrides its settings)
    with the seed :func:`seed_of` ``key`` and the ``fit`` settings ``sampling``; returns the
    posterior (``arviz.InferenceData``)."""
    if method not in MODEL_OF:
        raise ValueError(f"method: expected one of {sorted(MODEL_OF)}, got {method!r}")
    name, kw = MODEL_OF[method]
    return fit(
        get_model(name),
        demos,
        mdp=mdp,
        seed=seed_of(key),
        progress_bar=False,
        **sampling,
        **{**kw, **extra},
    )


def visited_states(demos, num_states: int) -> np.ndarray:
    """``[num_states]`` bool: True at the states some unmasked step of ``demos`` is in."""
    mask = np.asarray(demos.mask)
    return np.bincount(np.asarray(demos.states)[mask], minlength=num_states) > 0


def nuts_convergence(idata) -> dict:
    """Convergence of a NUTS fit (``bayesian_irl``): rank-normalised split R-hat and bulk /
    tail ESS of every reward weight ``w_f`` (the largest R-hat, the smallest and the median
    ESS over ``f``) and of the log joint, the number of divergent transitions and the mean
    number of leapfrog steps per draw."""
    from behaviorzoo.inference import diagnostics  # ArviZ is loaded only here

    w = np.asarray(idata.posterior["w"].values)  # [chain, draw, F]
    d = diagnostics.draw_diagnostics(w)
    lp = diagnostics.draw_diagnostics(np.asarray(idata.sample_stats["log_joint"].values))
    stats = idata.sample_stats
    return {
        "num_chains": int(w.shape[0]),
        "num_draws": int(w.shape[1]),
        "num_weights": int(w.shape[2]),
        "w_rhat_max": float(np.nanmax(d["r_hat"])),
        "w_ess_bulk_min": float(np.nanmin(d["ess_bulk"])),
        "w_ess_bulk_median": float(np.nanmedian(d["ess_bulk"])),
        "w_ess_tail_min": float(np.nanmin(d["ess_tail"])),
        "log_joint_rhat": float(lp["r_hat"]),
        "log_joint_ess_bulk": float(lp["ess_bulk"]),
        "num_divergences": int(np.asarray(stats["diverging"].values).sum()),
        "leapfrog_steps_mean": float(np.asarray(stats["num_steps"].values).mean()),
    }


def nuts_log_text(conv: dict) -> str:
    """One log line's worth of :func:`nuts_convergence`."""
    return (
        f"[NUTS {conv['num_chains']}x{conv['num_draws']}: R-hat(w) max {conv['w_rhat_max']:.3f}, "
        f"ESS(w) min {conv['w_ess_bulk_min']:.0f} / median {conv['w_ess_bulk_median']:.0f}, "
        f"log joint R-hat {conv['log_joint_rhat']:.3f}, {conv['num_divergences']} divergences, "
        f"{conv['leapfrog_steps_mean']:.0f} leapfrog steps/draw]"
    )


def nuts_cell_text(idata) -> str:
    """A NUTS fit's record for its cell's ``nuts`` column: its seed and
    :func:`nuts_convergence`, as JSON (:func:`nuts_row` reads it back)."""
    return json.dumps({"seed": int(idata.posterior.attrs["seed"]), **nuts_convergence(idata)})


def nuts_row(key: dict, nuts: str, error_all: float, seconds: float) -> dict:
    """A row of ``nuts_diagnostics.csv``: the cell's ``key`` fields, the seed, the cell's
    ``error_all``, the convergence record ``nuts`` (a :func:`nuts_cell_text`) and the fit's
    ``seconds``."""
    conv = json.loads(nuts)
    seed = conv.pop("seed")
    return {**key, "seed": seed, "error_all": error_all, **conv, "seconds": seconds}


def summarise_errors(scores, methods, sizes, reps, key_name="num_demonstrations") -> list[dict]:
    """The rows of a policy-error ``results.csv``: for each method and size, the mean and
    standard error of ``error_all`` and ``error_unvisited`` over the repetitions.

    ``scores[(method, size)]`` is the list of ``(error_all, error_unvisited)`` of the
    repetitions; the size column is named ``key_name``."""
    rows = []
    for m in methods:
        for n in sizes:
            ea, sa = mean_se([e for e, _ in scores[(m, n)]])
            eu, su = mean_se([u for _, u in scores[(m, n)]])
            rows.append(
                {
                    "method": m,
                    key_name: n,
                    "error_all": ea,
                    "error_unvisited": eu,
                    "error_all_se": sa,
                    "error_unvisited_se": su,
                    "num_repetitions": reps,
                }
            )
    return rows


def error_curves_section(rows, title: str, caption: str):
    """A report section ``(caption, figure)``: the error over all and over unvisited states
    (mean ± s.e., one curve per method) against the number of demonstrations (log axis), from
    :func:`summarise_errors` rows."""
    ys = [("error_all", "error, all states"), ("error_unvisited", "error, unvisited states")]
    x, xlabel = "num_demonstrations", "number of demonstrations"
    plt = report.pyplot()
    fig, axes = plt.subplots(1, len(ys), figsize=(6.5 * len(ys), 4.5), squeeze=False)
    for ax, (col, label) in zip(axes[0], ys, strict=True):
        for m in dict.fromkeys(r["method"] for r in rows):
            sel = [r for r in rows if r["method"] == m]
            se = [0 if not np.isfinite(r[col + "_se"]) else r[col + "_se"] for r in sel]
            ax.errorbar(
                [r[x] for r in sel], [r[col] for r in sel], yerr=se, marker="o", capsize=3, label=m
            )
        ax.set(xlabel=xlabel, ylabel=label, title=title)
        ax.set_xscale("log")
        ax.legend(fontsize=8)
    return caption, fig
