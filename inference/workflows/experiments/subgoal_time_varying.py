"""Part II with time-varying intentions (thesis ch. 11): the loop task and the synthetic robot
stand-in, where one state is passed with several intentions and only ddBNIRL-T, whose
customers are the time steps, can predict the policy of the intention the expert holds now
(``reproduce subgoal-loop``, ``reproduce subgoal-robot``).

Both experiments share one resumable sweep (:func:`time_varying_sweep`): one cell per method
× number of demonstrations × repetition, scored by the error of the current intention's policy
field (:mod:`~behaviorzoo.inference.workflows.experiments.common`), and, for ddBNIRL-T, by how
well its time-step partition segments each demonstration into intentions.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.datasets.checks import integer
from behaviorzoo.inference import baselines
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import adjusted_rand_index, policy_error
from behaviorzoo.inference.numpyro.predict import draws as variable_draws
from behaviorzoo.inference.numpyro.predict import predictive_policy
from behaviorzoo.models import priors
from behaviorzoo.models import subgoal as sg

from .. import report
from ..results import CellStore, write_results
from .common import (
    bayesian_irl_sampling,
    collapsed_sampling,
    error_curves_section,
    fit_method,
    nuts_cell_text,
    nuts_log_text,
    nuts_row,
    sampling_text,
    summarise_errors,
    visited_states,
)

#: ddBNIRL-T prior for the loop and robot tasks: slow decay over the time lag, few new
#: intentions.  Chosen on held-out loop tasks only (root seeds 1000-1005, never the scored seed
#: 0): the best point of the grid of docs/results/subgoal-loop/tune_ddbnirl_t.py (its
#: ``chosen`` row).  Before, η = 0.1 had been picked on the scored quick runs; the held-out
#: grid put it 0.006 ± 0.005 behind.  The model's defaults are scale 3, η = 1.
TIME_VARYING_SETTINGS = {"decay": priors.ExponentialDecay(10.0), "self_weight": 0.001}

#: Methods of ``reproduce subgoal-loop``; a method's fit key is its index here.
LOOP_METHODS = ("ddbnirl_t", "ddbnirl_s", "bnirl", "maxent_irl", "bayesian_irl")
#: Methods of ``reproduce subgoal-robot``; a method's fit key is its index here.
ROBOT_METHODS = ("ddbnirl_t", "ddbnirl_s", "bnirl")
#: The columns :func:`_segmentation` adds to a ddBNIRL-T cell.
SEGMENTATION_FIELDS = ("ari_mean", "ari_within_mean", "ari_best_draw")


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
    states, see :func:`time_varying_sweep`) against the number of demonstrations (quick:
    2, 6 × 2 repetitions; full: 1, 2, 5, 10, 20 × 10).  ``bayesian_irl`` is Bayesian IRL
    (``boltzmann-irl``, one-hot state features, the observed actions scored) by NUTS with
    ``nuts_sampling`` (default :data:`~.common.BAYESIAN_IRL_SAMPLING`); its R-hat / ESS per
    fit go to ``nuts_diagnostics.csv``.  Resumable: ``cells.csv`` holds one row per method ×
    size × repetition, written as each finishes, and a rerun with the same ``out`` and settings
    keeps the cells it finds.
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


def time_varying_sweep(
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

    Arguments: ``store`` a :class:`~behaviorzoo.inference.workflows.results.CellStore` keyed
    by ``method, num_demonstrations, repetition``; ``task`` a time-varying subgoal task
    (``mdp``, ``policies [K, S, A]``, sampled by ``subgoal_tasks.sample_intention_trajectories``);
    ``methods`` the methods to run, a subset of ``allowed`` (of ``maxent_irl``,
    ``bayesian_irl`` and the subgoal models of :data:`~.common.MODEL_OF`); ``sizes`` the
    numbers of demonstrations and ``reps`` the repetitions of each; ``seed`` the root seed;
    ``length`` the steps per demonstration; ``sampling`` and ``nuts_sampling`` the ``fit``
    settings of the collapsed samplers and of NUTS; ``log`` one call per cell; ``t_kwargs``
    ddBNIRL-T's prior settings (``decay``, ``self_weight``).

    Returns ``(rows, example, nuts_rows, segmentation)``: ``example`` holds the fits of
    repetition 0 at the largest size that ran in this call (for the report's panels),
    ``nuts_rows`` one :func:`~.common.nuts_convergence` row per NUTS fit and ``segmentation`` the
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
                        unvisited = ~visited_states(demos, S)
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
                    nuts_rows.append(nuts_row(cell, row["nuts"], got["error_all"], got["seconds"]))
                if r == 0 and n == sizes[-1] and row.get("ari_mean", "") != "":
                    # cells written before ari_within_mean existed lack it: an empty cell
                    have = [f for f in SEGMENTATION_FIELDS if f in row]
                    seg_rows.append({"method": m, **CellStore.floats(row, have)})
    return summarise_errors(scores, methods, sizes, reps), example, nuts_rows, seg_rows


def _time_varying_cell(
    m, key, demos, intent, truth, unvisited, mdp, sampling, nuts_sampling, t_kwargs
):
    """One fit of :func:`time_varying_sweep`: the cell's results (errors, seconds, the NUTS
    diagnostics as JSON, the segmentation ARI) plus ``idata`` and ``pred`` for the report."""
    n = truth.shape[0]
    t0 = time.perf_counter()
    idata, nuts = None, ""
    if m == "maxent_irl":
        pred = np.broadcast_to(np.asarray(baselines.maxent_irl(demos, mdp).policy), truth.shape)
    elif m == "bayesian_irl":
        fitted = fit_method(m, key, demos, mdp, nuts_sampling)
        pred = np.broadcast_to(predictive_policy(fitted), truth.shape)
        nuts = nuts_cell_text(fitted)
    else:
        extra = t_kwargs if m == "ddbnirl_t" else {}
        idata = fit_method(m, key, demos, mdp, sampling, **extra)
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
    z = variable_draws(idata, "partition").reshape((lj.shape[0], -1))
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
    """Shared body of the loop and robot experiments (see :func:`time_varying_sweep`):
    ``cells.csv`` (one row per method × size × repetition, kept on a rerun with the same
    ``out`` and settings), then ``results.csv``, ``segmentation.csv`` and
    ``nuts_diagnostics.csv`` from the cells alone, ``figure.png`` and ``report.html``."""
    out = Path(out)
    unknown = sorted(set(methods) - set(allowed))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected some of {list(allowed)}")
    reps = integer("repetitions", reps, minimum=1)
    sampling = collapsed_sampling(full, sampling, vectorized=True)
    nuts_sampling = bayesian_irl_sampling(full, nuts_sampling)
    store = CellStore(
        out,
        experiment=experiment,
        key_fields=("method", "num_demonstrations", "repetition"),
        settings=(
            f"{experiment} seed={seed} length={length} {sampling_text(sampling)} "
            f"{sampling_text(nuts_sampling, 'nuts_')} "
            + " ".join(f"t_{k}={v!r}" for k, v in sorted(TIME_VARYING_SETTINGS.items()))
        ),
    )
    t_start = time.perf_counter()
    rows, example, nuts_rows, seg = time_varying_sweep(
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
    sections = [error_curves_section(rows, plot_title, "current-intention policy error")]
    sections += _example_sections(task, example)
    extra = {"segmentation.csv": seg} if seg else {}
    if nuts_rows:
        extra["nuts_diagnostics.csv"] = nuts_rows
    intro += (
        f" Mean ± s.e. over {reps} repetition(s); {time.perf_counter() - t_start:.0f} s in this "
        "call; the example panels show the fits of repetition 0 at the largest size that ran in "
        "this call (none if its cells were kept from cells.csv)."
    )
    write_results(
        out,
        title=title,
        full=full,
        table=rows,
        csvs={"results.csv": rows, **extra},
        sections=sections,
        intro=intro,
    )
    return rows


def _example_sections(task, example):
    mdp = task.mdp
    coords = np.asarray(mdp.coords)
    S = mdp.num_states
    out = []
    for m, (idata, pred, truth_t, demos, _intent) in example.items():
        visits = np.bincount(np.asarray(demos.states)[np.asarray(demos.mask)], minlength=S)
        out.append(
            (
                f"{m}: predicted policy of the last demonstration's current intention (red "
                "arrows: the true intention's policy)",
                report.policy_figure(
                    pred[-1],
                    np.zeros_like(pred[-1]),
                    coords,
                    np.asarray(mdp.action_displacement()),
                    visits.astype(float),
                    expert=np.asarray(truth_t[-1]),
                ),
            )
        )
        if idata is not None:
            out.append(
                (
                    f"{m}: subgoals (stars: the true subgoals) and segmentation",
                    report.subgoal_figure(idata, coords, task.goals),
                )
            )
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
