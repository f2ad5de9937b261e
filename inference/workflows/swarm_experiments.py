"""Part III experiments (Šošić et al., AAMAS 2017): ``behaviorzoo reproduce swarm-vicsek`` and
``swarm-ising``.

Each compares five policies on one swarm: the expert, max-margin IRL with the swarm
feature-expectation estimator, the same with the single-agent estimator, Q-learning on a
hand-crafted reward (positive only in the 0° misalignment bin / at zero local energy) and the
uniform random policy.  Every learning run draws its own expert demonstration (one trajectory),
learns, and its policy is rolled out in fresh Monte Carlo runs; ``results.csv`` holds, per
method and time step, the mean and the 10/90 % quantiles of the metric over all (learning run,
rollout) pairs: the order parameter ``ω_t`` (Vicsek) or the global energy normalised to 1 at
t = 0 (Ising).  IRL policies are the *best* policy of each learning run (the smallest
estimated ``‖μ_E − μ_j‖``, Abbeel & Ng's selection); ``irl_runs.csv`` also scores the last one.

**Beyond the paper: the Bayesian reward posterior** (row ``bayesian_posterior``,
:func:`behaviorzoo.models.swarm.swarm_reward_count_model`).  Successor features ``ψ`` are
estimated once per experiment under the expert's swarm (``psi_runs`` runs of ``psi_steps``
steps in which 10 % of the agents try random actions,
:func:`behaviorzoo.inference.swarm.successor_features`), so the posteriors of all learning runs
share its estimation error (the model takes ψ as known); each learning run's
expert demonstration (the one its IRL rows learn from) gives the action counts ``n(o, a)``, and
NUTS (dense mass matrix) draws the reward weights ``w`` under the Gaussian prior and the
Boltzmann likelihood ``softmax_a(β wᵀψ(o, a))`` (β = 1, σ = 1); ArviZ's split R-hat and
bulk / tail ESS of every weight are in ``posterior.csv`` and ``posterior_runs.csv``.  NUTS's
potential is the model's log joint summed so that it keeps its precision in float32
(:func:`behaviorzoo.models.swarm.count_log_joint`, :func:`_potential_fn_gen`): the model's own
log density (NumPyro's multinomial) has a float32 round-off of about ±1 at the full Ising
setting's 5 · 10⁵ actions, which stopped every chain there (R-hat 14).  The posterior
predictive of a draw ``w`` is the policy the model's likelihood assigns to the expert, the
Boltzmann policy ``softmax_a(β wᵀψ(o, a))``; ``posterior_draws`` draws per learning run are
each rolled out once, so the band mixes posterior and rollout spread.
(``posterior_policy="q_learning"`` instead runs heterogeneous Q-learning on each drawn reward,
as the IRL rows do for theirs.)
Rewards are defined up to shift and scale (the greedy policies of ``w`` and ``c·w + b`` agree
for ``c > 0``, up to the never-tried pairs of ``ψ``; the max-margin reward has unit norm by
construction, the posterior's scale is set by the prior and β), so the posterior draws and the
max-margin reward are compared after the same normalisation: subtract the mean over
observations, divide by the Euclidean norm.

Quick by default (a few minutes on two cores); ``full=True`` is the paper's 100 learning runs
× 100 Monte Carlo rollouts at the paper's sizes.  Deterministic given ``seed``.

**Resumable.**  Each learning run (its demonstration, the IRL and hand-crafted learning, the
Monte Carlo curves of the five paper rows and of the last IRL policies, the IRL iteration log)
and each reward posterior (its NUTS draws and diagnostics, the predictive curves) is one cell:
a row of ``<out>/cells.csv`` (:class:`~behaviorzoo.inference.workflows.results.CellStore`,
key ``part, run``) and the arrays in ``<out>/cells/<part>-<run>-<settings hash>.npz``, written
as the cell finishes.  A rerun with the same ``out`` and settings keeps the cells it finds; a
cell's keys depend only on the seed and its run number (:func:`_learn_keys`; the posterior's
on ``fold_in(key(seed), 1)`` and the run number), so a stopped and resumed run writes the
files of a straight run, and every output is computed from the cells alone.  ψ is
recomputed on each start (deterministic, seconds).  Both Vicsek settings use the dense
neighbour search (at N = 200 under ``vmap`` faster than the cell lists), and the Vicsek
settings text names the simulator's version (``simulator``,
:data:`behaviorzoo.datasets.swarm.VICSEK_SIMULATOR`): cells computed by another version of the
rollouts (another random stream, other rounding) are never read.

**Compact cells for the full runs** (so that they can be committed and resumed in a later
session).  ``record_times`` (:func:`record_times`) names the time steps whose metric a cell
stores and ``results.csv`` reports: every step in the quick setting (t = 0 … T, as before), in
the full setting every 10th step for Vicsek (t = 0, 10, …, 500: 51 steps, the paper's linear
axis) and t = 0 plus 60 steps spread evenly in log t up to T = 1000 for Ising (61 steps,
1 … 14 all kept, the paper's log axis).  ``results.csv`` then has rows only at those t; the
rollouts run every step as before (the grid is taken from the simulated curves, so a recorded
value is the one the every-step run gives).  The summaries use the same grid: ``summary.csv``'s
Vicsek "end" is ω averaged over the recorded steps with T − 100 < t ≤ T (the last 100 steps
in the quick setting, the 10 steps 410, 420, …, 500 in the full one), Ising's is E_T / E_0,
and ``irl_runs.csv``'s ``metric_end_*`` is the metric at t = T (always recorded).
``cell_dtype`` is the precision the cells store the metric curves in: float64 in the quick
setting (its committed outputs are reproduced bit for bit), float32 in the full one (lossless
for the command, which simulates in float32, up to the rounding of Ising's E_t / E_0, relative
6e-8); ``"float16"`` would halve the full Vicsek cells again at 11 significant bits.  Every
statistic is computed in float64 from the stored curves.  The other arrays of a learning cell
(IRL iteration log, policies, action counts) are stored as computed; a posterior cell keeps
per-weight summaries of its NUTS draws (:func:`_draw_summaries`), not the draws.
"""

from __future__ import annotations

import html
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro.infer.hmc import hmc

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference import swarm as irl
from behaviorzoo.models import swarm as sm

from . import report
from .results import ArrayCellStore, write_results

#: the paper's five rows: a policy each, learned per learning run
PAPER_METHODS = ("expert", "irl_swarm", "irl_single", "handcrafted", "random")
#: every row of results.csv
METHODS = (*PAPER_METHODS, "bayesian_posterior")
DISCOUNT = 0.9
#: rationality β and prior scale σ of the reward posterior (only β σ matters for its policy)
BETA = 1.0
PRIOR_SCALE = 1.0
#: fraction of agents trying random actions in the successor-feature run
PSI_EXPLORE = 0.1
POSTERIOR_POLICIES = ("boltzmann", "q_learning")
#: precisions a cell may store its metric curves in (``cell_dtype``)
CELL_DTYPES = ("float64", "float32", "float16")


def _settings(full, system_kind, overrides):
    if system_kind == "vicsek":
        base = {
            "num_agents": 200,
            "num_steps": 500,
            "demo_steps": 50,
            "irl_iterations": 20 if full else 8,
            "q_iterations": 200,
            "learning_runs": 100 if full else 4,
            "rollouts": 100 if full else 10,
            # the dense search in both settings: at N = 200 under vmap ≈ 2.5x faster than the
            # cell lists since the rollouts' own path (datasets/swarm.py, simulator 2)
            "neighbours": "dense" if full else "auto",
            "record_times": "every 10" if full else "all",
        }
        base.update(_posterior_settings(full, base["rollouts"]))
    else:
        base = {
            "side": 100 if full else 50,
            "num_steps": 1000,
            "demo_steps": 50,
            "irl_iterations": 20 if full else 8,
            "q_iterations": 200,
            "learning_runs": 100 if full else 4,
            "rollouts": 100 if full else 8,
            "record_times": "log 60" if full else "all",  # the figure's log time axis
        }
        base.update(_posterior_settings(full, base["rollouts"]))
    base["cell_dtype"] = "float32" if full else "float64"
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"unknown setting(s) {sorted(unknown)}; expected some of {sorted(base)}")
    base.update(overrides)
    if system_kind == "vicsek":
        # the Vicsek simulator's version, in the cells' settings text: cells computed by
        # another version (another random stream and rounding) are never read.  Not a
        # setting (an override raises): only the current simulator can run.
        base["simulator"] = sw.VICSEK_SIMULATOR
    if base["posterior_policy"] not in POSTERIOR_POLICIES:
        raise ValueError(
            f"posterior_policy: expected one of {POSTERIOR_POLICIES}, "
            f"got {base['posterior_policy']!r}"
        )
    if base["cell_dtype"] not in CELL_DTYPES:
        raise ValueError(f"cell_dtype: expected one of {CELL_DTYPES}, got {base['cell_dtype']!r}")
    record_times(base["record_times"], base["num_steps"])  # a clear error before any work
    return base


def record_times(spec, num_steps):
    """The time steps whose metric a run stores in its cells and reports in ``results.csv``
    (sorted int array; 0 and ``num_steps`` always among them).

    ``spec`` is ``"all"`` (t = 0, 1, …, T), ``"every k"`` (t = 0, k, 2k, …, and T) or
    ``"log n"`` (t = 0 and n distinct integers spread evenly in log t over 1 … T: the rounded
    ``geomspace(1, T, m)`` with the smallest ``m ≥ n`` that gives n distinct values, so the
    first steps are all kept; every step when ``n ≥ T``).

      >>> record_times("every 5", 20).tolist()
      [0, 5, 10, 15, 20]
      >>> record_times("log 4", 100).tolist()
      [0, 1, 5, 22, 100]
    """
    T = num_steps
    word, _, arg = str(spec).partition(" ")
    if spec == "all":
        return np.arange(T + 1)
    if word in ("every", "log") and arg.isdigit() and int(arg) >= 1:
        n = int(arg)
        if word == "every":
            return np.unique(np.r_[np.arange(0, T + 1, n), T])
        if n >= T:
            return np.arange(T + 1)
        for m in range(n, 100 * T):
            t = np.unique(np.round(np.geomspace(1, T, m)).astype(int))
            if len(t) >= n:
                return np.r_[0, t]
        return np.arange(T + 1)  # not reached for n < T (m large enough gives every step)
    raise ValueError(
        f"record_times: expected 'all', 'every K' or 'log N' (positive integers K, N), got {spec!r}"
    )


def _posterior_settings(full, rollouts):
    return {
        "psi_steps": 200,
        "psi_runs": 10 if full else 1,
        "posterior_chains": 4,
        "posterior_warmup": 1000 if full else 500,
        "posterior_samples": 1000 if full else 500,
        "posterior_draws": rollouts,  # predictive rollouts per learning run, one per draw
        "posterior_policy": "boltzmann",
    }


def _quantile_rows(method, curves, times):
    """``curves [R, G]`` recorded at the steps ``times [G]`` -> one row per recorded t: mean,
    10 % and 90 % quantiles."""
    mean = curves.mean(0)
    q10, q90 = np.quantile(curves, [0.1, 0.9], axis=0)
    return [
        {
            "method": method,
            "t": int(t),
            "metric_mean": float(mean[i]),
            "metric_q10": float(q10[i]),
            "metric_q90": float(q90[i]),
        }
        for i, t in enumerate(times)
    ]


def _learn(key, system, expert, cfg, log):
    """One learning run: demonstration, IRL (swarm and single), hand-crafted Q-learning."""
    k_demo, k_swarm, k_single, k_hand = jax.random.split(key, 4)
    demo = sw.simulate(k_demo, system, expert, cfg["demo_steps"], keep="observations")
    out = {"demo": demo}
    qkw = {"num_iterations": cfg["q_iterations"]}
    for name, k, est in (("irl_swarm", k_swarm, "swarm"), ("irl_single", k_single, "single")):
        out[name] = irl.swarm_irl(
            k,
            system,
            demo.observations,
            discount=DISCOUNT,
            num_iterations=cfg["irl_iterations"],
            estimator=est,
            q_learning=qkw,
        )
    hand = np.zeros(system.num_observations)
    hand[0] = 1.0  # the 0° misalignment bin / zero local energy
    out["handcrafted"] = irl.heterogeneous_q_learning(
        k_hand, system, hand, discount=DISCOUNT, **qkw
    )
    return out


def _metric_curves(key, system, policy, cfg, normalise):
    """``rollouts`` Monte Carlo runs of ``policy``: the metric ``[rollouts, G]`` at the
    recorded steps (:func:`record_times`; normalised by its t = 0 value first)."""
    traj = sw.simulate_runs(key, system, policy, cfg["num_steps"], cfg["rollouts"])
    m = np.asarray(traj.metric_t, dtype=float)
    m = m / m[:, :1] if normalise else m
    return _recorded(m, cfg)


def _recorded(m, cfg):
    """The columns of the recorded steps of curves ``m [R, T+1]``, C-ordered (a column
    selection is Fortran-ordered, and the mean over axis 0 of such an array, summed pairwise
    down the columns, rounds differently from the row-by-row sum of the every-step curves)."""
    return np.ascontiguousarray(m[:, record_times(cfg["record_times"], cfg["num_steps"])])


def _learn_keys(seed, run):
    """The (learning, evaluation) keys of learning run ``run``: the ``run + 1``-th link of the
    chain ``key, k_learn, k_eval = split(key, 3)`` from ``key(seed)``.  Recomputed from the
    seed alone, so a cell's keys do not depend on which cells ran before it in this process (a
    resumed run gives what a straight run gives), and the quick outputs committed before the
    runs were resumable are reproduced bit for bit."""
    key = jax.random.key(seed)
    for _ in range(run + 1):
        key, k_learn, k_eval = jax.random.split(key, 3)
    return k_learn, k_eval


class _Cells(ArrayCellStore):
    """The resumable record of one experiment: ``<out>/cells.csv`` (key ``part, run``;
    ``part`` is ``"learn"`` or ``"posterior"``) and one ``.npz`` per cell in ``<out>/cells/``
    holding its arrays (:class:`ArrayCellStore`)."""

    def __init__(self, out, experiment, cfg, seed):
        settings = {**cfg, "seed": seed, "x64": bool(jax.config.jax_enable_x64)}
        text = " ".join(f"{k}={v!r}" for k, v in settings.items())
        super().__init__(out, experiment=experiment, key_fields=("part", "run"), settings=text)

    def get(self, part, run):
        """The arrays of a finished cell, or None."""
        return self.get_arrays(part=part, run=run)

    def put(self, part, run, arrays, seconds):
        self.put_arrays({"part": part, "run": run}, f"{part}-{run:03d}", arrays, seconds)


_IRL_FIELDS = ("weights", "policy", "best_policy", "best_index", "best_weights", "expert_mu",
               "mus", "weights_t", "margins", "distances", "policies")  # fmt: skip


def _learning_cell(run, system, expert, cfg, seed, normalise):
    """One learning run (:func:`_learn`) and its Monte Carlo evaluation, as the arrays of its
    cell: the metric curves ``[rollouts, G]`` of the five paper rows at the recorded steps
    (:func:`record_times`), stored as ``cell_dtype``, the IRL iteration log of both estimators
    (every :class:`~behaviorzoo.inference.swarm.IRLResult` field, as computed), the end metric
    of the last IRL policies, the hand-crafted policy and the demonstration's action counts
    (the data of the reward posterior)."""
    k_learn, k_eval = _learn_keys(seed, run)
    res = _learn(k_learn, system, expert, cfg, None)
    keys = jax.random.split(k_eval, 6)
    policies = {
        "expert": expert,
        "irl_swarm": res["irl_swarm"].best_policy,
        "irl_single": res["irl_single"].best_policy,
        "handcrafted": np.asarray(res["handcrafted"].policy),
        "random": sw.random_policy(system),
    }
    arrays = {
        "counts": irl.action_counts(
            res["demo"].observations[:-1],
            res["demo"].actions,
            system.num_observations,
            system.num_actions,
        ),
        "handcrafted_policy": policies["handcrafted"],
    }
    for k, m in zip(keys, PAPER_METHODS, strict=False):
        curves = _metric_curves(k, system, policies[m], cfg, normalise)
        arrays[f"curves_{m}"] = curves.astype(cfg["cell_dtype"])
    for est in ("irl_swarm", "irl_single"):
        ir = res[est]
        last = _metric_curves(keys[5], system, ir.policy, cfg, normalise)
        arrays[f"{est}_metric_end_last"] = np.float64(last[:, -1].mean())
        for field in _IRL_FIELDS:
            arrays[f"{est}_{field}"] = np.asarray(getattr(ir, field))
    return arrays


def _unpack_learning(arrays):
    """A learning cell's arrays -> the record the tables and figures read."""
    out = {"counts": arrays["counts"], "curves": {}, "runs": []}
    for m in PAPER_METHODS:  # the statistics in float64, whatever the cell stores
        out["curves"][m] = np.ascontiguousarray(arrays[f"curves_{m}"], dtype=float)
    for est in ("irl_swarm", "irl_single"):
        fields = {f: arrays[f"{est}_{f}"] for f in _IRL_FIELDS}
        fields["best_index"] = int(fields["best_index"])
        ir = irl.IRLResult(**fields)
        out[est] = ir
        out["runs"].append(
            {
                "method": est,
                "iterations": len(ir.margins),
                "best_index": ir.best_index,
                "final_margin": float(ir.margins[-1]),
                "best_distance": float(ir.distances[ir.best_index]),
                "metric_end_best": float(out["curves"][est][:, -1].mean()),
                "metric_end_last": float(arrays[f"{est}_metric_end_last"]),
            }
        )
    return out


def _run(system, expert, cfg, seed, log, normalise, cells):
    """Every learning run, each one cell of ``cells`` (kept if it is there)."""
    R = cfg["learning_runs"]
    learned, runs = [], []
    for r in range(R):
        arrays = cells.get("learn", r)
        if arrays is None:
            t0 = time.perf_counter()
            arrays = _learning_cell(r, system, expert, cfg, seed, normalise)
            seconds = time.perf_counter() - t0
            cells.put("learn", r, arrays, seconds)
            log(f"learning run {r + 1}/{R}: {seconds:.1f} s")
        else:
            log(f"learning run {r + 1}/{R}: kept from cells.csv")
        res = _unpack_learning(arrays)
        learned.append(res)
        runs += [{"method": row["method"], "run": r, **row} for row in res["runs"]]
    curves = {m: np.concatenate([res["curves"][m] for res in learned], 0) for m in PAPER_METHODS}
    return curves, runs, learned


# --------------------------------------------------------------------------- reward posterior


def normalised_reward(w):
    """Rewards up to shift and scale: ``(w − mean_o w) / ‖w − mean_o w‖`` over the last axis
    (a constant reward maps to zeros)."""
    w = np.asarray(w, dtype=float)
    centred = w - w.mean(-1, keepdims=True)
    norm = np.linalg.norm(centred, axis=-1, keepdims=True)
    return np.where(norm > 0, centred / np.where(norm > 0, norm, 1.0), 0.0)


def _potential_fn_gen(psi, counts):
    """NUTS's potential: minus the log joint of
    :func:`~behaviorzoo.models.swarm.swarm_reward_count_model`, up to a constant in ``w``,
    as :func:`~behaviorzoo.models.swarm.count_log_joint` sums it.  Not ``log_density`` of the
    model: NumPyro's multinomial log probability is a difference of terms of size
    ``n(o)·|logit|``, and in float32 (the command's precision) its round-off at the full Ising
    setting's 5 · 10⁵ actions is about ±1 -- NUTS's energy error then stays random however
    small the step, the step size adapts to ~0, every tree reaches the maximal depth and the
    chains stay where they started (R-hat 14).  The same posterior, only summed stably."""

    def potential(w):
        return -sm.count_log_joint(psi, counts, w, beta=BETA, prior_scale=PRIOR_SCALE)

    return potential


@partial(jax.jit, static_argnames=("num_warmup", "num_samples"))
def _nuts_chains(keys, psi, counts, num_warmup, num_samples):
    """Independent NUTS chains in one compiled program, chain ``i`` on the counts
    ``counts[i]`` (each adapts its own step size and dense mass matrix; starts uniform in
    ``[−2, 2]^K`` like NumPyro's default): draws ``[I, S, K]``, divergences ``[I, S]``.

    Dense, not diagonal: the walls pin combinations of the weights, so the posterior is
    correlated.  With a diagonal mass matrix the quick Vicsek setting (500 draws per chain) kept
    flagging one weight of 144 (R-hat 1.010–1.019, a rarely seen bin whose posterior is nearly
    the prior); the dense one takes steps of ≈ 0.5 instead of ≈ 0.3 and 7 leapfrog steps per
    draw instead of 15, and that weight mixes (R-hat 1.005).  K ≤ 36, so the K × K matrix
    costs nothing.

    ``lax.map``, not ``vmap``: the gradient is tiny (``O·A·K``), so running the chains one
    after another costs little, and the program compiles in half the time of the ``vmap``-ed
    one (5 s against 10 s for an Ising posterior on the loaded 2-core machine)."""
    init_kernel, sample_kernel = hmc(potential_fn_gen=_potential_fn_gen, algo="NUTS")

    def chain(key, n):
        k_init, k_run = jax.random.split(key)
        w0 = jax.random.uniform(k_init, psi.shape[-1:], psi.dtype, -2.0, 2.0)
        state = init_kernel(w0, num_warmup, model_args=(psi, n), rng_key=k_run, dense_mass=True)

        def body(state, _):
            state = sample_kernel(state, model_args=(psi, n))
            return state, (state.z, state.diverging)

        _, (z, diverging) = lax.scan(body, state, None, length=num_warmup + num_samples)
        return z[num_warmup:], diverging[num_warmup:]

    return lax.map(lambda a: chain(*a), (keys, counts))


def _predictive_policy(key, system, psi, w, cfg):
    if cfg["posterior_policy"] == "boltzmann":
        return np.asarray(sm.reward_policy(psi, w, BETA), dtype=float)
    res = irl.heterogeneous_q_learning(
        key, system, w, discount=DISCOUNT, num_iterations=cfg["q_iterations"]
    )
    return np.asarray(res.policy)


#: one rollout per (key, policy table) pair, all in one ``vmap``: the predictive rollouts of a
#: posterior, each under its own draw's policy
_simulate_policies = jax.jit(
    jax.vmap(sw._simulate, in_axes=(0, None, 0, None, None, None)), static_argnums=(1, 3, 5)
)


def _policy_curves(keys, system, policies, cfg, normalise):
    """One rollout of ``cfg["num_steps"]`` steps per ``(keys[j], policies[j])``: metric curves
    ``[J, G]`` at the recorded steps.  Row j is what ``_metric_curves(keys[j], …,
    rollouts=1)`` returns (the same per-rollout key, ``split(keys[j], 1)[0]``, and program),
    but the J rollouts run as one ``vmap`` (policies with tables of one kind batched
    together)."""
    tables = [sw._policy_table(system, p) for p in policies]
    sub = [jax.random.split(k, 1)[0] for k in keys]
    curves = [None] * len(tables)
    groups = {}
    for j, t in enumerate(tables):
        groups.setdefault((t.shape, t.dtype), []).append(j)
    for idx in groups.values():
        traj = _simulate_policies(
            jnp.stack([sub[j] for j in idx]),
            system,
            jnp.stack([tables[j] for j in idx]),
            cfg["num_steps"],
            None,
            "metric",
        )
        sw.check_overflow(traj, system)
        m = np.asarray(traj.metric_t, dtype=float)
        m = m / m[:, :1] if normalise else m
        for row, j in zip(_recorded(m, cfg), idx, strict=True):
            curves[j] = row
    return np.stack(curves)


def _posterior_cell(r, keys, system, psi, counts, cfg, normalise):
    """The reward posterior of learning run ``r``'s demonstration (``counts [O, A]``): its
    NUTS chains (keys ``keys["fit"]``, one per chain), ArviZ diagnostics and
    ``posterior_draws`` predictive rollouts (key ``keys["pred"]``), as the arrays of its cell.

    Separate chains per data set, not one NUTS run over the ``"datasets"`` plate: each
    posterior is then one resumable cell, and its adaptation sees one posterior only.  (Each
    posterior of a deterministic expert is a Gaussian cut by steep exponential walls -- the
    expert's actions win everywhere, so the likelihood saturates -- but not an ill-conditioned
    one: at the full Ising setting the likelihood's Hessian at the mode has 3 eigenvalues of
    3–9 and the rest below 0.4, against the prior's 1, and NUTS mixes in 7 leapfrog steps of
    ≈ 0.55 (15 of ≈ 0.32 with a diagonal mass matrix).  A plate run over several quick Ising
    data sets was once seen to adapt its step size to zero (R-hat 3).  The float32 round-off of
    the model's log density (:func:`_potential_fn_gen`) adds up over data sets and may explain
    it: over the four quick Ising data sets at once (diagonal mass), the old potential gave
    step sizes 0.12–0.21 and 25–31 leapfrog steps, ``count_log_joint`` 0.25–0.31 and 15, as
    one data set alone.)  The chain keys are ``split(k_fit, R·C)[r·C : (r+1)·C]``, those the
    quick results were computed with when all ``R·C`` chains ran in one ``lax.map``.

    The cell keeps the per-weight summaries of the draws the outputs use
    (:func:`_draw_summaries`), not the ``C·S × K`` draws themselves (1.2 MB in float64 for
    the full Vicsek setting's 4000 × 36), and the predictive curves at the recorded steps as
    ``cell_dtype``."""
    O = system.num_observations
    C = cfg["posterior_chains"]
    z, diverging = _nuts_chains(
        keys["fit"],
        jnp.asarray(psi),
        jnp.asarray(np.repeat(counts[None], C, axis=0)),
        cfg["posterior_warmup"],
        cfg["posterior_samples"],
    )
    draws = np.asarray(z, dtype=float)  # [C, S, K]
    diag = diagnostics.draw_diagnostics(draws[:, :, None])  # [C, S, 1, K] -> [1, K]
    flat = draws.reshape(-1, O)  # [C·S, K]
    D = cfg["posterior_draws"]
    # evenly spaced over the chains' draws: a thinned sample of each posterior
    picks = np.linspace(0, flat.shape[0] - 1, D).round().astype(int)
    sims, policies = [], []
    for j, k in enumerate(jax.random.split(keys["pred"], D)):
        k_pol, k_sim = jax.random.split(k)
        policies.append(_predictive_policy(k_pol, system, psi, flat[picks[j]], cfg))
        sims.append(k_sim)
    curves = _policy_curves(sims, system, policies, cfg, normalise)
    return {
        **_draw_summaries(flat),
        "divergences": np.int64(np.asarray(diverging).sum()),
        **{name: v[0] for name, v in diag.items()},
        "curves": curves.astype(cfg["cell_dtype"]),
    }


#: what a posterior cell keeps of its draws: ``[K]`` each (:func:`_draw_summaries`)
DRAW_SUMMARIES = ("w_mean", "w_q05", "w_q95", "normalised_mean", "normalised_q05",
                  "normalised_q95", "normalised_mean_rows")  # fmt: skip


def _draw_summaries(w):
    """Per weight, over the draws ``w [D, K]``: the mean and the 5 / 95 % quantiles of the raw
    and of the normalised (:func:`normalised_reward`) rewards, everything ``posterior.csv``,
    ``posterior_runs.csv`` and the figure read.  The normalised mean twice, summed per column
    (``normalised_mean``, posterior.csv's column) and row by row (``normalised_mean_rows``, the
    cosine's and the figure's), as the tables computed them from the draws before the cells
    kept only these summaries: the two round differently, and the quick outputs stay bit for
    bit."""
    wn = normalised_reward(w)
    K = w.shape[1]
    raw_lo, raw_hi = np.quantile(w, [0.05, 0.95], axis=0)
    lo, hi = np.quantile(wn, [0.05, 0.95], axis=0)
    return {
        "w_mean": np.array([w[:, o].mean() for o in range(K)]),
        "w_q05": raw_lo,
        "w_q95": raw_hi,
        "normalised_mean": np.array([wn[:, o].mean() for o in range(K)]),
        "normalised_q05": lo,
        "normalised_q95": hi,
        "normalised_mean_rows": wn.mean(0),
    }


def _reward_posterior(key, system, expert, learned, cfg, log, normalise, cells=None):
    """The ``bayesian_posterior`` row: ψ once, one posterior per learning run's
    demonstration (``learned[r]["counts"]``, or its ``"demo"``), ``posterior_draws``
    predictive rollouts per posterior (module docstring); each posterior one cell of
    ``cells`` (kept if it is there) when given."""
    t0 = time.perf_counter()
    O, A = system.num_observations, system.num_actions
    k_psi, k_fit, k_pred = jax.random.split(key, 3)
    psi, psi_counts = irl.successor_features(
        k_psi,
        system,
        expert,
        discount=DISCOUNT,
        num_steps=cfg["psi_steps"],
        num_runs=cfg["psi_runs"],
        explore_fraction=PSI_EXPLORE,
    )
    counts = np.stack(
        [
            res["counts"]
            if "counts" in res
            else irl.action_counts(res["demo"].observations[:-1], res["demo"].actions, O, A)
            for res in learned
        ]
    )
    R, C = len(counts), cfg["posterior_chains"]
    fit_keys = jax.random.split(k_fit, R * C)
    pred_keys = jax.random.split(k_pred, R)
    cell_list = []
    for r in range(R):
        arrays = None if cells is None else cells.get("posterior", r)
        if arrays is None:
            t1 = time.perf_counter()
            keys = {"fit": fit_keys[r * C : (r + 1) * C], "pred": pred_keys[r]}
            arrays = _posterior_cell(r, keys, system, psi, counts[r], cfg, normalise)
            seconds = time.perf_counter() - t1
            if cells is not None:
                cells.put("posterior", r, arrays, seconds)
            log(f"reward posterior {r + 1}/{R}: {seconds:.1f} s")
        else:
            log(f"reward posterior {r + 1}/{R}: kept from cells.csv")
        cell_list.append(arrays)
    log(f"reward posterior, all fits and predictive rollouts: {time.perf_counter() - t0:.1f} s")
    return {
        "psi": psi,
        "psi_tried": float(np.mean(psi_counts.sum(-1) > 0)),
        "counts": counts,
        "summaries": {name: np.stack([c[name] for c in cell_list]) for name in DRAW_SUMMARIES},
        "divergences": np.array([int(c["divergences"]) for c in cell_list]),
        "diagnostics": {
            name: np.stack([c[name] for c in cell_list])
            for name in ("r_hat", "ess_bulk", "ess_tail")
        },
        "curves": np.concatenate([np.asarray(c["curves"], dtype=float) for c in cell_list], 0),
    }


def _posterior_tables(post, learned, cfg):
    """``posterior.csv`` (per learning run and observation: the raw and the normalised
    posterior, the normalised max-margin reward, inside the 90 % band?, R-hat, ESS) and
    ``posterior_runs.csv`` (per learning run)."""
    rows, runs = [], []
    num_draws = cfg["posterior_chains"] * cfg["posterior_samples"]
    min_ess = diagnostics.MIN_ESS_PER_CHAIN * cfg["posterior_chains"]
    for r, res in enumerate(learned):
        s = {name: v[r] for name, v in post["summaries"].items()}
        mm = normalised_reward(res["irl_swarm"].best_weights)
        lo, hi = s["normalised_q05"], s["normalised_q95"]
        inside = (lo <= mm) & (mm <= hi)
        d = {name: v[r] for name, v in post["diagnostics"].items()}
        n_obs = post["counts"][r].sum(-1)
        for o in range(len(mm)):
            rows.append(
                {
                    "run": r,
                    "observation": o,
                    "num_actions_observed": int(n_obs[o]),
                    "w_mean": float(s["w_mean"][o]),
                    "w_q05": float(s["w_q05"][o]),
                    "w_q95": float(s["w_q95"][o]),
                    "normalised_mean": float(s["normalised_mean"][o]),
                    "normalised_q05": float(lo[o]),
                    "normalised_q95": float(hi[o]),
                    "max_margin_normalised": float(mm[o]),
                    "max_margin_inside_90": bool(inside[o]),
                    "r_hat": float(d["r_hat"][o]),
                    "ess_bulk": float(d["ess_bulk"][o]),
                    "ess_tail": float(d["ess_tail"][o]),
                }
            )
        mean_n = s["normalised_mean_rows"]
        runs.append(
            {
                "run": r,
                "num_draws": num_draws,
                "divergences": int(post["divergences"][r]),
                "r_hat_max": float(np.nanmax(d["r_hat"])),
                "ess_bulk_min": float(np.nanmin(d["ess_bulk"])),
                "ess_tail_min": float(np.nanmin(d["ess_tail"])),
                "num_flagged": int(
                    np.sum(
                        ~(d["r_hat"] <= diagnostics.RHAT_THRESHOLD)
                        | ~(np.minimum(d["ess_bulk"], d["ess_tail"]) >= min_ess)
                    )
                ),
                "max_margin_inside_90": float(inside.mean()),
                "cosine_mean_vs_max_margin": float(
                    mean_n @ mm / max(np.linalg.norm(mean_n) * np.linalg.norm(mm), 1e-300)
                ),
            }
        )
    return rows, runs


def _posterior_text(post_runs, post, cfg):
    r_hat = max(r["r_hat_max"] for r in post_runs)
    ess_b = min(r["ess_bulk_min"] for r in post_runs)
    ess_t = min(r["ess_tail_min"] for r in post_runs)
    flagged = sum(r["num_flagged"] for r in post_runs)
    inside = np.mean([r["max_margin_inside_90"] for r in post_runs])
    cosine = np.mean([r["cosine_mean_vs_max_margin"] for r in post_runs])
    K = post["summaries"]["w_mean"].shape[-1]
    policy = (
        "the Boltzmann policy softmax(β wᵀψ) of each draw (the model's predictive of the expert)"
        if cfg["posterior_policy"] == "boltzmann"
        else "heterogeneous Q-learning on each drawn reward (as the IRL rows)"
    )
    return (
        f"Bayesian reward posterior: one NUTS fit per learning run on its demonstration "
        f"({cfg['posterior_chains']} chains × {cfg['posterior_samples']} draws after "
        f"{cfg['posterior_warmup']} warm-up; β = {BETA}, prior σ = {PRIOR_SCALE}; ψ from "
        f"{cfg['psi_runs']} × {cfg['psi_steps']} steps with {PSI_EXPLORE:.0%} exploring agents, "
        f"{post['psi_tried']:.0%} of the (o, a) pairs tried). Over the {len(post_runs)} "
        f"posteriors × {K} weights: R-hat ≤ {r_hat:.3f}, bulk ESS ≥ {ess_b:.0f}, tail ESS ≥ "
        f"{ess_t:.0f}, {int(post['divergences'].sum())} divergences, {flagged} weights flagged "
        f"(R-hat > {diagnostics.RHAT_THRESHOLD} or ESS < "
        f"{diagnostics.MIN_ESS_PER_CHAIN * cfg['posterior_chains']}). After centring and unit "
        f"norm, the max-margin (best IRL, swarm estimator) reward lies inside the 90 % "
        f"credible band in {inside:.0%} of the bins (cosine to the posterior mean {cosine:.2f}). "
        f"Predictive row bayesian_posterior: {policy}, {cfg['posterior_draws']} draws per "
        "learning run, one rollout each; posterior.csv and posterior_runs.csv hold the details."
    )


def _posterior_figure(post, learned, curves, times, system, vicsek, ylabel):
    plt = report.pyplot()
    fig, (ax_w, ax_m) = plt.subplots(1, 2, figsize=(13, 4.5))
    O = system.num_observations
    s = {name: v[0] for name, v in post["summaries"].items()}
    mm = normalised_reward(learned[0]["irl_swarm"].best_weights)
    if vicsek:  # misalignment in degrees, -170 ... 180
        x = np.arange(O) * 360.0 / O
        x = np.where(x > 180.0, x - 360.0, x)
        order = np.argsort(x)
        xlabel = "misalignment (degrees)"
    else:
        x, order = np.arange(O), np.arange(O)
        xlabel = "local energy (disagreeing neighbours)"
    lo, hi = s["normalised_q05"], s["normalised_q95"]
    ax_w.fill_between(x[order], lo[order], hi[order], alpha=0.3, label="posterior 90 % band")
    ax_w.plot(x[order], s["normalised_mean_rows"][order], color="C0", label="posterior mean")
    ax_w.plot(x[order], mm[order], "o-", color="C3", ms=3, label="max margin (best IRL)")
    ax_w.axhline(0, color="k", lw=0.5)
    ax_w.set(
        xlabel=xlabel,
        ylabel="(R − mean R) / ‖R − mean R‖",
        title="reward, learning run 1: posterior vs max margin",
    )
    ax_w.legend(fontsize=8)
    logx = not vicsek
    for m, style in (("expert", "-"), ("bayesian_posterior", "-"), ("random", "--")):
        c = curves[m]
        t = times + (1 if logx else 0)
        q10, q90 = np.quantile(c, [0.1, 0.9], axis=0)
        ax_m.plot(t, c.mean(0), style, label=m)
        ax_m.fill_between(t, q10, q90, alpha=0.2)
    if logx:
        ax_m.set_xscale("log")
    ax_m.set(
        xlabel="t + 1" if logx else "t",
        ylabel=ylabel,
        title="posterior predictive (mean, 10/90 % band over draws)",
    )
    ax_m.legend(fontsize=8)
    return fig


def _tail_start(times, tail):
    """The first column of the last ``tail`` steps: the index of the first recorded step
    ``t > T − tail`` in the sorted ``times`` (``T = times[-1]``)."""
    return int(np.searchsorted(times, times[-1] - tail, side="right"))


def _summary(curves, higher_is_better, tail, times):
    """Per method: the metric averaged over the recorded steps of the last ``tail`` steps,
    ``T − tail < t ≤ T`` (``times`` the recorded steps of the curves' columns, ``T`` the
    last; 100 steps and every step recorded: the mean of the last 100 columns, every 5th step
    recorded: of the last 20), per (learning run, rollout); its mean and 10/90 %
    quantiles."""
    first = _tail_start(times, tail)
    out = []
    for m, c in curves.items():
        end = c[:, first:].mean(1)
        out.append(
            {
                "method": m,
                "metric_end_mean": float(end.mean()),
                "metric_end_q10": float(np.quantile(end, 0.1)),
                "metric_end_q90": float(np.quantile(end, 0.9)),
            }
        )
    out.sort(key=lambda r: -r["metric_end_mean"] if higher_is_better else r["metric_end_mean"])
    for rank, r in enumerate(out, 1):
        r["rank"] = rank
    return out


def _curve_figure(curves, ylabel, title, logx=False, times=None):
    """Mean and 10/90 % band of each ``curves[m] [R, G]`` over the steps ``times [G]``
    (default every step from 0)."""
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for m, c in curves.items():
        t = np.arange(c.shape[1]) if times is None else np.asarray(times)
        q10, q90 = np.quantile(c, [0.1, 0.9], axis=0)
        x = t + 1 if logx else t
        ax.plot(x, c.mean(0), label=m)
        ax.fill_between(x, q10, q90, alpha=0.2)
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel="t + 1" if logx else "t", ylabel=ylabel, title=title)
    ax.legend(fontsize=8)
    return fig


def _reward_figure(learned, system, polar):
    plt = report.pyplot()
    O = system.num_observations
    fig = plt.figure(figsize=(11, 4.5))
    for i, est in enumerate(("irl_swarm", "irl_single")):
        w = np.stack([res[est].best_weights for res in learned])
        if polar:
            ax = fig.add_subplot(1, 2, i + 1, projection="polar")
            theta = np.deg2rad(np.arange(O + 1) * 360.0 / O)
            for row in w:
                ax.plot(theta, np.r_[row, row[:1]], alpha=0.3, color="grey")
            mean = w.mean(0)
            ax.plot(theta, np.r_[mean, mean[:1]], color="C0", lw=2)
            ax.set_title(f"{est}: learned reward over misalignment")
        else:
            ax = fig.add_subplot(1, 2, i + 1)
            for row in w:
                ax.plot(np.arange(O), row, alpha=0.3, color="grey")
            ax.plot(np.arange(O), w.mean(0), color="C0", lw=2)
            ax.axhline(0, color="k", lw=0.5)
            ax.set(xlabel="local energy (disagreeing neighbours)", ylabel="R(o)", title=est)
    return fig


def _snapshots(system, policies, key, times):
    plt = report.pyplot()
    fig, axes = plt.subplots(
        len(policies), len(times), figsize=(2.6 * len(times), 2.6 * len(policies))
    )
    initial = system.init(key)
    for row, (name, policy) in enumerate(policies.items()):
        traj = sw.simulate(key, system, policy, max(times), initial=initial)
        for col, t in enumerate(times):
            ax = axes[row, col]
            if isinstance(system, sw.VicsekSystem):
                pos = np.asarray(traj.states.positions[t])
                head = np.asarray(traj.states.headings[t])
                ax.quiver(
                    pos[:, 0], pos[:, 1], np.cos(head), np.sin(head), angles="xy", width=0.006
                )
                ax.set(xlim=(0, system.box), ylim=(0, system.box))
            else:
                ax.imshow(np.asarray(traj.states[t]), cmap="gray", vmin=-1, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name}, t = {t}", fontsize=8)
    return fig


def _margin_figure(learned):
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for est, color in (("irl_swarm", "C0"), ("irl_single", "C1")):
        for i, res in enumerate(learned):
            r = res[est]
            ax.plot(
                np.arange(len(r.distances)),
                r.distances / np.linalg.norm(r.expert_mu),
                color=color,
                alpha=0.5,
                label=est if i == 0 else None,
            )
    ax.set(xlabel="IRL iteration j", ylabel="‖μ_E − μ_j‖ / ‖μ_E‖", title="feature distance")
    ax.legend(fontsize=8)
    return fig


def _ranking_text(summary, paper):
    ours = " > ".join(r["method"] for r in summary)
    return f"Measured ranking (metric at the end): {ours}. The paper's: {paper}."


def _experiment(out, system, expert, cfg, seed, log, *, kind, full):
    vicsek = kind == "vicsek"
    cells = _Cells(out, f"swarm-{kind}", cfg, seed)
    curves, runs, learned = _run(system, expert, cfg, seed, log, not vicsek, cells)
    # its own key stream: the paper's rows stay those of the same seed without the posterior
    post = _reward_posterior(
        jax.random.fold_in(jax.random.key(seed), 1),
        system,
        expert,
        learned,
        cfg,
        log,
        not vicsek,
        cells,
    )
    curves["bayesian_posterior"] = post["curves"]
    times = record_times(cfg["record_times"], cfg["num_steps"])
    rows = [row for m in METHODS for row in _quantile_rows(m, curves[m], times)]
    post_rows, post_runs = _posterior_tables(post, learned, cfg)
    log(_posterior_text(post_runs, post, cfg))
    tail = 100 if vicsek else 1
    summary = _summary(curves, higher_is_better=vicsek, tail=tail, times=times)
    first_tail = _tail_start(times, tail)
    paper = "expert ≳ irl_swarm ≫ irl_single ≫ handcrafted > random"
    log(_ranking_text(summary, paper))
    best = learned[0]["irl_swarm"].best_policy
    snap_times = (0, 10, 50, 200) if vicsek else (0, 1, 5, 50)
    snap_times = tuple(t for t in snap_times if t <= cfg["num_steps"])
    sections = [
        (
            "order parameter ω_t (mean, 10/90 % band)"
            if vicsek
            else "global energy / energy at t = 0 (mean, 10/90 % band), log time",
            _curve_figure(
                curves,
                "ω_t" if vicsek else "E_t / E_0",
                "Vicsek" if vicsek else "Ising",
                logx=not vicsek,
                times=times,
            ),
        ),
        (
            "learned reward (best policy's reward, every learning run in grey, mean in blue)",
            _reward_figure(learned, system, polar=vicsek),
        ),
        (
            "snapshots from one start: expert vs IRL (swarm estimator)",
            _snapshots(
                system, {"expert": expert, "irl_swarm": best}, jax.random.key(seed + 1), snap_times
            ),
        ),
        ("IRL iterations: feature distance of each iteration's policy", _margin_figure(learned)),
        (
            "Bayesian reward posterior: the normalised reward (90 % band) with the max-margin "
            "reward, and the posterior-predictive "
            + ("order parameter" if vicsek else "normalised energy")
            + " beside the expert's",
            _posterior_figure(
                post, learned, curves, times, system, vicsek, "ω_t" if vicsek else "E_t / E_0"
            ),
        ),
    ]
    settings = ", ".join(f"{k} = {v}" for k, v in cfg.items())
    intro = (
        f"{settings}; γ = {DISCOUNT}. {html.escape(_ranking_text(summary, paper))} "
        "The first table summarises the end of the runs "
        + (
            f"(ω averaged over the last 100 steps, the {len(times) - first_tail} recorded "
            "t with T − 100 < t ≤ T)"
            if vicsek
            else "(E_T / E_0)"
        )
        + f"; results.csv holds the curves (method, t, metric_mean, metric_q10, metric_q90) "
        f"at the {len(times)} recorded steps (record_times = {cfg['record_times']}); "
        "irl_runs.csv scores the best and the last IRL policy of each learning run. "
        + html.escape(_posterior_text(post_runs, post, cfg))
    )
    title = "Swarm IRL: " + ("Vicsek" if vicsek else "Ising") + " (Šošić et al., AAMAS 2017)"
    csvs = {
        "results.csv": rows,
        "summary.csv": summary,
        "irl_runs.csv": runs,
        "posterior.csv": post_rows,
        "posterior_runs.csv": post_runs,
    }
    _write(Path(out), title, full, summary, csvs, sections, intro)
    return rows


def _write(out, title, full, summary, csvs, sections, intro):
    """The CSV files ``csvs``, figure.png, report.html; each file appears whole or not at
    all."""
    write_results(
        out, title=title, full=full, table=summary, csvs=csvs, sections=sections, intro=intro
    )


def reproduce_swarm_vicsek(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Vicsek swarm IRL (paper Fig. 3): ω_t for t = 0…500 for the five methods.

    Writes ``results.csv`` (``method, t, metric_mean, metric_q10, metric_q90``; a row per
    recorded t, :func:`record_times`: every step by default, every 10th with ``full``),
    ``summary.csv`` (the ranking), ``irl_runs.csv``, ``posterior.csv``,
    ``posterior_runs.csv``, ``figure.png`` and ``report.html`` to ``out``.  ``settings``
    override the sizes (``num_agents, num_steps, demo_steps, irl_iterations, q_iterations,
    learning_runs, rollouts``), the cell format (``record_times, cell_dtype``, module docstring)
    and the reward posterior's (``psi_steps, psi_runs, posterior_chains, posterior_warmup,
    posterior_samples, posterior_draws, posterior_policy``).  Returns the rows of results.csv.
    """
    cfg = _settings(full, "vicsek", settings)
    system = sw.vicsek_system(cfg["num_agents"], neighbours=cfg["neighbours"])
    return _experiment(
        out, system, sw.vicsek_expert(system), cfg, seed, log, kind="vicsek", full=full
    )


def reproduce_swarm_ising(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Ising swarm IRL (paper Fig. 4): E_t / E_0 for t = 0…1000 for the five methods.

    Same outputs as :func:`reproduce_swarm_vicsek` (with ``full``, results.csv has rows at t = 0
    and 60 steps log-spaced up to 1000); ``settings`` take ``side`` instead of
    ``num_agents``.
    """
    cfg = _settings(full, "ising", settings)
    system = sw.ising_system(cfg["side"])
    return _experiment(
        out, system, sw.ising_expert(system), cfg, seed, log, kind="ising", full=full
    )


EXPERIMENTS = {
    "swarm-vicsek": reproduce_swarm_vicsek,
    "swarm-ising": reproduce_swarm_ising,
}
