"""Thesis ch. 3.3: ML-EM and MAP-EM on states seen through a noisy channel.

What is the thesis' and what is ours: the model (a deterministic expert ``μ: S → A``, state
observations ``y_t ~ O(y | s_t)`` through a known channel, the policy fitted by EM on the
HMM ``P_μ(i, j) = T(j | i, μ(i))``, MAP-EM with a Potts smoothness prior solved by ICM) is
the thesis'.  The task, the channel, the noise levels, the sizes, the comparison with a naive
fit that takes the observations for states and the metric are ours:

- task (:func:`behaviorzoo.datasets.registry.noisy_grid_task`): the 10 × 10 grid world of
  the datasets (4 compass actions, slip 0.1) with the circling expert made deterministic (the
  compass move closest to the counter-clockwise tangent about the centre: four sectors).
  A grid world rather than the 21 × 21 circular grid because its moves are nearly
  deterministic (slip 0.1 against the circular grid's Gaussian motion with σ = 1), so a
  noisy observation is a move the dynamics cannot make and the channel matters; with σ = 1
  motion, a one-cell observation error looks like one more step of motion noise.  It is also
  small (S = 100) so that the full setting's 800 EM fits run in minutes.
- channel: the true cell with probability ``1 - ε``, else a uniformly random 4-neighbour;
  the noise levels share their random numbers (a step corrupted at ``ε`` is corrupted to the
  same neighbour at every larger ``ε``), and all levels and methods of one repetition share
  the true trajectories, so the comparisons are paired.
- methods: ``ml_em`` and ``map_em`` (Potts coupling ``J = 1`` over the 4-neighbourhood, the
  value of the ``circular-grid`` experiment's MAP-EM row, not tuned here) with the true
  channel; ``naive_ml_em`` and ``naive_map_em``, the same fits with ``O = I`` (the
  observations taken for states).  At ``ε = 0`` the channel is the identity and each naive
  fit equals its counterpart.
- metric: the fraction of states whose recovered action equals the expert's, over the
  visited states (those the true trajectories leave: a state seen only as a last step
  carries no information on its action), over the other states and over all 100.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets.checks import integer
from behaviorzoo.datasets.registry import noisy_grid_task, noisy_observations
from behaviorzoo.inference import baselines
from behaviorzoo.inference.keys import seed_key

from .. import report
from ..results import read_cells, write_cells, write_results
from ..stats import mean_se

EM_METHODS = ("ml_em", "map_em", "naive_ml_em", "naive_map_em")
#: Potts coupling J of the MAP-EM rows (the circular-grid experiment's; not tuned here).
EM_COUPLING = 1.0
EM_LENGTH = 20
METRICS = ("accuracy_visited", "accuracy_unvisited", "accuracy_all")
_CELL_FIELDS = ("method", "epsilon", "num_trajectories", "repetition", "settings", *METRICS)


def _left_states(truth, S) -> np.ndarray:
    """``[S]`` True at the states the true trajectories leave (a transition from them is in
    the data); a state seen only as a trajectory's last step tells nothing about its action."""
    states, mask = np.asarray(truth.states), np.asarray(truth.mask)
    left = np.zeros(S, bool)
    left[states[:, :-1][mask[:, 1:]]] = True
    return left


def _accuracies(actions, expert, visited) -> dict:
    right = np.asarray(actions) == expert
    return {
        "accuracy_visited": float(right[visited].mean()),
        "accuracy_unvisited": float(right[~visited].mean()) if (~visited).any() else float("nan"),
        "accuracy_all": float(right.mean()),
    }


def _fit(method, key, demos, task, num_restarts):
    true_channel = not method.startswith("naive_")
    coupling = EM_COUPLING if method.endswith("map_em") else 0.0
    return baselines.em_policy(
        key,
        demos,
        task.mdp,
        observation=task.observation if true_channel else None,
        coupling=coupling,
        neighbours=task.neighbours if coupling > 0 else None,
        num_restarts=num_restarts,
    )


def _figure(rows, epsilons):
    plt = report.pyplot()
    fig, axes = plt.subplots(1, len(epsilons), figsize=(3.2 * len(epsilons), 3.4), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, eps in zip(axes, epsilons, strict=True):
        for i, m in enumerate(dict.fromkeys(r["method"] for r in rows)):
            sel = [r for r in rows if r["method"] == m and r["epsilon"] == eps]
            n = [r["num_trajectories"] for r in sel]
            for metric, style in (("accuracy_visited", "-"), ("accuracy_all", ":")):
                se = [0 if np.isnan(r[metric + "_se"]) else r[metric + "_se"] for r in sel]
                ax.errorbar(
                    n,
                    [r[metric + "_mean"] for r in sel],
                    yerr=se,
                    color=f"C{i}",
                    ls=style,
                    marker="o",
                    ms=3,
                    capsize=2,
                    label=f"{m} ({metric.split('_')[1]})",
                )
        sizes = sorted({r["num_trajectories"] for r in rows})
        ax.set(xscale="log", xlabel="number of trajectories", title=f"ε = {eps:g}")
        ax.set_xticks(sizes, [str(n) for n in sizes])
        ax.minorticks_off()
    axes[0].set_ylabel("fraction of states with the expert's action")
    axes[-1].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return fig


def reproduce_em_noisy_observations(
    out: str | Path,
    *,
    full: bool = False,
    seed: int = 0,
    methods=EM_METHODS,
    epsilons=None,
    sizes=None,
    repetitions: int | None = None,
    length: int = EM_LENGTH,
    num_restarts: int = 5,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Thesis ch. 3.3: recovering a deterministic policy from noisy state observations.

    For every noise level ``ε`` (quick: 0, 0.2, 0.4; full: 0, 0.1, 0.2, 0.4), number of
    trajectories (quick: 5, 20; full: 2, 5, 10, 20, 50) of ``length`` steps and repetition
    (quick: 3, full: 10), each method of ``methods`` (see the module docstring) fits ``μ``
    from the observations alone (``num_restarts`` random starts, the best by its objective).
    Writes ``cells.csv`` (one row per method × ε × size × repetition, written as each
    finishes; a rerun with the same ``out`` and settings keeps the cells it finds),
    ``results.csv`` (mean ± s.e. of the accuracies over repetitions -- over the repetitions
    that have unvisited states, for ``accuracy_unvisited`` -- and the mean number of visited
    states), ``figure.png`` and ``report.html``.  Returns the rows of ``results.csv``.
    """
    out = Path(out)
    unknown = sorted(set(methods) - set(EM_METHODS))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected some of {list(EM_METHODS)}")
    epsilons = tuple(epsilons or ((0.0, 0.1, 0.2, 0.4) if full else (0.0, 0.2, 0.4)))
    sizes = tuple(sizes or ((2, 5, 10, 20, 50) if full else (5, 20)))
    reps = integer("repetitions", repetitions or (10 if full else 3), minimum=1)
    length = integer("length", length, minimum=2)  # one transition at least
    num_restarts = integer("num_restarts", num_restarts, minimum=1)
    if any(not 0 <= e <= 1 for e in epsilons):
        raise ValueError(f"epsilons: expected probabilities in [0, 1], got {epsilons}")
    settings = f"seed={seed} length={length} restarts={num_restarts} coupling={EM_COUPLING}"
    out.mkdir(parents=True, exist_ok=True)
    cells_path = out / "cells.csv"
    cell_rows = read_cells(cells_path, _CELL_FIELDS, "em-noisy-observations")

    def cell_key(m, eps, n, r):
        return (m, f"{float(eps):g}", int(n), int(r))

    done = {
        cell_key(c["method"], c["epsilon"], c["num_trajectories"], c["repetition"]): c
        for c in cell_rows
        if c["settings"] == settings
    }
    tasks = {eps: noisy_grid_task(eps) for eps in epsilons}
    expert = tasks[epsilons[0]].expert
    S = len(expert)
    root = seed_key(seed)
    scores = {}
    t_start = time.perf_counter()
    for n in sizes:
        for r in range(reps):
            k_data, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(root, n), r))
            truth, observed, fits = None, None, {}
            for e_i, eps in enumerate(epsilons):
                for m in methods:
                    key = cell_key(m, eps, n, r)
                    if key in done:
                        scores[key] = {k: float(done[key][k]) for k in (*METRICS, "num_visited")}
                        log(f"  eps={eps:g} n={n} rep={r} {m:<13} kept from {cells_path.name}")
                        continue
                    if truth is None:
                        truth, observed = noisy_observations(
                            k_data, tasks[epsilons[0]], n, length, epsilons
                        )
                        visited = _left_states(truth, S)
                    t0 = time.perf_counter()
                    twin = m.removeprefix("naive_")
                    if eps == 0 and twin != m and twin in fits:
                        res = fits[twin]  # O = I: the naive fit is its counterpart's
                    else:
                        res = _fit(m, k_fit, observed[e_i], tasks[eps], num_restarts)
                    if eps == 0:
                        fits[m] = res
                    seconds = time.perf_counter() - t0
                    acc = _accuracies(res.actions, expert, visited)
                    scores[key] = {**acc, "num_visited": int(visited.sum())}
                    cell_rows = [
                        c
                        for c in cell_rows
                        if (
                            cell_key(
                                c["method"], c["epsilon"], c["num_trajectories"], c["repetition"]
                            ),
                            c["settings"],
                        )
                        != (key, settings)
                    ]
                    cell_rows.append(
                        {
                            "method": m,
                            "epsilon": f"{float(eps):g}",
                            "num_trajectories": n,
                            "repetition": r,
                            "settings": settings,
                            **acc,
                            "num_visited": int(visited.sum()),
                            "log_likelihood": float(res.log_likelihood),
                            "seconds": round(seconds, 2),
                        }
                    )
                    write_cells(cells_path, cell_rows)
                    log(
                        f"  eps={eps:g} n={n} rep={r} {m:<13} visited {acc['accuracy_visited']:.3f}"
                        f"  all {acc['accuracy_all']:.3f}  ({seconds:.1f} s)"
                    )
    rows = []
    for m in methods:
        for eps in epsilons:
            for n in sizes:
                row = {"method": m, "epsilon": float(eps), "num_trajectories": n}
                for metric in METRICS:
                    mean, se = mean_se(
                        [scores[cell_key(m, eps, n, r)][metric] for r in range(reps)]
                    )
                    row[metric + "_mean"] = mean
                    row[metric + "_se"] = se
                cells = [scores[cell_key(m, eps, n, r)] for r in range(reps)]
                row["num_visited_mean"] = float(np.mean([c["num_visited"] for c in cells]))
                row["num_repetitions"] = reps
                rows.append(row)
    write_results(
        out,
        title="ML-EM and MAP-EM on noisy state observations (thesis ch. 3.3)",
        full=full,
        table=rows,
        csvs={"results.csv": rows},
        sections=[
            (
                "fraction of states with the expert's action: visited (solid) and all (dotted)",
                _figure(rows, [float(e) for e in epsilons]),
            )
        ],
        intro=(
            f"10 × 10 grid world (slip 0.1), deterministic circling expert, trajectories of "
            f"{length} steps, channel: a random 4-neighbour with probability ε; mean ± s.e. "
            f"over {reps} repetitions; {time.perf_counter() - t_start:.0f} s."
        ),
    )
    return rows
