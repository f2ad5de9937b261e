"""The Bayesian reward posterior of a swarm (beyond the paper): the ``bayesian_posterior`` row
of ``behaviorzoo reproduce swarm-<system>``.

Successor features ``ψ`` are estimated once per experiment under the expert's swarm
(``psi_runs`` runs of ``psi_steps`` steps in which :data:`PSI_EXPLORE` of the agents try random
actions, :func:`~behaviorzoo.inference.swarm.successor_features`), so the posteriors of all
learning runs share its estimation error (the model takes ψ as known).  Each learning run's
expert demonstration gives the action counts ``n(o, a)``, and NUTS (dense mass matrix, one
compiled program for independent chains) draws the reward weights ``w`` of
:func:`~behaviorzoo.models.swarm.swarm_reward_count_model` (Gaussian prior σ =
:data:`PRIOR_SCALE`, Boltzmann likelihood ``softmax_a(β wᵀψ(o, a))``, β = :data:`BETA`), its
potential summed stably in float32 (:func:`~behaviorzoo.models.swarm.count_log_joint`).  The
posterior predictive of a draw is the Boltzmann policy ``softmax_a(β wᵀψ(o, a))``
(``posterior_policy="q_learning"``: heterogeneous Q-learning on the drawn reward), rolled out
once per draw.  Rewards are compared after removing shift and scale
(:func:`normalised_reward`).

Each posterior is one resumable cell of the experiment's store (part ``"posterior"``): it
keeps per-weight summaries of the draws (:data:`DRAW_SUMMARIES`), the diagnostics and the
predictive curves, not the draws.  Nothing here depends on the system's kind: the system
describes its metric and observations itself.
"""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from numpyro.infer.hmc import hmc

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference import swarm as irl
from behaviorzoo.models import swarm as sm

from .. import report

__all__ = [
    "BETA",
    "DRAW_SUMMARIES",
    "POSTERIOR_POLICIES",
    "PRIOR_SCALE",
    "PSI_EXPLORE",
    "normalised_reward",
    "posterior_figure",
    "posterior_settings",
    "posterior_tables",
    "posterior_text",
    "reward_posterior",
]

#: rationality β and prior scale σ of the reward posterior (only β σ matters for its policy)
BETA = 1.0
PRIOR_SCALE = 1.0
#: fraction of agents trying random actions in the successor-feature run
PSI_EXPLORE = 0.1
#: how a posterior draw becomes a policy (``posterior_policy``)
POSTERIOR_POLICIES = ("boltzmann", "q_learning")


def posterior_settings(full: bool, rollouts: int) -> dict:
    """The reward posterior's settings, quick or ``full`` (``posterior_draws``: one predictive
    rollout per draw, as many as the paper rows' rollouts)."""
    return {
        "psi_steps": 200,
        "psi_runs": 10 if full else 1,
        "posterior_chains": 4,
        "posterior_warmup": 1000 if full else 500,
        "posterior_samples": 1000 if full else 500,
        "posterior_draws": rollouts,  # predictive rollouts per learning run, one per draw
        "posterior_policy": "boltzmann",
    }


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


def _predictive_policy(key, system, psi, w, cfg, discount):
    if cfg["posterior_policy"] == "boltzmann":
        return np.asarray(sm.reward_policy(psi, w, BETA), dtype=float)
    res = irl.heterogeneous_q_learning(
        key, system, w, discount=discount, num_iterations=cfg["q_iterations"]
    )
    return np.asarray(res.policy)


def _policy_curves(keys, system, policies, cfg, times):
    """One rollout of ``cfg["num_steps"]`` steps per ``(keys[j], policies[j])``: the reported
    metric curves ``[J, G]`` at the recorded steps ``times [G]`` (normalised by their start
    when the system's metric is).  Row j is what ``simulate_runs(keys[j], …, 1)`` gives (the
    same per-rollout key, ``split(keys[j], 1)[0]``), but the J rollouts run as one ``vmap``
    (:func:`~behaviorzoo.datasets.swarm.simulate_each`, policies with tables of one kind
    batched together)."""
    tables = [sw.policy_table(system, p) for p in policies]
    sub = [jax.random.split(k, 1)[0] for k in keys]
    curves = [None] * len(tables)
    groups = {}
    for j, t in enumerate(tables):
        groups.setdefault((t.shape, t.dtype), []).append(j)
    for idx in groups.values():
        traj = sw.simulate_each(
            [sub[j] for j in idx], system, [policies[j] for j in idx], cfg["num_steps"]
        )
        m = np.asarray(traj.metric_t, dtype=float)
        m = m / m[:, :1] if system.normalise_metric else m
        # C-ordered columns, as the paper rows' curves (their means round the same way)
        for row, j in zip(np.ascontiguousarray(m[:, times]), idx, strict=True):
            curves[j] = row
    return np.stack(curves)


def _posterior_cell(r, keys, system, psi, counts, cfg, times, discount):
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
        policies.append(_predictive_policy(k_pol, system, psi, flat[picks[j]], cfg, discount))
        sims.append(k_sim)
    curves = _policy_curves(sims, system, policies, cfg, times)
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


def reward_posterior(key, system, expert, learned, cfg, log, *, times, discount, cells=None):
    """The ``bayesian_posterior`` row: ψ once, one posterior per learning run's
    demonstration (``learned[r]["counts"]``, or its ``"demo"``), ``posterior_draws``
    predictive rollouts per posterior (module docstring), their curves at the recorded steps
    ``times``; each posterior one cell of ``cells`` (kept if it is there) when given.

    Args:
      key: the posterior's own key (ψ, the fits and the predictive rollouts split from it).
      system: the swarm system; expert: its expert's policy table ``[O]``.
      learned: one record per learning run, with its action ``"counts" [O, A]`` or its
        demonstration ``"demo"`` (a :class:`~behaviorzoo.datasets.swarm.SwarmTrajectory`).
      cfg: the experiment's settings (:func:`posterior_settings` and ``num_steps``,
        ``q_iterations``, ``cell_dtype``).
      log: receives one progress line per posterior.
      times: the recorded steps of the curves; discount: γ of ψ (and of Q-learning).
      cells: the experiment's cell store (``get(part, run)`` / ``put(part, run, arrays,
        seconds)``, part ``"posterior"``), or None.

    Returns a dict: ``psi``, ``psi_tried``, ``counts [R, O, A]``, ``summaries`` (per weight,
    :data:`DRAW_SUMMARIES`, ``[R, K]`` each), ``divergences [R]``, ``diagnostics`` (R-hat,
    bulk and tail ESS, ``[R, K]``) and ``curves [R · posterior_draws, G]``.
    """
    t0 = time.perf_counter()
    O, A = system.num_observations, system.num_actions
    k_psi, k_fit, k_pred = jax.random.split(key, 3)
    psi, psi_counts = irl.successor_features(
        k_psi,
        system,
        expert,
        discount=discount,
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
            arrays = _posterior_cell(r, keys, system, psi, counts[r], cfg, times, discount)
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


def posterior_tables(post, learned, cfg):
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


def posterior_text(post_runs, post, cfg):
    """One paragraph on the posteriors' diagnostics and their agreement with max margin."""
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


def posterior_figure(post, learned, curves, times, system):
    """The normalised reward of learning run 1 (posterior 90 % band and mean, max margin) over
    the observations, and the posterior-predictive metric curve beside the expert's and the
    random policy's."""
    plt = report.pyplot()
    fig, (ax_w, ax_m) = plt.subplots(1, 2, figsize=(13, 4.5))
    s = {name: v[0] for name, v in post["summaries"].items()}
    mm = normalised_reward(learned[0]["irl_swarm"].best_weights)
    x = np.asarray(system.observation_values())
    order = np.argsort(x)
    xlabel = system.observation_label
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
    logx = system.log_time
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
        ylabel=system.metric_label,
        title="posterior predictive (mean, 10/90 % band over draws)",
    )
    ax_m.legend(fontsize=8)
    return fig
