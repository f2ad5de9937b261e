"""Model comparison by PSIS-LOO: which prior explains the demonstrations best?

The thesis compares its priors by held-out prediction error (Part I: the policy's EMD to the
expert on the circular grid task; Part II: the error of the current intention's policy on
the loop task).  Here the same fits are ranked by the expected log predictive density of a
left-out *trajectory*, ``elpd_loo`` (PSIS-LOO, Vehtari et al. 2017, through ``az.compare``):
the pointwise term of every model is ``log p(trajectory i | draw)`` with the latent actions
summed out, so the models are scored on the same observations.  Each row also carries the
held-out-style error of the thesis for the same fit, so that the two rankings can be read
side by side.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.datasets.core import Trajectories
from behaviorzoo.datasets.registry import load_dataset
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference.keys import seed_key, seed_of
from behaviorzoo.inference.metrics import circular_emd, policy_error
from behaviorzoo.inference.numpyro.fit import fit
from behaviorzoo.inference.numpyro.predict import predictive_policy
from behaviorzoo.models import priors

from ..registry import get_model
from ..results import write_results
from .common import fit_method
from .policy_recognition import GRID_POTTS
from .subgoal_time_varying import TIME_VARYING_SETTINGS

#: Part I: the priors compared on the circular grid task (thesis ch. 6.2), by model name.
PART_I = ("static", "dpmm", "ddcrp", "potts")
#: Part II: the subgoal models compared on the loop task (thesis ch. 11).
PART_II = ("bnirl", "ddbnirl_s", "ddbnirl_t")


def _sampling(full: bool) -> dict:
    if full:
        return {"num_samples": 1000, "num_warmup": 300, "num_chains": 2}
    return {"num_samples": 300, "num_warmup": 150, "num_chains": 2}


def _part_i_fit(method, demos, mdp, seed, sampling):
    extra = {}
    model = method
    if method == "potts":
        nb = priors.grid_neighbours(mdp.coords)
        prior = priors.PottsPartition(GRID_POTTS["num_clusters"], GRID_POTTS["coupling"], nb)
        model = "clustering"
        extra = {"num_clusters": GRID_POTTS["num_clusters"], "partition_prior": prior}
    return fit(get_model(model), demos, mdp=mdp, seed=seed, progress_bar=False, **sampling, **extra)


def _compare_rows(part, fits, errors, seconds, error_name):
    table = diagnostics.compare(fits)
    rows = []
    for name, r in table.iterrows():
        k = np.asarray(diagnostics.loo(fits[name], pointwise=True).pareto_k)
        rows.append(
            {
                "part": part,
                "model": name,
                "rank": int(r["rank"]),
                "elpd_loo": round(float(r["elpd_loo"]), 2),
                "se": round(float(r["se"]), 2),
                "p_loo": round(float(r["p_loo"]), 2),
                "elpd_diff": round(float(r["elpd_diff"]), 2),
                "dse": round(float(r["dse"]), 2),
                "weight": round(float(r["weight"]), 3),
                "max_pareto_k": round(float(k.max()), 2),
                "trajectories_k_above_0.7": int((k > 0.7).sum()),
                error_name: round(float(errors[name]), 4),
                "seconds": round(float(seconds[name]), 1),
            }
        )
    return rows


def reproduce_model_comparison(
    out,
    *,
    full: bool = False,
    seed: int = 0,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Rank the Part I priors (static, CRP, ddCRP, Potts) on the circular grid task and the
    Part II models (BNIRL, ddBNIRL-S, ddBNIRL-T) on the loop task by PSIS-LOO.

    Quick: the first 30 trajectories of the bundled ``circular-grid`` dataset and 10 loop
    demonstrations of 20 steps, 300 draws after 150 warm-up, 2 chains; full: all 100
    trajectories, 20 loop demonstrations, 1000 draws after 300.  Writes ``results.csv``
    (one row per model: ``az.compare``'s columns, the largest Pareto ``k``, the thesis'
    error of the same fit, seconds) and ``report.html``.
    """
    sampling = _sampling(full)
    root = seed_key(seed)
    k1, k2 = jax.random.split(root)
    data = load_dataset("circular-grid")
    n = 100 if full else 30
    demos = Trajectories(states=data.demos.states[:n], mask=data.demos.mask[:n])
    fits, errors, seconds = {}, {}, {}
    for i, method in enumerate(PART_I):
        t0 = time.perf_counter()
        idata = _part_i_fit(method, demos, data.mdp, seed_of(jax.random.fold_in(k1, i)), sampling)
        seconds[method] = time.perf_counter() - t0
        errors[method] = float(np.mean(circular_emd(predictive_policy(idata), data.expert_policy)))
        fits[method] = idata
        log(f"  Part I  {method:<10} EMD {errors[method]:.3f} ({seconds[method]:.0f} s)")
    rows = _compare_rows("I", fits, errors, seconds, "thesis_error")
    task = tasks.loop_task()
    k_data, k_fit = jax.random.split(k2)
    loop, intent = tasks.sample_intention_trajectories(k_data, task, 20 if full else 10, 20)
    truth = task.policies[intent[:, -1]]
    fits, errors, seconds = {}, {}, {}
    for i, method in enumerate(PART_II):
        t0 = time.perf_counter()
        extra = TIME_VARYING_SETTINGS if method == "ddbnirl_t" else {}
        key = jax.random.fold_in(k_fit, i)
        idata = fit_method(method, key, loop, task.mdp, sampling, **extra)
        seconds[method] = time.perf_counter() - t0
        if method == "ddbnirl_t":
            pred = np.asarray(idata.predictive["current_policy"].values)
        else:
            pred = np.broadcast_to(predictive_policy(idata), truth.shape)
        errors[method] = float(
            np.mean([policy_error(pred[j], truth[j]) for j in range(len(truth))])
        )
        fits[method] = idata
        log(f"  Part II {method:<10} error {errors[method]:.3f} ({seconds[method]:.0f} s)")
    rows += _compare_rows("II", fits, errors, seconds, "thesis_error")
    write_results(
        out,
        title="Model comparison by PSIS-LOO (one left-out trajectory)",
        full=full,
        table=rows,
        csvs={"results.csv": rows},
        settings={
            "Part I data": f"circular-grid, first {n} trajectories",
            "Part II data": f"loop task, {len(truth)} demonstrations of 20 steps",
            "sampling": str(sampling),
            "seed": seed,
        },
        intro=(
            "<p>elpd_loo: expected log predictive density of a left-out trajectory (higher "
            "is better); elpd_diff and dse: difference to the best model of the part and its "
            "standard error; thesis_error: the thesis' held-out metric of the same fit (Part "
            "I: mean EMD of the predicted policy to the expert; Part II: mean TV error of the "
            "current intention's policy), lower is better.</p>"
        ),
    )
    return rows
