"""How much does a little action noise lower the Ising expert's energy?

The README compares the Bayesian posterior predictive's E/E₀ with the majority-vote expert's
and with the same expert taking a uniformly random action with probability ε (the policy
table ``(1 − ε) · expert + ε / A``).  This script measures the latter at the full Ising setting
of ``reproduce swarm-ising --full`` (100 × 100 grid, 5 × 5 block, 100 Monte Carlo rollouts of
10³ steps, energy normalised to 1 at t = 0) and writes ``noisy_expert.csv`` beside itself:
one row per ε with the mean, its standard error and the 10 / 90 % quantiles of E/E₀ at t = 10³.
The rollouts of every ε share the key, so the starts are the same.  The expert here is the
majority vote that keeps the spin on a tie (``ties="keep"``), the rule the committed CSV was
made with; the paper's expert breaks ties at random, which is itself a noise of this kind.

    python docs/results/swarm-ising/noisy_expert.py
"""

import csv
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import swarm as sw

EPSILONS = (0.0, 0.005, 0.01, 0.02, 0.05)


def main():
    system = sw.ising_system(100, block=5)
    expert = np.eye(system.num_actions)[sw.ising_expert(system, ties="keep")]
    rows = []
    for eps in EPSILONS:
        policy = (1.0 - eps) * expert + eps / system.num_actions
        traj = sw.simulate_runs(jax.random.key(7), system, policy, 1000, 100)
        m = np.asarray(traj.metric_t, dtype=float)
        e = m[:, -1] / m[:, 0]
        rows.append(
            {
                "epsilon": eps,
                "energy_mean": float(e.mean()),
                "energy_se": float(e.std(ddof=1) / np.sqrt(len(e))),
                "energy_q10": float(np.quantile(e, 0.1)),
                "energy_q90": float(np.quantile(e, 0.9)),
            }
        )
        print(", ".join(f"{k} {v:.4f}" for k, v in rows[-1].items()), flush=True)
    out = Path(__file__).with_name("noisy_expert.csv")
    with out.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
