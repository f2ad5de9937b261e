"""Why does ddBNIRL-T's segmentation ARI on the loop fall as the demonstrations grow?

``cells.csv`` of ``reproduce subgoal-loop --full`` has ``ari_mean``: the adjusted Rand index
between the sampled partition of *all* time steps and the true intentions, pooled over the
demonstrations.  ddBNIRL-T links a step only to earlier steps of its own trajectory, so a table
never spans two demonstrations: with n demonstrations that each hold both intentions there are
at least 2n tables against 2 true intentions, and the pooled ARI must fall towards 0 even for a
perfect segmentation of every demonstration.  This script refits the full run's ddBNIRL-T cells
(the same data, fit key, sampling and prior, so the same draws) and reports, per cell, averaged
over the same draws as ``ari_mean`` (up to 200, evenly thinned):

* ``ari_pooled``: ``ari_mean`` recomputed (a check that the refit is the cell's fit);
* ``ari_within``: the ARI inside each demonstration that holds both intentions, averaged over
  those demonstrations — what the model can be asked to get right;
* ``ari_side``: the pooled ARI of the steps' sampled *subgoals*, each mapped to the end of the
  corridor it lies in (west / middle column / east): do the tables of different
  demonstrations that serve one intention agree on its goal?;
* ``tables_per_demo`` and ``segments_per_demo`` (runs of one intention in the truth), and
  ``distinct_subgoals`` (subgoal states in use per draw; the truth has 2).

Writes ``segmentation_check.csv`` beside itself.  Precision float32, as in the CLI.

    nice -n 15 python docs/results/subgoal-loop/segmentation_check.py [SIZE:REPS ...]

(default ``1:1 2:1 5:1 10:1 20:3``: repetitions 0 … REPS−1 of each number of demonstrations.)
"""

import csv
import sys
import time
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import adjusted_rand_index
from behaviorzoo.inference.numpyro import predict
from behaviorzoo.inference.workflows.experiments import common
from behaviorzoo.inference.workflows.experiments import subgoal_time_varying as stv
from behaviorzoo.models import priors
from behaviorzoo.models import subgoal as sg

HERE = Path(__file__).parent
LENGTH = 20  # steps per demonstration, as in reproduce_subgoal_loop


def _runs(x):
    return 1 + int(np.sum(x[1:] != x[:-1]))


#: The ddBNIRL-T prior of the cells this check refitted (segmentation_check.csv): η = 0.1, the
#: setting before the held-out choice (stv.TIME_VARYING_SETTINGS, η = 0.001) replaced it.
EARLIER_PRIOR = {"decay": priors.ExponentialDecay(10.0), "self_weight": 0.1}


def check_cell(task, n, r, sampling):
    mdp = task.mdp
    k_data, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(seed_key(0), n), r))
    demos, intent = tasks.sample_intention_trajectories(k_data, task, n, LENGTH)
    key = jax.random.fold_in(k_fit, stv.LOOP_METHODS.index("ddbnirl_t"))
    idata = common.fit_method("ddbnirl_t", key, demos, mdp, sampling, **EARLIER_PRIOR)
    steps = sg.observed_steps(demos, mdp)
    true = np.asarray(intent)[steps.trajectory, steps.time]
    lj = idata.sample_stats["log_joint"].values.reshape(-1)
    z = predict.draws(idata, "partition").reshape((lj.shape[0], -1))
    goal = predict.draws(idata, "subgoal").reshape((lj.shape[0], -1))  # state, per step
    draws = range(0, len(z), max(1, len(z) // 200))
    width = 9  # loop_task(): a 9 × 3 corridor, state = x + 9 y
    x = goal % width
    side = np.where(x < width // 2, 0, np.where(x > width // 2, 1, 2))
    both = [k for k in range(n) if len(np.unique(true[steps.trajectory == k])) > 1]
    within, tables = [], []
    for i in draws:
        for k in range(n):
            m = steps.trajectory == k
            tables.append(len(np.unique(z[i][m])))
            if k in both:
                within.append(adjusted_rand_index(z[i][m], true[m]))
    return {
        "num_demonstrations": n,
        "repetition": r,
        "ari_pooled": float(np.mean([adjusted_rand_index(z[i], true) for i in draws])),
        "ari_within": float(np.mean(within)) if within else float("nan"),
        "demos_with_both": len(both),
        "ari_side": float(np.mean([adjusted_rand_index(side[i], true) for i in draws])),
        "tables_per_demo": float(np.mean(tables)),
        "segments_per_demo": float(np.mean([_runs(true[steps.trajectory == k]) for k in range(n)])),
        "distinct_subgoals": float(np.mean([len(np.unique(goal[i])) for i in draws])),
    }


def main(argv):
    plan = [tuple(int(v) for v in a.split(":")) for a in (argv or "1:1 2:1 5:1 10:1 20:3".split())]
    task = tasks.loop_task()
    sampling = common.collapsed_sampling(True, None, vectorized=True)
    rows = []
    for n, reps in plan:
        for r in range(reps):
            t0 = time.perf_counter()
            rows.append(check_cell(task, n, r, sampling))
            print(
                ", ".join(
                    f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                    for k, v in rows[-1].items()
                )
                + f" ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    with (HERE / "segmentation_check.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main(sys.argv[1:])
