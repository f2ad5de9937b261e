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
width), written as soon as it is finished.  A run stopped at any moment and started again with
the same ``out`` keeps the finished cells, and since each cell's keys come from its place in
the experiment alone (:func:`_cell_keys`), it writes the tables and figures a straight run
writes (wall times aside).

What is the paper's and what is ours: the circle, the window observation, the RBF controller of
the observation, the order-parameter reward, ``T = 20`` for the partial-observability sweep and
the 100 Monte Carlo runs are the paper's; the solver, the learning algorithms (Adam through the
PDE, OpenES, pathwise gradients of agent simulations), ``D``, the RBF layout, ``u_max``, the
ε grid and the localisation reward ``r cos(ψ − x*)`` are ours.

The calibration of the behavioural-inference model is the other Part IV experiment,
:mod:`~behaviorzoo.inference.workflows.experiments.continuum_sbc`.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.datasets.checks import float_dtype
from behaviorzoo.inference import continuum as ic
from behaviorzoo.inference.keys import seed_key

from .. import plots, report
from ..results import CellStore, write_results

__all__ = [
    "DIFFUSION",
    "RBF_CENTERS",
    "RBF_WIDTH",
    "START_AMPLITUDE",
    "U_MAX",
    "near_uniform",
    "reproduce_continuum_aggregation",
    "reproduce_continuum_localization",
    "reproduce_continuum_partial_observability",
    "window_trend",
]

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
    dtype = float_dtype()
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


def _write(out: Path, title: str, full: bool, rows, sections, intro="", animations=()):
    """``results.csv``, ``figure.png`` (the first figure) and ``report.html``, each atomic."""
    csvs = {"results.csv": rows}
    write_results(
        out,
        title=title,
        full=full,
        table=rows,
        csvs=csvs,
        sections=sections,
        intro=intro,
        animations=animations,
    )


def _density_animation(task, w, max_frames: int = 40):
    """``(caption, GIF bytes)``: the PDE density under the controller ``w`` over the horizon,
    on the circle (:func:`behaviorzoo.plots.animate_density`, at most ``max_frames``)."""
    import tempfile

    p_t, _, _ = task.pde_path(jnp.asarray(w))
    p_t = np.asarray(p_t)
    every = max(1, len(p_t) // max_frames)
    times = np.arange(len(p_t)) * task.dt
    with tempfile.TemporaryDirectory() as tmp:
        path = plots.animate_density(p_t, Path(tmp) / "density.gif", times=times, polar=True,
                                     fps=8, every=every)  # fmt: skip
        return (f"the density p(x, t) on the circle, t = 0…{times[-1]:.3g}", path.read_bytes())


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
           animations=[_density_animation(task, w_best)],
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
           animations=[_density_animation(task, w)],
           intro=f"Target x* = {target:.3f}; reward r cos(ψ − x*).")  # fmt: skip
    return rows
