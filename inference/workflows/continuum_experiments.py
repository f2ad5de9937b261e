"""Part IV experiments (Šošić, Zoubir, Koeppl, Swarm Intelligence 2018; thesis ch. 21), one
``behaviorzoo reproduce continuum-*`` command each.

Every experiment learns RBF controllers for agents on the circle, evaluates each in the
mean-field PDE and in ``N = 10⁴`` agent simulations, and writes ``results.csv``, figures and a
self-contained ``report.html``.  All are deterministic given the seed and quick by default
(``full=True``: larger grids, longer training, 100 evaluation runs).

They are resumable: every training run's learned weights and every evaluation of them is a cell
of ``<out>/cells.csv`` (:class:`~behaviorzoo.inference.workflows.results.CellStore`, keyed by
method, run and window or target, under settings that name the seed, the sizes and the float
width), written as soon as it is finished.  A run stopped at any moment and started again with
the same ``out`` keeps the finished cells, and since each cell's keys come from its place in
the experiment alone, it writes the tables and figures a straight run writes (wall times
aside).

What is the paper's and what is ours: the circle, the window observation, the RBF controller of
the observation, the order-parameter reward, ``T = 20`` for the partial-observability sweep and
the 100 Monte Carlo runs are the paper's; the solver, the learning algorithms (Adam through the
PDE, OpenES, pathwise gradients of agent simulations), ``D``, the RBF layout, ``u_max``, the
ε grid and the localisation reward ``r cos(ψ − x*)`` are ours.

``continuum-sbc`` (beyond the paper, ours throughout) checks the behavioural-inference model
``behaviorzoo.models.continuum`` by simulation-based calibration (Talts et al. 2018): gains and
noises drawn from the prior, snapshots drawn from the model's own PDE density (or, with
``simulator="agents"``, from agent simulations), one NUTS fit per data set, rank statistics of
the truth among the posterior draws.
"""

from __future__ import annotations

import functools
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro import handlers
from numpyro.distributions.transforms import biject_to
from numpyro.infer import Predictive, init_to_median
from numpyro.infer.hmc import hmc
from numpyro.infer.util import initialize_model, log_density

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.inference import continuum as ic
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.models import continuum as mc

from . import report
from .results import CellStore, write_results

#: Defaults (ours): noise, controller bound, RBF layout, start r_G(0).
DIFFUSION = 0.1
U_MAX = 1.0
RBF_CENTERS = 7
RBF_WIDTH = 0.3
START_AMPLITUDE = 0.1  # p_0 ∝ 1 + a cos(x − μ): r_G(0) = a/2, a near-uniform start


def _settings(full, **overrides):
    base = {
        "num_cells": 128 if full else 64,
        "horizon": 10.0 if full else 5.0,
        "iterations": 150 if full else 40,
        "population": 16 if full else 8,
        "train_runs": 5 if full else 2,  # training repetitions (initial weights) per method
        "train_sizes": (10, 100, 1000),
        "agent_train_runs": 8 if full else 2,  # agent runs per return estimate while training
        "eval_agents": 10_000,
        "eval_runs": 100 if full else 4,
        "learning_rate": 0.1,
        "sigma": 0.2,
    }
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"overrides: unknown settings {sorted(unknown)}; known {sorted(base)}")
    base.update(overrides)
    return base


def near_uniform(num_cells, amplitude=START_AMPLITUDE, mean=0.0):
    """``p_0(x) = (1 + a cos(x − μ)) / 2π`` as cell averages (exact), ``[M]``."""
    h = 2 * math.pi / num_cells
    x = np.arange(num_cells) * h
    p = (1.0 + amplitude * np.cos(x - mean) * math.sin(h / 2) / (h / 2)) / (2 * math.pi)
    return jnp.asarray(p)


class _Task:
    """A system, a controller family and a start, with PDE and agent return estimators."""

    def __init__(self, cfg, window, target=None, horizon=None):
        self.cfg = cfg
        self.target = target
        self.system = dc.circle_system(
            num_cells=cfg["num_cells"], diffusion=DIFFUSION, window=window
        )
        if target is None:
            self.centers = jnp.linspace(-1.0, 1.0, RBF_CENTERS)
        else:  # a (y, relative angle / π) grid; the angle axis is periodic, so no +1 column
            gy, ga = np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 6)[:-1] + 0.2)
            self.centers = jnp.asarray(np.stack([gy.ravel(), ga.ravel()], -1))
        self.num_params = self.centers.shape[0]
        self.density0 = near_uniform(cfg["num_cells"])
        self.dt = ic.cfl_max_dt(self.system, self.policy(jnp.zeros(self.num_params)))
        self.horizon = cfg["horizon"] if horizon is None else horizon
        self.num_steps = int(math.ceil(self.horizon / self.dt))
        self.dt = self.horizon / self.num_steps

    def policy(self, w):
        width = RBF_WIDTH if self.target is None else 0.45
        return dc.rbf_policy(w, centers=self.centers, width=width, u_max=U_MAX, target=self.target)

    def reward_t(self, cos_t, sin_t):
        if self.target is None:
            return jnp.hypot(cos_t, sin_t)
        return cos_t * math.cos(self.target) + sin_t * math.sin(self.target)

    def pde_value(self, w, key=None):
        return ic.continuum_return(
            self.system, self.policy(w), self.density0, horizon=self.horizon, dt=self.dt,
            target=self.target,
        )  # fmt: skip

    def pde_path(self, w):
        p_t = ic.propagate(
            self.system, self.policy(w), self.density0, num_steps=self.num_steps, dt=self.dt
        )
        z_t = ic.first_moment(p_t)
        return np.asarray(p_t), np.asarray(self.reward_t(z_t[:, 0], z_t[:, 1])), np.asarray(z_t)

    def agents(self, key, w, num_agents, num_runs, record_every=None):
        return dc.simulate_agents(
            key, self.system, self.policy(w), num_agents, self.num_steps, self.dt,
            initial_density=self.density0, num_runs=num_runs,
            record_every=record_every or self.num_steps,
        )  # fmt: skip

    def agent_value_fn(self, num_agents, num_runs):
        def value(w, key):
            pos = self.agents(key, w, num_agents, num_runs)
            # reward per run and step from the recorded moments
            r_t, psi_t = pos.order_t, pos.mean_phase_t
            rew = self.reward_t(r_t * jnp.cos(psi_t), r_t * jnp.sin(psi_t))
            return jnp.mean(ic.return_of(rew, dt=self.dt))

        return value


def _train(task, method, key, w0):
    cfg = task.cfg
    source, optimiser = method.split("/")
    if source == "pde":
        value = task.pde_value
    else:
        value = task.agent_value_fn(int(source.removeprefix("agents-N")), cfg["agent_train_runs"])
    if optimiser == "gradient":
        return ic.gradient_ascent(
            key, value, w0, num_iterations=cfg["iterations"], learning_rate=cfg["learning_rate"]
        )
    return ic.openes(
        key, value, w0, num_iterations=cfg["iterations"], population=cfg["population"],
        sigma=cfg["sigma"], learning_rate=cfg["learning_rate"],
    )  # fmt: skip


def _methods(cfg):
    out = ["pde/gradient", "pde/openes"]
    for n in cfg["train_sizes"]:
        out += [f"agents-N{n}/gradient", f"agents-N{n}/openes"]
    return out


#: The numbers of :func:`_evaluate`, in its order (and, with a target, the closeness ones).
_EVAL_FIELDS = ("return_pde", "final_r_pde", "return_agents", "return_agents_sd",
                "final_r_agents", "final_r_agents_sd")  # fmt: skip
_TARGET_FIELDS = ("final_closeness_pde", "final_closeness_agents")


def _evaluate(task, key, w):
    """PDE return and final reward; agent (N = eval_agents) mean ± sd over eval_runs."""
    cfg = task.cfg
    _, rew_t, z_t = task.pde_path(w)
    traj = task.agents(key, w, cfg["eval_agents"], cfg["eval_runs"])
    r_t, psi_t = np.asarray(traj.order_t), np.asarray(traj.mean_phase_t)
    a_rew = np.asarray(task.reward_t(r_t * np.cos(psi_t), r_t * np.sin(psi_t)))
    a_ret = np.asarray(ic.return_of(a_rew, dt=task.dt))
    out = {
        "return_pde": float(ic.return_of(jnp.asarray(rew_t), dt=task.dt)),
        "final_r_pde": float(np.hypot(*z_t[-1])),
        "return_agents": float(a_ret.mean()),
        "return_agents_sd": float(a_ret.std(ddof=1)) if a_ret.size > 1 else float("nan"),
        "final_r_agents": float(r_t[:, -1].mean()),
        "final_r_agents_sd": float(r_t[:, -1].std(ddof=1)) if r_t.shape[0] > 1 else float("nan"),
    }
    if task.target is not None:
        out["final_closeness_pde"] = float(
            math.cos(math.atan2(z_t[-1, 1], z_t[-1, 0]) - task.target)
        )
        out["final_closeness_agents"] = float(np.mean(np.cos(psi_t[:, -1] - task.target)))
    return out


def _cell_keys(key, index):
    """The (initial weights, training, evaluation) keys of training run number ``index`` of an
    experiment (methods in their fixed order, runs within a method): the ``index + 1``-th
    link of the chain ``key, k0, k1, k2 = split(key, 4)``.

    Recomputed from the experiment's key alone, so a cell's keys do not depend on which cells
    ran before it in this process (a resumed run gives what a straight run gives), and the
    quick outputs committed before the cells were resumable are reproduced bit for bit."""
    for _ in range(index + 1):
        key, k0, k1, k2 = jax.random.split(key, 4)
    return k0, k1, k2


def _cell_store(out, experiment, cfg, seed, key_fields, **more):
    """The experiment's :class:`CellStore`; its settings name everything a cell depends on
    besides its key, including the float width (x64 and x32 runs differ in the last bits)."""
    settings = {
        **cfg, "seed": seed, "diffusion": DIFFUSION, "u_max": U_MAX,
        "rbf": (RBF_CENTERS, RBF_WIDTH), "start_amplitude": START_AMPLITUDE,
        "x64": bool(jax.config.jax_enable_x64), **more,
    }  # fmt: skip
    return CellStore(
        out, experiment=experiment, key_fields=(*key_fields, "method", "run", "stage"),
        settings=" ".join(f"{k}={v!r}" for k, v in settings.items()),
    )  # fmt: skip


def _train_and_evaluate(task, methods, key, log, store, extra=None, order=None):
    """Train and evaluate every ``method`` × training run, each a pair of cells of ``store``
    (``stage="train"``: the learned weights; ``stage="evaluate"``: :func:`_evaluate`'s
    numbers); a cell already in ``store`` is kept, not recomputed.  ``order`` (default
    ``methods``) is the method order that fixes the keys (:func:`_cell_keys`)."""
    extra, order = extra or {}, list(order or methods)
    runs = task.cfg["train_runs"]
    fields = _EVAL_FIELDS + (_TARGET_FIELDS if task.target is not None else ())
    dtype = jnp.zeros(()).dtype
    where = store.path.name
    rows, learned = [], {}
    for method in methods:
        for run in range(runs):
            k0, k1, k2 = _cell_keys(key, order.index(method) * runs + run)
            cell = {**extra, "method": method, "run": run}
            name = " ".join(f"{k}={_angle_label(v) if k == 'window' else v}"
                            for k, v in cell.items())  # fmt: skip
            trained = store.get(**cell, stage="train")
            if trained is None:
                w0 = 0.1 * jax.random.normal(k0, (task.num_params,))
                t0 = time.perf_counter()
                w = np.asarray(_train(task, method, k1, w0).params)
                seconds = time.perf_counter() - t0
                store.put({**cell, "stage": "train", "train_seconds": seconds,
                           "weights": json.dumps(w.tolist())})  # fmt: skip
                log(f"{name}: trained ({seconds:.1f} s)")
            else:
                w = np.asarray(json.loads(trained["weights"]), dtype=dtype)
                seconds = float(trained["train_seconds"])
                log(f"{name}: weights kept from {where}")
            evaluated = store.get(**cell, stage="evaluate")
            if evaluated is None:
                t0 = time.perf_counter()
                numbers = _evaluate(task, k2, jnp.asarray(w))
                eval_seconds = time.perf_counter() - t0
                store.put({**cell, "stage": "evaluate", **numbers,
                           "evaluate_seconds": eval_seconds})  # fmt: skip
                how = f"evaluated ({eval_seconds:.1f} s)"
            else:
                numbers = CellStore.floats(evaluated, fields)
                how = f"evaluation kept from {where}"
            row = {**cell, "train_seconds": seconds, **numbers}
            rows.append(row)
            learned.setdefault(method, []).append(w)
            log(f"{name}: PDE return {row['return_pde']:.3f}, agents "
                f"{row['return_agents']:.3f}, {how}")  # fmt: skip
    return rows, learned


# --------------------------------------------------------------------------- output


def _write(out: Path, title: str, full: bool, rows, sections, intro=""):
    """``results.csv``, ``figure.png`` (the first figure) and ``report.html``, each atomic."""
    csvs = {"results.csv": rows}
    write_results(
        out, title=title, full=full, table=rows, csvs=csvs, sections=sections, intro=intro
    )


def _controller_figure(task, learned):
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    y = jnp.linspace(-1, 1, 201)
    for method, ws in learned.items():
        u = np.stack([np.asarray(task.policy(jnp.asarray(w))(y, 0 * y)) for w in ws])
        mean, sd = u.mean(0), u.std(0)
        (line,) = ax.plot(y, mean, label=f"{method} ({len(ws)} runs)")
        ax.fill_between(y, mean - sd, mean + sd, color=line.get_color(), alpha=0.2)
    ax.set(xlim=(-1, 1), ylim=(-U_MAX * 1.05, U_MAX * 1.05), xlabel="observation y",
           ylabel="control u", title="learned controllers, mean ± sd over runs")  # fmt: skip
    ax.axhline(0, color="k", lw=0.5)
    ax.axvline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    return fig


def _heatmap_figure(task, w, key, title):
    plt = report.pyplot()
    p_t, _, _ = task.pde_path(jnp.asarray(w))
    frames = 20
    every = max(1, task.num_steps // frames)
    while task.num_steps % every:
        every -= 1
    traj = task.agents(key, jnp.asarray(w), 200, None, record_every=every)
    fig, ax = plt.subplots(figsize=(7.5, 4))
    t = np.arange(task.num_steps + 1) * task.dt
    im = ax.imshow(p_t.T, origin="lower", aspect="auto", cmap="magma",
                   extent=(0, t[-1], 0, 2 * math.pi))  # fmt: skip
    ta = np.arange(traj.positions_t.shape[0]) * every * task.dt
    pos = np.asarray(traj.positions_t)
    ax.scatter(np.repeat(ta, pos.shape[1]), pos.ravel(), s=1.5, c="c", alpha=0.5,
               label="200 agents")  # fmt: skip
    if task.target is not None:
        ax.axhline(task.target, color="w", ls="--", lw=1, label="target x*")
    ax.set(xlabel="time t", ylabel="angle x", title=title)
    ax.legend(loc="upper right", fontsize=7)
    fig.colorbar(im, ax=ax, label="density p(x, t)")
    return fig


def _angle_label(e):
    for k in (1, 2, 4, 8, 16):
        if abs(e - math.pi / k) < 1e-9:
            return "π" if k == 1 else f"π/{k}"
    return f"{e:.3f}"


def _summary(rows, key_cols):
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in key_cols), []).append(r)
    out = []
    for k, rs in groups.items():
        d = {**dict(zip(key_cols, k, strict=True)), "method": "mean over runs"}
        for col in ("return_pde", "return_agents", "final_r_pde", "final_r_agents"):
            v = np.array([r[col] for r in rs])
            d[col] = float(v.mean())
            d[col + "_sd_over_runs"] = float(v.std(ddof=1)) if v.size > 1 else float("nan")
        d["num_runs"] = len(rs)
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
    with fewer than two runs gives no interval (NaN) and ``"no clear change"``."""
    from scipy import stats

    by_window = {}
    for r in rows:
        if r.get("method") == "mean over runs":
            continue
        by_window.setdefault(float(r["window"]), []).append(r)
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
            out.append({"window_wide": wide, "window_narrow": narrow, "column": col,
                        "mean_wide": float(a.mean()), "mean_narrow": float(b.mean()),
                        "difference": diff, "se": se, "ci_low": lo, "ci_high": hi,
                        "runs_wide": a.size, "runs_narrow": b.size, "change": change})  # fmt: skip
    return out


def _trend_text(trend, level=0.95):
    rises = [t for t in trend if t["change"] == "rises"]
    parts = [
        f"{t['column']}: ε = {_angle_label(t['window_wide'])} → {_angle_label(t['window_narrow'])}"
        f" changes by {t['difference']:+.3f} [{t['ci_low']:+.3f}, {t['ci_high']:+.3f}]"
        for t in trend
    ]
    verdict = (
        "r_G does not rise significantly at any narrowing of the window"
        if not rises
        else "r_G RISES significantly at "
        + "; ".join(
            f"{t['column']} {_angle_label(t['window_wide'])} → {_angle_label(t['window_narrow'])}"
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


def reproduce_continuum_aggregation(
    out, *, full=False, seed=0, log=print, methods=None, **overrides
):
    """ε = π: learn aggregation controllers through the PDE (Adam, OpenES) and from agent
    simulations at N = 10, 100, 1000; evaluate each in the PDE and with N = 10⁴ agents.
    ``methods`` (default: all) names a subset such as ``("pde/gradient", "agents-N10/openes")``;
    it must include ``"pde/gradient"``."""
    cfg = _settings(full, **overrides)
    task = _Task(cfg, math.pi)
    every = _methods(cfg)
    methods = list(methods or every)
    if "pde/gradient" not in methods or set(methods) - set(every):
        raise ValueError(
            f"methods: expected some of {every} including 'pde/gradient', got {methods}"
        )
    store = _cell_store(out, "continuum-aggregation", cfg, seed, ())
    rows, learned = _train_and_evaluate(task, methods, seed_key(seed), log, store, order=every)
    best = max(rows, key=lambda r: r["return_pde"] if r["method"] == "pde/gradient" else -1)
    w_best = learned["pde/gradient"][best["run"]]
    sections = [
        ("Learned controllers (ε = π)", _controller_figure(task, learned)),
        ("Density from a near-uniform start under the PDE-gradient controller, agents overlaid",
         _heatmap_figure(task, w_best, jax.random.fold_in(seed_key(seed), 1), "ε = π")),
    ]  # fmt: skip
    _write(out, "Continuum: aggregation (ε = π)", full, rows, sections,
           intro=f"D = {DIFFUSION}, u_max = {U_MAX}, T = {task.horizon}, "
           f"M = {cfg['num_cells']} cells; agents evaluated with N = {cfg['eval_agents']} "
           f"over {cfg['eval_runs']} runs.")  # fmt: skip
    return rows


def reproduce_continuum_partial_observability(
    out, *, full=False, seed=0, log=print, windows=None, **overrides
):
    """Final ``r_G`` against the window ε ∈ {π, π/2, π/4, π/8} with ``T = 20`` (the paper's
    horizon), controllers learned by gradient ascent through the PDE."""
    overrides.setdefault("horizon", 20.0)
    cfg = _settings(full, **overrides)
    windows = tuple(windows or (math.pi, math.pi / 2, math.pi / 4, math.pi / 8))
    # a window's key is its place in `windows`, which is therefore part of the settings
    store = _cell_store(out, "continuum-partial-observability", cfg, seed, ("window",),
                        windows=windows)  # fmt: skip
    rows, all_learned, key = [], {}, seed_key(seed)
    for eps in windows:
        task = _Task(cfg, eps)
        key, k = jax.random.split(key)
        r, learned = _train_and_evaluate(
            task, ["pde/gradient"], k, log, store, extra={"window": eps}
        )
        rows += r
        all_learned[eps] = learned["pde/gradient"]
    summary = _summary(rows, ["window"])
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    eps = [s["window"] for s in summary]
    for col, label in (("final_r_pde", "PDE"), ("final_r_agents", f"N = {cfg['eval_agents']}")):
        sd = [0 if not np.isfinite(s[col + "_sd_over_runs"]) else s[col + "_sd_over_runs"]
              for s in summary]  # fmt: skip
        ax.errorbar(eps, [s[col] for s in summary], yerr=sd, marker="o", capsize=3, label=label)
    ax.set(xscale="log", xlabel="window half-width ε", ylabel="final r_G(T)",
           title=f"partial observability, T = {cfg['horizon']}")  # fmt: skip
    ax.set_xticks(eps, [_angle_label(e) for e in eps])
    ax.minorticks_off()
    ax.legend()
    fig2 = report.pyplot().figure(figsize=(6.5, 4.5))
    ax2 = fig2.gca()
    y = jnp.linspace(-1, 1, 201)
    for e, ws in all_learned.items():
        task = _Task(cfg, e)
        u = np.stack([np.asarray(task.policy(jnp.asarray(w))(y, 0 * y)) for w in ws])
        ax2.plot(y, u.mean(0), label=f"ε = {_angle_label(e)}")
    ax2.set(xlabel="observation y", ylabel="control u", xlim=(-1, 1),
            ylim=(-1.05 * U_MAX, 1.05 * U_MAX),
            title="learned controllers (mean over runs)")  # fmt: skip
    ax2.legend()
    sections = [("Final order parameter against the window", fig), ("Controllers", fig2)]
    trend = window_trend(rows)
    write_results(
        out, title="Continuum: partial observability", full=full, table=rows + summary,
        csvs={"results.csv": rows + summary, **({"trend.csv": trend} if trend else {})},
        sections=sections,
        intro="Rows with num_runs are the means over training runs per window. "
        + _trend_text(trend),
    )  # fmt: skip
    return rows


def reproduce_continuum_localization(out, *, full=False, seed=0, log=print, target=None,
                                     **overrides):  # fmt: skip
    """Aggregate at a target angle ``x*``: reward ``r cos(ψ − x*)`` (order parameter times the
    closeness of the mean phase to the target); the controller also sees its own angle
    relative to ``x*``."""
    cfg = _settings(full, **overrides)
    target = math.pi / 2 if target is None else float(target)
    task = _Task(cfg, math.pi, target=target)
    methods = ["pde/gradient", "pde/openes"]
    store = _cell_store(out, "continuum-localization", cfg, seed, ("target",))
    rows, learned = _train_and_evaluate(
        task, methods, seed_key(seed), log, store, extra={"target": target}
    )
    # the target names the cells but is one number per run: the intro says it, the table not
    rows = [{k: v for k, v in r.items() if k != "target"} for r in rows]
    w = learned["pde/gradient"][0]
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    yy, aa = np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-1, 1, 81))
    pol = task.policy(jnp.asarray(w))
    u = np.asarray(pol(jnp.asarray(yy), target + math.pi * jnp.asarray(aa)))
    im = ax.imshow(u, origin="lower", extent=(-1, 1, -1, 1), cmap="RdBu_r", vmin=-U_MAX,
                   vmax=U_MAX, aspect="auto")  # fmt: skip
    ax.set(xlabel="observation y", ylabel="own angle relative to x*, in units of π",
           title="learned localisation controller u(y, x − x*) (PDE gradient)")  # fmt: skip
    fig.colorbar(im, ax=ax, label="u")
    sections = [
        ("Learned controller", fig),
        ("Density under the learned controller, agents overlaid",
         _heatmap_figure(task, w, jax.random.fold_in(seed_key(seed), 1), f"x* = {target:.3f}")),
    ]  # fmt: skip
    _write(out, "Continuum: aggregation and localisation", full, rows, sections,
           intro=f"Target x* = {target:.3f}; reward r cos(ψ − x*).")  # fmt: skip
    return rows


# --------------------------------------------------------------------------- behavioural inference


def sbc_settings(full=False, **overrides):
    """Settings of :func:`run_sbc` (all ours): the quick or ``full`` number of data sets, the
    observation design, the model's priors, the NUTS run per data set and the rank binning.

    ``prior_width ≠ 1`` simulates from a deliberately wrong prior — gains from
    ``Uniform(0, w·gain_max)`` and ``log D`` with ``w`` times the model's scale — to show that
    the check can fail.  ``dt=None`` picks the CFL step at the largest simulated gain.
    ``chunk_size`` data sets share one vectorised NUTS program (``vmap`` over data sets)."""
    base = {
        "num_datasets": 100 if full else 20,
        "simulator": "pde",  # or "agents": N = num_points agents per swarm
        "num_cells": 32,
        "num_points": 500,  # angles per snapshot
        "snapshot_times": (0.5, 1.0, 2.0),
        "start_concentration": 1.0,  # von Mises start at angle 0, r_G(0) = 0.45
        "gain_max": 3.0,
        "diffusion_loc": 0.3,
        "diffusion_scale": 0.75,
        "infer_diffusion": True,
        "prior_width": 1.0,
        "dt": None,
        # ESS is about a third of the draws on the ridge of (K, D): thin to near independence
        "num_warmup": 300 if full else 200,
        "num_samples": 600 if full else 400,
        "thinning": 6 if full else 4,  # L = num_samples / thinning = 100 draws enter a rank
        "max_tree_depth": (8, 10),  # (warmup, sampling)
        "chart": "linear",  # NUTS's coordinates: "linear" (K, D bent near bounds) or "numpyro"
        "chart_bend": 0.1,
        "chart_jacobian": True,  # False: a deliberately broken sampler (see _nuts_program)
        "chunk_size": 10,  # measured best of 1, 5, 10, 25 (vmap lanes wait for the longest tree)
        "num_bins": 10,
    }
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"overrides: unknown settings {sorted(unknown)}; known {sorted(base)}")
    base.update(overrides)
    if base["simulator"] not in ("pde", "agents"):
        raise ValueError(f"simulator: expected 'pde' or 'agents', got {base['simulator']!r}")
    if base["chart"] not in ("linear", "numpyro"):
        raise ValueError(f"chart: expected 'linear' or 'numpyro', got {base['chart']!r}")
    if not base["prior_width"] > 0:
        raise ValueError(f"prior_width: expected a positive number, got {base['prior_width']}")
    if base["num_samples"] % base["thinning"]:
        raise ValueError(
            f"thinning: expected a divisor of num_samples={base['num_samples']}, "
            f"got {base['thinning']}"
        )
    base["snapshot_times"] = tuple(float(t) for t in base["snapshot_times"])
    if base["dt"] is None:  # the CFL step at the largest simulated gain
        system = dc.circle_system(num_cells=base["num_cells"], diffusion=base["diffusion_loc"])
        widest = base["gain_max"] * max(1.0, base["prior_width"])
        base["dt"] = mc.model_dt(system, max_speed=widest)
    if isinstance(base["max_tree_depth"], list):
        base["max_tree_depth"] = tuple(base["max_tree_depth"])
    return base


def _sbc_params(cfg):
    return ("gain", "diffusion") if cfg["infer_diffusion"] else ("gain",)


def _sbc_model_kwargs(cfg):
    """The model's keyword arguments: system, known start, snapshot steps, step, priors."""
    m = cfg["num_cells"]
    system = dc.circle_system(num_cells=m, diffusion=cfg["diffusion_loc"])
    dt = cfg["dt"]
    return {
        "system": system,
        "density0": ic.von_mises_density(m, 0.0, cfg["start_concentration"]),
        "snapshot_steps": tuple(round(t / dt) for t in cfg["snapshot_times"]),
        "dt": dt,
        "gain_max": cfg["gain_max"],
        "diffusion_loc": cfg["diffusion_loc"],
        "diffusion_scale": cfg["diffusion_scale"],
        "infer_diffusion": cfg["infer_diffusion"],
    }


@functools.lru_cache(maxsize=4)
def _prior_predictive_program(sim_key):
    """``key -> {site: [1, B, ...]}``: the model's prior predictive under the simulation prior,
    compiled once per setting (run eagerly, each of its many small operations would compile
    on its own)."""
    cfg = dict(sim_key)
    w = cfg["prior_width"]
    sim_kw = {
        **_sbc_model_kwargs(cfg),
        "gain_max": w * cfg["gain_max"],
        "diffusion_scale": w * cfg["diffusion_scale"],
    }
    model = functools.partial(
        mc.continuum_model, num_points=cfg["num_points"], num_swarms=cfg["num_datasets"], **sim_kw
    )
    return jax.jit(Predictive(model, num_samples=1))


def simulate_sbc_datasets(key, cfg):
    """Parameters from the (simulation) prior and snapshots ``[B, K, n]`` given them.

    ``simulator="pde"``: the model's own prior predictive, angles i.i.d. from the PDE density
    at each snapshot time (what calibration of the model as written needs).  ``"agents"``: the
    same parameters, snapshots of an ``n``-agent swarm started from an ``n``-sample of
    ``p_0`` (the model is then only the ``N → ∞`` approximation of the data).

    Returns:
      ``(truth, snapshots)``: ``{name: [B]}`` and ``[B, K, n]``.
    """
    kw = _sbc_model_kwargs(cfg)
    k_prior, k_agents = jax.random.split(key)
    draws = _prior_predictive_program(tuple((k, cfg[k]) for k in _SIMULATION_KEYS))(k_prior)
    truth = {name: np.asarray(draws[name][0]) for name in _sbc_params(cfg)}
    if cfg["simulator"] == "pde":
        return truth, jnp.asarray(draws["snapshots"][0])
    steps = jnp.array(kw["snapshot_steps"])
    snaps = []
    for b, k in enumerate(jax.random.split(k_agents, cfg["num_datasets"])):
        d = truth["diffusion"][b] if cfg["infer_diffusion"] else cfg["diffusion_loc"]
        traj = dc.simulate_agents(
            k, kw["system"].replace(diffusion=jnp.asarray(d)),
            dc.linear_policy(jnp.asarray(truth["gain"][b])), cfg["num_points"],
            kw["snapshot_steps"][-1], kw["dt"], initial_density=kw["density0"],
        )  # fmt: skip
        snaps.append(traj.positions_t[steps])
    return truth, jnp.stack(snaps)


#: the settings that shape the compiled simulation
_SIMULATION_KEYS = ("num_datasets", "num_cells", "num_points", "snapshot_times",
                    "start_concentration", "gain_max", "diffusion_loc", "diffusion_scale",
                    "infer_diffusion", "dt", "prior_width")  # fmt: skip
#: the settings that shape the compiled NUTS program (the rest only choose data)
_FIT_KEYS = ("num_cells", "num_points", "snapshot_times", "start_concentration", "gain_max",
             "diffusion_loc", "diffusion_scale", "infer_diffusion", "dt",
             "num_warmup", "num_samples", "max_tree_depth", "chunk_size", "chart",
             "chart_bend", "chart_jacobian")  # fmt: skip


def _soft_interval(w, low, high, bend):
    """A smooth bijection ``ℝ → (low, high)`` that is the identity to within ``e^{−d/bend}`` at
    a distance ``d`` from both ends, and its log-derivative
    ``log σ((w − low)/bend) + log σ((high − w)/bend) + log(1 − e^{−(high − low)/bend})``."""
    a, b = (w - low) / bend, (w - high) / bend
    value = low + bend * (jax.nn.softplus(a) - jax.nn.softplus(b))
    log_slope = (
        jax.nn.log_sigmoid(a) + jax.nn.log_sigmoid(-b) + jnp.log1p(-jnp.exp(-(high - low) / bend))
    )
    return value, log_slope


def _soft_positive(w, bend):
    """``ℝ → (0, ∞)``: ``bend · softplus(w / bend)`` (the identity for ``w ≫ bend``), and its
    log-derivative ``log σ(w / bend)``."""
    return bend * jax.nn.softplus(w / bend), jax.nn.log_sigmoid(w / bend)


def _linear_chart(cfg):
    """The sampler's coordinates ``w`` for ``chart="linear"``: ``K`` and ``D`` themselves away
    from their bounds (bent within ``chart_bend`` of them), so that the posterior ridge along
    ``K/2 − D ≈ const`` (the growth rate of the first mode) stays straight; in NumPyro's own
    chart (``logit K``, ``log D``) it is a banana.  Returns ``to_params(w) -> (params,
    log|∂params/∂w|)`` and the starting point (the prior median, mapped)."""
    bend, gain_max = cfg["chart_bend"], cfg["gain_max"]

    def to_params(w):
        gain, log_jac = _soft_interval(w["gain"], 0.0, gain_max, bend)
        params = {"gain": gain}
        if cfg["infer_diffusion"]:
            params["diffusion"], log_jac_d = _soft_positive(w["diffusion"], bend)
            log_jac = log_jac + log_jac_d
        return params, log_jac

    start = {"gain": jnp.asarray(0.5 * gain_max)}  # the chart is the identity there
    if cfg["infer_diffusion"]:  # the inverse of bend·softplus(w/bend) at the median D
        start["diffusion"] = jnp.asarray(bend * math.log(math.expm1(cfg["diffusion_loc"] / bend)))
    return to_params, start


@functools.lru_cache(maxsize=4)
def _nuts_program(fit_key):
    """``(keys [C], snapshots [C, K, n]) -> per-iteration draws and statistics``: ``C``
    independent single-chain NUTS runs, ``vmap``-ed so that ``C`` PDE solves share every
    vectorised operation, compiled once per setting (``lru_cache``) and reused for every chunk.

    The target is the model's log joint density (``numpyro.infer.util.log_density``) in the
    chart ``cfg["chart"]``: ``"numpyro"`` (NumPyro's unconstrained ``logit``/``log``
    coordinates) or ``"linear"`` (:func:`_linear_chart`, plus its log-Jacobian); the
    posterior of ``(K, D)`` is the same in both, only NUTS's geometry differs."""
    cfg = dict(fit_key)
    kw = _sbc_model_kwargs(cfg)
    model = functools.partial(mc.continuum_model, **kw)
    names = _sbc_params(cfg)
    dummy = jnp.zeros((len(kw["snapshot_steps"]), cfg["num_points"]))
    if cfg["chart"] == "linear":
        to_params, w_init = _linear_chart(cfg)
        bend = cfg["chart_bend"]

        def potential_fn_gen(snapshots):
            def potential(w):
                params, log_jac = to_params(w)
                if not cfg["chart_jacobian"] and cfg["infer_diffusion"]:
                    # deliberately broken: D's log-Jacobian dropped (K's kept, or the target
                    # would be improper beyond K's bounds), a wrong but proper density
                    log_jac = log_jac - jax.nn.log_sigmoid(w["diffusion"] / bend)
                log_joint, _ = log_density(model, (snapshots,), {}, params)
                return -(log_joint + log_jac)

            return potential

    else:
        info = initialize_model(
            jax.random.PRNGKey(0), model, init_strategy=init_to_median(num_samples=101),
            model_args=(dummy,), dynamic_args=True,
        )  # fmt: skip
        w_init = info.param_info.z  # the prior median (unconstrained)
        potential_fn_gen = info.potential_fn
        trace = handlers.trace(handlers.seed(model, 0)).get_trace(dummy)
        constrain = {n: biject_to(trace[n]["fn"].support) for n in names}

        def to_params(z):
            return {n: constrain[n](z[n]) for n in names}, None

    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_fn_gen, algo="NUTS")
    num_warmup, num_samples = cfg["num_warmup"], cfg["num_samples"]

    def fit_one(key, snapshots):
        state = init_kernel(
            w_init, num_warmup, dense_mass=True, max_tree_depth=cfg["max_tree_depth"],
            find_heuristic_step_size=True, model_args=(snapshots,), rng_key=key,
        )  # fmt: skip

        def body(state, _):
            state = sample_kernel(state, model_args=(snapshots,))
            return state, (to_params(state.z)[0], state.diverging, state.num_steps)

        _, out = lax.scan(body, state, None, length=num_warmup + num_samples)
        return out

    return jax.jit(jax.vmap(fit_one))


class SBCResult(NamedTuple):
    """One calibration run over ``B`` data sets: ``truth {name: [B]}``, post-warmup draws
    ``{name: [B, S]}``, ranks ``{name: [B]}`` in ``0..L`` (``L`` thinned draws below the
    truth), ``divergences [B]`` after warmup, ``leapfrogs [B, W + S]`` per iteration,
    ``diagnostics {name: {"r_hat", "ess_bulk", "ess_tail": [B]}}`` and the fit's wall time."""

    truth: dict
    draws: dict
    ranks: dict
    num_ranks: int  # L + 1 possible rank values
    divergences: np.ndarray
    leapfrogs: np.ndarray
    diagnostics: dict
    seconds: float


def run_sbc(key, cfg, log=print) -> SBCResult:
    """Simulate ``cfg["num_datasets"]`` data sets (:func:`simulate_sbc_datasets`), fit each with
    its own NUTS chain (dense mass matrix, started at the prior median), and rank every true
    parameter among ``L = num_samples / thinning`` thinned draws of its posterior.

    If the model, the sampler and the simulator agree, each rank is uniform on ``0..L``
    (Talts et al. 2018, Theorem 1).  Example (small): ``run_sbc(jax.random.key(0),
    sbc_settings(num_datasets=4))``."""
    k_sim, k_fit = jax.random.split(key)
    truth, snapshots = simulate_sbc_datasets(k_sim, cfg)
    program = _nuts_program(tuple((k, cfg[k]) for k in _FIT_KEYS))
    num = cfg["num_datasets"]
    chunk = min(cfg["chunk_size"], num)
    # pad the last chunk with copies of data set 0 (one compiled shape), dropped afterwards
    index = np.concatenate([np.arange(num), np.zeros(-num % chunk, int)])
    keys = jax.random.split(k_fit, num)
    outs = []
    t0 = time.perf_counter()
    for start in range(0, index.size, chunk):
        sel = index[start : start + chunk]
        outs.append(jax.device_get(program(keys[sel], snapshots[sel])))
        log(f"SBC: fitted {min(start + chunk, num)} of {num} data sets "
            f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
    seconds = time.perf_counter() - t0
    draws_t, diverging, leapfrogs = jax.tree.map(lambda *a: np.concatenate(a)[:num], *outs)
    w = cfg["num_warmup"]
    draws = {n: np.asarray(draws_t[n][:, w:], dtype=float) for n in _sbc_params(cfg)}
    thinned = {n: v[:, :: cfg["thinning"]] for n, v in draws.items()}
    ranks = {n: np.sum(thinned[n] < truth[n][:, None], axis=1) for n in draws}
    diag = {n: diagnostics.draw_diagnostics(v.T[None]) for n, v in draws.items()}
    return SBCResult(
        truth, draws, ranks, cfg["num_samples"] // cfg["thinning"] + 1,
        np.asarray(diverging[:, w:]).sum(1), np.asarray(leapfrogs), diag, seconds,
    )  # fmt: skip


def _chi2_sf(x, dof):
    """``P(χ²_dof > x)`` for an integer ``dof`` ≥ 1, in closed form (no SciPy at run time)."""
    x = max(float(x), 0.0)
    if dof % 2 == 0:  # exp(−x/2) Σ_{i<dof/2} (x/2)^i / i!
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= (x / 2) / i
            total += term
        return math.exp(-x / 2) * total
    total = math.erfc(math.sqrt(x / 2))  # odd: erfc + √(2x/π) e^{−x/2} Σ x^{i−1}/(2i−1)!!
    term = math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
    for i in range(1, (dof + 1) // 2):
        total += term
        term *= x / (2 * i + 1)
    return min(total, 1.0)


def rank_histogram(ranks, num_ranks, num_bins):
    """Counts of ``ranks`` (values ``0..num_ranks − 1``) in ``num_bins`` bins of consecutive
    values, and each bin's probability under uniform ranks (exact when bins are unequal)."""
    ranks = np.asarray(ranks, dtype=int)
    if ranks.size and (ranks.min() < 0 or ranks.max() >= num_ranks):
        raise ValueError(f"ranks: expected values in 0..{num_ranks - 1}, got {ranks.min()}..")
    bin_of = np.arange(num_ranks) * num_bins // num_ranks
    probs = np.bincount(bin_of, minlength=num_bins) / num_ranks
    return np.bincount(bin_of[ranks], minlength=num_bins), probs


def rank_uniformity_pvalue(ranks, num_ranks, num_bins) -> float:
    """Pearson χ² p-value of the binned ranks against uniform (``num_bins − 1`` degrees of
    freedom; keep ``len(ranks)·p_bin ≥ 5``)."""
    counts, probs = rank_histogram(ranks, num_ranks, num_bins)
    expected = probs * counts.sum()
    return _chi2_sf(float(np.sum((counts - expected) ** 2 / expected)), num_bins - 1)


def _binom_cdf(k, n, p):
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


def _bisect(f, lo=0.0, hi=1.0):
    """The root of ``f`` increasing on ``[lo, hi]``."""
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return 0.5 * (lo + hi)


def clopper_pearson(k, n, level=0.95):
    """The exact (Clopper–Pearson) ``level`` interval of a binomial proportion ``k / n``."""
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else _bisect(lambda p: (1 - _binom_cdf(k - 1, n, p)) - a)
    hi = 1.0 if k == n else _bisect(lambda p: a - _binom_cdf(k, n, p))
    return lo, hi


def _binom_quantile(q, n, p):
    k = 0
    while _binom_cdf(k, n, p) < q:
        k += 1
    return k


def sbc_summary(result: SBCResult, cfg, level=0.9):
    """Per parameter: the χ² uniformity p-value of the ranks, the coverage of the central
    ``level`` posterior intervals with its 95 % Clopper–Pearson interval, and the sampler
    diagnostics over data sets; and per data set: truth, posterior summaries, rank,
    coverage, R-hat, ESS and divergences."""
    lo_q, hi_q = (1 - level) / 2, (1 + level) / 2
    summary, per_dataset = [], []
    num = len(result.divergences)
    min_ess = diagnostics.MIN_ESS_PER_CHAIN
    for name, draws in result.draws.items():
        t = result.truth[name]
        q_lo, q_hi = np.quantile(draws, [lo_q, hi_q], axis=1)
        covered = (q_lo <= t) & (t <= q_hi)
        k = int(covered.sum())
        c_lo, c_hi = clopper_pearson(k, num)
        d = result.diagnostics[name]
        summary.append({
            "parameter": name,
            "num_datasets": num,
            "num_ranks": result.num_ranks,
            "uniformity_pvalue": rank_uniformity_pvalue(
                result.ranks[name], result.num_ranks, cfg["num_bins"]),
            "coverage_90": k / num,
            "coverage_ci_low": c_lo,
            "coverage_ci_high": c_hi,
            "median_r_hat": float(np.nanmedian(d["r_hat"])),
            "max_r_hat": float(np.nanmax(d["r_hat"])),
            "num_r_hat_above_1.01": int(np.sum(~(d["r_hat"] <= diagnostics.RHAT_THRESHOLD))),
            "min_ess_bulk": float(np.nanmin(d["ess_bulk"])),
            "median_ess_bulk": float(np.nanmedian(d["ess_bulk"])),
            "min_ess_tail": float(np.nanmin(d["ess_tail"])),
            f"num_ess_below_{min_ess}": int(np.sum(~(np.minimum(d["ess_bulk"], d["ess_tail"])
                                                     >= min_ess))),
            "divergences": int(result.divergences.sum()),
            "num_datasets_with_divergences": int(np.sum(result.divergences > 0)),
        })  # fmt: skip
        for b in range(num):
            per_dataset.append({
                "dataset": b, "parameter": name, "truth": float(t[b]),
                "posterior_mean": float(draws[b].mean()), "posterior_sd": float(draws[b].std()),
                "q05": float(q_lo[b]), "q95": float(q_hi[b]), "rank": int(result.ranks[name][b]),
                "covered_90": bool(covered[b]), "r_hat": float(d["r_hat"][b]),
                "ess_bulk": float(d["ess_bulk"][b]), "ess_tail": float(d["ess_tail"][b]),
                "divergences": int(result.divergences[b]),
                "leapfrogs_per_iteration": float(result.leapfrogs[b].mean()),
            })  # fmt: skip
    return summary, per_dataset


def _rank_figure(result, cfg, summary):
    plt = report.pyplot()
    names = list(result.ranks)
    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 3.8), squeeze=False)
    num, nb = len(result.divergences), cfg["num_bins"]
    for ax, name, row in zip(axes[0], names, summary, strict=True):
        counts, probs = rank_histogram(result.ranks[name], result.num_ranks, nb)
        edges = np.searchsorted(np.arange(result.num_ranks) * nb // result.num_ranks,
                                np.arange(nb + 1))  # fmt: skip
        widths = np.diff(edges)
        lo = [_binom_quantile(0.005, num, p) for p in probs]
        hi = [_binom_quantile(0.995, num, p) for p in probs]
        ax.stairs(hi, edges, baseline=lo, fill=True, color="grey", alpha=0.35, zorder=0,
                  label="99 % band per bin if uniform")  # fmt: skip
        ax.bar(edges[:-1], counts, width=widths, align="edge", color="C0", edgecolor="w",
               alpha=0.8, zorder=1, label="data sets per rank bin")  # fmt: skip
        ax.stairs(num * probs, edges, color="k", lw=1, zorder=2, label="expected")
        ax.set(xlabel=f"rank of the true {name} among {result.num_ranks - 1} draws",
               ylabel="data sets", title=f"{name}: χ² p = {row['uniformity_pvalue']:.3f}, "
               f"90 % coverage {row['coverage_90']:.2f} "
               f"[{row['coverage_ci_low']:.2f}, {row['coverage_ci_high']:.2f}]")  # fmt: skip
        ax.legend(fontsize=7)
    return fig


def _recovery_figure(result):
    plt = report.pyplot()
    names = list(result.draws)
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        t, d = result.truth[name], result.draws[name]
        mid = np.median(d, 1)
        lo, hi = np.quantile(d, [0.05, 0.95], axis=1)
        inside = (lo <= t) & (t <= hi)
        for mask, colour, label in ((inside, "C0", "90 % interval covers"),
                                    (~inside, "C3", "misses")):  # fmt: skip
            ax.errorbar(t[mask], mid[mask], yerr=[mid[mask] - lo[mask], hi[mask] - mid[mask]],
                        fmt="o", ms=3, color=colour, elinewidth=0.8, label=label)  # fmt: skip
        span = [min(t.min(), lo.min()), max(t.max(), hi.max())]
        ax.plot(span, span, "k--", lw=0.8)
        ax.set(
            xlabel=f"planted {name}",
            ylabel="posterior median, 90 % interval",
            title=f"recovery of the planted {name}",
        )
        if name == "diffusion":
            ax.set(xscale="log", yscale="log")
        ax.legend(fontsize=7)
    return fig


def reproduce_continuum_sbc(out, *, full=False, seed=0, log=print, **overrides):
    """Simulation-based calibration of the behavioural-inference model (``--full``: 100 data
    sets, quick: 20): rank histograms with χ² uniformity p-values, coverage of 90 % posterior
    intervals with a Clopper–Pearson interval, recovery of the planted gains and noises, and
    ArviZ diagnostics (split R-hat, bulk / tail ESS) and divergences of every NUTS fit.
    ``overrides`` are :func:`sbc_settings`.  Writes ``results.csv`` (per parameter),
    ``datasets.csv`` (per data set and parameter), ``figure.png`` (rank histograms) and
    ``report.html``."""
    cfg = sbc_settings(full, **overrides)
    t0 = time.perf_counter()
    result = run_sbc(seed_key(seed), cfg, log=log)
    summary, per_dataset = sbc_summary(result, cfg)
    for row in summary:
        row["fit_seconds"] = result.seconds
        row["total_seconds"] = time.perf_counter() - t0
        row["seed"] = seed
        log(f"SBC {row['parameter']}: χ² p = {row['uniformity_pvalue']:.3f}, 90 % coverage "
            f"{row['coverage_90']:.2f} [{row['coverage_ci_low']:.2f}, "
            f"{row['coverage_ci_high']:.2f}], max R-hat {row['max_r_hat']:.3f}, min bulk ESS "
            f"{row['min_ess_bulk']:.0f}, divergences {row['divergences']}")  # fmt: skip
    kw = _sbc_model_kwargs(cfg)
    wrong = "" if cfg["prior_width"] == 1 else (
        f" <b>Deliberately wrong:</b> the data sets come from a prior {cfg['prior_width']} "
        "times as wide as the model's.")  # fmt: skip
    source = ("the model's own PDE density (i.i.d. angles per snapshot)"
              if cfg["simulator"] == "pde" else
              f"simulations of {cfg['num_points']} agents per swarm")  # fmt: skip
    intro = (
        f"{cfg['num_datasets']} data sets: K ~ Uniform(0, {cfg['gain_max']}), "
        + (f"D ~ LogNormal(log {cfg['diffusion_loc']}, {cfg['diffusion_scale']}²)"
           if cfg["infer_diffusion"] else f"D = {cfg['diffusion_loc']} known")
        + f"; {cfg['num_points']} angles at t = {cfg['snapshot_times']} from {source}, "
        f"von Mises start (κ = {cfg['start_concentration']}), {cfg['num_cells']} cells, "
        f"dt = {kw['dt']:.4g}. One NUTS chain per data set (dense mass matrix, start at the "
        f"prior median, {cfg['num_warmup']} warmup + {cfg['num_samples']} draws, tree depth "
        f"{cfg['max_tree_depth']} in warmup / sampling), ranks among every "
        f"{cfg['thinning']}-th draw; {cfg['chunk_size']} data sets per vectorised NUTS "
        f"program; fits {result.seconds:.0f} s. R-hat compares each chain's halves. "
        f"Per-data-set numbers: datasets.csv.{wrong}"
    )  # fmt: skip
    sections = [
        ("Rank histograms (uniform if the inference is calibrated)",
         _rank_figure(result, cfg, summary)),
        ("Recovery of the planted parameters", _recovery_figure(result)),
    ]  # fmt: skip
    write_results(out, title="Continuum: simulation-based calibration of behavioural inference",
                  full=full, table=summary,
                  csvs={"results.csv": summary, "datasets.csv": per_dataset},
                  sections=sections, intro=intro)  # fmt: skip
    return summary


EXPERIMENTS = {
    "continuum-aggregation": reproduce_continuum_aggregation,
    "continuum-partial-observability": reproduce_continuum_partial_observability,
    "continuum-localization": reproduce_continuum_localization,
    "continuum-sbc": reproduce_continuum_sbc,
}
