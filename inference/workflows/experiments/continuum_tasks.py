"""Part IV experiments (Šošić, Zoubir, Koeppl, Swarm Intelligence 2018; thesis ch. 21):
reinforcement learning of reactive controllers for agents on the circle, one ``behaviorzoo
reproduce`` command each: ``continuum-aggregation``, ``continuum-partial-observability`` and
``continuum-localization``.

Every experiment learns RBF controllers, evaluates each in the mean-field PDE and in
``N = 10⁴`` agent simulations, and writes ``results.csv``, figures and a self-contained
``report.html``.  All are deterministic given the seed and quick by default (``full=True``:
larger grids, longer training, 100 evaluation runs).

They are resumable: every training run's learned weights and every evaluation of them is a cell
of ``<out>/cells.csv`` (:class:`~behaviorzoo.inference.workflows.results.CellStore`, keyed by
method, run and window or target, under settings that name the seed, the sizes and the float
width; :func:`~.continuum_common.train_and_evaluate`), written as soon as it is finished.  A
run stopped at any moment and started again with the same ``out`` keeps the finished cells,
and since each cell's keys come from its place in the experiment alone
(:func:`~.continuum_budget.cell_keys`), it writes the tables and figures a straight run writes
(wall times aside).

What is the paper's and what is ours: the circle, the window observation, the RBF controller of
the observation, the order-parameter reward, ``T = 20`` for the partial-observability sweep and
the 100 Monte Carlo runs are the paper's; the solver, the learning algorithms (Adam through the
PDE, OpenES, pathwise gradients of agent simulations), ``D``, the RBF layout, ``u_max``, the
ε grid and the localisation reward ``r cos(ψ − x*)`` are ours.

Comparisons are made at equal budgets and with tuned optimisers.  A training run is charged
the evaluations of its return it makes (:data:`~.continuum_budget.GRADIENT_COST` for a
value-and-gradient, one for a forward evaluation; a PDE solve, or one ensemble of agent
simulations whose agent steps are counted too), and every method gets the same budget.  Each
optimiser's step size, σ and population are chosen from a grid on tuning starts that are never
scored; the scored runs of all methods start from the same weights, so methods are compared on
paired runs with a Student-t interval for the mean difference.  The aggregation experiment
begins with
:func:`budget_study` (Adam against OpenES through the PDE, read at several fractions of the
budget, at the default operating point and at a harder one); the partial-observability sweep
gives each run several restarts inside its budget.

This module holds the three experiments, their grids and their tables and figures; what they
share lives beside it: the defaults, the task (system, controller family, start, return
estimators) and the training runs as cells in
:mod:`~behaviorzoo.inference.workflows.experiments.continuum_common`, the budget accounting,
tuning, restarts and paired intervals in
:mod:`~behaviorzoo.inference.workflows.experiments.continuum_budget`.

The calibration of the behavioural-inference model is the other Part IV experiment,
:mod:`~behaviorzoo.inference.workflows.experiments.continuum_sbc`.
"""

from __future__ import annotations

import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.inference.keys import seed_key

from .. import report
from ..results import write_results
from . import continuum_budget as cb
from . import continuum_common as cc

__all__ = [
    "GRADIENT_GRID",
    "OPENES_GRID",
    "OPERATING_POINTS",
    "SWEEP_GRADIENT_GRID",
    "SWEEP_OPENES_GRID",
    "budget_study",
    "reproduce_continuum_aggregation",
    "reproduce_continuum_localization",
    "reproduce_continuum_partial_observability",
    "window_trend",
]

#: The grids searched on the tuning seeds (ours): Adam's learning rate; OpenES's
#: (population, learning rate, σ).
GRADIENT_GRID = ((0.1,), (0.3,), (1.0,), (3.0,), (10.0,))
OPENES_GRID = tuple((p, lr, s) for p in (8, 16) for lr in (0.3, 1.0, 3.0, 10.0) for s in (0.1, 0.3))
#: The smaller grids of the partial-observability sweep, where every entry costs restarts.
SWEEP_GRADIENT_GRID = ((0.3,), (1.0,), (3.0,))
SWEEP_OPENES_GRID = tuple((8, lr, s) for lr in (1.0, 3.0) for s in (0.1, 0.3))

#: The budget study's operating points, (D, u_max): the experiments' defaults and a harder one
#: with five times the noise and half the control bound.
OPERATING_POINTS = {"standard": (cc.DIFFUSION, cc.U_MAX), "hard": (0.5, 0.5)}


def budget_study(cfg, key, log=print, points=None):
    """Adam through the PDE against OpenES at equal budgets, on each operating point.

    Per point and optimiser: every entry of its grid (:data:`GRADIENT_GRID`,
    :data:`OPENES_GRID`) runs from ``cfg["tune_runs"]`` tuning starts drawn from
    ``fold_in(key, 0)``; the entry with the largest mean return after the full budget is kept;
    it then runs from ``cfg["score_runs"]`` scoring starts drawn from ``fold_in(key, 1)``, the
    same starts for both optimisers (paired).  ``cfg["budget"]`` counts evaluations as
    :data:`~.continuum_budget.GRADIENT_COST` says.  Returns ``(runs, summary, curves)``: the
    per-run returns after each fraction of the budget, per budget level the means with the
    paired difference OpenES − Adam and each optimiser's gain over its start (Student-t 95 %
    intervals over the scoring runs), and the tuning rows."""
    points = dict(points or OPERATING_POINTS)
    budget = int(cfg["budget"])
    runs, summary, tuning = [], [], []
    for index, (name, (diffusion, u_max)) in enumerate(points.items()):
        task = cc.Task(cfg, math.pi, diffusion=diffusion, u_max=u_max)
        fn = task.value_fn()
        pkey = jax.random.fold_in(key, index)
        keys, w0s = cb.seeds(jax.random.fold_in(pkey, 1), cfg["score_runs"], task.num_params)
        keys, w0s = keys[:, 0], w0s[:, 0]
        curves = {}
        for optimiser, grid in (("gradient", GRADIENT_GRID), ("openes", OPENES_GRID)):
            t0 = time.perf_counter()
            chosen, rows = cb.tune(fn, optimiser, grid, jax.random.fold_in(pkey, 0), cfg,
                                 task.num_params, budget)  # fmt: skip
            text = cb.config_text(optimiser, chosen)
            tuning += [{"point": name, **r, "chosen": r["config"] == text} for r in rows]
            vals, start = cb.budget_curves(fn, optimiser, [chosen], keys, w0s, budget)
            curves[optimiser] = vals[0]
            log(f"budget study {name} (D = {diffusion}, u_max = {u_max}): {optimiser} "
                f"{cb.config_text(optimiser, chosen)} chosen on the tuning runs; scored return "
                f"{vals[0][:, -1].mean():.4f} ({time.perf_counter() - t0:.1f} s)")  # fmt: skip
            for s in range(w0s.shape[0]):
                runs.append({"point": name, "diffusion": diffusion, "u_max": u_max,
                             "optimiser": optimiser, "config": cb.config_text(optimiser, chosen),
                             "run": s, "start": float(start[s]),
                             **{f"return_at_{f:g}": float(vals[0][s, b])
                                for b, f in enumerate(cb.BUDGET_FRACTIONS)}})  # fmt: skip
        for b, f in enumerate(cb.BUDGET_FRACTIONS):
            g, e = curves["gradient"][:, b], curves["openes"][:, b]
            d, se, lo, hi = cb.paired(g, e)
            row = {"point": name, "diffusion": diffusion, "u_max": u_max,
                   "budget": int(f * budget), "gradient_mean": float(g.mean()),
                   "openes_mean": float(e.mean()), "openes_minus_gradient": d,
                   "diff_se": se, "diff_ci_low": lo, "diff_ci_high": hi}  # fmt: skip
            for opt, v in (("gradient", g), ("openes", e)):
                gain, _, glo, ghi = cb.paired(start, v)
                row.update({f"{opt}_gain": gain, f"{opt}_gain_ci_low": glo,
                            f"{opt}_gain_ci_high": ghi})  # fmt: skip
            if b > 0:  # a gradient charged twice as much: Adam at half this budget
                d2, _, lo2, hi2 = cb.paired(curves["gradient"][:, b - 1], e)
                row.update({"openes_minus_gradient_at_half": d2, "half_ci_low": lo2,
                            "half_ci_high": hi2})  # fmt: skip
            summary.append(row)
    return runs, summary, tuning


def _methods(cfg):
    out = ["pde/gradient", "pde/openes"]
    for n in cfg["train_sizes"]:
        out += [f"agents-N{n}/gradient", f"agents-N{n}/openes"]
    return out


def _controller_figure(task, learned):
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    y = jnp.linspace(-1, 1, 201)
    for method, ws in learned.items():
        u = np.stack([np.asarray(task.policy(jnp.asarray(w))(y, 0 * y)) for w in ws])
        mean, sd = u.mean(0), u.std(0)
        (line,) = ax.plot(y, mean, label=f"{method} ({len(ws)} runs)")
        ax.fill_between(y, mean - sd, mean + sd, color=line.get_color(), alpha=0.2)
    ax.set(xlim=(-1, 1), ylim=(-cc.U_MAX * 1.05, cc.U_MAX * 1.05), xlabel="observation y",
           ylabel="control u", title="learned controllers, mean ± sd over runs")  # fmt: skip
    ax.axhline(0, color="k", lw=0.5)
    ax.axvline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    return fig


def _summary(rows, key_cols):
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in key_cols), []).append(r)
    out = []
    for k, rs in groups.items():
        d = dict(zip(key_cols, k, strict=True))
        d["method"] = f"{d['method']} (mean over runs)" if "method" in d else "mean over runs"
        for col in ("return_pde", "return_agents", "final_r_pde", "final_r_agents"):
            v = np.array([r[col] for r in rs])
            d[col] = float(v.mean())
            d[col + "_sd_over_runs"] = float(v.std(ddof=1)) if v.size > 1 else float("nan")
        d["num_runs"] = len(rs)
        d["near_uniform_runs"] = int(sum(float(r["final_r_pde"]) < 0.1 for r in rs))
        out.append(d)
    return out


def window_trend(rows, cols=("final_r_pde", "final_r_agents"), level=0.95):
    """How each column changes from one window to the next narrower one: per pair of
    successive windows (wide → narrow, in the order of the windows' values) and column, the
    difference of the means over training runs (narrow − wide), its standard error and a
    Welch ``level`` interval (the runs of two windows are independent: each window draws its
    own keys).  ``change`` is ``"rises"`` when the whole interval lies above zero,
    ``"falls"`` when it lies below, else ``"no clear change"``; the claim "``r_G`` does not
    rise as ε shrinks" fails exactly where a row says ``"rises"``.  ``rows`` are the
    per-run rows of the partial-observability experiment (``window`` and ``cols``); a window
    with fewer than two runs gives no interval (NaN) and ``"no clear change"``.  Rows of
    several methods give one trend per method (the ``method`` column)."""
    by_method = {}
    for r in rows:
        if str(r.get("method", "")).endswith("mean over runs"):
            continue
        windows_of = by_method.setdefault(r.get("method", ""), {})
        windows_of.setdefault(float(r["window"]), []).append(r)
    out = []
    for method, by_window in by_method.items():
        out += _trend_of(method, by_window, cols, level)
    return out


def _trend_of(method, by_window, cols, level):
    from scipy import stats

    windows = sorted(by_window, reverse=True)
    out = []
    for wide, narrow in zip(windows, windows[1:], strict=False):
        for col in cols:
            a = np.array([float(r[col]) for r in by_window[wide]])
            b = np.array([float(r[col]) for r in by_window[narrow]])
            diff = float(b.mean() - a.mean())
            if a.size > 1 and b.size > 1:
                va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
                se = float(np.sqrt(va + vb))
                df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1)) if se else 1.0
                half = float(stats.t.ppf(0.5 + level / 2, df)) * se
                lo, hi = diff - half, diff + half
            else:
                se = lo = hi = float("nan")
            change = "rises" if lo > 0 else "falls" if hi < 0 else "no clear change"
            out.append({"method": method, "window_wide": wide, "window_narrow": narrow,
                        "column": col,
                        "mean_wide": float(a.mean()), "mean_narrow": float(b.mean()),
                        "difference": diff, "se": se, "ci_low": lo, "ci_high": hi,
                        "runs_wide": a.size, "runs_narrow": b.size, "change": change})  # fmt: skip
    return out


def _short(method):
    return f"{method.split('/')[-1]} " if method else ""


def _trend_text(trend, level=0.95):
    rises = [t for t in trend if t["change"] == "rises"]
    parts = [
        f"{_short(t['method'])}{t['column']}: ε = {cc.angle_label(t['window_wide'])} → "
        f"{cc.angle_label(t['window_narrow'])} changes by {t['difference']:+.3f} "
        f"[{t['ci_low']:+.3f}, {t['ci_high']:+.3f}]"
        for t in trend
    ]
    verdict = (
        "r_G does not rise significantly at any narrowing of the window"
        if not rises
        else "r_G RISES significantly at "
        + "; ".join(
            f"{_short(t['method'])}{t['column']} {cc.angle_label(t['window_wide'])} → "
            f"{cc.angle_label(t['window_narrow'])}"
            for t in rises
        )  # fmt: skip
    )
    return (
        f"Change of the mean final r_G from each window to the next narrower one (narrow − wide, "
        f"Welch {level:.0%} interval over the training runs; trend.csv): "
        + "; ".join(parts)
        + f". {verdict}."
    )


# --------------------------------------------------------------------------- experiments


def _budget_figure(runs, cfg):
    """Mean return (± s.e. over the scoring runs) against the evaluations spent, one panel per
    operating point."""
    plt = report.pyplot()
    points = list(dict.fromkeys(r["point"] for r in runs))
    fig, axes = plt.subplots(1, len(points), figsize=(5.5 * len(points), 4), squeeze=False)
    budgets = [0] + [f * cfg["budget"] for f in cb.BUDGET_FRACTIONS]
    for ax, point in zip(axes[0], points, strict=True):
        for optimiser in ("gradient", "openes"):
            rs = [r for r in runs if r["point"] == point and r["optimiser"] == optimiser]
            v = np.array([[r["start"]] + [r[f"return_at_{f:g}"] for f in cb.BUDGET_FRACTIONS]
                          for r in rs])  # fmt: skip
            se = v.std(0, ddof=1) / math.sqrt(len(v)) if len(v) > 1 else 0 * v[0]
            label = {"gradient": "Adam through the PDE", "openes": "OpenES"}[optimiser]
            ax.errorbar(budgets, v.mean(0), yerr=se, marker="o", capsize=3,
                        label=f"{label} ({rs[0]['config']})")  # fmt: skip
        d, u = rs[0]["diffusion"], rs[0]["u_max"]
        ax.set(xlabel=f"evaluations of the return (a gradient counts {cb.GRADIENT_COST})",
               ylabel="return (PDE)", title=f"{point}: D = {d}, u_max = {u}")  # fmt: skip
        ax.legend(fontsize=7)
    return fig


def _budget_text(summary, cfg):
    parts = []
    for r in summary:
        if r["budget"] != cfg["budget"]:
            continue
        parts.append(
            f"{r['point']} (D = {r['diffusion']}, u_max = {r['u_max']}): Adam "
            f"{r['gradient_mean']:.4f}, OpenES {r['openes_mean']:.4f}, OpenES − Adam "
            f"{r['openes_minus_gradient']:+.4f} [{r['diff_ci_low']:+.4f}, "
            f"{r['diff_ci_high']:+.4f}]; with a gradient charged twice as much "
            f"{r['openes_minus_gradient_at_half']:+.4f} [{r['half_ci_low']:+.4f}, "
            f"{r['half_ci_high']:+.4f}]"
        )
    return (
        f"Budget study (budget.csv, budget_runs.csv, budget_tuning.csv): every optimiser's "
        f"step size, σ and population chosen on {cfg['tune_runs']} tuning starts per grid "
        f"entry, then scored from {cfg['score_runs']} other starts shared by both optimisers; "
        f"return after {cfg['budget']} evaluations, paired 95 % intervals: "
        + "; ".join(parts)
        + "."
    )


def reproduce_continuum_aggregation(
    out, *, full=False, seed=0, log=print, methods=None, **overrides
):
    """ε = π: learn aggregation controllers through the PDE (Adam, OpenES) and from agent
    simulations at N = 10, 100, 1000; evaluate each in the PDE and with N = 10⁴ agents.

    First the budget study (:func:`budget_study`: Adam against OpenES through the PDE at equal
    budgets, tuned on held-out starts, on :data:`OPERATING_POINTS`); its choice at the
    standard point is the config of every method of the table, each trained on
    ``cfg["budget"]`` evaluations of its own return.  ``methods`` (default: all) names a subset
    such as ``("pde/gradient", "agents-N10/openes")``; it must include ``"pde/gradient"``."""
    cfg = cc.settings(full, **overrides)
    task = cc.Task(cfg, math.pi)
    every = _methods(cfg)
    methods = list(methods or every)
    if "pde/gradient" not in methods or set(methods) - set(every):
        raise ValueError(
            f"methods: expected some of {every} including 'pde/gradient', got {methods}"
        )
    grids = (GRADIENT_GRID, OPENES_GRID)
    store = cc.cell_store(out, "continuum-aggregation", cfg, seed, (), points=OPERATING_POINTS,
                        grids=grids, gradient_cost=cb.GRADIENT_COST)  # fmt: skip
    cell = {"method": "budget-study", "run": 0}
    kept = store.get(**cell, stage="study")
    if kept is None:
        t0 = time.perf_counter()
        runs, summary, tuning = budget_study(cfg, jax.random.fold_in(seed_key(seed), 2), log)
        store.put(
            {
                **cell,
                "stage": "study",
                "study_seconds": time.perf_counter() - t0,
                "study": json.dumps({"runs": runs, "summary": summary, "tuning": tuning}),
            }
        )
    else:
        log(f"budget study kept from {store.path.name}")
        data = json.loads(kept["study"])
        runs, summary, tuning = data["runs"], data["summary"], data["tuning"]
    chosen = {r["optimiser"]: r["config"] for r in tuning
              if r["point"] == "standard" and r["chosen"]}  # fmt: skip
    grids = {"gradient": GRADIENT_GRID, "openes": OPENES_GRID}
    configs = {o: next(c for c in grids[o] if cb.config_text(o, c) == chosen[o]) for o in grids}
    # the methods trained on agents are tuned on their own (agent) return, on tuning starts
    rows, learned, source_tuning = [], {}, []
    for source in dict.fromkeys(m.split("/")[0] for m in methods):
        mine = [m for m in methods if m.split("/")[0] == source]
        these = configs
        used = {o: grids[o] for o in grids if f"{source}/{o}" in mine}
        if source != "pde":
            num_agents = int(source.removeprefix("agents-N"))
            these, tune_rows = cb.tuned(
                store, {"method": f"tuning-{source}-{'+'.join(used)}", "run": 0},
                lambda n=num_agents, g=used: cb.tune_all(
                    task, jax.random.fold_in(seed_key(seed), 3 + n), cfg, g, log=log,
                    num_agents=n), log)  # fmt: skip
            these = {o: tuple(c) for o, c in these.items()}
            source_tuning += [{"source": source, **r} for r in tune_rows]
        r, lrn = cc.train_and_evaluate(task, mine, seed_key(seed), log, store, these)
        rows += r
        learned.update(lrn)
    best = max(rows, key=lambda r: r["return_pde"] if r["method"] == "pde/gradient" else -1)
    w_best = learned["pde/gradient"][best["run"]]
    sections = [
        ("Learned controllers (ε = π)", _controller_figure(task, learned)),
        ("Budget study: return against the evaluations spent, tuned optimisers, scoring runs",
         _budget_figure(runs, cfg)),
        ("Density from a near-uniform start under the PDE-gradient controller, agents overlaid",
         cc.heatmap_figure(task, w_best, jax.random.fold_in(seed_key(seed), 1), "ε = π")),
    ]  # fmt: skip
    write_results(
        out, title="Continuum: aggregation (ε = π)", full=full, table=rows,
        csvs={"results.csv": rows, "budget.csv": summary, "budget_runs.csv": runs,
              "budget_tuning.csv": tuning, "agent_tuning.csv": source_tuning},
        sections=sections, animations=[cc.density_animation(task, w_best)],
        tables=[("Budget study at equal evaluations (paired over the scoring runs)", summary)],
        intro=f"D = {cc.DIFFUSION}, u_max = {cc.U_MAX}, T = {task.horizon}, M = {cfg['num_cells']} "
        f"cells; every method trained on {cfg['budget']} evaluations of its return (a gradient "
        f"counts {cb.GRADIENT_COST}); the PDE methods with the configs the budget study chose at "
        f"the standard point (gradient {chosen['gradient']}; OpenES {chosen['openes']}), the "
        f"agent methods with configs tuned on their own return (agent_tuning.csv); agents "
        f"evaluated with "
        f"N = {cfg['eval_agents']} over {cfg['eval_runs']} runs. " + _budget_text(summary, cfg),
    )  # fmt: skip
    return rows


def _sweep_store(out, cfg, seed, windows):
    """The partial-observability experiment's cell store (its settings name the windows, the
    grids and the budget accounting)."""
    return cc.cell_store(out, "continuum-partial-observability", cfg, seed, ("window",),
                       windows=windows, grids=(SWEEP_GRADIENT_GRID, SWEEP_OPENES_GRID),
                       gradient_cost=cb.GRADIENT_COST)  # fmt: skip


def reproduce_continuum_partial_observability(
    out, *, full=False, seed=0, log=print, windows=None, **overrides
):
    """Final ``r_G`` against the window ε ∈ {π, π/2, π/4, π/8} with ``T = 20`` (the paper's
    horizon), controllers learned through the PDE by Adam and by OpenES.

    Each scored run is the best of ``cfg["restarts"]`` restarts, all within its budget
    (``cfg["budget"]`` evaluations, the pick of the best restart included); per window each
    optimiser's config is chosen from :data:`SWEEP_GRADIENT_GRID` / :data:`SWEEP_OPENES_GRID`
    on ``cfg["tune_runs"]`` tuning runs of the same kind, whose starts are not among the
    scored ones; run ``i`` of both optimisers starts from the same restarts (paired)."""
    overrides.setdefault("horizon", 20.0)
    overrides.setdefault("budget", 1200 if full else 480)
    overrides.setdefault("train_runs", 5 if full else 4)  # paired runs per window and optimiser
    cfg = cc.settings(full, **overrides)
    windows = tuple(windows or (math.pi, math.pi / 2, math.pi / 4, math.pi / 8))
    # a window's key is its place in `windows`, which is therefore part of the settings
    store = _sweep_store(out, cfg, seed, windows)
    grids = {"gradient": SWEEP_GRADIENT_GRID, "openes": SWEEP_OPENES_GRID}
    methods = ["pde/gradient", "pde/openes"]
    rows, all_learned, tuning, key = [], {}, [], seed_key(seed)
    for eps in windows:
        task = cc.Task(cfg, eps)
        key, k = jax.random.split(key)
        configs, tune_rows = cb.tuned(
            store, {"window": eps, "method": "tuning", "run": 0},
            lambda task=task, k=k: cb.tune_all(task, jax.random.fold_in(k, 1), cfg, grids,
                                             cfg["restarts"], log), log)  # fmt: skip
        configs = {o: tuple(c) for o, c in configs.items()}
        tuning += [{"window": eps, **r} for r in tune_rows]
        r, learned = cc.train_and_evaluate(
            task, methods, k, log, store, configs, extra={"window": eps}, restarts=cfg["restarts"]
        )
        rows += r
        all_learned[eps] = learned
    summary = _summary(rows, ["window", "method"])
    paired = _method_pairs(rows)
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    eps = sorted({s["window"] for s in summary}, reverse=True)
    for method in methods:
        ss = sorted((s for s in summary if s["method"] == method), key=lambda s: -s["window"])
        for col, label in (("final_r_pde", "PDE"),
                           ("final_r_agents", f"N = {cfg['eval_agents']}")):  # fmt: skip
            sd = [0 if not np.isfinite(s[col + "_sd_over_runs"]) else s[col + "_sd_over_runs"]
                  for s in ss]  # fmt: skip
            ax.errorbar([s["window"] for s in ss], [s[col] for s in ss], yerr=sd, marker="o",
                        capsize=3, label=f"{method.split('/')[1]}, {label}")  # fmt: skip
    ax.set(xscale="log", xlabel="window half-width ε", ylabel="final r_G(T)",
           title=f"partial observability, T = {cfg['horizon']}")  # fmt: skip
    ax.set_xticks(eps, [cc.angle_label(e) for e in eps])
    ax.minorticks_off()
    ax.legend()
    fig2 = report.pyplot().figure(figsize=(6.5, 4.5))
    ax2 = fig2.gca()
    y = jnp.linspace(-1, 1, 201)
    for e, learned in all_learned.items():
        task = cc.Task(cfg, e)
        for method, ws in learned.items():
            u = np.stack([np.asarray(task.policy(jnp.asarray(w))(y, 0 * y)) for w in ws])
            ax2.plot(y, u.mean(0), ls="-" if method.endswith("gradient") else "--",
                     label=f"ε = {cc.angle_label(e)}, {method.split('/')[1]}")  # fmt: skip
    ax2.set(xlabel="observation y", ylabel="control u", xlim=(-1, 1),
            ylim=(-1.05 * cc.U_MAX, 1.05 * cc.U_MAX),
            title="learned controllers (mean over runs)")  # fmt: skip
    ax2.legend(fontsize=7)
    sections = [("Final order parameter against the window", fig), ("Controllers", fig2)]
    trend = window_trend(rows)
    write_results(
        out, title="Continuum: partial observability", full=full, table=rows + summary,
        csvs={"results.csv": rows + summary, **({"trend.csv": trend} if trend else {}),
              "methods.csv": paired, "tuning.csv": tuning},
        sections=sections,
        tables=[("OpenES − Adam per window, paired over the runs", paired)],
        intro=f"Rows with num_runs are the means over training runs per window and method. "
        f"Each run: the best of {cfg['restarts']} restarts within {cfg['budget']} evaluations "
        f"of the PDE return (a gradient counts {cb.GRADIENT_COST}), configs chosen per window on "
        f"{cfg['tune_runs']} tuning runs (tuning.csv). " + _trend_text(trend)
        + " " + _pairs_text(paired),
    )  # fmt: skip
    return rows


def _method_pairs(rows, cols=("return_pde", "final_r_pde", "final_r_agents"), level=0.95):
    """Per window and column: OpenES − Adam over the paired runs (same run index, same starts),
    with a Student-t ``level`` interval, and how many runs of each end near uniform
    (final PDE ``r_G`` < 0.1)."""
    by = {}
    for r in rows:
        by.setdefault(float(r["window"]), {}).setdefault(r["method"], {})[r["run"]] = r
    out = []
    for eps, m in sorted(by.items(), reverse=True):
        if not {"pde/gradient", "pde/openes"} <= set(m):
            continue
        common = sorted(set(m["pde/gradient"]) & set(m["pde/openes"]))
        for col in cols:
            g = [float(m["pde/gradient"][i][col]) for i in common]
            e = [float(m["pde/openes"][i][col]) for i in common]
            d, se, lo, hi = cb.paired(g, e, level)
            out.append({"window": eps, "column": col, "gradient_mean": float(np.mean(g)),
                        "openes_mean": float(np.mean(e)), "openes_minus_gradient": d,
                        "se": se, "ci_low": lo, "ci_high": hi, "runs": len(common),
                        "gradient_near_uniform": _near_uniform(m["pde/gradient"], common),
                        "openes_near_uniform": _near_uniform(m["pde/openes"], common)})  # fmt: skip
    return out


def _near_uniform(runs, which, level=0.1):
    return int(sum(float(runs[i]["final_r_pde"]) < level for i in which))


def _pairs_text(paired):
    parts = [
        f"ε = {cc.angle_label(p['window'])}: {p['openes_minus_gradient']:+.3f} "
        f"[{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] (near uniform: Adam "
        f"{p['gradient_near_uniform']}, OpenES {p['openes_near_uniform']} of {p['runs']})"
        for p in paired
        if p["column"] == "final_r_pde"
    ]
    return "Final PDE r_G, OpenES − Adam (methods.csv): " + "; ".join(parts) + "."


def reproduce_continuum_localization(out, *, full=False, seed=0, log=print, target=None,
                                     **overrides):  # fmt: skip
    """Aggregate at a target angle ``x*``: reward ``r cos(ψ − x*)`` (order parameter times the
    closeness of the mean phase to the target); the controller also sees its own angle
    relative to ``x*``."""
    overrides.setdefault("train_runs", 5 if full else 4)  # paired runs per optimiser
    cfg = cc.settings(full, **overrides)
    target = math.pi / 2 if target is None else float(target)
    task = cc.Task(cfg, math.pi, target=target)
    methods = ["pde/gradient", "pde/openes"]
    store = cc.cell_store(
        out,
        "continuum-localization",
        cfg,
        seed,
        ("target",),
        grids=(GRADIENT_GRID, OPENES_GRID),
        gradient_cost=cb.GRADIENT_COST,
    )
    grids = {"gradient": GRADIENT_GRID, "openes": OPENES_GRID}
    configs, tuning = cb.tuned(
        store,
        {"target": target, "method": "tuning", "run": 0},
        lambda: cb.tune_all(task, jax.random.fold_in(seed_key(seed), 2), cfg, grids, log=log),
        log,
    )
    configs = {o: tuple(c) for o, c in configs.items()}
    rows, learned = cc.train_and_evaluate(
        task, methods, seed_key(seed), log, store, configs, extra={"target": target}
    )
    # the target names the cells but is one number per run: the intro says it, the table not
    rows = [{k: v for k, v in r.items() if k != "target"} for r in rows]
    w = learned["pde/gradient"][0]
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    yy, aa = np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-1, 1, 81))
    pol = task.policy(jnp.asarray(w))
    u = np.asarray(pol(jnp.asarray(yy), target + math.pi * jnp.asarray(aa)))
    im = ax.imshow(u, origin="lower", extent=(-1, 1, -1, 1), cmap="RdBu_r", vmin=-cc.U_MAX,
                   vmax=cc.U_MAX, aspect="auto")  # fmt: skip
    ax.set(xlabel="observation y", ylabel="own angle relative to x*, in units of π",
           title="learned localisation controller u(y, x − x*) (PDE gradient)")  # fmt: skip
    fig.colorbar(im, ax=ax, label="u")
    sections = [
        ("Learned controller", fig),
        ("Density under the learned controller, agents overlaid",
         cc.heatmap_figure(task, w, jax.random.fold_in(seed_key(seed), 1), f"x* = {target:.3f}")),
    ]  # fmt: skip
    paired = []
    for col in ("return_pde", "return_agents", "final_closeness_pde"):
        g = [r[col] for r in rows if r["method"] == "pde/gradient"]
        e = [r[col] for r in rows if r["method"] == "pde/openes"]
        d, se, lo, hi = cb.paired(g, e)
        paired.append({"column": col, "gradient_mean": float(np.mean(g)),
                       "openes_mean": float(np.mean(e)), "openes_minus_gradient": d, "se": se,
                       "ci_low": lo, "ci_high": hi, "runs": len(g)})  # fmt: skip
    ret = paired[0]
    write_results(
        out, title="Continuum: aggregation and localisation", full=full, table=rows,
        csvs={"results.csv": rows, "methods.csv": paired, "tuning.csv": tuning},
        sections=sections, animations=[cc.density_animation(task, w)],
        tables=[("OpenES − Adam, paired over the runs", paired)],
        intro=f"Target x* = {target:.3f}; reward r cos(ψ − x*).  Both optimisers trained on "
        f"{cfg['budget']} evaluations of the PDE return (a gradient counts {cb.GRADIENT_COST}), "
        f"configs chosen on {cfg['tune_runs']} tuning runs (tuning.csv: gradient "
        f"{cb.config_text('gradient', configs['gradient'])}, OpenES "
        f"{cb.config_text('openes', configs['openes'])}); PDE return OpenES − Adam "
        f"{ret['openes_minus_gradient']:+.4f} [{ret['ci_low']:+.4f}, {ret['ci_high']:+.4f}] "
        f"over {ret['runs']} paired runs.",
    )  # fmt: skip
    return rows
