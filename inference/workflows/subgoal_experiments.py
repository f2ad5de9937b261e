"""Part II experiments (thesis ch. 11), one ``behaviorzoo reproduce subgoal-*`` command each.

Every experiment is deterministic given its seed, writes ``results.csv``, figures and a
self-contained ``report.html``, and runs a quick setting by default (``full=True`` for the
thesis-sized one).  Policy prediction error is the mean total variation distance between the
predicted and the expert's action distribution, over all states and over the states no
demonstration visited.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import sample_trajectories
from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference import baselines
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import adjusted_rand_index, policy_error
from behaviorzoo.inference.runner import fit, predictive_policy
from behaviorzoo.models import priors
from behaviorzoo.models import subgoal as sg

from . import report
from .active import STRATEGIES, active_learning
from .registry import get_model
from .results import CellStore, mean_se, read_cells, write_cells, write_results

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
    # Bayesian IRL (issue #11): a N(0, 1) prior on a free reward per state (one-hot state
    # features, the hypothesis class of the MaxEnt IRL baseline), soft value iteration, a
    # Boltzmann expert (β = 1); fitted by NUTS with BAYESIAN_IRL_SAMPLING.
    "bayesian_irl": ("boltzmann-irl", {"features": "one-hot"}),
}

#: NUTS settings of the ``bayesian_irl`` rows when an experiment's ``nuts_sampling`` is None.
#: Two chains, so that R-hat compares chains; NUTS adapts its step size and mass matrix in the
#: warm-up, so it gets more of it than the collapsed Gibbs samplers' 50 / 200.
BAYESIAN_IRL_SAMPLING = {
    "quick": {"num_samples": 150, "num_warmup": 150, "num_chains": 2},
    "full": {"num_samples": 1000, "num_warmup": 500, "num_chains": 2},
}


#: ddBNIRL-T prior for the loop and robot tasks: slow decay over the time lag, few new
#: intentions.  Chosen on held-out loop tasks only (root seeds 1000-1005, never the scored seed
#: 0): the best point of the grid of docs/results/subgoal-loop/tune_ddbnirl_t.py (its
#: ``chosen`` row).  Before, η = 0.1 had been picked on the scored quick runs; the held-out
#: grid put it 0.006 ± 0.005 behind.  The model's defaults are scale 3, η = 1.
TIME_VARYING_SETTINGS = {"decay": priors.ExponentialDecay(10.0), "self_weight": 0.001}
#: ddBNIRL-S self-link weight on random MDPs, whose hitting-time distances are 5-12 steps:
#: with η = 1 a third of the states sit alone (chosen on a separate random MDP, seed 12345).
RANDOM_MDP_SELF_WEIGHT = 0.01


def _sampling(full, sampling, vectorized=False):
    """The collapsed Gibbs samplers' settings: ``sampling`` if given, else quick (150 draws
    after 50 warm-up, 1 chain) or full (1000 after 200, 2 chains).  ``vectorized``: the full
    setting's two chains run as one batched chain (``chain_method="vectorized"``; on one CPU
    device that costs about 5 ms per sweep of both at 10 demonstrations of a 100-state random
    MDP, against 8 ms for one chain after the other)."""
    if sampling is not None:
        return sampling
    if full:
        chains = {"chain_method": "vectorized"} if vectorized else {}
        return {"num_samples": 1000, "num_warmup": 200, "num_chains": 2, **chains}
    return {"num_samples": 150, "num_warmup": 50, "num_chains": 1}


def _nuts_sampling(full, nuts_sampling):
    if nuts_sampling is not None:
        return nuts_sampling
    return dict(BAYESIAN_IRL_SAMPLING["full" if full else "quick"])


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


def _seed(key) -> int:
    return int(jax.random.randint(key, (), 0, 2**30))


def _fit(method, key, demos, mdp, sampling, **extra):
    """Fit ``method``'s model (:data:`MODEL_OF`; ``extra`` adds to or overrides its settings)
    with the seed drawn from ``key``."""
    name, kw = MODEL_OF[method]
    return fit(
        get_model(name),
        demos,
        mdp=mdp,
        seed=_seed(key),
        progress_bar=False,
        **sampling,
        **{**kw, **extra},
    )


def _visited(demos, S) -> np.ndarray:
    mask = np.asarray(demos.mask)
    return np.bincount(np.asarray(demos.states)[mask], minlength=S) > 0


def _positive(name, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    return value


def _settings_text(sampling: dict, prefix: str = "") -> str:
    """A sampler settings dict as ``cells.csv``'s settings text (keys sorted)."""
    return " ".join(f"{prefix}{k}={v}" for k, v in sorted(sampling.items()))


def _summarise(scores, methods, sizes, reps, key_name="num_demonstrations"):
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


def _curve_figure(rows, x, ys, title, xlabel, logx=True):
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
        if logx:
            ax.set_xscale("log")
        ax.legend(fontsize=8)
    return fig


def _write(out: Path, title: str, full: bool, rows, sections, extra_csv=None, intro=""):
    """``results.csv`` (+ extra CSVs), ``figure.png`` (the first figure) and ``report.html``."""
    csvs = {"results.csv": rows, **(extra_csv or {})}
    write_results(
        out, title=title, full=full, table=rows, csvs=csvs, sections=sections, intro=intro
    )


def _policy_section(name, pi, sd, mdp, visits):
    return (
        f"{name}: predicted policy over all cells",
        report.policy_figure(
            pi, sd, np.asarray(mdp.coords), np.asarray(mdp.action_displacement()), visits
        ),
    )


def _subgoal_posterior_exact(mdp, demos, likelihood, discount=0.9, beta=sg.DEFAULT_BETA):
    """``p(g | D)`` of a single subgoal explaining every step (uniform prior over all states),
    exactly, from the models' own step flattening and score tables."""
    steps = sg.observed_steps(demos, mdp)
    cand = sg.candidate_states(None, mdp, steps)
    scores = sg.subgoal_scores(mdp, cand, discount=discount, likelihood=likelihood)
    logp = jax.nn.log_softmax(beta * scores, axis=-1)  # [G, S, A]
    ll = np.asarray(logp[:, steps.state, steps.action]).sum(1)
    return np.exp(ll - jax.nn.logsumexp(ll))


#: Methods of ``reproduce subgoal-gridworld``; a method's fit key is its index here.
GRIDWORLD_METHODS = ("bnirl", "ddbnirl_s")
#: Repetitions of the full proof of concept (issue #8 asks for at least 5).
GRIDWORLD_FULL_REPETITIONS = 10


def _gridworld_sections(method, idata, pi, sd, mdp, visits):
    """The report's panels of one proof-of-concept fit: policy, subgoals (and partition)."""
    coords = np.asarray(mdp.coords)
    out = [
        _policy_section(method, pi, sd, mdp, visits.astype(float)),
        (f"{method}: subgoals", report.subgoal_figure(idata, coords)),
    ]
    if method == "ddbnirl_s":
        out.append((f"{method}: partition of the states", report.partition_figure(idata, coords)))
    return out


def reproduce_subgoal_gridworld(
    out,
    *,
    full: bool = False,
    seed: int = 0,
    sampling: dict | None = None,
    num_demonstrations: int | None = None,
    repetitions: int | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Proof of concept (thesis ch. 11): BNIRL vs ddBNIRL-S on a three-region grid world,
    and the likelihood comparison of §10.1 on an expert whose flow piles up at a wall.

    Quick: 8 demonstrations of 12 steps, one repetition; full: 20 demonstrations,
    :data:`GRIDWORLD_FULL_REPETITIONS` repetitions (new demonstrations and fit seeds each).
    Writes ``cells.csv`` (one row per method × repetition, written as each finishes; a rerun
    with the same ``out`` and settings keeps the cells it finds), ``results.csv``
    (``method, num_demonstrations, error_all, error_unvisited`` and their ``_se`` over the
    repetitions, computed from the cells only), ``likelihood.csv`` (posterior mass at the true
    subgoal and the distance of the posterior mode to it, for both likelihoods),
    ``figure.png`` and ``report.html`` (policy arrows over all cells, partitions, subgoal
    posteriors: of repetition 0, when its fits ran in this call).
    """
    out = Path(out)
    sampling = _sampling(full, sampling, vectorized=True)
    n = num_demonstrations or (20 if full else 8)
    reps = _positive("repetitions", repetitions or (GRIDWORLD_FULL_REPETITIONS if full else 1))
    task = tasks.subgoal_gridworld()
    mdp = task.mdp
    S = mdp.num_states
    root = seed_key(seed)
    store = CellStore(
        out,
        experiment="subgoal-gridworld",
        key_fields=("method", "num_demonstrations", "repetition"),
        settings=f"subgoal-gridworld seed={seed} length=12 {_settings_text(sampling)}",
    )
    sections = [
        _policy_section("expert", task.expert, np.zeros_like(task.expert), mdp, np.zeros(S))
    ]
    scores = {(m, n): [] for m in GRIDWORLD_METHODS}
    for r in range(reps):
        # Repetition 0 keeps the keys of the one-repetition runs (``split(root)``); repetition
        # r > 0 draws its data and fits from ``fold_in(root, r)``: a cell's keys depend on its
        # key alone, never on which cells ran before.
        k_data, k_fit, _ = jax.random.split(root if r == 0 else jax.random.fold_in(root, r), 3)
        demos = None
        for i, method in enumerate(GRIDWORLD_METHODS):
            cell = {"method": method, "num_demonstrations": n, "repetition": r}
            row = store.get(**cell)
            if row is None:
                if demos is None:
                    demos = sample_trajectories(k_data, mdp, task.expert, n, 12)
                    visited = _visited(demos, S)
                t0 = time.perf_counter()
                idata = _fit(method, jax.random.fold_in(k_fit, i), demos, mdp, sampling)
                pi, sd = predictive_policy(idata, return_sd=True)
                ea, eu = policy_error(pi, task.expert), policy_error(pi, task.expert, ~visited)
                seconds = time.perf_counter() - t0
                row = {**cell, "error_all": ea, "error_unvisited": eu, "seconds": round(seconds, 1)}
                store.put(row)
                log(
                    f"  rep={r} {method:<10} error all {ea:.3f} unvisited {eu:.3f} "
                    f"({seconds:.1f} s)"
                )
                if r == 0:
                    visits = np.bincount(np.asarray(demos.states).ravel(), minlength=S)
                    sections += _gridworld_sections(method, idata, pi, sd, mdp, visits)
            else:
                log(f"  rep={r} {method:<10} kept from {store.path.name}")
            got = CellStore.floats(store.get(**cell), ("error_all", "error_unvisited"))
            scores[(method, n)].append((got["error_all"], got["error_unvisited"]))
    rows = _summarise(scores, GRIDWORLD_METHODS, (n,), reps)
    k_wall = jax.random.split(root, 3)[2]
    # §10.1: likelihood comparison on the wall task (one subgoal, exact posterior).
    wall = tasks.wall_task()
    wdemos = sample_trajectories(
        k_wall,
        wall.mdp,
        wall.expert,
        30 if full else 10,
        12,
        initial=tasks.west_edge_start(wall.mdp),
    )
    coords = np.asarray(wall.mdp.coords)
    goal = int(wall.goals[0])
    lik_rows = []
    plt = report.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(18, 4.8))
    wv = np.bincount(np.asarray(wdemos.states).ravel(), minlength=wall.mdp.num_states)
    sc = report.grid_scatter(axes[0], coords, wv, "Greys")
    fig.colorbar(sc, ax=axes[0], shrink=0.8)
    axes[0].set_title("visits: the flow runs east, towards the wall")
    for ax, lik in zip(axes[1:], ("bnirl", "normalized"), strict=True):
        post = np.asarray(_subgoal_posterior_exact(wall.mdp, wdemos, lik), np.float64)
        mode = int(np.argmax(post))
        dist_mode = float(np.abs(coords[mode] - coords[goal]).sum())
        lik_rows.append(
            {
                "likelihood": lik,
                "p_true_subgoal": float(post[goal]),
                "mode_distance_to_true": dist_mode,
                "entropy": float(-(post * np.log(np.clip(post, 1e-300, None))).sum()),
            }
        )
        log(
            f"  likelihood {lik:<10} P(true subgoal) {post[goal]:.3f}, mode {dist_mode:.0f} "
            "cells away"
        )
        sc = report.grid_scatter(ax, coords, post, "inferno", vmin=0)
        fig.colorbar(sc, ax=ax, shrink=0.8)
        ax.scatter(*coords[goal], marker="*", s=250, c="cyan", edgecolors="black")
        ax.set_title(f"subgoal posterior, {lik} likelihood (star: truth)")
    sections.append(
        (
            "§10.1: subgoal posterior under BNIRL's exp(αQ*) vs the normalised exp(βQ•) likelihood",
            fig,
        )
    )
    _write(
        out,
        "Subgoal grid world: BNIRL vs ddBNIRL-S, and the likelihood comparison",
        full,
        rows,
        sections,
        {"likelihood.csv": lik_rows},
        intro=(
            f"{n} demonstrations of length 12; policy error = mean total variation; mean ± s.e. "
            f"over {reps} repetition(s)."
        ),
    )
    return rows


def _time_varying_sweep(
    store, task, methods, allowed, sizes, reps, seed, length, sampling, nuts_sampling, log, t_kwargs
):
    """The policy field of the expert's *current* intention, for a time-varying expert.

    The truth is ``p(a | s, g)`` over all states for the intention the expert holds at the
    last step of each demonstration.  ddBNIRL-T predicts each trajectory's current-intention
    policy (``Σ_g p(g | D_k(last)) p(a | s, g)``, averaged over draws); per-state models,
    Bayesian IRL and MaxEnt IRL can only predict one policy for every trajectory.

    One cell of ``store`` per method × number of demonstrations × repetition; a cell found
    there is kept.  The demonstrations of ``(n, r)`` come from ``fold_in(fold_in(root, n), r)``
    and a method's fit key is ``fold_in(k_fit, allowed.index(method))``: the same whichever
    subset of ``allowed`` runs and whichever cells were kept, so rows of separate runs share
    data *and* seeds.

    Returns ``(rows, example, nuts_rows, segmentation)``: ``example`` holds the fits of
    repetition 0 at the largest size that ran in this call (for the report's panels),
    ``nuts_rows`` one :func:`nuts_convergence` row per NUTS fit and ``segmentation`` the
    :func:`_segmentation` row of each method of that example cell that has one.
    """
    mdp = task.mdp
    S = mdp.num_states
    scores = {(m, n): [] for m in methods for n in sizes}
    example = {}
    nuts_rows, seg_rows = [], []
    root = seed_key(seed)
    for n in sizes:
        for r in range(reps):
            k_data, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(root, n), r))
            demos = None
            for m in methods:
                cell = {"method": m, "num_demonstrations": n, "repetition": r}
                row = store.get(**cell)
                if row is not None:
                    log(f"  n={n:3d} rep={r} {m:<12} kept from {store.path.name}")
                else:
                    if demos is None:
                        demos, intent = tasks.sample_intention_trajectories(k_data, task, n, length)
                        truth = task.policies[intent[:, -1]]  # [n, S, A]
                        unvisited = ~_visited(demos, S)
                    row = _time_varying_cell(
                        m,
                        jax.random.fold_in(k_fit, allowed.index(m)),
                        demos,
                        intent,
                        truth,
                        unvisited,
                        mdp,
                        sampling,
                        nuts_sampling,
                        t_kwargs,
                    )
                    idata, pred = row.pop("idata"), row.pop("pred")
                    row = {**cell, **row}
                    store.put(row)
                    conv = json.loads(row["nuts"]) if row.get("nuts") else None
                    log(
                        f"  n={n:3d} rep={r} {m:<12} error all {row['error_all']:.3f} unvisited "
                        f"{row['error_unvisited']:.3f} ({row['seconds']:.1f} s)"
                        + ("  " + nuts_log_text(conv) if conv else "")
                    )
                    if r == 0 and n == sizes[-1]:
                        # idata only for the subgoal models: the report draws their subgoals.
                        example[m] = (idata, pred, truth, demos, intent)
                got = CellStore.floats(row, ("error_all", "error_unvisited", "seconds"))
                scores[(m, n)].append((got["error_all"], got["error_unvisited"]))
                if row.get("nuts"):
                    conv = json.loads(row["nuts"])
                    nuts_rows.append(
                        {
                            "method": m,
                            "num_demonstrations": n,
                            "repetition": r,
                            "seed": conv.pop("seed"),
                            "error_all": got["error_all"],
                            **conv,
                            "seconds": got["seconds"],
                        }
                    )
                if r == 0 and n == sizes[-1] and row.get("ari_mean", "") != "":
                    # cells written before ari_within_mean existed lack it: an empty cell
                    have = [f for f in SEGMENTATION_FIELDS if f in row]
                    seg_rows.append({"method": m, **CellStore.floats(row, have)})
    return _summarise(scores, methods, sizes, reps), example, nuts_rows, seg_rows


def _time_varying_cell(
    m, key, demos, intent, truth, unvisited, mdp, sampling, nuts_sampling, t_kwargs
):
    """One fit of :func:`_time_varying_sweep`: the cell's results (errors, seconds, the NUTS
    diagnostics as JSON, the segmentation ARI) plus ``idata`` and ``pred`` for the report."""
    n = truth.shape[0]
    t0 = time.perf_counter()
    idata, nuts = None, ""
    if m == "maxent_irl":
        pred = np.broadcast_to(np.asarray(baselines.maxent_irl(demos, mdp).policy), truth.shape)
    elif m == "bayesian_irl":
        fitted = _fit(m, key, demos, mdp, nuts_sampling)
        pred = np.broadcast_to(predictive_policy(fitted), truth.shape)
        nuts = json.dumps({"seed": int(fitted.posterior.attrs["seed"]), **nuts_convergence(fitted)})
    else:
        extra = t_kwargs if m == "ddbnirl_t" else {}
        idata = _fit(m, key, demos, mdp, sampling, **extra)
        if m == "ddbnirl_t":
            pred = np.asarray(idata.predictive["current_policy"].values)
        else:
            pred = np.broadcast_to(predictive_policy(idata), truth.shape)
    seconds = time.perf_counter() - t0
    ea = float(np.mean([policy_error(pred[j], truth[j]) for j in range(n)]))
    eu = float(np.mean([policy_error(pred[j], truth[j], unvisited) for j in range(n)]))
    seg = _segmentation(idata, demos, intent, mdp) or dict.fromkeys(SEGMENTATION_FIELDS, "")
    return {
        "error_all": ea,
        "error_unvisited": eu,
        "seconds": round(seconds, 1),
        **seg,
        "nuts": nuts,
        "idata": idata,
        "pred": pred,
    }


def _segmentation(idata, demos, intent, mdp) -> dict | None:
    """ARI between the sampled step partitions and the true intentions (ddBNIRL-T; None for a
    model whose customers are not the time steps), averaged over up to 200 draws.

    ``ari_mean`` pools the steps of all demonstrations.  ddBNIRL-T links a step only to
    earlier steps of its own trajectory, so no table spans two demonstrations and this pooled
    index falls towards 0 as demonstrations are added, however well each one is segmented
    (``docs/results/subgoal-loop/segmentation_check.py``).  ``ari_within_mean`` is the index
    inside each demonstration that holds more than one intention, averaged over those
    (empty if none does); ``ari_best_draw`` is the pooled index of the highest-log-joint draw.
    """
    if idata is None or "step_time" not in idata.constant_data:
        return None
    lj = idata.sample_stats["log_joint"].values.reshape(-1)
    z = idata.posterior["partition"].values.reshape((lj.shape[0], -1))
    steps = sg.observed_steps(demos, mdp)  # the model's customers, in its order
    true = np.asarray(intent)[steps.trajectory, steps.time]
    draws = z[:: max(1, len(z) // 200)]
    num_demos = int(steps.trajectory.max()) + 1
    masks = [m for m in (steps.trajectory == k for k in range(num_demos)) if len(set(true[m])) > 1]
    within = [np.mean([adjusted_rand_index(zi[m], true[m]) for m in masks]) for zi in draws]
    return {
        "ari_mean": float(np.mean([adjusted_rand_index(zi, true) for zi in draws])),
        "ari_within_mean": float(np.mean(within)) if masks else "",
        "ari_best_draw": float(adjusted_rand_index(z[int(np.argmax(lj))], true)),
    }


#: the columns :func:`_segmentation` adds to a ddBNIRL-T cell
SEGMENTATION_FIELDS = ("ari_mean", "ari_within_mean", "ari_best_draw")

LOOP_METHODS = ("ddbnirl_t", "ddbnirl_s", "bnirl", "maxent_irl", "bayesian_irl")


def reproduce_subgoal_loop(
    out,
    *,
    full: bool = False,
    seed: int = 0,
    methods=LOOP_METHODS,
    sizes=None,
    repetitions: int | None = None,
    sampling: dict | None = None,
    nuts_sampling: dict | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """The loop task (thesis ch. 11): a corridor walked back and forth, so every state is
    passed with two intentions.  Only a time-varying model can predict the next step.

    Metric: error of the current intention's policy field (mean TV over all / unvisited
    states, see :func:`_time_varying_sweep`) against the number of demonstrations (quick:
    2, 6 × 2 repetitions; full: 1, 2, 5, 10, 20 × 10).  ``bayesian_irl`` is Bayesian IRL
    (``boltzmann-irl``, one-hot state features, the observed actions scored) by NUTS with
    ``nuts_sampling`` (default :data:`BAYESIAN_IRL_SAMPLING`); its R-hat / ESS per fit go to
    ``nuts_diagnostics.csv``.  Resumable: ``cells.csv`` holds one row per method × size ×
    repetition, written as each finishes, and a rerun with the same ``out`` and settings keeps
    the cells it finds (:func:`_time_varying_experiment`).
    """
    sizes = sizes or ((1, 2, 5, 10, 20) if full else (2, 6))
    reps = repetitions or (10 if full else 2)
    return _time_varying_experiment(
        out,
        tasks.loop_task(),
        methods,
        LOOP_METHODS,
        sizes,
        reps,
        seed,
        20,
        sampling,
        full,
        log,
        "Loop task: time-varying intentions",
        "loop task",
        "Trajectories of 20 steps; the truth is the policy field of the intention the expert "
        "holds at the last step of each demonstration.",
        "subgoal-loop",
        nuts_sampling=nuts_sampling,
    )


def _error_curves(rows, title, caption):
    fig = _curve_figure(
        rows,
        "num_demonstrations",
        [("error_all", "error, all states"), ("error_unvisited", "error, unvisited states")],
        title,
        "number of demonstrations",
    )
    return caption, fig


def _time_varying_experiment(
    out,
    task,
    methods,
    allowed,
    sizes,
    reps,
    seed,
    length,
    sampling,
    full,
    log,
    title,
    plot_title,
    intro,
    experiment,
    nuts_sampling=None,
):
    """Shared body of the loop and robot experiments (see :func:`_time_varying_sweep`):
    ``cells.csv`` (one row per method × size × repetition, kept on a rerun with the same
    ``out`` and settings), then ``results.csv``, ``segmentation.csv`` and
    ``nuts_diagnostics.csv`` from the cells alone, ``figure.png`` and ``report.html``."""
    out = Path(out)
    unknown = sorted(set(methods) - set(allowed))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected some of {list(allowed)}")
    reps = _positive("repetitions", reps)
    sampling = _sampling(full, sampling, vectorized=True)
    nuts_sampling = _nuts_sampling(full, nuts_sampling)
    store = CellStore(
        out,
        experiment=experiment,
        key_fields=("method", "num_demonstrations", "repetition"),
        settings=(
            f"{experiment} seed={seed} length={length} {_settings_text(sampling)} "
            f"{_settings_text(nuts_sampling, 'nuts_')} "
            + " ".join(f"t_{k}={v!r}" for k, v in sorted(TIME_VARYING_SETTINGS.items()))
        ),
    )
    t_start = time.perf_counter()
    rows, example, nuts_rows, seg = _time_varying_sweep(
        store,
        task,
        methods,
        allowed,
        sizes,
        reps,
        seed,
        length,
        sampling,
        nuts_sampling,
        log,
        TIME_VARYING_SETTINGS,
    )
    sections = [_error_curves(rows, plot_title, "current-intention policy error")]
    sections += _example_sections(task, example)
    extra = {"segmentation.csv": seg} if seg else {}
    if nuts_rows:
        extra["nuts_diagnostics.csv"] = nuts_rows
    intro += (
        f" Mean ± s.e. over {reps} repetition(s); {time.perf_counter() - t_start:.0f} s in this "
        "call; the example panels show the fits of repetition 0 at the largest size that ran in "
        "this call (none if its cells were kept from cells.csv)."
    )
    _write(out, title, full, rows, sections, extra or None, intro=intro)
    return rows


def _example_sections(task, example):
    mdp = task.mdp
    coords = np.asarray(mdp.coords)
    S = mdp.num_states
    out = []
    for m, (idata, pred, _truth, demos, _intent) in example.items():
        visits = np.bincount(np.asarray(demos.states)[np.asarray(demos.mask)], minlength=S)
        out.append(
            (
                f"{m}: predicted policy of the last demonstration's current intention",
                report.policy_figure(
                    pred[-1],
                    np.zeros_like(pred[-1]),
                    coords,
                    np.asarray(mdp.action_displacement()),
                    visits.astype(float),
                ),
            )
        )
        if idata is not None:
            out.append((f"{m}: subgoals and segmentation", report.subgoal_figure(idata, coords)))
    if example:
        _, _, truth, demos, intent = next(iter(example.values()))
        plt = report.pyplot()
        fig, ax = plt.subplots(figsize=(7, 3))
        seg = np.where(np.asarray(demos.mask), intent, -1).astype(float)
        seg[seg < 0] = np.nan
        ax.imshow(seg, aspect="auto", cmap="tab10", interpolation="nearest")
        ax.set(xlabel="time step", ylabel="trajectory", title="true intentions")
        out.append(("true segmentation", fig))
    return out


RANDOM_METHODS = (
    "bnirl",
    "bnirl_normalized",
    "ddbnirl_s",
    "maxent_irl",
    "ddbnirl_s_bnirl_likelihood",
    "bayesian_irl",
)


def reproduce_subgoal_random_mdp(
    out,
    *,
    full: bool = False,
    seed: int = 0,
    methods=RANDOM_METHODS,
    sizes=None,
    repetitions: int | None = None,
    sampling: dict | None = None,
    nuts_sampling: dict | None = None,
    num_states: int = 100,
    locality: int | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Random MDPs (thesis ch. 11): |S| = 100, |A| = 4, 3-5 successors with Dirichlet(1)
    weights, an expert whose states are split among 3 subgoals by the dynamics distance.

    Policy prediction error over all and over unvisited states against the number of
    demonstrations (trajectories of 10 steps; quick: 2, 10 × 2 random MDPs; full: 1, 2, 5, 10,
    20, 50 × 10), for BNIRL (Michini & How's original), BNIRL's CRP with the normalised
    likelihood, ddBNIRL-S, MaxEnt IRL, ddBNIRL-S with BNIRL's likelihood and Bayesian IRL
    (``bayesian_irl``: ``boltzmann-irl`` with one-hot state features by NUTS with
    ``nuts_sampling``, default :data:`BAYESIAN_IRL_SAMPLING`; R-hat / ESS per fit in
    ``nuts_diagnostics.csv``).  ``locality=r`` uses random MDPs whose successors lie within
    ``r`` steps on a ring (``reproduce subgoal-random-mdp-local``: r = 3); None the expander
    family.  A method's fit key depends on its place in :data:`RANDOM_METHODS`, not in
    ``methods``, so rows of runs with different ``methods`` share data and seeds.

    Resumable: ``cells.csv`` holds one row per method × size × MDP (errors, seconds, the NUTS
    diagnostics as JSON), written as each finishes; a rerun with the same ``out`` and
    settings keeps the cells it finds, and ``results.csv`` and ``nuts_diagnostics.csv`` are
    computed from the cells alone.
    """
    out = Path(out)
    unknown = sorted(set(methods) - set(RANDOM_METHODS))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected some of {list(RANDOM_METHODS)}")
    sizes = sizes or ((1, 2, 5, 10, 20, 50) if full else (2, 10))
    reps = _positive("repetitions", repetitions or (10 if full else 2))
    sampling = _sampling(full, sampling, vectorized=True)
    nuts_sampling = _nuts_sampling(full, nuts_sampling)
    experiment = "subgoal-random-mdp" + ("" if locality is None else "-local")
    store = CellStore(
        out,
        experiment=experiment,
        key_fields=("method", "num_demonstrations", "mdp"),
        settings=(
            f"subgoal-random-mdp seed={seed} states={num_states} locality={locality} length=10 "
            f"self_weight={RANDOM_MDP_SELF_WEIGHT} {_settings_text(sampling)} "
            f"{_settings_text(nuts_sampling, 'nuts_')}"
        ),
    )
    scores = {(m, n): [] for m in methods for n in sizes}
    nuts_rows = []
    root = seed_key(seed)
    t_start = time.perf_counter()
    for r in range(reps):
        task = None
        for n in sizes:
            k_data, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(root, n), r))
            demos = None
            for m in methods:
                cell = {"method": m, "num_demonstrations": n, "mdp": r}
                row = store.get(**cell)
                if row is not None:
                    log(f"  mdp={r} n={n:3d} {m:<27} kept from {store.path.name}")
                else:
                    if task is None:
                        task = tasks.random_subgoal_task(
                            jax.random.fold_in(root, 10_000 + r), num_states, locality=locality
                        )
                        mdp = task.mdp
                        uniform = np.full(mdp.num_states, 1.0 / mdp.num_states)
                    if demos is None:
                        demos = sample_trajectories(
                            k_data, mdp, task.expert, n, 10, initial=uniform
                        )
                        unvisited = ~_visited(demos, mdp.num_states)
                    key = jax.random.fold_in(k_fit, RANDOM_METHODS.index(m))
                    t0 = time.perf_counter()
                    nuts = ""
                    if m == "maxent_irl":
                        pi = np.asarray(baselines.maxent_irl(demos, mdp).policy)
                    elif m == "bayesian_irl":
                        idata = _fit(m, key, demos, mdp, nuts_sampling)
                        pi = predictive_policy(idata)
                        nuts = json.dumps(
                            {"seed": int(idata.posterior.attrs["seed"]), **nuts_convergence(idata)}
                        )
                    else:
                        extra = {"self_weight": RANDOM_MDP_SELF_WEIGHT} if "ddbnirl_s" in m else {}
                        pi = predictive_policy(_fit(m, key, demos, mdp, sampling, **extra))
                    seconds = time.perf_counter() - t0
                    ea = policy_error(pi, task.expert)
                    eu = policy_error(pi, task.expert, unvisited)
                    row = {
                        **cell,
                        "error_all": float(ea),
                        "error_unvisited": float(eu),
                        "seconds": round(seconds, 1),
                        "nuts": nuts,
                    }
                    store.put(row)
                    log(
                        f"  mdp={r} n={n:3d} {m:<27} error all {ea:.3f} unvisited {eu:.3f} "
                        f"({seconds:.1f} s)"
                        + ("  " + nuts_log_text(json.loads(nuts)) if nuts else "")
                    )
                got = CellStore.floats(row, ("error_all", "error_unvisited", "seconds"))
                scores[(m, n)].append((got["error_all"], got["error_unvisited"]))
                if row.get("nuts"):
                    conv = json.loads(row["nuts"])
                    nuts_rows.append(
                        {
                            "method": m,
                            "num_demonstrations": n,
                            "mdp": r,
                            "seed": conv.pop("seed"),
                            "error_all": got["error_all"],
                            **conv,
                            "seconds": got["seconds"],
                        }
                    )
    rows = _summarise(scores, methods, sizes, reps)
    sections = [_error_curves(rows, "random MDPs", "policy prediction error")]
    _write(
        out,
        "Random MDPs: policy prediction error",
        full,
        rows,
        sections,
        {"nuts_diagnostics.csv": nuts_rows} if nuts_rows else None,
        intro=(
            f"|S| = {num_states}, |A| = 4, K = 3 subgoals; "
            + (
                "uniformly random successors (expander)"
                if locality is None
                else f"successors within {locality} steps on a ring (locality)"
            )
            + f"; mean ± s.e. over {reps} random MDPs; {time.perf_counter() - t_start:.0f} s "
            "in this call."
        ),
    )
    return rows


#: Environments of ``reproduce subgoal-active``: the three-region subgoal grid (one MDP; its
#: repetitions differ in the start demonstration and the seeds), random MDPs whose successors
#: lie within 3 ring steps (``subgoal-random-mdp-local``) and the expander family.
ACTIVE_ENVIRONMENTS = ("grid", "local", "expander")
#: Pairs of strategies whose paired error differences ``first − second`` are reported.
ACTIVE_COMPARISONS = (("entropy", "random"), ("information", "random"), ("entropy", "information"))
_CELL_FIELDS = (
    "environment",
    "answer_length",
    "strategy",
    "mdp",
    "num_queries",
    "error_all",
    "error_unvisited",
    "max_entropy",
    "queried_state",
    "seconds",
    "settings",
)


def _t_quantile(p: float, df: int) -> float:
    """Quantile of Student's t with ``df`` degrees of freedom (``p > 0.5``), by bisection on
    ``F(t) = 1 − I_{df/(df+t²)}(df/2, 1/2) / 2`` (the regularised incomplete beta ``I``)."""
    from jax.scipy.special import betainc

    def cdf(t):
        return 1.0 - 0.5 * float(betainc(0.5 * df, 0.5, df / (df + t * t)))

    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return 0.5 * (lo + hi)


def _paired_interval(diff) -> tuple[float, float, float]:
    """Mean of paired differences and its 95 % t-interval ``(mean, low, high)`` (NaN-free
    entries only; NaN bounds with fewer than two)."""
    d = np.asarray([x for x in diff if np.isfinite(x)], float)
    if d.size == 0:
        return float("nan"), float("nan"), float("nan")
    if d.size < 2:
        return float(d.mean()), float("nan"), float("nan")
    half = _t_quantile(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


def _active_task(environment, root, r, num_states):
    """Task of repetition ``r`` and the ddBNIRL-S settings used on it."""
    if environment == "grid":
        return tasks.subgoal_gridworld(), {}
    task = tasks.random_subgoal_task(
        jax.random.fold_in(root, 20_000 + r),
        num_states,
        locality=3 if environment == "local" else None,
    )
    return task, {"self_weight": RANDOM_MDP_SELF_WEIGHT}


def _cell_curves(rows, num_queries):
    """``(errors_all [Q+1], errors_unvisited [Q+1])`` of one cell's rows, or None if the
    rows do not hold the whole curve."""
    by_q = {int(r["num_queries"]): r for r in rows}
    if set(by_q) != set(range(num_queries + 1)):
        return None
    ea = np.asarray([float(by_q[q]["error_all"]) for q in range(num_queries + 1)])
    eu = np.asarray([float(by_q[q]["error_unvisited"]) for q in range(num_queries + 1)])
    return ea, eu


def _active_summary(curves, environments, lengths, reps, Q):
    """Per-strategy curves (mean ± s.e.) with paired differences against random queries,
    and the table of every comparison of :data:`ACTIVE_COMPARISONS`."""
    rows, paired = [], []
    for env in environments:
        for L in lengths:

            def err(s, q, j, env=env, L=L):
                return np.asarray([curves[(env, L, s, r)][j][q] for r in range(reps)])

            for s in STRATEGIES:
                for q in range(Q + 1):
                    ea, sa = mean_se(err(s, q, 0))
                    eu, su = mean_se(err(s, q, 1))
                    row = {
                        "environment": env,
                        "answer_length": L,
                        "strategy": s,
                        "num_queries": q,
                        "error_all": ea,
                        "error_all_se": sa,
                        "error_unvisited": eu,
                        "error_unvisited_se": su,
                        "num_mdps": reps,
                    }
                    for j, part in enumerate(("all", "unvisited")):
                        m, lo, hi = (
                            _paired_interval(err(s, q, j) - err("random", q, j))
                            if s != "random"
                            else (float("nan"),) * 3
                        )
                        row[f"diff_vs_random_{part}"] = m
                        row[f"diff_vs_random_{part}_ci_low"] = lo
                        row[f"diff_vs_random_{part}_ci_high"] = hi
                    rows.append(row)
            for a, b in ACTIVE_COMPARISONS:
                for q in range(1, Q + 1):
                    row = {
                        "environment": env,
                        "answer_length": L,
                        "comparison": f"{a} - {b}",
                        "num_queries": q,
                    }
                    for j, part in enumerate(("all", "unvisited")):
                        d = err(a, q, j) - err(b, q, j)
                        m, lo, hi = _paired_interval(d)
                        row[f"mean_diff_{part}"] = m
                        row[f"ci_low_{part}"] = lo
                        row[f"ci_high_{part}"] = hi
                        row[f"num_first_better_{part}"] = int(np.sum(d < 0))
                    row["num_mdps"] = reps
                    paired.append(row)
    return rows, paired


def _active_figure(rows, environments, lengths):
    plt = report.pyplot()
    cols = [(e, L) for e in environments for L in lengths]
    fig, axes = plt.subplots(3, len(cols), figsize=(6 * len(cols), 12), squeeze=False)
    for c, (env, L) in enumerate(cols):
        sel = [r for r in rows if r["environment"] == env and r["answer_length"] == L]
        for i, (col, label) in enumerate(
            (("error_all", "error, all states"), ("error_unvisited", "error, unvisited states"))
        ):
            ax = axes[i, c]
            for s in STRATEGIES:
                rs = [r for r in sel if r["strategy"] == s]
                se = [r[col + "_se"] if np.isfinite(r[col + "_se"]) else 0 for r in rs]
                ax.errorbar(
                    [r["num_queries"] for r in rs],
                    [r[col] for r in rs],
                    yerr=se,
                    marker="o",
                    ms=3,
                    capsize=2,
                    label=s,
                )
            ax.set(xlabel="number of queries", ylabel=label, title=f"{env}, answers of {L} step(s)")
            ax.legend(fontsize=8)
        ax = axes[2, c]
        for s in ("entropy", "information"):
            rs = [r for r in sel if r["strategy"] == s and r["num_queries"] > 0]
            x = [r["num_queries"] for r in rs]
            ax.plot(x, [r["diff_vs_random_all"] for r in rs], marker="o", ms=3, label=s)
            ax.fill_between(
                x,
                [r["diff_vs_random_all_ci_low"] for r in rs],
                [r["diff_vs_random_all_ci_high"] for r in rs],
                alpha=0.2,
            )
        ax.axhline(0.0, color="black", lw=0.8)
        ax.set(
            xlabel="number of queries",
            ylabel="error − random's error (all states)",
            title="paired difference to random queries, 95 % CI",
        )
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def reproduce_subgoal_active(
    out,
    *,
    full: bool = False,
    seed: int = 0,
    environments=None,
    num_queries: int | None = None,
    repetitions: int | None = None,
    answer_lengths=(1,),
    initial_length: int = 10,
    sampling: dict | None = None,
    num_states: int = 100,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Active learning (thesis §11.4): ddBNIRL-S querying the state of highest predictive
    entropy (the thesis' rule), of highest mutual information between action and subgoal, or
    a random state, never the same state twice, starting from one expert demonstration of
    ``initial_length`` steps.

    Environments (:data:`ACTIVE_ENVIRONMENTS`): ``"grid"`` (the 10 × 10 three-region subgoal
    grid, ddBNIRL-S defaults), ``"local"`` (random MDPs with successors within 3 ring steps)
    and ``"expander"`` (uniformly random successors), both with ``num_states`` states and
    η = :data:`RANDOM_MDP_SELF_WEIGHT`.  Quick: grid and local, 3 repetitions, 5 queries;
    full: grid and local, 10 repetitions, 30 queries.  Each answer is the expert's action at
    the queried state (``answer_lengths`` 1) or an expert trajectory of that many steps from
    it (:func:`~behaviorzoo.inference.workflows.active.active_learning`).

    The strategies are paired: within a repetition they share the MDP, the start
    demonstration, the fits' seeds and the expert's answer at each state, so the reported
    differences are paired differences (mean over repetitions ± the 95 % t-interval).

    Writes ``cells.csv`` (one learning curve per environment × answer length × strategy ×
    repetition, written as each finishes; a rerun with the same ``out`` and settings keeps
    the cells it finds and computes only the missing ones), ``results.csv`` (per strategy and
    number of queries: error over all / unvisited states, mean ± s.e., and the paired
    difference to random queries with its 95 % interval), ``paired.csv`` (every comparison of
    :data:`ACTIVE_COMPARISONS`), ``figure.png`` and ``report.html``.  Refits of a data size
    seen before read their compiled sampler from ``fit``'s per-process compilation cache, and
    round 0 (the start demonstration, the same fit seed) is fitted once per repetition and
    handed to the other strategies' cells (the same draws a refit would give).
    """
    out = Path(out)
    environments = tuple(environments or ("grid", "local"))
    unknown = sorted(set(environments) - set(ACTIVE_ENVIRONMENTS))
    if unknown or not environments:
        raise ValueError(
            f"environments: unknown {unknown}; expected some of {list(ACTIVE_ENVIRONMENTS)}"
        )
    lengths = tuple(answer_lengths)
    if not lengths or any(isinstance(L, bool) or not isinstance(L, int) or L < 1 for L in lengths):
        raise ValueError(f"answer_lengths: expected integers >= 1, got {answer_lengths!r}")
    Q = num_queries or (30 if full else 5)
    reps = repetitions or (10 if full else 3)
    if isinstance(Q, bool) or not isinstance(Q, int) or Q < 1:
        raise ValueError(f"num_queries: expected an integer >= 1, got {num_queries!r}")
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ValueError(f"repetitions: expected an integer >= 1, got {repetitions!r}")
    sampling = _sampling(full, sampling)
    settings = f"seed={seed} queries={Q} states={num_states} start={initial_length} " + " ".join(
        f"{k}={v}" for k, v in sorted(sampling.items())
    )
    cells_path = out / "cells.csv"
    cell_rows = read_cells(cells_path, _CELL_FIELDS, "subgoal-active")
    done = {}
    for r in cell_rows:
        key = (r["environment"], int(r["answer_length"]), r["strategy"], int(r["mdp"]))
        if r["settings"] == settings:
            done.setdefault(key, []).append(r)
    root = seed_key(seed)
    model = get_model("ddbnirl-s")
    curves = {}
    t_start = time.perf_counter()
    for env in environments:
        for r in range(reps):
            task, model_kwargs = _active_task(env, root, r, num_states)
            env_id = ACTIVE_ENVIRONMENTS.index(env)  # the seeds do not depend on the list
            mdp = task.mdp
            S = mdp.num_states
            k_init, k_learn = jax.random.split(
                jax.random.fold_in(jax.random.fold_in(root, 30_000 + env_id), r)
            )
            init = first = None  # ``first``: the round-0 fit, the same for every cell here
            for L in lengths:
                for s in STRATEGIES:
                    key = (env, L, s, r)
                    kept = _cell_curves(done.get(key, []), Q)
                    if kept is not None:
                        curves[key] = kept
                        log(f"  {env} L={L} mdp={r} {s:<11} kept from {cells_path.name}")
                        continue
                    if init is None:  # the same start demonstration for every strategy
                        init = sample_trajectories(
                            k_init, mdp, task.expert, 1, initial_length, initial=np.ones(S) / S
                        )
                    t0 = time.perf_counter()
                    res = active_learning(
                        k_learn,
                        model,
                        mdp,
                        task.expert,
                        Q,
                        s,
                        initial=init,
                        answer_length=L,
                        fit_kwargs=sampling,
                        initial_posterior=first,
                        **model_kwargs,
                    )
                    first = res.initial_posterior
                    seconds = time.perf_counter() - t0
                    curves[key] = (res.errors, res.errors_unvisited)
                    cell_rows = [
                        c
                        for c in cell_rows
                        if (
                            c["environment"],
                            int(c["answer_length"]),
                            c["strategy"],
                            int(c["mdp"]),
                            c["settings"],
                        )
                        != (env, L, s, r, settings)
                    ]
                    for q in range(Q + 1):
                        cell_rows.append(
                            {
                                "environment": env,
                                "answer_length": L,
                                "strategy": s,
                                "mdp": r,
                                "num_queries": q,
                                "error_all": float(res.errors[q]),
                                "error_unvisited": float(res.errors_unvisited[q]),
                                "max_entropy": float(res.max_entropy[q]),
                                "queried_state": int(res.queried_states[q]) if q < Q else "",
                                "seconds": round(seconds, 1),
                                "settings": settings,
                            }
                        )
                    write_cells(cells_path, cell_rows)
                    log(
                        f"  {env} L={L} mdp={r} {s:<11} error all {res.errors[0]:.3f} -> "
                        f"{res.errors[-1]:.3f}, unvisited {res.errors_unvisited[0]:.3f} -> "
                        f"{res.errors_unvisited[-1]:.3f} ({seconds:.1f} s)"
                    )
    rows, paired = _active_summary(curves, environments, lengths, reps, Q)
    fig = _active_figure(rows, environments, lengths)
    final = [p for p in paired if p["num_queries"] == Q]
    _write(
        out,
        "Active learning: entropy, information and random queries (ddBNIRL-S)",
        full,
        rows,
        [("learning curves and paired differences to random queries", fig)],
        {"paired.csv": paired},
        intro=(
            f"{reps} repetitions per environment ({', '.join(environments)}), {Q} queries, "
            f"answers of {' / '.join(map(str, lengths))} step(s), one start demonstration of "
            f"{initial_length} steps; the strategies share each repetition's MDP, start "
            "demonstration, fit seeds and expert answers.  Paired differences after the last "
            "query (mean, 95 % t-interval over repetitions, all / unvisited states): "
            + "; ".join(
                f"{p['environment']} L={p['answer_length']} {p['comparison']}: "
                f"{p['mean_diff_all']:+.3f} [{p['ci_low_all']:+.3f}, {p['ci_high_all']:+.3f}]"
                f" / {p['mean_diff_unvisited']:+.3f} [{p['ci_low_unvisited']:+.3f}, "
                f"{p['ci_high_unvisited']:+.3f}]"
                for p in final
            )
            + f".  Computed in {time.perf_counter() - t_start:.0f} s."
        ),
    )
    return rows


ROBOT_METHODS = ("ddbnirl_t", "ddbnirl_s", "bnirl")


def reproduce_subgoal_robot(
    out,
    *,
    full: bool = False,
    seed: int = 0,
    methods=ROBOT_METHODS,
    sizes=None,
    repetitions: int | None = None,
    sampling: dict | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """SYNTHETIC stand-in for the thesis' robot experiment (the KUKA recordings are not
    available): a planar end-effector on a 10 × 10 grid (8 moves, slip 0.1) visiting three
    targets in a recurring order.  Current-intention policy error as for the loop task, and the
    segmentation of each trajectory into intentions (``segmentation.csv``: adjusted Rand index
    of the sampled time-step partitions to the true intentions, of repetition 0 at the largest
    size; every ddBNIRL-T cell's ARI is in ``cells.csv``).  Quick: 3 demonstrations × 1
    repetition; full: 2, 5, 10 × 5.  Resumable like ``subgoal-loop``.
    """
    sizes = sizes or ((2, 5, 10) if full else (3,))
    reps = repetitions or (5 if full else 1)
    return _time_varying_experiment(
        out,
        tasks.robot_standin(),
        methods,
        ROBOT_METHODS,
        sizes,
        reps,
        seed,
        40,
        sampling,
        full,
        log,
        "Robot stand-in (SYNTHETIC data, not the thesis' recordings)",
        "robot stand-in (synthetic)",
        "Trajectories of 40 steps through three recurring targets.",
        "subgoal-robot",
    )


EXPERIMENTS = {
    "subgoal-gridworld": reproduce_subgoal_gridworld,
    "subgoal-loop": reproduce_subgoal_loop,
    "subgoal-random-mdp": reproduce_subgoal_random_mdp,
    "subgoal-random-mdp-local": partial(reproduce_subgoal_random_mdp, locality=3),
    "subgoal-active": reproduce_subgoal_active,
    "subgoal-robot": reproduce_subgoal_robot,
}
