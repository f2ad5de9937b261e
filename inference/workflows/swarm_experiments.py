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

Quick by default (a few minutes on two cores); ``full=True`` is the paper's 100 learning runs
× 100 Monte Carlo rollouts at the paper's sizes.  Deterministic given ``seed``.
"""

from __future__ import annotations

import html
import time
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import swarm as irl

from . import report
from .results import write_results

METHODS = ("expert", "irl_swarm", "irl_single", "handcrafted", "random")
DISCOUNT = 0.9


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
        }
    else:
        base = {
            "side": 100 if full else 50,
            "num_steps": 1000,
            "demo_steps": 50,
            "irl_iterations": 20 if full else 8,
            "q_iterations": 200,
            "learning_runs": 100 if full else 4,
            "rollouts": 100 if full else 8,
        }
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"unknown setting(s) {sorted(unknown)}; expected some of {sorted(base)}")
    base.update(overrides)
    return base


def _quantile_rows(method, curves):
    """``curves [R, T+1]`` -> one row per t: mean, 10 % and 90 % quantiles."""
    mean = curves.mean(0)
    q10, q90 = np.quantile(curves, [0.1, 0.9], axis=0)
    return [
        {
            "method": method,
            "t": t,
            "metric_mean": float(mean[t]),
            "metric_q10": float(q10[t]),
            "metric_q90": float(q90[t]),
        }
        for t in range(curves.shape[1])
    ]


def _learn(key, system, expert, cfg, log):
    """One learning run: demonstration, IRL (swarm and single), hand-crafted Q-learning."""
    k_demo, k_swarm, k_single, k_hand = jax.random.split(key, 4)
    demo = sw.simulate(k_demo, system, expert, cfg["demo_steps"], keep="observations")
    out = {}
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
    traj = sw.simulate_runs(key, system, policy, cfg["num_steps"], cfg["rollouts"])
    m = np.asarray(traj.metric_t, dtype=float)
    return m / m[:, :1] if normalise else m


def _run(system, expert, cfg, seed, log, normalise):
    key = jax.random.key(seed)
    curves = {m: [] for m in METHODS}
    runs, learned = [], []
    for r in range(cfg["learning_runs"]):
        t0 = time.perf_counter()
        key, k_learn, k_eval = jax.random.split(key, 3)
        res = _learn(k_learn, system, expert, cfg, log)
        learned.append(res)
        keys = jax.random.split(k_eval, 6)
        policies = {
            "expert": expert,
            "irl_swarm": res["irl_swarm"].best_policy,
            "irl_single": res["irl_single"].best_policy,
            "handcrafted": np.asarray(res["handcrafted"].policy),
            "random": sw.random_policy(system),
        }
        for k, m in zip(keys, METHODS, strict=False):
            curves[m].append(_metric_curves(k, system, policies[m], cfg, normalise))
        for est in ("irl_swarm", "irl_single"):
            ir = res[est]
            last = _metric_curves(keys[5], system, ir.policy, cfg, normalise)
            runs.append(
                {
                    "method": est,
                    "run": r,
                    "iterations": len(ir.margins),
                    "best_index": ir.best_index,
                    "final_margin": float(ir.margins[-1]),
                    "best_distance": float(ir.distances[ir.best_index]),
                    "metric_end_best": float(curves[est][-1][:, -1].mean()),
                    "metric_end_last": float(last[:, -1].mean()),
                }
            )
        log(f"learning run {r + 1}/{cfg['learning_runs']}: {time.perf_counter() - t0:.1f} s")
    curves = {m: np.concatenate(c, 0) for m, c in curves.items()}
    rows = [row for m in METHODS for row in _quantile_rows(m, curves[m])]
    return rows, curves, runs, learned


def _summary(curves, higher_is_better, tail):
    """Per method: the metric averaged over the last ``tail`` steps (mean and 10/90 %)."""
    out = []
    for m, c in curves.items():
        end = c[:, -tail:].mean(1)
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


def _curve_figure(curves, ylabel, title, logx=False):
    plt = report._pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for m, c in curves.items():
        t = np.arange(c.shape[1])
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
    plt = report._pyplot()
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
    plt = report._pyplot()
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
    plt = report._pyplot()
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
    rows, curves, runs, learned = _run(system, expert, cfg, seed, log, normalise=not vicsek)
    summary = _summary(curves, higher_is_better=vicsek, tail=100 if vicsek else 1)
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
    ]
    settings = ", ".join(f"{k} = {v}" for k, v in cfg.items())
    intro = (
        f"{settings}; γ = {DISCOUNT}. {html.escape(_ranking_text(summary, paper))} "
        "The first table summarises the end of the runs "
        + ("(ω averaged over the last 100 steps)" if vicsek else "(E_T / E_0)")
        + "; results.csv holds the curves (method, t, metric_mean, metric_q10, metric_q90); "
        "irl_runs.csv scores the best and the last IRL policy of each learning run."
    )
    title = "Swarm IRL: " + ("Vicsek" if vicsek else "Ising") + " (Šošić et al., AAMAS 2017)"
    _write(Path(out), title, full, rows, summary, runs, sections, intro)
    return rows


def _write(out, title, full, rows, summary, runs, sections, intro):
    """results.csv (curves), summary.csv, irl_runs.csv, figure.png, report.html; each file
    appears whole or not at all."""
    csvs = {"results.csv": rows, "summary.csv": summary, "irl_runs.csv": runs}
    write_results(
        out, title=title, full=full, table=summary, csvs=csvs, sections=sections, intro=intro
    )


def reproduce_swarm_vicsek(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Vicsek swarm IRL (paper Fig. 3): ω_t for t = 0…500 for the five methods.

    Writes ``results.csv`` (``method, t, metric_mean, metric_q10, metric_q90``),
    ``summary.csv`` (the ranking), ``irl_runs.csv``, ``figure.png`` and ``report.html`` to
    ``out``.  ``settings`` override the sizes (``num_agents, num_steps, demo_steps,
    irl_iterations, q_iterations, learning_runs, rollouts``).  Returns the rows of results.csv.
    """
    cfg = _settings(full, "vicsek", settings)
    system = sw.vicsek_system(cfg["num_agents"])
    return _experiment(
        out, system, sw.vicsek_expert(system), cfg, seed, log, kind="vicsek", full=full
    )


def reproduce_swarm_ising(out, *, full: bool = False, seed: int = 0, log=print, **settings):
    """Ising swarm IRL (paper Fig. 4): E_t / E_0 for t = 0…1000 for the five methods.

    Same outputs as :func:`reproduce_swarm_vicsek`; ``settings`` take ``side`` instead of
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
