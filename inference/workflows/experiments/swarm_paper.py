"""The Part III experiments (Šošić et al., AAMAS 2017) on every registered swarm system:
``behaviorzoo reproduce swarm-<system>`` (``swarm-vicsek``, ``swarm-ising``, ...).

Contract.  Each run compares the paper's five policies on one system -- the expert, max-margin
IRL with the swarm and with the single-agent feature-expectation estimator (the *best* policy
of each learning run), Q-learning on the system's hand-crafted reward and the uniform random
policy -- with three rows of ours (:data:`OUR_METHODS`: Q-learning on the system's
``signal_reward``, a hand-crafted reward with a learning signal, and Abbeel & Ng's mixture
policy of each IRL run) and the reward posterior's predictive (:mod:`.swarm_posterior`).
Every learning run draws its own expert demonstration, learns, and its policies are rolled out
in fresh Monte Carlo runs; ``results.csv`` holds, per method and recorded step
(:func:`record_times`), the mean and the 10/90 % quantiles of the system's reported metric over
all (learning run, rollout) pairs, ``summary.csv`` the ranking at the end of the runs (the
system's ``end_window``), ``irl_runs.csv`` the best and the last IRL policy of each learning
run, ``irl_iterations.csv`` every IRL iteration, ``irl_policy_step.csv`` how many policy
updates were near-optimal for their own reward, and ``irl_paired.csv`` the returned policies
(mixture, best, last) against iteration 0's, paired over learning runs (these three, and the
figures of the loop, :mod:`.swarm_learning`).

Learning settings (the entry's, else :data:`LEARNING_DEFAULTS`, the paper's one-shot loop):
``q_iterations``, ``q_learning_rate`` (α₀) and ``q_episode_length`` for every Q-learning run,
``warm_start`` and ``mu_rollouts`` for :func:`~behaviorzoo.inference.swarm_irl.swarm_irl`.

The system comes from the registry ``behaviorzoo.datasets.swarm.SYSTEMS``: its entry gives
the default sizes (quick, or the paper's with ``full=True``), the system itself its expert,
its hand-crafted reward, how its metric is reported and its figure labels; nothing here asks
which system it runs.  Deterministic given ``seed``: learning run r uses the keys of
:func:`_learn_keys`, the posterior ``fold_in(seed_key(seed), 1)``.

Resumable: each learning run and each posterior is one cell of ``<out>/cells.csv`` (key
``part, run``) with its arrays in ``<out>/cells/`` (:class:`_Cells`), named by a hash of the
settings (the simulator's version included), so a stopped and resumed run writes the files of
a straight run and every output is computed from the cells alone.  ``cell_dtype`` is the
precision of the stored metric curves (float64 quick, float32 full); every statistic is
computed in float64 from them.
"""

from __future__ import annotations

import html
import time
from functools import partial
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import swarm as irl
from behaviorzoo.inference.keys import MAX_SEED, seed_key
from behaviorzoo.inference.swarm_irl import IRLResult, mixture_draws, swarm_irl

from .. import plots, report
from ..results import ArrayCellStore, write_results
from .swarm_learning import (
    ESTIMATORS,
    iteration_rows,
    learning_text,
    margin_figure,
    paired_rows,
    policy_step_rows,
    reward_figure,
)
from .swarm_posterior import (
    POSTERIOR_POLICIES,
    posterior_figure,
    posterior_settings,
    posterior_tables,
    posterior_text,
    reward_posterior,
)

__all__ = [
    "CELL_DTYPES",
    "DISCOUNT",
    "METHODS",
    "PAPER_METHODS",
    "curve_figure",
    "record_times",
    "registered_experiments",
    "reproduce_swarm",
    "reproduce_swarm_ising",
    "reproduce_swarm_vicsek",
    "snapshot_figure",
]

#: the paper's five rows: a policy each, learned per learning run
PAPER_METHODS = ("expert", "irl_swarm", "irl_single", "handcrafted", "random")
#: rows that are ours: Q-learning on the system's ``signal_reward`` (a hand-crafted reward
#: with a learning signal) and Abbeel & Ng's mixture policy of each IRL run
OUR_METHODS = ("handcrafted_signal", "irl_swarm_mixture", "irl_single_mixture")
#: every row of results.csv
METHODS = (*PAPER_METHODS, *OUR_METHODS, "bayesian_posterior")
#: the learning settings a system's entry may leave out, and their defaults (the paper's
#: one-shot loop)
LEARNING_DEFAULTS = {
    "q_learning_rate": 1.0,
    "q_episode_length": None,
    "warm_start": False,
    "mu_rollouts": 1,
}
#: γ of the feature expectations, of Q-learning and of the posterior's successor features
DISCOUNT = 0.9
#: precisions a cell may store its metric curves in (``cell_dtype``)
CELL_DTYPES = ("float64", "float32", "float16")


def _settings(entry, full, overrides):
    """The experiment's settings: the system's sizes (``entry.settings(full)``), the reward
    posterior's, the cell format, the overrides, and the simulator's version (not a setting:
    an override of it raises)."""
    base = entry.settings(full)
    for k, v in LEARNING_DEFAULTS.items():
        base.setdefault(k, v)
    base.update(posterior_settings(full, base["rollouts"]))
    base["cell_dtype"] = "float32" if full else "float64"
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"unknown setting(s) {sorted(unknown)}; expected some of {sorted(base)}")
    base.update(overrides)
    # the simulator's version, in the cells' settings text: cells computed by another
    # version (another random stream and rounding) are never read
    base.update(entry.version)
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


def _q_settings(cfg):
    """The keywords of every Q-learning run of the experiment (IRL's policy steps and the
    hand-crafted baselines alike)."""
    return {
        "num_iterations": cfg["q_iterations"],
        "initial_learning_rate": cfg["q_learning_rate"],
        "episode_length": cfg["q_episode_length"],
    }


def _learn(key, system, expert, cfg, log):
    """One learning run: demonstration, IRL (swarm and single), Q-learning on the
    hand-crafted rewards (the paper's and the one with a signal)."""
    k_demo, k_swarm, k_single, k_hand = jax.random.split(key, 4)
    demo = sw.simulate(k_demo, system, expert, cfg["demo_steps"], keep="observations")
    out = {"demo": demo}
    qkw = _q_settings(cfg)
    for name, k, est in (("irl_swarm", k_swarm, "swarm"), ("irl_single", k_single, "single")):
        out[name] = swarm_irl(
            k,
            system,
            demo.observations,
            discount=DISCOUNT,
            num_iterations=cfg["irl_iterations"],
            estimator=est,
            q_learning=qkw,
            warm_start=cfg["warm_start"],
            num_rollouts=cfg["mu_rollouts"],
        )
    out["handcrafted"] = irl.heterogeneous_q_learning(
        k_hand, system, system.handcrafted_reward(), discount=DISCOUNT, **qkw
    )
    out["handcrafted_signal"] = irl.heterogeneous_q_learning(
        jax.random.fold_in(k_hand, 1), system, system.signal_reward(), discount=DISCOUNT, **qkw
    )
    return out


def _metric_curves(key, system, policy, cfg):
    """``rollouts`` Monte Carlo runs of ``policy``: the reported metric ``[rollouts, G]`` at
    the recorded steps (:func:`record_times`; normalised by its t = 0 value first when the
    system's metric is)."""
    traj = sw.simulate_runs(key, system, policy, cfg["num_steps"], cfg["rollouts"])
    m = np.asarray(traj.metric_t, dtype=float)
    m = m / m[:, :1] if system.normalise_metric else m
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
    key = seed_key(seed)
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
               "mus", "weights_t", "margins", "distances", "policies", "mixture_weights",
               "scores", "score_se")  # fmt: skip


def _end_values(curves, system, cfg):
    """The end of each run of ``curves [R, G]``: the mean over its recorded steps of the last
    ``end_window`` steps (as summary.csv), ``[R]``."""
    times = record_times(cfg["record_times"], cfg["num_steps"])
    return curves[:, _tail_start(times, system.end_window) :].mean(1)


def _learning_cell(run, system, expert, cfg, seed):
    """One learning run (:func:`_learn`) and its Monte Carlo evaluation, as the arrays of its
    cell: the metric curves ``[rollouts, G]`` of the paper's rows and of ours at the recorded
    steps (:func:`record_times`), stored as ``cell_dtype``, the IRL iteration log of both
    estimators (every :class:`~behaviorzoo.inference.swarm_irl.IRLResult` field, as computed),
    the end metric of *every* iteration's policy ``[J, rollouts]`` (all rolled out with the
    same keys, so they are paired), the rollouts' draws of the mixture policy, the
    hand-crafted policies and the demonstration's action counts (the data of the reward
    posterior).

    Keys: ``split(k_eval, 8)``; the paper's rows use the first five (in
    :data:`PAPER_METHODS` order), every iteration's policy the sixth, the signal baseline the
    seventh, the mixture draws the eighth.  The mixture's rollout r runs ``π_{j_r}`` with the
    sixth key's rollout r (``j_r ~ λ``), so it is paired with the iteration policies."""
    k_learn, k_eval = _learn_keys(seed, run)
    res = _learn(k_learn, system, expert, cfg, None)
    keys = jax.random.split(k_eval, 8)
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
        "handcrafted_signal_policy": np.asarray(res["handcrafted_signal"].policy),
    }
    for k, m in zip(keys, PAPER_METHODS, strict=False):
        curves = _metric_curves(k, system, policies[m], cfg)
        arrays[f"curves_{m}"] = curves.astype(cfg["cell_dtype"])
    arrays["curves_handcrafted_signal"] = _metric_curves(
        keys[6], system, arrays["handcrafted_signal_policy"], cfg
    ).astype(cfg["cell_dtype"])
    for i, est in enumerate(ESTIMATORS):
        ir = res[est]
        each = np.stack([_metric_curves(keys[5], system, p, cfg) for p in ir.policies])
        draws = mixture_draws(jax.random.fold_in(keys[7], i), ir.mixture_weights, cfg["rollouts"])
        mixture = each[draws, np.arange(cfg["rollouts"])]
        arrays[f"curves_{est}_mixture"] = mixture.astype(cfg["cell_dtype"])
        arrays[f"{est}_mixture_draws"] = draws
        arrays[f"{est}_iteration_end"] = np.stack([_end_values(c, system, cfg) for c in each])
        arrays[f"{est}_metric_end_last"] = np.float64(each[-1][:, -1].mean())
        for field in _IRL_FIELDS:
            arrays[f"{est}_{field}"] = np.asarray(getattr(ir, field))
    return arrays


def _unpack_learning(arrays, system, cfg):
    """A learning cell's arrays -> the record the tables and figures read."""
    out = {"counts": arrays["counts"], "curves": {}, "runs": [], "iterations": {}}
    for m in (*PAPER_METHODS, *OUR_METHODS):  # the statistics in float64, whatever the cell stores
        out["curves"][m] = np.ascontiguousarray(arrays[f"curves_{m}"], dtype=float)
    for est in ESTIMATORS:
        fields = {f: arrays[f"{est}_{f}"] for f in _IRL_FIELDS}
        fields["best_index"] = int(fields["best_index"])
        ir = IRLResult(**fields)
        out[est] = ir
        end = np.asarray(arrays[f"{est}_iteration_end"], dtype=float)  # [J, rollouts]
        draws = np.asarray(arrays[f"{est}_mixture_draws"])
        ends = {
            "it0": end[0],
            "best": end[ir.best_index],
            "last": end[-1],
            "mixture": end[draws, np.arange(end.shape[1])],
        }
        out["iterations"][est] = {"end": end, "ends": ends}
        out["runs"].append(
            {
                "method": est,
                "iterations": len(ir.margins),
                "best_index": ir.best_index,
                "final_margin": float(ir.margins[-1]),
                "best_distance": float(ir.distances[ir.best_index]),
                "metric_end_best": float(out["curves"][est][:, -1].mean()),
                "metric_end_last": float(arrays[f"{est}_metric_end_last"]),
                "heldout_end_it0": float(ends["it0"].mean()),
                "heldout_end_best": float(ends["best"].mean()),
                "heldout_end_last": float(ends["last"].mean()),
                "heldout_end_mixture": float(ends["mixture"].mean()),
                "mixture_support": int(np.sum(ir.mixture_weights > 1e-9)),
            }
        )
    return out


def _run(system, expert, cfg, seed, log, cells):
    """Every learning run, each one cell of ``cells`` (kept if it is there)."""
    R = cfg["learning_runs"]
    learned, runs = [], []
    for r in range(R):
        arrays = cells.get("learn", r)
        if arrays is None:
            t0 = time.perf_counter()
            arrays = _learning_cell(r, system, expert, cfg, seed)
            seconds = time.perf_counter() - t0
            cells.put("learn", r, arrays, seconds)
            log(f"learning run {r + 1}/{R}: {seconds:.1f} s")
        else:
            log(f"learning run {r + 1}/{R}: kept from cells.csv")
        res = _unpack_learning(arrays, system, cfg)
        learned.append(res)
        runs += [{"method": row["method"], "run": r, **row} for row in res["runs"]]
    curves = {
        m: np.concatenate([res["curves"][m] for res in learned], 0)
        for m in (*PAPER_METHODS, *OUR_METHODS)
    }
    return curves, runs, learned


# --------------------------------------------------------------------------- reward posterior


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


def curve_figure(curves, ylabel, title, logx=False, times=None):
    """Mean and 10/90 % band of each ``curves[m] [R, G]`` over the steps ``times [G]``
    (default every step from 0), against ``t + 1`` on a log axis with ``logx``
    (:func:`behaviorzoo.plots.plot_order_parameter`)."""
    ax = plots.plot_order_parameter(
        dict(curves), times=times, logx=logx, ylabel=ylabel, title=title
    )
    return ax.figure


def swarm_animation(system, policy, key, num_steps: int, max_frames: int = 60) -> bytes:
    """A GIF of one rollout of ``policy`` from ``system.init(key)`` over ``num_steps``
    (:func:`behaviorzoo.plots.animate_swarm`, at most ``max_frames`` frames); b"" for a
    system whose states the plot cannot draw."""
    import tempfile

    traj = sw.simulate(key, system, policy, num_steps)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = plots.animate_swarm(
                traj,
                Path(tmp) / "swarm.gif",
                box=getattr(system, "box", None),
                fps=8,
                every=max(1, num_steps // max_frames),
            )
        except ValueError:
            return b""
        return path.read_bytes()


def snapshot_figure(system, policies, key, times):
    """Snapshots of one start state ``system.init(key)`` under each of ``policies`` (name ->
    table; a row each) at the steps ``times`` (a column each), drawn by the system's
    ``draw_state``."""
    plt = report.pyplot()
    fig, axes = plt.subplots(
        len(policies), len(times), figsize=(2.6 * len(times), 2.6 * len(policies)), squeeze=False
    )
    initial = system.init(key)
    for row, (name, policy) in enumerate(policies.items()):
        traj = sw.simulate(key, system, policy, max(times), initial=initial)
        for col, t in enumerate(times):
            ax = axes[row, col]
            system.draw_state(ax, jax.tree.map(lambda x, t=t: x[t], traj.states))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name}, t = {t}", fontsize=8)
    return fig


def _ranking_text(summary, ranking):
    ours = " > ".join(r["method"] for r in summary)
    paper = f"The paper's: {ranking}." if ranking else "No published ranking to compare with."
    return f"Measured ranking (metric at the end): {ours}. {paper}"


def _end_text(system, times, first_tail):
    """How the first table's "end" of a run is computed, in words."""
    w = system.end_window
    if w == 1:
        return f"({system.metric_label} at t = T)"
    return (
        f"({system.metric_label} averaged over the last {w} steps, the "
        f"{len(times) - first_tail} recorded t with T − {w} < t ≤ T)"
    )


def _experiment(out, name, entry, system, cfg, seed, log, *, full):
    expert = system.expert_policy()
    cells = _Cells(out, f"swarm-{name}", cfg, seed)
    curves, runs, learned = _run(system, expert, cfg, seed, log, cells)
    times = record_times(cfg["record_times"], cfg["num_steps"])
    # its own key stream: the paper's rows stay those of the same seed without the posterior
    post = reward_posterior(
        jax.random.fold_in(seed_key(seed), 1),
        system,
        expert,
        learned,
        cfg,
        log,
        times=times,
        discount=DISCOUNT,
        cells=cells,
    )
    curves["bayesian_posterior"] = post["curves"]
    rows = [row for m in METHODS for row in _quantile_rows(m, curves[m], times)]
    post_rows, post_runs = posterior_tables(post, learned, cfg)
    log(posterior_text(post_runs, post, cfg))
    tail = system.end_window
    summary = _summary(curves, higher_is_better=system.higher_is_better, tail=tail, times=times)
    first_tail = _tail_start(times, tail)
    ranking = _ranking_text(summary, entry.ranking)
    log(ranking)
    iterations = iteration_rows(learned, system)
    step_rows = policy_step_rows(iterations)
    paired = paired_rows(learned, system.higher_is_better)
    loop_text = learning_text(step_rows, paired, system)
    log(loop_text)
    best = learned[0]["irl_swarm"].best_policy
    snap_times = tuple(t for t in system.snapshot_times if t <= cfg["num_steps"])
    # the snapshots' start: the key of seed + 1 (wrapping at 2**64, the seeds' range)
    snap_key = seed_key((seed + 1) % (MAX_SEED + 1))
    log_time = ", log time" if system.log_time else ""
    sections = [
        (
            f"{system.metric_caption} (mean, 10/90 % band){log_time}",
            curve_figure(
                curves, system.metric_label, system.title, logx=system.log_time, times=times
            ),
        ),
        (
            "learned rewards: the start w₀, the best policy's reward and the final weights "
            "(means over learning runs, 10–90 % bands)",
            reward_figure(learned, system),
        ),
        (
            "snapshots from one start: expert vs IRL (swarm estimator)",
            snapshot_figure(system, {"expert": expert, "irl_swarm": best}, snap_key, snap_times),
        ),
        ("IRL iterations: feature distance of each iteration's policy", margin_figure(learned)),
        (
            "Bayesian reward posterior: the normalised reward (90 % band) with the max-margin "
            f"reward, and the posterior-predictive {system.metric_caption} beside the expert's",
            posterior_figure(post, learned, curves, times, system),
        ),
    ]
    gif = swarm_animation(system, expert, snap_key, max(snap_times))
    animations = [(f"the expert swarm from the snapshots' start, t = 0…{max(snap_times)}", gif)]
    intro = (
        f"γ = {DISCOUNT}. {html.escape(ranking)} "
        "The first table summarises the end of the runs "
        + html.escape(_end_text(system, times, first_tail))
        + f"; results.csv holds the curves (method, t, metric_mean, metric_q10, metric_q90) "
        f"at the {len(times)} recorded steps (record_times = {cfg['record_times']}); "
        "irl_runs.csv scores the best and the last IRL policy of each learning run, "
        "irl_iterations.csv every iteration, irl_policy_step.csv the policy steps, "
        "irl_paired.csv the returned policies against iteration 0. "
        + html.escape(loop_text)
        + " "
        + html.escape(posterior_text(post_runs, post, cfg))
    )
    csvs = {
        "results.csv": rows,
        "summary.csv": summary,
        "irl_runs.csv": runs,
        "irl_iterations.csv": iterations,
        "irl_policy_step.csv": step_rows,
        "irl_paired.csv": paired,
        "posterior.csv": post_rows,
        "posterior_runs.csv": post_runs,
    }
    write_results(
        Path(out),
        title=f"Swarm IRL: {system.title} ({entry.reference})",
        full=full,
        table=summary,
        csvs=csvs,
        sections=sections,
        intro=intro,
        settings={"system": system.title, **{k: str(v) for k, v in cfg.items()}, "seed": seed},
        animations=[a for a in animations if a[1]],
    )
    return rows


def _entry(name):
    if name not in sw.SYSTEMS:
        raise ValueError(f"system: expected one of {sorted(sw.SYSTEMS)}, got {name!r}")
    return sw.SYSTEMS[name]


def reproduce_swarm(system: str, out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Swarm IRL on the registered system ``system`` (``behaviorzoo reproduce
    swarm-<system>``; paper Fig. 3 for ``"vicsek"``, Fig. 4 for ``"ising"``): the metric
    curves of the expert, max-margin IRL with the swarm and the single-agent estimator,
    Q-learning on the hand-crafted reward, the random policy and the reward posterior's
    predictive.

    Writes ``results.csv`` (``method, t, metric_mean, metric_q10, metric_q90``; a row per
    recorded t, :func:`record_times`), ``summary.csv`` (the ranking), ``irl_runs.csv``,
    ``irl_iterations.csv``, ``irl_policy_step.csv``, ``irl_paired.csv``,
    ``posterior.csv``, ``posterior_runs.csv``, ``cells.csv`` and ``cells/``, ``figure.png``
    and ``report.html`` to ``out``.  ``settings`` override the system's default sizes (its
    entry's ``settings``, e.g. ``num_agents, num_steps, demo_steps, irl_iterations,
    q_iterations, q_learning_rate, q_episode_length, warm_start, mu_rollouts, learning_runs,
    rollouts``), the cell format (``record_times, cell_dtype``)
    and the reward posterior's (``psi_steps, psi_runs, posterior_chains, posterior_warmup,
    posterior_samples, posterior_draws, posterior_policy``).  Returns the rows of results.csv.
    """
    entry = _entry(system)
    cfg = _settings(entry, full, settings)
    swarm = sw.check_system(entry.build(cfg), described=True)
    return _experiment(out, system, entry, swarm, cfg, seed, log, full=full)


def reproduce_swarm_vicsek(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Vicsek swarm IRL (paper Fig. 3): ω_t for t = 0…500 for the five methods and the reward
    posterior; :func:`reproduce_swarm` on ``"vicsek"`` (with ``full``, results.csv has a row
    every 10th step)."""
    return reproduce_swarm("vicsek", out, full=full, seed=seed, log=log, **settings)


def reproduce_swarm_ising(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Ising swarm IRL (paper Fig. 4): E_t / E_0 for t = 0…1000; :func:`reproduce_swarm` on
    ``"ising"`` (``settings`` take ``side`` instead of ``num_agents``; with ``full``,
    results.csv has rows at t = 0 and 60 steps log-spaced up to 1000)."""
    return reproduce_swarm("ising", out, full=full, seed=seed, log=log, **settings)


def registered_experiments() -> dict[str, dict]:
    """The experiment of every registered swarm system (``behaviorzoo.datasets.swarm.SYSTEMS``):
    ``{"swarm-<name>": {"run", "source", "summary", "quick_minutes", "full_hours"}}``, the
    fields of an :class:`~behaviorzoo.inference.workflows.experiments.Experiment`."""
    return {
        f"swarm-{name}": {
            "run": partial(reproduce_swarm, name),
            "source": entry.source,
            "summary": entry.summary,
            "quick_minutes": entry.quick_minutes,
            "full_hours": entry.full_hours,
        }
        for name, entry in sw.SYSTEMS.items()
    }
