"""Equal-budget training for the Part IV experiments
(:mod:`~behaviorzoo.inference.workflows.experiments.continuum_tasks`): what a training run is
charged, tuning on held-out starts, restarts, and the paired intervals that compare methods.

A training run is charged the evaluations of its return it makes (:data:`GRADIENT_COST` for a
value-and-gradient, one for a forward evaluation; a PDE solve, or one ensemble of agent
simulations whose agent steps are counted too), and every method gets the same budget
(:func:`iterations`, :func:`train`).  Each optimiser's step size, σ and population are chosen
from a grid on tuning starts that are never scored (:func:`tune`, :func:`tune_all`; the choice
is kept as a cell by :func:`tuned`); the scored runs of all methods start from the same weights
(:func:`seeds`, :func:`cell_keys`), so methods are compared on paired runs with a Student-t
interval for the mean difference (:func:`paired`).  :func:`budget_curves` reads single-start
runs at the fractions :data:`BUDGET_FRACTIONS` of the budget; :func:`best_of_restarts` gives a
run several restarts inside its budget.

The return being trained is a :class:`TrainingReturn`, a pytree whose structure holds the
sizes, so each optimiser's loop is compiled once per configuration and runs every start and
config of a call as lanes of one vmapped program.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.inference import continuum as ic

__all__ = [
    "BUDGET_FRACTIONS",
    "GRADIENT_COST",
    "TrainingReturn",
    "best_of_restarts",
    "budget_curves",
    "cell_keys",
    "config_text",
    "iterations",
    "paired",
    "seeds",
    "train",
    "tune",
    "tune_all",
    "tuned",
]


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["system", "density0", "centers", "width", "u_max", "dt"],
    meta_fields=["num_steps", "target", "num_agents", "num_runs"],
)
@dataclasses.dataclass(frozen=True)
class TrainingReturn:
    """The training return of RBF weights ``w``: the PDE's (``num_agents = 0``) or the mean over
    ``num_runs`` agent simulations of ``num_agents``.  A pytree whose structure holds the sizes
    (static) and whose leaves hold the arrays, so the optimisers of
    :mod:`~behaviorzoo.inference.continuum` compile their loop once per configuration and reuse
    it for every run, seed and step size."""

    system: dc.CircleSystem
    density0: jax.Array
    centers: jax.Array
    width: jax.Array
    u_max: jax.Array
    dt: jax.Array
    num_steps: int
    target: float | None
    num_agents: int = 0
    num_runs: int = 1

    def policy(self, w):
        return dc.rbf_policy(w, centers=self.centers, width=self.width, u_max=self.u_max,
                             target=self.target)  # fmt: skip

    def reward_t(self, cos_t, sin_t):
        if self.target is None:
            return jnp.hypot(cos_t, sin_t)
        return cos_t * math.cos(self.target) + sin_t * math.sin(self.target)

    def __call__(self, w, key=None):
        if self.num_agents == 0:
            z_t = ic.first_moment_trajectory(self.system, self.policy(w), self.density0,
                                             num_steps=self.num_steps, dt=self.dt)  # fmt: skip
            if self.target is None:  # r_G, kept off √0 where the gradient would be undefined
                rew_t = jnp.sqrt(jnp.sum(z_t**2, -1) + 1e-30)
            else:
                rew_t = self.reward_t(z_t[:, 0], z_t[:, 1])
            return ic.return_of(rew_t, dt=self.dt)
        pos = dc.simulate_agents(
            key, self.system, self.policy(w), self.num_agents, self.num_steps, self.dt,
            initial_density=self.density0, num_runs=self.num_runs, record_every=self.num_steps,
        )  # fmt: skip
        r_t, psi_t = pos.order_t, pos.mean_phase_t
        rew = self.reward_t(r_t * jnp.cos(psi_t), r_t * jnp.sin(psi_t))
        return jnp.mean(ic.return_of(rew, dt=self.dt))


#: What a training run is charged (ours): one evaluation of the return (a PDE solve, or one
#: ensemble of agent simulations) counts 1; a value-and-gradient counts ``GRADIENT_COST``,
#: the forward solve and one reverse sweep through the same steps.
GRADIENT_COST = 2


#: Fractions of the budget at which the study reads every run's return.
BUDGET_FRACTIONS = (0.125, 0.25, 0.5, 1.0)


def _cost_per_iteration(optimiser, config):
    return GRADIENT_COST if optimiser == "gradient" else int(config[0])


def iterations(optimiser, config, budget, restarts=1):
    """Iterations per restart that fit ``budget``: each of ``restarts`` runs gets
    ``budget // restarts`` evaluations, less the one that scores its end when there are
    several (the pick of the best restart), at :func:`_cost_per_iteration` each."""
    share = budget // restarts - (1 if restarts > 1 else 0)
    n = share // _cost_per_iteration(optimiser, config)
    if n < 1:
        raise ValueError(
            f"budget: {budget} evaluations over {restarts} restarts leave no iteration of "
            f"{optimiser} {config}; expected a larger budget"
        )
    return n


@partial(jax.jit, static_argnames=("num_iterations",))
def _gradient_lanes(fn, keys, w0s, rates, num_iterations):
    def one(k, w, lr):
        return ic.gradient_ascent(k, fn, w, num_iterations=num_iterations, learning_rate=lr)

    res = jax.vmap(one)(keys, w0s, rates)
    return jnp.concatenate([res.params_t, res.params[:, None]], 1)


@partial(jax.jit, static_argnames=("num_iterations", "population"))
def _openes_lanes(fn, keys, w0s, rates, sigmas, num_iterations, population):
    def one(k, w, lr, sigma):
        return ic.openes(k, fn, w, num_iterations=num_iterations, population=population,
                         sigma=sigma, learning_rate=lr, monitor=False)  # fmt: skip

    res = jax.vmap(one)(keys, w0s, rates, sigmas)
    return jnp.concatenate([res.params_t, res.params[:, None]], 1)


@jax.jit
def _values(fn, w, key=None):
    """``fn`` at weights ``w [..., P]``, all with ``key`` (common random numbers for agent
    returns; the PDE's needs none)."""
    flat = w.reshape(-1, w.shape[-1])
    return jax.vmap(lambda v: fn(v, key))(flat).reshape(w.shape[:-1])


def _paths(fn, optimiser, configs, keys, w0s, num_iterations):
    """Train one lane per ``configs[i]``, ``keys[i]``, ``w0s[i]`` (configs of one OpenES call
    share the population); ``[L, num_iterations + 1, P]``, row ``j`` the weights after ``j``
    iterations."""
    c = np.asarray(configs, dtype=float)
    dtype = w0s.dtype
    if optimiser == "gradient":
        return _gradient_lanes(fn, keys, w0s, jnp.asarray(c[:, 0], dtype), num_iterations)
    return _openes_lanes(fn, keys, w0s, jnp.asarray(c[:, 1], dtype), jnp.asarray(c[:, 2], dtype),
                         num_iterations, int(c[0, 0]))  # fmt: skip


def seeds(key, num_runs, num_params, restarts=1):
    """Optimiser keys ``[num_runs, restarts]`` and initial weights ``0.1·N(0, I)``
    ``[num_runs, restarts, P]``; run ``i``, restart ``r`` from ``fold_in(fold_in(key, i), r)``,
    so a run's starts do not depend on how many runs there are."""
    ks, ws = [], []
    for i in range(num_runs):
        for r in range(restarts):
            k0, k1 = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, i), r))
            ks.append(k1)
            ws.append(0.1 * jax.random.normal(k0, (num_params,)))
    keys = jnp.stack(ks).reshape(num_runs, restarts, *ks[0].shape)
    return keys, jnp.stack(ws).reshape(num_runs, restarts, num_params)


def best_of_restarts(fn, optimiser, configs, keys, w0s, budget, value_key=None):
    """For each run ``i`` (config ``configs[i]``, restarts ``keys[i], w0s[i]``): every restart
    trained on its share of ``budget`` (:func:`iterations`), the one with the largest final
    return kept.  Returns the kept weights ``[I, P]``, their return ``[I]`` and the index of
    the kept restart ``[I]``; with one restart there is nothing to pick (its return is still
    computed, for the caller, and not charged to the budget).
    ``value_key`` is the key of the returns that score the ends (agent returns need one)."""
    restarts = w0s.shape[1]
    out_w = []
    groups = {}
    for i, c in enumerate(configs):
        groups.setdefault(_cost_per_iteration(optimiser, c), []).append(i)
    for idx in groups.values():
        n = iterations(optimiser, configs[idx[0]], budget, restarts)
        lane_cfg = [configs[i] for i in idx for _ in range(restarts)]
        path = _paths(fn, optimiser, lane_cfg, keys[jnp.asarray(idx)].reshape(-1, *keys.shape[2:]),
                      w0s[jnp.asarray(idx)].reshape(-1, w0s.shape[-1]), n)  # fmt: skip
        final = path[:, -1].reshape(len(idx), restarts, -1)
        value = np.asarray(_values(fn, final, value_key))
        best = value.argmax(1)
        for a, i in enumerate(idx):
            out_w.append((i, np.asarray(final[a, best[a]]), value[a, best[a]], int(best[a])))
    out_w.sort(key=lambda t: t[0])
    return (np.stack([t[1] for t in out_w]), np.array([t[2] for t in out_w]),
            np.array([t[3] for t in out_w]))  # fmt: skip


def budget_curves(fn, optimiser, configs, keys, w0s, budget):
    """Single-start runs (one lane per config × start): the return after each fraction of
    ``budget`` in :data:`BUDGET_FRACTIONS` (the weights after ``⌊f·budget / cost⌋``
    iterations), ``[C, S, F]``, and the return at the start ``[S]``."""
    out = np.zeros((len(configs), w0s.shape[0], len(BUDGET_FRACTIONS)))
    groups = {}
    for i, c in enumerate(configs):
        groups.setdefault(_cost_per_iteration(optimiser, c), []).append(i)
    for cost, idx in groups.items():
        n = iterations(optimiser, configs[idx[0]], budget)
        lanes = [configs[i] for i in idx for _ in range(w0s.shape[0])]
        reps = len(idx)
        tile = jnp.tile(jnp.arange(w0s.shape[0]), reps)
        path = _paths(fn, optimiser, lanes, keys[tile], w0s[tile], n)
        at = [min(n, int(f * budget) // cost) for f in BUDGET_FRACTIONS]
        vals = np.asarray(_values(fn, path[:, jnp.asarray(at)]))
        out[np.asarray(idx)] = vals.reshape(reps, w0s.shape[0], len(at))
    return out, np.asarray(_values(fn, w0s))


def paired(a, b, level=0.95):
    """Mean of ``b − a`` over paired runs with its standard error and Student-t interval."""
    from scipy import stats

    d = np.asarray(b, float) - np.asarray(a, float)
    mean = float(d.mean())
    if d.size < 2:
        return mean, float("nan"), float("nan"), float("nan")
    se = float(d.std(ddof=1) / math.sqrt(d.size))
    half = float(stats.t.ppf(0.5 + level / 2, d.size - 1)) * se
    return mean, se, mean - half, mean + half


def config_text(optimiser, config):
    """An optimiser's config as the text of the tables: ``lr=…`` (Adam) or ``population=… lr=…
    sigma=…`` (OpenES)."""
    if optimiser == "gradient":
        return f"lr={config[0]:g}"
    return f"population={config[0]} lr={config[1]:g} sigma={config[2]:g}"


def tune(fn, optimiser, grid, key, cfg, num_params, budget, restarts=1):
    """Pick the entry of ``grid`` with the largest mean final return over ``cfg["tune_runs"]``
    tuning runs drawn from ``key`` (best of ``restarts`` each); returns the chosen config and
    one row per entry (mean and the per-run returns).  The ends are scored by ``fn`` itself
    (for agent returns, with one common key drawn from ``key``)."""
    keys, w0s = seeds(key, cfg["tune_runs"], num_params, restarts)
    value_key = jax.random.fold_in(key, 10**6) if getattr(fn, "num_agents", 0) else None
    n = cfg["tune_runs"]
    configs = [c for c in grid for _ in range(n)]
    tile = jnp.tile(jnp.arange(n), len(grid))
    _, v, _ = best_of_restarts(fn, optimiser, configs, keys[tile], w0s[tile], budget, value_key)
    v = v.reshape(len(grid), n)
    rows = [{"optimiser": optimiser, "config": config_text(optimiser, c),
             "tune_mean": float(v[g].mean()), "tune_returns": json.dumps(v[g].round(6).tolist())}
            for g, c in enumerate(grid)]  # fmt: skip
    return grid[int(v.mean(1).argmax())], rows


def tune_all(task, key, cfg, grids, restarts=1, log=print, num_agents=0):
    """Each optimiser's config chosen on tuning runs from ``key`` (:func:`tune` on the
    method's own return: the PDE's, or with ``num_agents`` the agent estimate it trains on):
    ``({optimiser: config}, rows)``."""
    configs, rows = {}, []
    fn = task.value_fn(num_agents, cfg["agent_train_runs"])
    for optimiser, grid in grids.items():
        index = ("gradient", "openes").index(optimiser)  # a subset keeps each one's key
        chosen, r = tune(fn, optimiser, grid, jax.random.fold_in(key, index), cfg,
                          task.num_params, cfg["budget"], restarts)  # fmt: skip
        configs[optimiser] = chosen
        rows += [{**row, "chosen": row["config"] == config_text(optimiser, chosen)} for row in r]
        log(f"tuned {optimiser}: {config_text(optimiser, chosen)}")
    return configs, rows


def train(task, method, key, w0s, config):
    """Train ``method`` (``"<source>/<optimiser>"``) with ``config`` on ``task.cfg["budget"]``
    evaluations from the starts ``w0s [R, P]`` (best of the ``R`` restarts, each on its share,
    :func:`iterations`).  Returns the weights ``[P]`` and what the run was charged:
    ``evaluations`` of the return, ``pde_solves`` (forward solves and reverse sweeps) or
    ``agent_steps`` (agents × runs × steps, a reverse sweep counted as one more pass)."""
    cfg = task.cfg
    source, optimiser = method.split("/")
    num_agents = 0 if source == "pde" else int(source.removeprefix("agents-N"))
    fn = task.value_fn(num_agents, cfg["agent_train_runs"])
    restarts = w0s.shape[0]
    keys = jax.random.split(key, restarts)
    n = iterations(optimiser, config, cfg["budget"], restarts)
    path = _paths(fn, optimiser, [config] * restarts, keys, w0s, n)
    final = path[:, -1]
    if restarts > 1:  # the pick is charged: one evaluation per restart
        pick_key = jax.random.fold_in(key, restarts) if num_agents else None
        w = final[int(np.asarray(_values(fn, final, pick_key)).argmax())]
    else:
        w = final[0]
    evaluations = restarts * (n * _cost_per_iteration(optimiser, config) + (restarts > 1))
    per_evaluation = cfg["agent_train_runs"] * num_agents * task.num_steps
    return np.asarray(w), {
        "evaluations": evaluations,
        "pde_solves": evaluations if num_agents == 0 else 0,
        "agent_steps": evaluations * per_evaluation,
        "config": config_text(optimiser, config),
    }


def cell_keys(key, index):
    """The (initial weights, training, evaluation) keys of training run number ``index``, the
    same for every method (paired runs): the ``index + 1``-th link of the chain
    ``key, k0, k1, k2 = split(key, 4)``.

    Recomputed from the experiment's key alone, so a cell's keys do not depend on which cells
    ran before it in this process: a resumed run gives what a straight run gives."""
    for _ in range(index + 1):
        key, k0, k1, k2 = jax.random.split(key, 4)
    return k0, k1, k2


def tuned(store, cell, tune_fn, log):
    """The configs chosen by ``tune_fn() -> (configs, rows)``, stored as the cell ``cell``
    (``stage="tune"``) so a resumed run does not tune again."""
    kept = store.get(**cell, stage="tune")
    if kept is not None:
        log(f"{cell}: tuning kept from {store.path.name}")
        data = json.loads(kept["tuning"])
        return {k: tuple(v) for k, v in data["configs"].items()}, data["rows"]
    t0 = time.perf_counter()
    configs, rows = tune_fn()
    store.put({**cell, "stage": "tune", "tune_seconds": time.perf_counter() - t0,
               "tuning": json.dumps({"configs": configs, "rows": rows})})  # fmt: skip
    return configs, rows
