"""Ablation of heterogeneous Q-learning: persistent explorers against explorers redrawn every step.

The paper keeps a *persistent* set of exploring agents that shrinks over the 200 Q-learning
iterations (``inference.swarm.heterogeneous_q_learning``, the default); the ablation redraws
the explorers at every step (``redraw=True``).  This script runs swarm max-margin IRL (the
swarm estimator) at the quick settings of ``reproduce swarm-vicsek`` / ``swarm-ising``
(Vicsek N = 200; Ising 50 × 50 with 5 × 5 blocks; demonstrations of 50 expert steps, at most 8
IRL iterations of 200 Q-learning steps) with both rules, on the same demonstration and the
same keys in each of ``RUNS`` learning runs (paired), and scores the best IRL policy on Monte
Carlo rollouts with shared keys: Vicsek ω averaged over steps 401-500 of 10 rollouts (higher
is better), Ising E / E₀ at t = 10³ over 8 rollouts (lower is better).  Learning run r of a
system uses ``fold_in(key(SEED), r)``, not the experiments' keys.  Writes ``results.csv``
beside itself (one row per system and run) and prints the paired differences with 95 %
t-intervals.

    python docs/results/swarm-ablation-redraw/ablation_redraw.py
"""

import csv
from pathlib import Path

import jax
import numpy as np
from scipy import stats

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference.swarm_irl import swarm_irl

RUNS, SEED = 20, 11


def vicsek_score(key, system, policy):
    traj = sw.simulate_runs(key, system, policy, 500, 10)
    return float(np.asarray(traj.metric_t)[:, 401:].mean())


def ising_score(key, system, policy):
    m = np.asarray(sw.simulate_runs(key, system, policy, 1000, 8).metric_t, dtype=float)
    return float((m[:, -1] / m[:, 0]).mean())


SYSTEMS = {
    "vicsek": (lambda: sw.vicsek_system(200), sw.vicsek_expert, vicsek_score),
    "ising": (lambda: sw.ising_system(50, block=5), sw.ising_expert, ising_score),
}


def main():
    rows = []
    for name, (make, make_expert, score) in SYSTEMS.items():
        system = make()
        expert = make_expert(system)
        for r in range(RUNS):
            key = jax.random.fold_in(jax.random.key(SEED), r)
            k_demo, k_irl, k_eval = jax.random.split(key, 3)
            demo = sw.simulate(k_demo, system, expert, 50, keep="observations")
            row = {"system": name, "run": r}
            for rule, redraw in (("persistent", False), ("redrawn", True)):
                res = swarm_irl(
                    k_irl,
                    system,
                    demo.observations,
                    discount=0.9,
                    num_iterations=8,
                    q_learning={"num_iterations": 200, "redraw": redraw},
                )
                row[f"metric_{rule}"] = score(k_eval, system, np.asarray(res.best_policy))
            rows.append(row)
            print(row, flush=True)
        d = np.array([x["metric_persistent"] - x["metric_redrawn"] for x in rows[-RUNS:]])
        half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
        print(
            f"{name}: persistent - redrawn {d.mean():+.3f} [{d.mean() - half:+.3f}, "
            f"{d.mean() + half:+.3f}] (95 % t-interval over {len(d)} paired runs; persistent "
            f"higher in {(d > 0).sum()})",
            flush=True,
        )
    with open(Path(__file__).with_name("results.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
