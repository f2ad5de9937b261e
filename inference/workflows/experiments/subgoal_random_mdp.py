"""Part II on random MDPs (thesis ch. 11): subgoal IRL against MaxEnt and Bayesian IRL on
random transition structures, with uniformly random successors (the expander family,
``reproduce subgoal-random-mdp``) or successors within a few steps on a ring (locality,
``reproduce subgoal-random-mdp-local``).

Policy prediction error is the mean total variation distance between the predicted and the
expert's action distribution, over all states and over the states no demonstration visited
(:mod:`~behaviorzoo.inference.workflows.experiments.common`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import sample_trajectories
from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.datasets.checks import integer
from behaviorzoo.inference import baselines
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.numpyro.predict import predictive_policy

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

#: ddBNIRL-S self-link weight on random MDPs, whose hitting-time distances are 5-12 steps:
#: with η = 1 a third of the states sit alone (chosen on a separate random MDP, seed 12345).
RANDOM_MDP_SELF_WEIGHT = 0.01

#: Methods of ``reproduce subgoal-random-mdp``; a method's fit key is its index here.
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
    ``nuts_sampling``, default :data:`~.common.BAYESIAN_IRL_SAMPLING`; R-hat / ESS per fit in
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
    reps = integer("repetitions", repetitions or (10 if full else 2), minimum=1)
    sampling = collapsed_sampling(full, sampling, vectorized=True)
    nuts_sampling = bayesian_irl_sampling(full, nuts_sampling)
    experiment = "subgoal-random-mdp" + ("" if locality is None else "-local")
    store = CellStore(
        out,
        experiment=experiment,
        key_fields=("method", "num_demonstrations", "mdp"),
        settings=(
            f"subgoal-random-mdp seed={seed} states={num_states} locality={locality} length=10 "
            f"self_weight={RANDOM_MDP_SELF_WEIGHT} {sampling_text(sampling)} "
            f"{sampling_text(nuts_sampling, 'nuts_')}"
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
                        unvisited = ~visited_states(demos, mdp.num_states)
                    key = jax.random.fold_in(k_fit, RANDOM_METHODS.index(m))
                    t0 = time.perf_counter()
                    nuts = ""
                    if m == "maxent_irl":
                        pi = np.asarray(baselines.maxent_irl(demos, mdp).policy)
                    elif m == "bayesian_irl":
                        idata = fit_method(m, key, demos, mdp, nuts_sampling)
                        pi = predictive_policy(idata)
                        nuts = nuts_cell_text(idata)
                    else:
                        extra = {"self_weight": RANDOM_MDP_SELF_WEIGHT} if "ddbnirl_s" in m else {}
                        pi = predictive_policy(fit_method(m, key, demos, mdp, sampling, **extra))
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
                    nuts_rows.append(nuts_row(cell, row["nuts"], got["error_all"], got["seconds"]))
    rows = summarise_errors(scores, methods, sizes, reps)
    sections = [error_curves_section(rows, "random MDPs", "policy prediction error")]
    csvs = {"results.csv": rows}
    if nuts_rows:
        csvs["nuts_diagnostics.csv"] = nuts_rows
    write_results(
        out,
        title="Random MDPs: policy prediction error",
        full=full,
        table=rows,
        csvs=csvs,
        sections=sections,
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
