"""ddBNIRL-S on local random MDPs: the tuned absolute self-link weight against the two options
that need no tuning (issue #8: "offer a k-nearest-neighbour window decay for ddBNIRL-S and set η
relative to the largest link weight").

Variants (all: exponential or k-NN decay over hitting-time distances, the normalised
likelihood, every state a candidate, the quick sampling of ``reproduce``: 1 chain, 50 warm-up +
150 draws):

* ``absolute_0.01`` -- ``self_weight=0.01``, ``ExponentialDecay(2)``: the experiment's setting,
  η chosen on a separate random MDP (seed 12345);
* ``relative_1`` -- ``self_weight=1``, ``relative_self_weight=True``, ``ExponentialDecay(2)``:
  sitting alone as likely as linking to the nearest state, untuned;
* ``knn4_relative_1`` -- ``NearestNeighbourDecay(4)`` with the same relative η = 1 (each state
  links to one of its 4 nearest states or itself, all equally likely a priori), untuned;
* ``relative_0.1``, ``knn4_relative_0.1`` -- the same at η = 0.1 (a sensitivity check on the
  same MDPs, so not a tuned choice).

Data: local random MDPs (|S| = 100, successors within 3 ring steps), root seed 2000 (neither the
scored seed 0 nor the tuning seed 12345), MDP ``r`` = ``random_subgoal_task(fold_in(root,
10000 + r), 100, locality=3)``, 10 demonstrations of 10 steps from uniform starts; every variant
of an MDP sees the same demonstrations and the same fit key, so differences are paired.

Run: ``nice -n 15 python docs/results/subgoal-random-mdp-local/eta/compare_eta.py [NUM_MDPS
[ROOT_SEED]]``; writes ``seed<ROOT_SEED>/cells.csv`` (resumable: finished fits are kept) and
``seed<ROOT_SEED>/results.csv`` (mean ± s.e. per variant, paired differences to
``absolute_0.01`` with 95 % t-intervals) next to this file.  Root seed 2000 compared all five
variants; η = 0.1 looked best there, so root seed 3000 (fresh MDPs) is the confirmation run of
that choice.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import sample_trajectories
from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.numpyro.predict import predictive_policy
from behaviorzoo.inference.workflows.experiments import common
from behaviorzoo.inference.workflows.results import CellStore, csv_text
from behaviorzoo.inference.workflows.stats import mean_se, paired_interval
from behaviorzoo.models import priors

HERE = Path(__file__).resolve().parent
ROOT_SEED = 2000
NUM_DEMOS = 10
VARIANTS = {
    "absolute_0.01": {"self_weight": 0.01, "decay": priors.ExponentialDecay(2.0)},
    "relative_1": {
        "self_weight": 1.0,
        "decay": priors.ExponentialDecay(2.0),
        "relative_self_weight": True,
    },
    "knn4_relative_1": {
        "self_weight": 1.0,
        "decay": priors.NearestNeighbourDecay(4),
        "relative_self_weight": True,
    },
    # sensitivity, not a choice: the same two options at η = 0.1
    "relative_0.1": {
        "self_weight": 0.1,
        "decay": priors.ExponentialDecay(2.0),
        "relative_self_weight": True,
    },
    "knn4_relative_0.1": {
        "self_weight": 0.1,
        "decay": priors.NearestNeighbourDecay(4),
        "relative_self_weight": True,
    },
}


def main(num_mdps: int = 8, root_seed: int = ROOT_SEED) -> None:
    sampling = common.collapsed_sampling(False, None)
    folder = HERE / f"seed{root_seed}"
    store = CellStore(
        folder,
        experiment="compare-eta",
        key_fields=("variant", "mdp"),
        settings=f"seed={root_seed} n={NUM_DEMOS} {common.sampling_text(sampling)}",
    )
    root = seed_key(root_seed)
    for r in range(num_mdps):
        task = tasks.random_subgoal_task(jax.random.fold_in(root, 10_000 + r), 100, locality=3)
        mdp = task.mdp
        k_data, k_fit = jax.random.split(jax.random.fold_in(root, r))
        demos = sample_trajectories(
            k_data, mdp, task.expert, NUM_DEMOS, 10, initial=np.full(100, 0.01)
        )
        unvisited = ~common.visited_states(demos, mdp.num_states)
        for name, kw in VARIANTS.items():
            if store.get(variant=name, mdp=r) is not None:
                print(f"mdp={r} {name}: kept")
                continue
            t0 = time.perf_counter()
            pi = predictive_policy(
                common.fit_method("ddbnirl_s", k_fit, demos, mdp, sampling, **kw)
            )
            row = {
                "variant": name,
                "mdp": r,
                "error_all": float(policy_error(pi, task.expert)),
                "error_unvisited": float(policy_error(pi, task.expert, unvisited)),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            store.put(row)
            print(f"mdp={r} {name}: {row['error_all']:.3f} / {row['error_unvisited']:.3f}")
    cells = {(c["variant"], int(c["mdp"])): c for c in store.rows()}
    rows = []
    for name in VARIANTS:
        out = {"variant": name, "num_mdps": num_mdps}
        for metric in ("error_all", "error_unvisited"):
            vals = [float(cells[(name, r)][metric]) for r in range(num_mdps)]
            base = [float(cells[("absolute_0.01", r)][metric]) for r in range(num_mdps)]
            out[metric], out[metric + "_se"] = mean_se(vals)
            d, lo, hi = paired_interval(np.subtract(vals, base))
            out.update({f"{metric}_diff": d, f"{metric}_diff_low": lo, f"{metric}_diff_high": hi})
        rows.append(out)
    (folder / "results.csv").write_text(csv_text(rows))
    for row in rows:
        print(row)


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
