"""Part II proof of concept (thesis ch. 11 and §10.1): BNIRL against ddBNIRL-S on the
three-region subgoal grid world, and BNIRL's ``exp(α Q*)`` likelihood against the normalised
subgoal likelihood on an expert whose flow piles up at a wall (``reproduce subgoal-gridworld``).

Policy prediction error is the mean total variation distance between the predicted and the
expert's action distribution, over all states and over the states no demonstration visited
(:mod:`~behaviorzoo.inference.workflows.experiments.common`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import sample_trajectories
from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.datasets.checks import integer
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.numpyro.predict import predictive_policy
from behaviorzoo.models import subgoal as sg

from .. import plots, report
from ..results import CellStore, write_results
from .common import collapsed_sampling, fit_method, sampling_text, summarise_errors, visited_states

#: Methods of ``reproduce subgoal-gridworld``; a method's fit key is its index here.
GRIDWORLD_METHODS = ("bnirl", "ddbnirl_s")
#: Repetitions of the full proof of concept (at least 5, for a standard error worth reading).
GRIDWORLD_FULL_REPETITIONS = 10


def _policy_section(name, pi, sd, mdp, visits, expert=None):
    return (
        f"{name}: predicted policy over all cells"
        + (" (red arrows: the expert)" if expert is not None else ""),
        report.policy_figure(
            pi,
            sd,
            np.asarray(mdp.coords),
            np.asarray(mdp.action_displacement()),
            visits,
            expert=expert,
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


def _gridworld_sections(method, idata, pi, sd, task, visits):
    """The report's panels of one proof-of-concept fit: policy, subgoals (and partition),
    with the task's expert, true subgoals and true regions overlaid."""
    mdp = task.mdp
    coords = np.asarray(mdp.coords)
    truth = task.assignment if method == "ddbnirl_s" else None
    out = [
        _policy_section(method, pi, sd, mdp, visits.astype(float), expert=task.expert),
        (
            f"{method}: subgoals (stars: the true subgoals)",
            report.subgoal_figure(idata, coords, task.goals, truth),
        ),
    ]
    if method == "ddbnirl_s":
        out.append(
            (
                f"{method}: partition of the states (black edges: the true regions)",
                report.partition_figure(idata, coords, task.assignment),
            )
        )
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
    sampling = collapsed_sampling(full, sampling, vectorized=True)
    n = num_demonstrations or (20 if full else 8)
    reps = integer(
        "repetitions", repetitions or (GRIDWORLD_FULL_REPETITIONS if full else 1), minimum=1
    )
    task = tasks.subgoal_gridworld()
    mdp = task.mdp
    S = mdp.num_states
    root = seed_key(seed)
    store = CellStore(
        out,
        experiment="subgoal-gridworld",
        key_fields=("method", "num_demonstrations", "repetition"),
        settings=f"subgoal-gridworld seed={seed} length=12 {sampling_text(sampling)}",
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
                    visited = visited_states(demos, S)
                t0 = time.perf_counter()
                idata = fit_method(method, jax.random.fold_in(k_fit, i), demos, mdp, sampling)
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
                    sections += _gridworld_sections(method, idata, pi, sd, task, visits)
            else:
                log(f"  rep={r} {method:<10} kept from {store.path.name}")
            got = CellStore.floats(store.get(**cell), ("error_all", "error_unvisited"))
            scores[(method, n)].append((got["error_all"], got["error_unvisited"]))
    rows = summarise_errors(scores, GRIDWORLD_METHODS, (n,), reps)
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
    fig, axes = plt.subplots(1, 3, figsize=(18, 4.8), layout="constrained")
    wv = np.bincount(np.asarray(wdemos.states).ravel(), minlength=wall.mdp.num_states)
    plots.plot_state_map(
        wv,
        coords,
        label="visits (count)",
        cmap="Greys",
        ax=axes[0],
        title="visits: the flow runs east, towards the wall",
    )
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
        plots.plot_subgoals(
            post,
            coords=coords,
            true_subgoals=[goal],
            ax=ax,
            title=f"subgoal posterior, {lik} likelihood",
        )
    sections.append(
        (
            "§10.1: subgoal posterior under BNIRL's exp(αQ*) vs the normalised exp(βQ•) likelihood",
            fig,
        )
    )
    write_results(
        out,
        title="Subgoal grid world: BNIRL vs ddBNIRL-S, and the likelihood comparison",
        full=full,
        table=rows,
        csvs={"results.csv": rows, "likelihood.csv": lik_rows},
        sections=sections,
        intro=(
            f"{n} demonstrations of length 12; policy error = mean total variation; mean ± s.e. "
            f"over {reps} repetition(s)."
        ),
    )
    return rows
