"""Part II active learning (thesis §10.4 and §11.4, ``reproduce subgoal-active``): ddBNIRL-S
asks the expert for the action at a state of its choice, by predictive entropy (the thesis'
rule), by the mutual information between the expert's action and its subgoal, or at random,
and the three strategies are compared on the same MDPs, start demonstrations, fit seeds and
expert answers (paired differences, :mod:`~behaviorzoo.inference.workflows.stats`).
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

from .. import report
from ..active import STRATEGIES, active_learning
from ..registry import get_model
from ..results import read_cells, write_cells, write_results
from ..stats import mean_se, paired_interval
from .common import collapsed_sampling, sampling_text
from .subgoal_random_mdp import RANDOM_MDP_SELF_WEIGHT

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
                            paired_interval(err(s, q, j) - err("random", q, j))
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
                        m, lo, hi = paired_interval(d)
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
    η = :data:`~.subgoal_random_mdp.RANDOM_MDP_SELF_WEIGHT`.  Quick: grid and local, 3
    repetitions, 5 queries; full: grid and local, 10 repetitions, 30 queries.  Each answer is
    the expert's action at the queried state (``answer_lengths`` 1) or an expert trajectory of
    that many steps from it (:func:`~behaviorzoo.inference.workflows.active.active_learning`).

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
    Q = integer("num_queries", num_queries or (30 if full else 5), minimum=1)
    reps = integer("repetitions", repetitions or (10 if full else 3), minimum=1)
    sampling = collapsed_sampling(full, sampling)
    settings = (
        f"seed={seed} queries={Q} states={num_states} start={initial_length} "
        + sampling_text(sampling)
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
    write_results(
        out,
        title="Active learning: entropy, information and random queries (ddBNIRL-S)",
        full=full,
        table=rows,
        csvs={"results.csv": rows, "paired.csv": paired},
        sections=[("learning curves and paired differences to random queries", fig)],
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
