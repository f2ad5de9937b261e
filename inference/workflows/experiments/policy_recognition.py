"""Part I experiments (thesis ch. 6): policy recognition on the circular task, finite
(``reproduce circular-grid``) and continuous (``reproduce circular-continuous``).

Both score each method's predicted local policies by their earth mover's distance to the
circling expert, one resumable cell per method × number of trajectories × repetition
(:func:`_emd_sweep`).  Models are looked up by short name through the model registry, as the
CLI does.  Every experiment is deterministic given its seed, writes ``results.csv``, a figure
and a self-contained HTML report, and has a quick default and a ``full`` setting.
"""

from __future__ import annotations

import html
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import circular_grid_expert, circular_task_grid, sample_trajectories
from behaviorzoo.datasets.io import atomic_path
from behaviorzoo.inference import baselines
from behaviorzoo.inference.keys import seed_key, seed_of
from behaviorzoo.inference.metrics import circular_emd
from behaviorzoo.inference.numpyro.fit import fit
from behaviorzoo.inference.numpyro.predict import has_draws, predictive_policy
from behaviorzoo.models import priors

from .. import report
from ..registry import get_model
from ..results import CellStore, csv_text, figure_png
from ..stats import mean_se
from .common import fit_method, nuts_convergence, nuts_log_text

GRID_METHODS = (
    "static",
    "clustering",
    "dpmm",
    "ddcrp",
    "map_em",
    "maxent_irl",
    "max_margin_irl",
    "bayesian_irl",
    "potts",
)


def sweep_design(full: bool, sizes, repetitions, sampling) -> tuple[tuple, int, dict]:
    """``(sizes, repetitions, sampling)`` of a Part I run: the quick (2 and 20 trajectories ×
    2 repetitions, 150 draws after 50 warm-up, 1 chain) or the full setting (1, 2, 5, 10, 20,
    50, 100 trajectories × 10 repetitions, 1000 draws after 200 warm-up, 2 chains), each part
    replaced by the argument given (not None)."""
    if sizes is None:
        sizes = (1, 2, 5, 10, 20, 50, 100) if full else (2, 20)
    reps = repetitions if repetitions is not None else (10 if full else 2)
    if sampling is None:
        sampling = (
            {"num_samples": 1000, "num_warmup": 200, "num_chains": 2}
            if full
            else {"num_samples": 150, "num_warmup": 50, "num_chains": 1}
        )
    return sizes, reps, sampling


#: Features of the ``bayesian_irl`` row on the circular grid: the state coordinates, a reward
#: linear in position (F = 2).  Every NUTS gradient solves the soft Bellman equation on the
#: dense 441 × 8 × 441 transition tensor (16 ms on a quiet 2-core machine, ``benchmarks/
#: reward.py``; about 75 ms when first measured, beside other jobs), and one-hot features
#: (F = 441) need about 15 leapfrog steps per draw against about 4 for the coordinates: a
#: one-hot fit of the full setting's 2 × (500 + 500) iterations would take ≈ 8 min, ≈ 4 h for
#: the row's 30 fits, against 3 min per fit with the coordinates
#: (``bayesian_irl_features="one-hot"`` runs the one-hot version).
GRID_BAYESIAN_IRL_FEATURES = "coords"
#: NUTS settings of the circular grid's ``bayesian_irl`` row when ``nuts_sampling`` is None
#: (two weights; see GRID_BAYESIAN_IRL_FEATURES for the cost).  The full setting's 2 × (100 +
#: 100) iterations left R-hat up to 1.084 and bulk ESS down to 23 over its 30 fits; with
#: 2 × (500 + 500) a trial fit (100 trajectories) reached R-hat 1.005, bulk ESS 779 in 174 s.
GRID_NUTS_SAMPLING = {
    "quick": {"num_samples": 100, "num_warmup": 100, "num_chains": 2},
    "full": {"num_samples": 500, "num_warmup": 500, "num_chains": 2},
}
#: The ``bayesian_irl`` row's own sizes and repetitions in the full setting (the other rows
#: run all seven sizes).  Its fits cost about 0.17 s per NUTS iteration (two chains) on a
#: quiet 2-core machine whatever the data size, so the other rows' 7 sizes × 10 repetitions
#: would take about 3.5 h; three sizes spanning the range × 10 repetitions ×
#: ``GRID_NUTS_SAMPLING["full"]`` take about 1.5 h of one core.
GRID_BAYESIAN_IRL_FULL = {"sizes": (1, 10, 100), "repetitions": 10}


#: The ``potts`` row: the finite clustering model (thesis ch. 4.2) with the Potts prior
#: ``p(z) ∝ exp(J Σ_{i~j} 1[z_i = z_j])`` on the grid's 4-neighbourhood graph instead of the
#: exchangeable ``Dir(γ/K)`` weights.  K and J were chosen on held-out data sets that no run
#: scores (root seed 1000; K in {4, 8, 16, 32} × J in {0.5, 1, 2, 3, 4, 6}, quick sizes and
#: sampling; ``docs/results/circular-grid/tune_potts.py``): K = 16, J = 4 had the lowest mean
#: EMD there, 0.701 (K = 8, J = 1, the library's example setting: 0.915).
GRID_POTTS = {"num_clusters": 16, "coupling": 4.0}


def _potts_arguments(mdp, num_clusters, coupling):
    """``clustering_model`` arguments of the Potts row: K clusters, coupling J, 4-neighbours."""
    nb = priors.grid_neighbours(mdp.coords)  # the 4-neighbourhood of the unit grid
    prior = priors.PottsPartition(num_clusters, coupling, nb)
    return {"num_clusters": num_clusters, "partition_prior": prior}


def _grid_policy(method, key, demos, mdp, sampling, nuts_sampling, irl_features, potts):
    """Predicted policy ``[S, A]`` of one method (and the posterior, for Bayesian ones)."""
    if method == "bayesian_irl":
        # The demonstrations are state-only: the model sums the action out of every move,
        # p(s'|s) = Σ_a π(a|s) T(s'|s, a).  Seed seed_of(key), as for the collapsed models.
        idata = fit_method(method, key, demos, mdp, nuts_sampling, features=irl_features)
        return predictive_policy(idata), idata
    if method in ("static", "clustering", "dpmm", "ddcrp", "potts"):
        extra = {"num_clusters": 8} if method == "clustering" else {}
        model = method
        if method == "potts":
            model, extra = "clustering", _potts_arguments(mdp, **potts)
        seed = seed_of(key)
        idata = fit(
            get_model(model), demos, mdp=mdp, seed=seed, progress_bar=False, **sampling, **extra
        )
        return predictive_policy(idata), idata
    if method == "map_em":
        nb = priors.grid_neighbours(mdp.coords)  # the 4-neighbourhood of the unit grid
        return baselines.em_policy(key, demos, mdp, coupling=1.0, neighbours=nb).policy, None
    if method == "maxent_irl":
        return baselines.maxent_irl(demos, mdp).policy, None
    if method == "max_margin_irl":
        return baselines.max_margin_irl(demos, mdp).policy, None
    raise ValueError(f"method: unknown method {method!r}; expected one of {GRID_METHODS}")


def reproduce_circular_grid(
    out: str | Path,
    *,
    full: bool = False,
    seed: int = 0,
    methods=GRID_METHODS,
    sizes=None,
    repetitions: int | None = None,
    sampling: dict | None = None,
    nuts_sampling: dict | None = None,
    bayesian_irl_features=GRID_BAYESIAN_IRL_FEATURES,
    potts: dict | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Thesis ch. 6.2: EMD of predicted local policies on the finite circular task.

    For every number of trajectories (quick: 2, 20; full: 1, 2, 5, 10, 20, 50, 100) and
    repetition (quick: 2, full: 10), state trajectories of length 10 are drawn from the
    circling expert (actions latent); each method predicts ``π̂ [S, A]``; the metric is the
    earth mover's distance to the expert (ground distance: angle between directions),
    averaged over all 441 states.  Writes ``results.csv`` (``method, num_trajectories,
    emd_mean, emd_se, num_repetitions``), ``emd.png`` and ``report.html``.

    Resumable: every fit is one cell (method × number of trajectories × repetition) of
    ``cells.csv``, stored as soon as it finishes; a rerun with the same ``out`` and settings
    keeps the cells it finds and fits only the others, and ``results.csv`` is computed from
    the cells alone, so a run completed over several sittings writes the tables a straight
    run writes.  The example posteriors of the report (each method's largest data set, first
    repetition) are kept as PNG files under ``out/cells``.

    ``bayesian_irl`` is Bayesian IRL (``boltzmann-irl``: ``N(0, 1)`` weights of the features
    ``bayesian_irl_features``, default the state coordinates, see
    :data:`GRID_BAYESIAN_IRL_FEATURES`; the actions summed out of every move) by NUTS with
    ``nuts_sampling`` (default :data:`GRID_NUTS_SAMPLING`); each of its fits' R-hat / ESS goes
    to ``nuts_diagnostics.csv``.  Its fits are the slow ones, so in the full setting it runs
    its own smaller design, :data:`GRID_BAYESIAN_IRL_FULL` (1, 10 and 100 trajectories × 10
    repetitions, 2 × (500 + 500) NUTS iterations), unless ``sizes`` or ``repetitions`` are
    given (they then apply to every row).  Every method's fit key is the same ``k_fit`` of the data
    set, so runs with different ``methods`` share data and seeds.

    ``potts`` is the finite clustering model with a Potts prior on the grid's 4-neighbourhood
    graph, K clusters and coupling J from :data:`GRID_POTTS` (chosen on held-out seeds), or
    ``potts={"num_clusters": K, "coupling": J}``; the same ``sampling`` as the others.

    ``methods``, ``sizes``, ``repetitions``, ``sampling`` (``fit`` settings of the collapsed
    samplers) and ``nuts_sampling`` override the defaults, e.g. for a smoke run.
    """
    out = Path(out)
    unknown = sorted(set(methods) - set(GRID_METHODS))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected some of {list(GRID_METHODS)}")
    design_given = sizes is not None or repetitions is not None
    sizes, reps, sampling = sweep_design(full, sizes, repetitions, sampling)
    if nuts_sampling is None:
        nuts_sampling = dict(GRID_NUTS_SAMPLING["full" if full else "quick"])
    unknown = sorted(set(potts or {}) - set(GRID_POTTS))
    if unknown:
        raise ValueError(f"potts: unknown {unknown}; expected some of {sorted(GRID_POTTS)}")
    potts = {**GRID_POTTS, **(potts or {})}
    mdp = circular_task_grid()
    expert = np.asarray(circular_grid_expert(mdp))

    def make_demos(key, n):
        return sample_trajectories(key, mdp, expert, n, 10).replace(actions=None)

    def predict(m, key, demos):
        return _grid_policy(
            m, key, demos, mdp, sampling, nuts_sampling, bayesian_irl_features, potts
        )

    plan = {m: (tuple(sizes), reps) for m in methods}
    if "bayesian_irl" in plan and full and not design_given:
        plan["bayesian_irl"] = (
            GRID_BAYESIAN_IRL_FULL["sizes"],
            GRID_BAYESIAN_IRL_FULL["repetitions"],
        )
    settings = cell_settings_text(
        seed,
        sampling=sampling,
        nuts=nuts_sampling,
        irl_features=bayesian_irl_features,
        potts=potts,
    )
    store = CellStore(out, experiment="circular-grid", key_fields=CELL_KEY, settings=settings)
    rows, nuts_rows = _emd_sweep(
        plan,
        seed,
        make_demos,
        predict,
        expert,
        log,
        store,
        _example_saver(out, mdp, settings, expert=expert),
    )
    title = "finite circular task (thesis ch. 6.2)"
    _write_outputs(out, rows, plan, settings, full, title, nuts_rows)
    return rows


#: The columns that name a cell of ``cells.csv`` (one fit of one method on one data set).
CELL_KEY = ("method", "num_trajectories", "repetition")
#: Integer columns of a NUTS cell's convergence record (the rest are floats).
_NUTS_INT_FIELDS = ("seed", "num_chains", "num_draws", "num_weights", "num_divergences")


def cell_settings_text(seed, **parts) -> str:
    """The ``settings`` text of a run's cells: everything a cell's result depends on besides
    its key (the seed, the precision and each method's settings), so cells of the quick and
    the full setting, of two seeds or of float32 and float64 runs never mix.  The sizes and
    repetitions are not in it: a cell does not depend on which other cells a run has."""
    x64 = bool(jax.config.jax_enable_x64)
    text = " ".join(f"{k}={_plain_text(v)}" for k, v in parts.items())
    return f"seed={seed} x64={x64} {text}"


def _plain_text(value) -> str:
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_plain_text(value[k])}" for k in sorted(value)) + "}"
    if isinstance(value, str | int | float | bool | type(None)):
        return repr(value)
    if isinstance(value, tuple | list):
        return "(" + ",".join(_plain_text(v) for v in value) + ")"
    if hasattr(value, "spec"):  # a prior or decay object: its parameters
        return _plain_text(value.spec())
    import hashlib

    arr = np.ascontiguousarray(np.asarray(value))  # e.g. a feature matrix
    return f"array{arr.shape}:{hashlib.sha256(arr.tobytes()).hexdigest()[:16]}"


#: Rows whose cells :func:`_emd_sweep` runs last (NUTS through soft value iteration).
SLOW_METHODS = ("bayesian_irl",)


def _emd_sweep(plan, seed, make_demos, predict, truth, log, store, example_figures=None):
    """Mean EMD of each method's predicted policy to ``truth``, one resumable cell at a time.

    ``plan`` maps a method to its ``(sizes, repetitions)``.  A cell (method, number of
    trajectories ``n``, repetition ``r``) already in ``store`` is kept; every other one is
    fitted and put in ``store`` as soon as it finishes.  The data key and the fit key of a cell
    are ``split(fold_in(fold_in(seed_key(seed), n), r))`` whatever the method list and
    whichever cells ran before, so a resumed run fits exactly what a straight run fits.
    ``example_figures(method, idata)`` (PNG bytes by name) runs on each method's largest data
    set's first repetition before its cell is put, for the report.

    Returns ``(rows, nuts_rows)``: the summary rows and one convergence row per NUTS cell,
    both computed from the stored cells only (a rerun writes the same tables)."""
    root = seed_key(seed)
    sizes = list(dict.fromkeys(n for ns, _ in plan.values() for n in ns))
    max_reps = max(reps for _, reps in plan.values())
    # The slow rows' cells run after every other cell, so that a run stopped early (or
    # resumed in several sittings) has the other rows complete first.
    passes = [[m for m in plan if m not in SLOW_METHODS], [m for m in plan if m in SLOW_METHODS]]
    for group, n, r in ((g, n, r) for g in passes for n in sizes for r in range(max_reps)):
        todo = []
        for m in group:
            ns, reps = plan[m]
            if n not in ns or r >= reps:
                continue
            if store.get(method=m, num_trajectories=n, repetition=r) is None:
                todo.append(m)
            else:
                log(f"  n={n:3d} rep={r} {m:<15} kept from {store.path.name}")
        if not todo:
            continue
        k_data, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(root, n), r))
        demos = make_demos(k_data, n)
        for m in todo:
            t0 = time.perf_counter()
            pi, idata = predict(m, k_fit, demos)
            emd = float(circular_emd(pi, truth).mean())
            seconds = time.perf_counter() - t0
            row = {"method": m, "num_trajectories": n, "repetition": r, "emd": emd}
            note = ""
            if idata is not None and idata.posterior.attrs.get("kernel") == "NUTS":
                conv = nuts_convergence(idata)
                note = "  " + nuts_log_text(conv)
                row.update(seed=int(idata.posterior.attrs["seed"]), **conv)
            row["seconds"] = round(seconds, 1)
            log(f"  n={n:3d} rep={r} {m:<15} EMD {emd:.3f}  ({seconds:.1f} s){note}")
            if example_figures and idata is not None and r == 0 and n == plan[m][0][-1]:
                example_figures(m, idata)
            store.put(row)
    rows, nuts_rows = [], []
    for m, (ns, reps) in plan.items():
        for n in ns:
            cells = [store.get(method=m, num_trajectories=n, repetition=r) for r in range(reps)]
            mean, se = mean_se([float(c["emd"]) for c in cells])
            rows.append(
                {
                    "method": m,
                    "num_trajectories": n,
                    "emd_mean": mean,
                    "emd_se": se,
                    "num_repetitions": reps,
                }
            )
            nuts_rows += [_nuts_row(c) for c in cells if c.get("w_rhat_max", "") != ""]
    return rows, nuts_rows


def _nuts_row(cell: dict) -> dict:
    """A NUTS cell's row of ``nuts_diagnostics.csv`` from its stored text."""
    fields = ("method", "num_trajectories", "repetition", "seed", "emd")
    fields += tuple(k for k in cell if k not in (*fields, "settings") and cell[k] != "")
    row = {}
    for k in fields:
        if k == "method":
            row[k] = cell[k]
        elif k in ("num_trajectories", "repetition", *_NUTS_INT_FIELDS):
            row[k] = int(cell[k])
        else:
            row[k] = float(cell[k])
    return row


def _example_path(out: Path, settings: str, method: str, name: str) -> Path:
    """Where a run (named by its cells' ``settings``) keeps a method's example figure."""
    import hashlib

    tag = hashlib.sha256(settings.encode()).hexdigest()[:8]
    return out / "cells" / f"{method}-{name}-{tag}.png"


def _example_saver(out: Path, mdp, settings: str, expert=None):
    """``example_figures`` of :func:`_emd_sweep`: a method's example posterior (policy map,
    with the ``expert [S, A]`` overlaid when given, and partition maps where there is a
    partition) as PNG files under ``<out>/cells`` (named by method, figure and run settings),
    which :func:`_write_outputs` embeds."""

    def save(m, idata):
        pi, sd = predictive_policy(idata, return_sd=True)
        coords = np.asarray(mdp.coords)
        visits = report.visits(idata, mdp.num_states)
        figures = {
            "policy": report.policy_figure(
                pi, sd, coords, np.asarray(mdp.action_displacement()), visits, expert=expert
            )
        }
        if has_draws(idata, "partition"):
            figures["partition"] = report.partition_figure(idata, coords)
        for name, fig in figures.items():
            with atomic_path(_example_path(out, settings, m, name)) as tmp:
                tmp.write_bytes(figure_png(fig))

    return save


CONTINUOUS_METHODS = ("static", "clustering", "dpmm", "ddcrp")


def reproduce_circular_continuous(
    out: str | Path,
    *,
    full: bool = False,
    seed: int = 0,
    methods=CONTINUOUS_METHODS,
    sizes=None,
    repetitions: int | None = None,
    sampling: dict | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Thesis ch. 6.1: EMD of predicted local policies on the continuous circular task.

    Trajectories of length 10 in ``R²`` (16 directions, σ = 0.3, uniform starts in
    ``[-10, 10]²``, actions latent).  The static model runs on a discretisation (the 21 × 21
    unit grid with the same Gaussian motion); the finite mixture (K = 8), the DPMM and the
    ddCRP (exponential decay, scale 2) treat every data point as a customer and predict at new
    points by their predictive rules.  Metric: mean EMD to the expert over the 441 grid
    points.  Same outputs, cells and overrides as :func:`reproduce_circular_grid`.
    """
    from behaviorzoo.datasets import circular_continuous_expert, circular_task_continuous

    out = Path(out)
    unknown = sorted(set(methods) - set(CONTINUOUS_METHODS))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; expected some of {list(CONTINUOUS_METHODS)}")
    sizes, reps, sampling = sweep_design(full, sizes, repetitions, sampling)
    env = circular_task_continuous()
    expert_fn = circular_continuous_expert(env)
    grid = circular_task_grid(radius=10, noise_std=env.noise_std, num_actions=env.num_actions)
    test_points = np.asarray(grid.coords)
    truth = np.asarray(expert_fn(test_points))

    def make_demos(key, n):
        return sample_trajectories(key, env, expert_fn, n, 10).replace(actions=None)

    def to_cells(demos):
        from behaviorzoo.datasets import Trajectories

        xy = np.clip(np.rint(np.asarray(demos.states)), -10, 10).astype(int) + 10
        return Trajectories(states=xy[..., 0] + 21 * xy[..., 1], mask=demos.mask)

    def predict(m, key, demos):
        seed_ = seed_of(key)
        common = {"seed": seed_, "progress_bar": False, **sampling}
        if m == "static":
            idata = fit(get_model("static"), to_cells(demos), mdp=grid, **common)
            return predictive_policy(idata), idata
        extra = {
            "clustering": {"num_clusters": 8},
            "dpmm": {},
            "ddcrp": {"decay": priors.ExponentialDecay(2.0)},
        }[m]
        idata = fit(get_model(m), demos, mdp=env, **common, **extra)
        return predictive_policy(idata, query_points=test_points), idata

    plan = {m: (tuple(sizes), reps) for m in methods}
    settings = cell_settings_text(seed, sampling=sampling)
    store = CellStore(out, experiment="circular-continuous", key_fields=CELL_KEY, settings=settings)
    save = _example_saver(out, grid, settings)

    def static_example(m, idata):  # grid maps only
        if m == "static":
            save(m, idata)

    rows, _ = _emd_sweep(plan, seed, make_demos, predict, truth, log, store, static_example)
    _write_outputs(out, rows, plan, settings, full, "continuous circular task (thesis ch. 6.1)")
    return rows


def _emd_figure(rows, title):
    """Mean EMD ± s.e. against the number of trajectories, one line per method."""
    ax = report.pyplot().figure(figsize=(7, 4.5)).add_subplot()
    for m in dict.fromkeys(r["method"] for r in rows):
        sel = [r for r in rows if r["method"] == m]
        ax.errorbar(
            [r["num_trajectories"] for r in sel],
            [r["emd_mean"] for r in sel],
            yerr=[0 if np.isnan(r["emd_se"]) else r["emd_se"] for r in sel],
            marker="o",
            capsize=3,
            label=m,
        )
    ax.set(
        xscale="log",
        xlabel="number of trajectories",
        ylabel="mean EMD to the expert (rad)",
        title=title,
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return ax.figure


def _write_outputs(out: Path, rows, plan, settings, full, title, nuts_rows=()):
    """``results.csv``, ``emd.png``, ``report.html`` (and ``nuts_diagnostics.csv``) from the
    summary rows and the example figures the sweep saved under ``<out>/cells``; the page is
    written by the reports' one writer (:func:`.report.html_page`)."""
    png = figure_png(_emd_figure(rows, title))
    blocks = [
        report.figure_html(png, "mean EMD to the expert ± s.e. over repetitions"),
        report.table_html(rows, headers={"emd": "EMD (rad)"}),
    ]
    if nuts_rows:
        blocks.append("<h2>NUTS fits: R-hat and ESS of the reward weights w</h2>")
        blocks.append(report.table_html(list(nuts_rows)))
    for m, (ns, _) in plan.items():
        for name in ("policy", "partition"):
            path = _example_path(out, settings, m, name)
            if path.exists():
                caption = f"{m}: example posterior ({name}, {ns[-1]} trajectories, repetition 0)"
                blocks.append(f"<h2>{html.escape(caption)}</h2>")
                blocks.append(report.figure_html(path.read_bytes(), alt=caption))
    page = report.html_page(
        f"{title}: EMD against the number of trajectories",
        blocks,
        settings={"setting": "full" if full else "quick", "cells": settings},
        intro="Mean ± s.e. over repetitions.",
    )
    with atomic_path(out / "results.csv") as tmp:
        tmp.write_text(csv_text(rows))
    if nuts_rows:
        with atomic_path(out / "nuts_diagnostics.csv") as tmp:
            tmp.write_text(csv_text(list(nuts_rows)))
    with atomic_path(out / "emd.png") as tmp:
        tmp.write_bytes(png)
    report.write_page(out / "report.html", page)
