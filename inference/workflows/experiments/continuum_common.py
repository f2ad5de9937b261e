"""What the Part IV experiments
(:mod:`~behaviorzoo.inference.workflows.experiments.continuum_tasks`) share: the defaults
(noise, control bound, RBF layout, start), the quick and full settings, the task (a system on
the circle, an RBF controller family and a start, with PDE and agent return estimators), the
training and evaluation of every method × run as resumable cells, and the figures of one
learned controller.

Every training run's learned weights and every evaluation of them is a cell of
``<out>/cells.csv`` (:class:`~behaviorzoo.inference.workflows.results.CellStore`, keyed by
method, run and window or target, under settings that name the seed, the sizes and the float
width; :func:`cell_store`), written as soon as it is finished; :func:`train_and_evaluate` keeps
the cells it finds.  How a run is charged and paired is
:mod:`~behaviorzoo.inference.workflows.experiments.continuum_budget`'s.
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

from .. import plots, report
from ..results import CellStore
from . import continuum_budget as cb

__all__ = [
    "DIFFUSION",
    "RBF_CENTERS",
    "RBF_WIDTH",
    "START_AMPLITUDE",
    "U_MAX",
    "Task",
    "angle_label",
    "cell_store",
    "density_animation",
    "heatmap_figure",
    "near_uniform",
    "settings",
    "train_and_evaluate",
]

#: Defaults (ours): noise, controller bound, RBF layout, start r_G(0).
DIFFUSION = 0.1
U_MAX = 1.0
RBF_CENTERS = 7
RBF_WIDTH = 0.3
START_AMPLITUDE = 0.1  # p_0 ∝ 1 + a cos(x − μ): r_G(0) = a/2, a near-uniform start


def settings(full, **overrides):
    """The sizes of an experiment: quick (``full=False``) or the full ones, with ``overrides``
    (names among the defaults' keys, else a ``ValueError``) replacing defaults."""
    base = {
        "num_cells": 128 if full else 64,
        "horizon": 10.0 if full else 5.0,
        # evaluations of the return per training run, a gradient counting cb.GRADIENT_COST
        "budget": 800 if full else 320,
        "tune_runs": 6 if full else 4,  # tuning starts per grid entry (held out from scoring)
        "score_runs": 10 if full else 4,  # scored starts per optimiser in the budget study
        "restarts": 4 if full else 3,  # restarts within a budget (partial-observability sweep)
        "train_runs": 5 if full else 2,  # training repetitions (initial weights) per method
        "train_sizes": (10, 100, 1000),
        "agent_train_runs": 8 if full else 2,  # agent runs per return estimate while training
        "eval_agents": 10_000,
        "eval_runs": 100 if full else 4,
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


class Task:
    """A system, a controller family and a start, with PDE and agent return estimators."""

    def __init__(self, cfg, window, target=None, horizon=None, diffusion=DIFFUSION, u_max=U_MAX):
        self.cfg = cfg
        self.target = target
        self.diffusion, self.u_max = float(diffusion), float(u_max)
        self.system = dc.circle_system(
            num_cells=cfg["num_cells"], diffusion=self.diffusion, window=window
        )
        if target is None:
            self.centers = jnp.linspace(-1.0, 1.0, RBF_CENTERS)
        else:  # a (y, relative angle / π) grid; the angle axis is periodic, so no +1 column
            gy, ga = np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 6)[:-1] + 0.2)
            self.centers = jnp.asarray(np.stack([gy.ravel(), ga.ravel()], -1))
        self.width = RBF_WIDTH if target is None else 0.45
        self.num_params = self.centers.shape[0]
        self.density0 = near_uniform(cfg["num_cells"])
        self.dt = ic.cfl_max_dt(self.system, self.policy(jnp.zeros(self.num_params)))
        self.horizon = cfg["horizon"] if horizon is None else horizon
        self.num_steps = int(math.ceil(self.horizon / self.dt))
        self.dt = self.horizon / self.num_steps

    def policy(self, w):
        return dc.rbf_policy(w, centers=self.centers, width=self.width, u_max=self.u_max,
                             target=self.target)  # fmt: skip

    def reward_t(self, cos_t, sin_t):
        if self.target is None:
            return jnp.hypot(cos_t, sin_t)
        return cos_t * math.cos(self.target) + sin_t * math.sin(self.target)

    def value_fn(self, num_agents=0, num_runs=1):
        """The training return (:class:`~.continuum_budget.TrainingReturn`): the PDE's, or the
        mean over ``num_runs`` agent simulations of ``num_agents`` agents."""
        dtype = self.density0.dtype
        return cb.TrainingReturn(
            self.system, self.density0, self.centers, jnp.asarray(self.width, dtype),
            jnp.asarray(self.u_max, dtype), jnp.asarray(self.dt, dtype), self.num_steps,
            self.target, int(num_agents), int(num_runs),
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


def cell_store(out, experiment, cfg, seed, key_fields, **more):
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


def train_and_evaluate(task, methods, key, log, store, configs, extra=None, restarts=1):
    """Train and evaluate every ``method`` × training run, each a pair of cells of ``store``
    (``stage="train"``: the learned weights and the budget they took; ``stage="evaluate"``:
    :func:`_evaluate`'s numbers); a cell already in ``store`` is kept, not recomputed.
    ``configs`` maps an optimiser to its (tuned) config.  Run ``i`` of every method starts
    from the same initial weights and is evaluated with the same key
    (:func:`~.continuum_budget.cell_keys` of ``i``), so methods are compared on paired runs;
    each is trained by :func:`~.continuum_budget.train` on the task's budget."""
    extra = extra or {}
    runs = task.cfg["train_runs"]
    fields = _EVAL_FIELDS + (_TARGET_FIELDS if task.target is not None else ())
    dtype = float_dtype()
    where = store.path.name
    rows, learned = [], {}
    for method in methods:
        optimiser = method.split("/")[1]
        for run in range(runs):
            k0, k1, k2 = cb.cell_keys(key, run)
            cell = {**extra, "method": method, "run": run}
            name = " ".join(f"{k}={angle_label(v) if k == 'window' else v}"
                            for k, v in cell.items())  # fmt: skip
            trained = store.get(**cell, stage="train")
            if trained is None:
                w0s = 0.1 * jax.random.normal(k0, (restarts, task.num_params))
                t0 = time.perf_counter()
                w, spent = cb.train(task, method, k1, w0s, configs[optimiser])
                seconds = time.perf_counter() - t0
                store.put({**cell, "stage": "train", "train_seconds": seconds, **spent,
                           "weights": json.dumps(w.tolist())})  # fmt: skip
                log(
                    f"{name}: trained ({seconds:.1f} s; {spent['config']}, "
                    f"{spent['evaluations']} evaluations)"
                )
            else:
                w = np.asarray(json.loads(trained["weights"]), dtype=dtype)
                seconds = float(trained["train_seconds"])
                spent = {
                    "evaluations": int(trained["evaluations"]),
                    "pde_solves": int(trained["pde_solves"]),
                    "agent_steps": int(trained["agent_steps"]),
                    "config": trained["config"],
                }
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
            row = {**cell, **spent, "train_seconds": seconds, **numbers}
            rows.append(row)
            learned.setdefault(method, []).append(w)
            log(f"{name}: PDE return {row['return_pde']:.3f}, agents "
                f"{row['return_agents']:.3f}, {how}")  # fmt: skip
    return rows, learned


# --------------------------------------------------------------------------- output


def density_animation(task, w, max_frames: int = 40):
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


def heatmap_figure(task, w, key, title):
    """The PDE density under the controller ``w`` over the horizon as a heat map (time ×
    angle), 200 agents simulated with ``key`` overlaid, and the target when there is one."""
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


def angle_label(e):
    """``e`` as ``π`` or ``π/k`` (k = 2, 4, 8, 16) when it is one of them, else to 3 decimals."""
    for k in (1, 2, 4, 8, 16):
        if abs(e - math.pi / k) < 1e-9:
            return "π" if k == 1 else f"π/{k}"
    return f"{e:.3f}"
