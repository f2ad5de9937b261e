"""Choose K and J of the circular grid's ``potts`` row on held-out data sets.

The scored runs use root seed 0 (quick and full); this script draws its data sets from root
seed 1000 (the same sizes 2 and 20 and two repetitions, the quick sampling), so no data set it
looks at is ever scored.  It prints the mean EMD of every (K, J) over those four data sets;
GRID_POTTS in ``inference/workflows/experiments.py`` is the best of them.

    nice -n 15 python docs/results/circular-grid/tune_potts.py OUT_FOLDER
"""

import itertools
import sys
import time

import numpy as np

from behaviorzoo.inference.workflows.experiments.policy_recognition import reproduce_circular_grid

TUNING_SEED = 1000
#: K around the ``clustering`` row's 8; J from below to above the library's example value 1
#: (the square-lattice Potts model with K = 8 orders at J = log(1 + √8) ≈ 1.34).
CLUSTERS = (4, 8, 16, 32)
COUPLINGS = (0.5, 1.0, 2.0, 3.0, 4.0, 6.0)

if __name__ == "__main__":
    out = sys.argv[1]
    results = []
    for K, J in itertools.product(CLUSTERS, COUPLINGS):
        t0 = time.perf_counter()
        rows = reproduce_circular_grid(
            f"{out}/K{K}_J{J}",
            seed=TUNING_SEED,
            methods=("potts",),
            potts={"num_clusters": K, "coupling": J},
            log=lambda s: None,
        )
        by_n = {r["num_trajectories"]: r["emd_mean"] for r in rows}
        score = float(np.mean(list(by_n.values())))
        results.append((score, K, J))
        cells = "  ".join(f"n={n}: {v:.3f}" for n, v in by_n.items())
        print(f"K={K:2d} J={J:3.1f}  {cells}  mean {score:.3f}  ({time.perf_counter() - t0:.0f} s)")
        sys.stdout.flush()
    score, K, J = min(results)
    print(f"best: K={K} J={J} (mean EMD {score:.3f} over the held-out data sets)")
