"""Part III, the coupling study: ``behaviorzoo reproduce swarm-coupling``.

The paper's coupling study (Šošić et al., AAMAS 2017) is not available to us: its design and
numbers are not published.  **This is our design**: how well
max-margin IRL with the swarm estimator recovers the expert's behaviour as the strength of the
agents' coupling changes, each setting learned from its own expert demonstrations.

Sweeps (each value one *setting*, a system of its own):

* Vicsek, neighbourhood radius ``ρ ∈ {0.03, 0.05, 0.1, 0.2}`` at the paper's 10° noise; the
  expected number of other agents within ρ is ``(N − 1) π ρ²`` on the unit torus (``N = 200``:
  0.6, 1.6, 6.3, 25).
* Vicsek, heading noise ``σ ∈ {0°, 10°, 30°, 60°}`` at the paper's ρ = 0.1.  The setting
  (ρ = 0.1, σ = 10°), the paper's, belongs to both sweeps and is computed once.
* Ising, neighbourhood block ``b ∈ {3, 5, 7}`` (``b² − 1`` neighbours; observations
  ``0 … b² − 1`` disagreeing neighbours, actions keep / flip; the paper's b = 5).

For each setting and learning run: one expert demonstration (``demo_steps`` steps of the
expert swarm, :func:`~behaviorzoo.inference.swarm.rollout_observations`), max-margin IRL with
the swarm estimator and (unless ``irl_single=False``) with the single-agent estimator
(:func:`~behaviorzoo.inference.swarm_irl.swarm_irl`, heterogeneous Q-learning of ``q_iterations``
steps per policy update, γ = :data:`DISCOUNT`; the *best* policy of the run, Abbeel & Ng's
selection), then ``rollouts`` Monte Carlo runs of the expert, of each IRL policy and of the
uniform random policy.  Every policy of a learning run is rolled out with *the same keys* (the
same start states and heading noise), so the differences between methods are paired.

Metric of a rollout: the system's reported metric (normalised by its start value when the
system says so) averaged over the last ``<system>_tail`` steps of ``<system>_steps``: the order
parameter ``ω_t`` over the last ``vicsek_tail`` = 50 of ``vicsek_steps`` = 500 (Vicsek; higher
is better), the global energy at ``t = ising_steps`` = 10³ divided by the energy at t = 0
(Ising, a tail of one step; lower is better).  Each sweep (:data:`SWEEPS`) names its system in
the registry ``behaviorzoo.datasets.swarm.SYSTEMS`` and the system's parameters at each swept
value; nothing else depends on the system's kind.
``results.csv`` has one row per (sweep, value, method): the mean and the 10 / 90 % quantiles
of the metric over all (learning run × rollout) pairs and, on the IRL rows, the gap
``metric(expert) − metric(IRL)`` with a 95 % paired interval: each learning run's mean paired
difference is one independent value (rollouts of one run share its learned policy, so they are
not independent replicates of the gap), ``mean ± t_{0.975, R−1} · sd / √R`` over the ``R``
learning runs.  ``summary.csv`` gives the same per setting in one row, with the *shortfall*
``(expert − IRL) / (expert − random)``: 0 when IRL does as well as the expert, 1 when it does
no better than random.  ``irl_runs.csv`` logs each IRL run (iterations, best iteration,
``‖μ_E − μ_best‖ / ‖μ_E‖``).

**Resumable.**  A cell is one (setting, learning run): a row of ``<out>/cells.csv``
(:class:`~behaviorzoo.inference.workflows.results.CellStore`, key ``setting, run``) and its
arrays in ``<out>/cells/<setting>-<run>-<settings hash>.npz``, written as the cell finishes.
Its keys are ``fold_in(fold_in(key(seed), id(setting)), run)`` with ``id`` a fixed hash of
the setting's name, so they depend on nothing but the seed, the setting and the run: a
stopped and resumed run, or one with other sweeps, computes exactly the cells a straight run
computes, and every output is computed from the cells alone.  The store's settings name the
sizes and the seed (not the sweeps or the number of learning runs, which no cell depends on).

Quick by default (a few minutes on one core: ``N = 100`` agents, so half the paper's density,
a 50 × 50 Ising grid, 3 learning runs × 8 rollouts, at most 6 IRL iterations); ``full=True``
is 20 learning runs × 50 rollouts at the paper's sizes (``N = 200``, 100 × 100, 20 IRL
iterations; the Vicsek swarm then uses the dense neighbour search, as ``swarm-vicsek --full``
does: at N = 200 under ``vmap`` it is faster than the cell lists).
"""

from __future__ import annotations

import hashlib
import html
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from scipy import stats

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import swarm as irl
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.swarm_irl import swarm_irl

from .. import report
from ..results import ArrayCellStore, write_results
from .swarm_paper import DISCOUNT

#: every row of results.csv, in order (``irl_single`` only when enabled)
METHODS = ("expert", "irl_swarm", "irl_single", "random")
IRL_METHODS = ("irl_swarm", "irl_single")
#: the paper's setting, the fixed point of the other sweep
PAPER_RADIUS = 0.1
PAPER_NOISE_DEG = 10.0
PAPER_BLOCK = 5
GAP_LEVEL = 0.95


class Sweep(NamedTuple):
    """One sweep of the study: a parameter of one registered system, swept over the values of
    the settings key ``values``.

    ``cast`` turns a given value into the one results.csv reports (None: as given);
    ``parameters(value)`` are the system's keyword parameters at a swept value (the other
    swept parameter at the paper's value); the system is ``SYSTEMS[system].factory(size,
    **parameters)`` with ``size`` the setting ``sizes`` names, and its neighbour search the
    setting ``neighbours`` when ``neighbours`` is True.  Rollouts run ``<system>_steps`` steps and
    score the mean of the last ``<system>_tail`` (1 when the settings have no such key);
    ``metric`` names the score in results.csv; ``title`` and ``ylabel`` label the figures."""

    system: str
    parameter: str
    values: str
    paper_value: float
    cast: Callable[[object], float] | None
    parameters: Callable[[float], dict]
    size: str
    neighbours: bool
    metric: str
    title: str
    ylabel: str


#: the sweeps of the study
SWEEPS = (
    Sweep("vicsek", "radius", "radii", PAPER_RADIUS, float,
          lambda v: {"radius": float(v), "noise_deg": float(PAPER_NOISE_DEG)},
          "num_agents", True, "order_parameter_last",
          "Vicsek: neighbourhood radius ρ (σ = 10°)", "ω, mean of the last steps"),
    Sweep("vicsek", "noise_deg", "noises", PAPER_NOISE_DEG, float,
          lambda v: {"radius": float(PAPER_RADIUS), "noise_deg": float(v)},
          "num_agents", True, "order_parameter_last",
          "Vicsek: heading noise σ, degrees (ρ = 0.1)", "ω, mean of the last steps"),
    Sweep("ising", "block", "blocks", PAPER_BLOCK, None, lambda v: {"block": v},
          "side", False, "energy_ratio_end", "Ising: neighbourhood block b", "E_T / E_0"),
)  # fmt: skip


def _settings(full, overrides):
    base = {
        "num_agents": 200 if full else 100,
        "side": 100 if full else 50,
        "vicsek_steps": 500,
        "vicsek_tail": 50,
        "ising_steps": 1000,
        "demo_steps": 50,
        "irl_iterations": 20 if full else 6,
        "q_iterations": 200,
        "learning_runs": 20 if full else 3,
        "rollouts": 50 if full else 8,
        "irl_single": True,
        "neighbours": "dense" if full else "auto",
        "radii": (0.03, 0.05, 0.1, 0.2),
        "noises": (0.0, 10.0, 30.0, 60.0),
        "blocks": (3, 5, 7),
    }
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"unknown setting(s) {sorted(unknown)}; expected some of {sorted(base)}")
    base.update(overrides)
    for name in (s.values for s in SWEEPS):
        values = base[name]
        if isinstance(values, str) or not hasattr(values, "__len__"):
            raise ValueError(f"{name}: expected a sequence of values, got {values!r}")
        base[name] = tuple(values)
        if len(set(base[name])) != len(base[name]):
            raise ValueError(f"{name}: expected distinct values, got {base[name]}")
    if not any(base[s.values] for s in SWEEPS):
        raise ValueError("radii, noises, blocks: expected at least one value to sweep, got none")
    for name in ("learning_runs", "rollouts", "vicsek_tail", "irl_iterations", "q_iterations"):
        v = base[name]
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    if base["vicsek_tail"] > base["vicsek_steps"] + 1:
        raise ValueError(
            f"vicsek_tail: expected at most vicsek_steps + 1 = {base['vicsek_steps'] + 1}, "
            f"got {base['vicsek_tail']}"
        )
    if not isinstance(base["irl_single"], bool):
        raise ValueError(f"irl_single: expected True or False, got {base['irl_single']!r}")
    return base


def _setting_name(system, parameters):
    """``"<system> <k>=<v> ..."`` of a setting's parameters (its key in the cells): integers
    as integers, anything else as the ``repr`` of a float."""

    def text(v):
        return str(int(v)) if isinstance(v, int | np.integer) else repr(float(v))

    return " ".join([system] + [f"{k}={text(v)}" for k, v in parameters.items()])


def _grid(cfg):
    """The rows of the study: ``(sweep, value, setting name)`` per sweep value."""
    out = []
    for sweep in SWEEPS:
        for v in cfg[sweep.values]:
            value = v if sweep.cast is None else sweep.cast(v)
            out.append((sweep, value, _setting_name(sweep.system, sweep.parameters(v))))
    return out


def _systems(cfg, grid):
    """Every distinct setting's system, built (and so validated) before any cell runs: a bad
    sweep value fails at once, naming its sweep."""
    systems = {}
    for sweep, value, name in grid:
        if name in systems:
            continue
        sizes = {sweep.size: cfg[sweep.size]}
        if sweep.neighbours:
            sizes["neighbours"] = cfg["neighbours"]
        try:
            system = sw.SYSTEMS[sweep.system].factory(**sizes, **sweep.parameters(value))
        except ValueError as err:
            raise ValueError(
                f"{sweep.values}: the value {value!r} gives no valid system ({err})"
            ) from err
        systems[name] = sw.check_system(system, described=True)
    return systems


def _setting_id(name):
    """A fixed 31-bit integer of a setting's name (for ``fold_in``; not Python's ``hash``,
    which changes between processes)."""
    return int(hashlib.sha1(name.encode()).hexdigest()[:8], 16) & 0x7FFFFFFF


def cell_key(seed, setting, run):
    """The key of learning run ``run`` of ``setting``: a function of these three only."""
    return jax.random.fold_in(jax.random.fold_in(seed_key(seed), _setting_id(setting)), run)


def _steps_and_tail(system_name, cfg):
    """The rollout length and the scored tail of a system's settings (a tail of 1 step, the
    last, when the settings have no ``<system>_tail``)."""
    return cfg[f"{system_name}_steps"], cfg.get(f"{system_name}_tail", 1)


def _end_metric(system, metric_t, tail):
    """``metric_t [R, T+1]`` -> the per-rollout score ``[R]`` (the mean of the last ``tail``
    steps) and the curves, normalised by their start when the system's metric is."""
    m = np.asarray(metric_t, dtype=float)
    if system.normalise_metric:
        m = m / m[:, :1]
    return m[:, -tail:].mean(1), m


def _learning_cell(key, system, cfg, steps, tail):
    """One learning run of one setting, as the arrays of its cell.

    ``end_<method> [rollouts]`` (the metric of every rollout, the same rollout keys for every
    method), ``curve_<method> [T+1]`` (the mean curve), and per IRL estimator the best
    policy, its reward, its iteration, the number of iterations and ``‖μ_E − μ_j‖ / ‖μ_E‖``.
    """
    k_demo, k_swarm, k_single, k_eval = jax.random.split(key, 4)
    expert = system.expert_policy()
    # the expert's observations, by the rollout IRL uses for its own policies (one compiled
    # program for both)
    demo = irl.rollout_observations(k_demo, system, expert, cfg["demo_steps"])
    policies = {"expert": expert}
    arrays = {}
    estimators = [("irl_swarm", k_swarm, "swarm")]
    if cfg["irl_single"]:
        estimators.append(("irl_single", k_single, "single"))
    for method, k, estimator in estimators:
        res = swarm_irl(
            k,
            system,
            demo,
            discount=DISCOUNT,
            num_iterations=cfg["irl_iterations"],
            estimator=estimator,
            q_learning={"num_iterations": cfg["q_iterations"]},
        )
        policies[method] = res.best_policy
        arrays[f"{method}_policy"] = np.asarray(res.best_policy)
        arrays[f"{method}_weights"] = np.asarray(res.best_weights)
        arrays[f"{method}_best_index"] = np.int64(res.best_index)
        arrays[f"{method}_iterations"] = np.int64(len(res.margins))
        arrays[f"{method}_distances"] = res.distances / np.linalg.norm(res.expert_mu)
    policies["random"] = sw.random_policy(system)
    for method, policy in policies.items():
        traj = sw.simulate_runs(k_eval, system, policy, steps, cfg["rollouts"])
        end, curves = _end_metric(system, traj.metric_t, tail)
        arrays[f"end_{method}"] = end
        arrays[f"curve_{method}"] = curves.mean(0)
    return arrays


class _Cells(ArrayCellStore):
    """``<out>/cells.csv`` (key ``setting, run``) and one ``.npz`` per cell in ``<out>/cells/``,
    named with a hash of the settings so that two settings' arrays never mix."""

    #: what a cell depends on besides its key (not the sweeps, not the number of runs)
    _FIELDS = ("num_agents", "side", "vicsek_steps", "vicsek_tail", "ising_steps",
               "demo_steps", "irl_iterations", "q_iterations", "rollouts", "irl_single",
               "neighbours")  # fmt: skip

    def __init__(self, out, cfg, seed):
        fields = {k: cfg[k] for k in self._FIELDS}
        fields.update(seed=seed, discount=DISCOUNT, x64=bool(jax.config.jax_enable_x64))
        # the Vicsek simulator's version: cells of an older simulator are never read
        fields["simulator"] = sw.VICSEK_SIMULATOR
        text = " ".join(f"{k}={v!r}" for k, v in fields.items())
        super().__init__(
            out, experiment="swarm-coupling", key_fields=("setting", "run"), settings=text
        )

    def get(self, setting, run):
        return self.get_arrays(setting=setting, run=run)

    def put(self, setting, run, arrays, seconds):
        slug = setting.replace(" ", "-").replace("=", "")
        extra = {f"{m}_mean": f"{arrays[f'end_{m}'].mean():.6g}" for m in _methods(arrays)}
        self.put_arrays({"setting": setting, "run": run}, f"{slug}-{run:03d}", arrays, seconds,
                        extra)  # fmt: skip


def _methods(arrays):
    return [m for m in METHODS if f"end_{m}" in arrays]


def _run_cells(cfg, grid, systems, seed, log, cells):
    """Every (setting, learning run) cell, setting by setting (one compilation each)."""
    R = cfg["learning_runs"]
    kinds = {name: sweep.system for sweep, _, name in grid}
    done = {}
    for name, system in systems.items():
        steps, tail = _steps_and_tail(kinds[name], cfg)
        for r in range(R):
            arrays = cells.get(name, r)
            if arrays is None:
                t0 = time.perf_counter()
                arrays = _learning_cell(cell_key(seed, name, r), system, cfg, steps, tail)
                seconds = time.perf_counter() - t0
                cells.put(name, r, arrays, seconds)
                means = ", ".join(f"{m} {arrays[f'end_{m}'].mean():.3f}" for m in _methods(arrays))
                log(f"{name} run {r + 1}/{R}: {means} ({seconds:.1f} s)")
            else:
                log(f"{name} run {r + 1}/{R}: kept from cells.csv")
            done[name, r] = arrays
    return done


def paired_gap(a, b, level=GAP_LEVEL):
    """Mean of ``a − b`` and its ``level`` interval, ``a, b [R, M]`` paired rollouts of R
    learning runs: the R per-run mean differences are the independent values (a t interval
    over them; NaN bounds when R = 1)."""
    d = (np.asarray(a, float) - np.asarray(b, float)).mean(1)
    mean = float(d.mean())
    if d.size < 2:
        return mean, float("nan"), float("nan")
    half = stats.t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size)
    return mean, mean - half, mean + half


def _tables(cfg, grid, systems, done):
    """results.csv, summary.csv and irl_runs.csv rows, from the cells alone."""
    R = cfg["learning_runs"]
    rows, summary, runs, logged = [], [], [], set()
    for sweep, value, name in grid:
        system = systems[name]
        cells = [done[name, r] for r in range(R)]
        methods = _methods(cells[0])
        ends = {m: np.stack([c[f"end_{m}"] for c in cells]) for m in methods}  # [R, M]
        common = {
            "system": sweep.system,
            "parameter": sweep.parameter,
            "value": value,
            "paper_setting": value == sweep.paper_value,
            "neighbours": system.mean_neighbours,
        }
        metric = sweep.metric
        line = {**common}
        for m in methods:
            e = ends[m]
            q10, q90 = np.quantile(e, [0.1, 0.9])
            row = {
                **common,
                "method": m,
                "metric": metric,
                "metric_mean": float(e.mean()),
                "metric_q10": float(q10),
                "metric_q90": float(q90),
                "num_learning_runs": e.shape[0],
                "num_rollouts": e.shape[1],
            }
            line[m] = float(e.mean())
            if m in IRL_METHODS:
                gap, lo, hi = paired_gap(ends["expert"], e)
                row.update(gap_expert_mean=gap, gap_expert_lo=lo, gap_expert_hi=hi)
                span = float(ends["expert"].mean() - ends["random"].mean())
                line[f"{m}_gap"], line[f"{m}_gap_lo"], line[f"{m}_gap_hi"] = gap, lo, hi
                line[f"{m}_shortfall"] = gap / span if span != 0 else float("nan")
            rows.append(row)
        summary.append(line)
        if name in logged:
            continue  # the paper's Vicsek setting, in both sweeps: its runs are logged once
        logged.add(name)
        for r, c in enumerate(cells):
            for m in (m for m in methods if m in IRL_METHODS):
                runs.append(
                    {
                        "system": sweep.system,
                        "parameter": sweep.parameter,
                        "value": value,
                        "run": r,
                        "method": m,
                        "iterations": int(c[f"{m}_iterations"]),
                        "best_index": int(c[f"{m}_best_index"]),
                        "best_distance_rel": float(c[f"{m}_distances"][int(c[f"{m}_best_index"])]),
                        "metric_mean": float(c[f"end_{m}"].mean()),
                        "expert_metric_mean": float(c["end_expert"].mean()),
                    }
                )
    return rows, summary, runs


def _sweeps_present(rows):
    return [s for s in SWEEPS if any(r["parameter"] == s.parameter for r in rows)]


def _tick_labels(rows, parameter):
    ticks = []
    for r in rows:
        if r["parameter"] == parameter and r["method"] == "expert":
            star = "*" if r["paper_setting"] else ""
            ticks.append(f"{r['value']:g}{star}\n({r['neighbours']:.1f} nb.)")
    return ticks


def _metric_figure(rows):
    """The metric against the coupling parameter, one panel per sweep (mean, 10/90 % bars)."""
    plt = report.pyplot()
    params = _sweeps_present(rows)
    fig, axes = plt.subplots(
        1, len(params), figsize=(5.2 * len(params), 4.2), squeeze=False, layout="constrained"
    )
    for ax, sweep in zip(axes[0], params, strict=True):
        p = sweep.parameter
        methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
        for i, m in enumerate(methods):
            sel = [r for r in rows if r["parameter"] == p and r["method"] == m]
            x = np.arange(len(sel)) + 0.08 * (i - (len(methods) - 1) / 2)
            mean = np.array([r["metric_mean"] for r in sel])
            # (clipped: a mean equal to a quantile can differ from it in the last bit)
            err = np.maximum(0.0, [[r["metric_mean"] - r["metric_q10"] for r in sel],
                                   [r["metric_q90"] - r["metric_mean"] for r in sel]])  # fmt: skip
            ax.errorbar(x, mean, yerr=err, marker="o", ms=4, capsize=3, label=m)
        ticks = _tick_labels(rows, p)
        ax.set_xticks(np.arange(len(ticks)), ticks, fontsize=8)
        ax.set(title=sweep.title, ylabel=sweep.ylabel)
        ax.legend(fontsize=7)
    fig.suptitle("mean and 10/90 % quantiles over learning runs × rollouts (* the paper's value)")
    return fig


def _gap_figure(rows):
    """The paired gap expert − IRL with its 95 % interval, one panel per sweep."""
    plt = report.pyplot()
    params = _sweeps_present(rows)
    fig, axes = plt.subplots(
        1, len(params), figsize=(5.2 * len(params), 3.8), squeeze=False, layout="constrained"
    )
    for ax, sweep in zip(axes[0], params, strict=True):
        p = sweep.parameter
        for i, m in enumerate(m for m in IRL_METHODS if any(r["method"] == m for r in rows)):
            sel = [r for r in rows if r["parameter"] == p and r["method"] == m]
            x = np.arange(len(sel)) + 0.1 * (i - 0.5)
            gap = np.array([r["gap_expert_mean"] for r in sel])
            lo = np.array([r["gap_expert_lo"] for r in sel])
            hi = np.array([r["gap_expert_hi"] for r in sel])
            err = np.maximum(0.0, [gap - lo, hi - gap])  # NaN (one learning run) stays NaN
            ax.errorbar(x, gap, yerr=err, marker="o", ms=4, capsize=3, label=m)
        ax.axhline(0, color="k", lw=0.6)
        ticks = _tick_labels(rows, p)
        ax.set_xticks(np.arange(len(ticks)), ticks, fontsize=8)
        ax.set(title=sweep.title, ylabel="expert − IRL (metric)")
        ax.legend(fontsize=7)
    fig.suptitle("paired gap expert − IRL, 95 % interval over learning runs")
    return fig


def _curve_figure(grid, systems, done, cfg):
    """Mean curves of the expert (solid) and IRL, swarm estimator (dashed), per sweep value."""
    plt = report.pyplot()
    params = [s for s in SWEEPS if any(g[0] is s for g in grid)]
    fig, axes = plt.subplots(
        1, len(params), figsize=(5.2 * len(params), 3.8), squeeze=False, layout="constrained"
    )
    R = cfg["learning_runs"]
    for ax, sweep in zip(axes[0], params, strict=True):
        sel = [g for g in grid if g[0] is sweep]
        system = systems[sel[0][2]]  # every value of a sweep: the same kind of system
        logx = system.log_time
        for i, (_, value, name) in enumerate(sel):
            color = f"C{i}"
            for m, style in (("expert", "-"), ("irl_swarm", "--")):
                c = np.mean([done[name, r][f"curve_{m}"] for r in range(R)], 0)
                t = np.arange(c.size) + (1 if logx else 0)
                ax.plot(t, c, style, color=color, label=f"{value:g}" if m == "expert" else None)
        if logx:
            ax.set_xscale("log")
        ax.set(title=sweep.title, xlabel="t + 1" if logx else "t", ylabel=system.metric_label)
        ax.legend(fontsize=7, title="solid expert, dashed irl_swarm", title_fontsize=7)
    return fig


def _verdict(summary):
    """One sentence per setting: the shortfall of IRL (swarm) and whether the gap's interval
    holds zero."""
    parts = []
    for s in summary:
        gap, lo, hi = s["irl_swarm_gap"], s["irl_swarm_gap_lo"], s["irl_swarm_gap_hi"]
        holds = "holds 0" if lo <= 0 <= hi else "excludes 0"
        if not np.isfinite(lo):
            holds = "no interval (one learning run)"
        parts.append(
            f"{s['system']} {s['parameter']} = {s['value']:g}: expert {s['expert']:.3f}, "
            f"irl_swarm {s['irl_swarm']:.3f}, random {s['random']:.3f}, gap {gap:+.3f} "
            f"[{lo:+.3f}, {hi:+.3f}] ({holds}), shortfall {s['irl_swarm_shortfall']:.2f}"
        )
    return parts


def reproduce_swarm_coupling(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """The coupling study (module docstring): how IRL tracks the expert as coupling changes.

    Writes ``results.csv`` (``system, parameter, value, method, metric_mean, metric_q10,
    metric_q90`` and more), ``summary.csv``, ``irl_runs.csv``, ``cells.csv`` and ``cells/``,
    ``figure.png`` and ``report.html`` to ``out``.  ``settings`` override the sizes
    (``num_agents, side, vicsek_steps, vicsek_tail, ising_steps, demo_steps, irl_iterations,
    q_iterations, learning_runs, rollouts, irl_single, neighbours``) and the sweeps
    (``radii, noises, blocks``; an empty sequence skips a sweep).  Returns the rows of
    results.csv.

    Example (seconds)::

        reproduce_swarm_coupling("out", radii=(0.1,), noises=(), blocks=(), num_agents=20,
                                 vicsek_steps=20, vicsek_tail=5, learning_runs=2, rollouts=2)
    """
    cfg = _settings(full, settings)
    grid = _grid(cfg)
    systems = _systems(cfg, grid)
    cells = _Cells(out, cfg, seed)
    done = _run_cells(cfg, grid, systems, seed, log, cells)
    rows, summary, runs = _tables(cfg, grid, systems, done)
    verdict = _verdict(summary)
    for line in verdict:
        log(line)
    sections = [
        ("the metric against the coupling parameter, one panel per sweep", _metric_figure(rows)),
        ("the paired gap expert − IRL with its 95 % interval", _gap_figure(rows)),
        ("mean curves: expert (solid) and IRL, swarm estimator (dashed)",
         _curve_figure(grid, systems, done, cfg)),
    ]  # fmt: skip
    sizes = ", ".join(f"{k} = {v}" for k, v in cfg.items())
    intro = (
        "Our design (the paper's coupling study is not available to us): each setting learns "
        "from its own expert demonstrations; metric: Vicsek ω averaged over the last "
        f"{cfg['vicsek_tail']} of {cfg['vicsek_steps']} steps (higher is better), Ising "
        f"E_T / E_0 at T = {cfg['ising_steps']} (lower is better). Gap = expert − IRL, paired "
        "(the same rollout keys for every policy of a learning run), 95 % t interval over the "
        "learning runs' mean differences; shortfall = gap / (expert − random). "
        f"{html.escape(sizes)}; γ = {DISCOUNT}; seed {seed}. "
        + html.escape(" ".join(v + "." for v in verdict))
    )
    write_results(
        Path(out),
        title="Swarm IRL: the coupling study (Vicsek radius and noise, Ising block)",
        full=full,
        table=summary,
        csvs={"results.csv": rows, "summary.csv": summary, "irl_runs.csv": runs},
        sections=sections,
        intro=intro,
    )
    return rows
