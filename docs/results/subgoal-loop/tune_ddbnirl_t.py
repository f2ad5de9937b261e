"""Choose the ddBNIRL-T prior of the loop and robot tasks on held-out data sets.

The scored ``subgoal-loop`` runs use root seed 0 (quick and full).  This script scores ddBNIRL-T
alone on root seeds 1000, 1001, ... (one repetition each, so every seed gives one data set per
size and the settings can be compared seed by seed), never on seed 0: the quick sizes (2 and 6
demonstrations of 20 steps) and the quick sampling (one chain, 50 warm-up + 150 draws), through
the experiment's own sweep (``time_varying_sweep``, with the prior as its ``t_kwargs``), so
the data, the fit keys and the metric are those of ``reproduce subgoal-loop``.

Grid: the decay of the time lag, exponential with scale 3, 5, 10, 20 × the self-link weight
η ∈ {0.001, 0.01, 0.1, 1}, and a window of width 10 or 20 steps × η ∈ {0.01, 0.1, 1}.
Criterion: the current-intention policy error over *all* states (mean total variation),
averaged over the seeds and then over the two sizes; the smallest wins.  Every grid point also
gets the paired difference of that criterion to the incumbent (exponential, scale 10, η = 0.1)
over the same seeds: the data and the fit keys are the same at every grid point, so the
difference has a small standard error.

It writes one row per grid point (mean ± s.e. per size, all / unvisited states, the criterion,
the paired difference) to ``tune_ddbnirl_t.csv`` beside it and prints the chosen setting.
Every fit is a cell of a ``cells.csv`` in ``WORK_FOLDER/<decay>_<parameter>_eta<η>/seed<seed>/``
(a :class:`~behaviorzoo.inference.workflows.results.CellStore`), so a rerun with the same
folder skips the fits it has.  Precision is JAX's default float32, as in the CLI.

    nice -n 15 python docs/results/subgoal-loop/tune_ddbnirl_t.py [WORK_FOLDER] [NUM_SEEDS]

(``WORK_FOLDER`` defaults to ``out/tune_ddbnirl_t``, ``NUM_SEEDS`` to 6.)
"""

import csv
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.workflows.experiments.common import collapsed_sampling, sampling_text
from behaviorzoo.inference.workflows.experiments.subgoal_time_varying import (
    LOOP_METHODS,
    time_varying_sweep,
)
from behaviorzoo.inference.workflows.results import CellStore, mean_se
from behaviorzoo.models import priors

#: Root seeds 1000, 1001, ...; the scored runs use 0.
FIRST_TUNING_SEED = 1000
NUM_SEEDS = 6
SIZES = (2, 6)  # the quick setting's numbers of demonstrations
LENGTH = 20  # steps per demonstration, as in reproduce_subgoal_loop
DECAYS = {
    "exponential": (3.0, 5.0, 10.0, 20.0),  # scale of exp(-lag / scale)
    # width: link only to steps at most this far back.  Widths 3 and 5 are left out to keep the
    # run near 40 minutes on the shared machine: on seed 1000 alone they scored 0.27-0.37 at
    # every η, against 0.09-0.25 for the exponential decays.
    "window": (10.0, 20.0),
}
#: The brief's 0.01, 0.1, 1 and one point below, since a first look put the best at 0.01.
SELF_WEIGHTS = (0.001, 0.01, 0.1, 1.0)
#: η of the window rows (without 0.001, for time as well).
WINDOW_SELF_WEIGHTS = (0.01, 0.1, 1.0)
#: The setting in use before this script (TIME_VARYING_SETTINGS, chosen on the scored runs).
INCUMBENT = ("exponential", 10.0, 0.1)


def _decay(kind, parameter):
    if kind == "exponential":
        return priors.ExponentialDecay(parameter)
    return priors.WindowDecay(parameter)


def _score(work, kind, parameter, eta, seeds, sampling):
    """``{n: [(error_all, error_unvisited) per seed]}`` of ddBNIRL-T with this prior."""
    t_kwargs = {"decay": _decay(kind, parameter), "self_weight": eta}
    per_size = {n: [] for n in SIZES}
    for seed in seeds:
        store = CellStore(
            Path(work) / f"{kind}_{parameter:g}_eta{eta:g}" / f"seed{seed}",
            experiment="tune-ddbnirl-t",
            key_fields=("method", "num_demonstrations", "repetition"),
            settings=f"subgoal-loop seed={seed} length={LENGTH} {sampling_text(sampling)} "
            + " ".join(f"t_{k}={v!r}" for k, v in sorted(t_kwargs.items())),
        )
        rows, *_ = time_varying_sweep(
            store,
            tasks.loop_task(),
            ("ddbnirl_t",),
            LOOP_METHODS,
            SIZES,
            1,
            seed,
            LENGTH,
            sampling,
            None,  # NUTS settings: only the bayesian_irl row uses them
            lambda s: None,
            t_kwargs,
        )
        for r in rows:
            per_size[r["num_demonstrations"]].append((r["error_all"], r["error_unvisited"]))
    return per_size


def _write(out, rows):
    """Write the grid points scored so far, the best flagged ``chosen``; return the best."""
    best = min(rows, key=lambda r: r["criterion"])
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*rows[0], "chosen"])
        writer.writeheader()
        writer.writerows({**r, "chosen": int(r is best)} for r in rows)
    return best


def _criterion_per_seed(per_size):
    """The criterion of each seed: its error over all states, averaged over the sizes."""
    return np.mean([[e for e, _ in per_size[n]] for n in SIZES], axis=0)


if __name__ == "__main__":
    work = sys.argv[1] if len(sys.argv) > 1 else "out/tune_ddbnirl_t"
    out = Path(__file__).with_suffix(".csv")
    num_seeds = int(sys.argv[2]) if len(sys.argv) > 2 else NUM_SEEDS
    seeds = range(FIRST_TUNING_SEED, FIRST_TUNING_SEED + num_seeds)
    sampling = collapsed_sampling(False, None)
    grid = [
        (kind, p, eta)
        for kind, params in DECAYS.items()
        for p, eta in itertools.product(
            params, SELF_WEIGHTS if kind == "exponential" else WINDOW_SELF_WEIGHTS
        )
    ]
    grid.remove(INCUMBENT)
    grid.insert(0, INCUMBENT)  # first, so that every later point can be paired with it

    t_start = time.perf_counter()
    rows = []
    for kind, p, eta in grid:
        t0 = time.perf_counter()
        per_size = _score(work, kind, p, eta, seeds, sampling)
        crit = _criterion_per_seed(per_size)
        if (kind, p, eta) == INCUMBENT:
            incumbent_crit = crit
        row = {"decay": kind, "decay_parameter": p, "self_weight": eta}
        for n in SIZES:
            ea, sa = mean_se([e for e, _ in per_size[n]])
            eu, su = mean_se([u for _, u in per_size[n]])
            row |= {
                f"n{n}_error_all": ea,
                f"n{n}_error_all_se": sa,
                f"n{n}_error_unvisited": eu,
                f"n{n}_error_unvisited_se": su,
            }
        row["criterion"], row["criterion_se"] = mean_se(crit)
        d, dse = mean_se(crit - incumbent_crit)
        row |= {"diff_to_incumbent": d, "diff_to_incumbent_se": dse}
        # seconds: this call's wall time (fits kept from an earlier call cost nothing)
        row |= {"num_seeds": num_seeds, "seconds": round(time.perf_counter() - t0, 1)}
        rows.append(row)
        _write(out, rows)  # after every grid point, so a stopped run leaves the points it has
        cells = "  ".join(
            f"n={n}: {row[f'n{n}_error_all']:.3f} / {row[f'n{n}_error_unvisited']:.3f}"
            for n in SIZES
        )
        print(
            f"{kind:<11} {p:4.0f}  eta={eta:<5}  {cells}  criterion {row['criterion']:.3f}"
            f"  vs incumbent {d:+.3f} ± {dse:.3f}  ({row['seconds']:.0f} s)",
            flush=True,
        )

    best = _write(out, rows)
    print(
        f"chosen: {best['decay']} decay {best['decay_parameter']:g}, eta = {best['self_weight']:g}"
        f" (criterion {best['criterion']:.3f}, incumbent {rows[0]['criterion']:.3f};"
        f" difference {best['diff_to_incumbent']:+.3f} ± {best['diff_to_incumbent_se']:.3f})"
        f" over root seeds {seeds.start}-{seeds.stop - 1}; {time.perf_counter() - t_start:.0f} s"
    )
