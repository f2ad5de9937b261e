# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Part III: inverse reinforcement learning in a swarm (Vicsek)
#
# **Run time:** about 4 min (217 s measured) at the default size on a 2-core CPU machine shared with
# other jobs; 2 min with `BEHAVIORZOO_TOY=1` (the size the tests run).
#
# Šošić, KhudaBukhsh, Zoubir & Koeppl (AAMAS 2017) learn *one* reward shared by all agents of
# a swarm from a demonstration of the whole swarm.  This notebook runs their Vicsek experiment
# end to end at a small size, then goes beyond the paper with a Bayesian posterior over the
# reward.  `BEHAVIORZOO_TOY=1` shrinks every size (the tests run the notebook that way);
# without it the swarm has the paper's N = 200 agents.
#
# ## The swarMDP
#
# **The paper's model.** An agent *prototype* `(S, O, A, R, π)`: local states, local
# observations, local actions, a reward on the local observation `R: O → ℝ` and a reactive
# policy `π: O → A`.  A *swarm* `(N, prototype, T, ξ)` puts N copies of the prototype in one
# world: a global transition model `T` on the joint state and an observation model `ξ` that
# gives agent n only `o_n = ξ_n(s)`, a function of its neighbourhood.  All agents share `R` and
# `π`, so the swarm is homogeneous (permuting agents permutes observations and transitions the
# same way); from a permutation-invariant start every agent has the same local value `V(o | π)`,
# and an optimal swarm policy is a symmetric Nash equilibrium.
#
# The IRL meta-loop (Abbeel & Ng's max-margin method, made swarm-aware) repeats three steps:
#
# 1. **policy update** — the optimal homogeneous policy for the current reward `R = wᵀφ`, by
#    *heterogeneous Q-learning*: one shared table `Q(o, a)`; a persistent set of explorers
#    (50 % of N at first, shrinking quadratically to none over 200 steps) acts at random among
#    greedy neighbours, and all N transitions of a step update `Q` one after another;
# 2. **value estimation** — feature expectations of one simulated run averaged over *all*
#    agents, `μ̂ = (1/N) Σ_n Σ_t γ^t φ(o_{n,t})` (the single-agent estimator uses one agent);
# 3. **reward update** — `w = argmax_{‖w‖≤1} min_j wᵀ(μ_E − μ_j)`.
#
# **Vicsek.** N agents on the unit torus, speed 0.1, neighbourhood radius 0.1 (the agent
# included).  The observation is the misalignment between the neighbourhood's mean heading and
# one's own, in 36 bins of 10°; the 13 actions turn by −60°, −50°, …, +60°, followed by
# N(0, (10°)²) heading noise.  The metric is the order parameter `ω_t = ‖Σ_n v_n‖ / (N v)`.
#
# **What is ours.** (a) The expert is the binned alignment rule (the turn nearest the observed
# misalignment, clipped to ±60°), which differs from the continuous Vicsek rule by at most
# half a bin.  (b) The max-margin step is solved exactly as the minimum-norm point of the convex
# hull of the `μ_E − μ_j` (Wolfe's algorithm; equivalent to the paper's cone program by the
# minimax theorem).  (c) The loop stops when the margin stops shrinking (`patience`) and keeps
# the policy with the smallest `‖μ_E − μ_j‖`.  (d) The Bayesian reward posterior at the end is
# not in the paper.  (e) At toy size we keep the paper's *density* (about 6 agents per
# neighbourhood) with fewer agents in a smaller torus of side `√(N/200)`.

# %%
import os
import time
from pathlib import Path

import numpyro

numpyro.set_host_device_count(2)  # two CPU devices: the two NUTS chains run side by side

import arviz as az  # noqa: E402
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpyro.infer import MCMC, NUTS  # noqa: E402

from behaviorzoo import plots  # noqa: E402
from behaviorzoo.datasets import swarm as sw  # noqa: E402
from behaviorzoo.inference import swarm as irl  # noqa: E402
from behaviorzoo.inference.swarm_irl import swarm_irl  # noqa: E402
from behaviorzoo.inference.workflows import report  # noqa: E402
from behaviorzoo.models import swarm as sm  # noqa: E402

TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = Path(os.environ.get("BEHAVIORZOO_OUT", "out/swarm_irl"))
OUT.mkdir(parents=True, exist_ok=True)
START = time.perf_counter()
GAMMA = 0.9
if TOY:
    N, DEMO_STEPS, EVAL_STEPS, ROLLOUTS = 50, 40, 150, 8
    IRL_ITERATIONS, Q_ITERATIONS, NUM_DRAWS, NUM_PAIRS = 6, 200, 200, 400
else:
    N, DEMO_STEPS, EVAL_STEPS, ROLLOUTS = 200, 50, 500, 50
    IRL_ITERATIONS, Q_ITERATIONS, NUM_DRAWS, NUM_PAIRS = 12, 200, 1000, 2000
system = sw.vicsek_system(N, box=(N / 200) ** 0.5)  # the paper's density; box 1 at N = 200
expert = sw.vicsek_expert(system)  # [36] action per misalignment bin
random = sw.random_policy(system)  # [36, 13] uniform
print(system)
figures = {}  # caption -> figure, for the report

# %% [markdown]
# ## The expert and a random swarm
#
# From uniform random headings `ω(0) ≈ √π / (2√N)`.  The aligning expert orders the swarm
# within a few dozen steps; the random policy stays disordered.

# %%
key = jax.random.key(0)
key, k_expert, k_random = jax.random.split(key, 3)
curves = {
    "expert": np.asarray(sw.simulate_runs(k_expert, system, expert, EVAL_STEPS, ROLLOUTS).metric_t),
    "random": np.asarray(sw.simulate_runs(k_random, system, random, EVAL_STEPS, ROLLOUTS).metric_t),
}
print(f"ω(0) = {curves['expert'][:, 0].mean():.3f} (theory {np.sqrt(np.pi / (4 * N)):.3f})")
ax = plots.plot_order_parameter(
    curves, ylabel="order parameter ω_t", title=f"Vicsek, N = {N}: expert vs random"
)
figures["order parameter of the expert and of the random policy (mean, 10/90 % band)"] = ax.figure

# %% [markdown]
# The printed ω(0) is the order parameter at the start, averaged over the rollouts, beside
# its expectation for N independent uniform headings; ω is between 0 (headings cancel) and 1
# (all agents move in the same direction).

# %% [markdown]
# ## Swarm IRL: swarm vs single-agent estimator
#
# One expert demonstration (`DEMO_STEPS` steps of all N agents) gives `μ_E`; the loop starts
# from `w₀ = μ_E / ‖μ_E‖`.  The same demonstration is used with both estimators.  We also train
# the paper's hand-crafted baseline: Q-learning on a reward that is positive only in the 0° bin.

# %%
key, k_demo, k_swarm, k_single, k_hand = jax.random.split(key, 5)
demo = sw.simulate(k_demo, system, expert, DEMO_STEPS, keep="observations")
learned = {}
for name, k, estimator in (("irl_swarm", k_swarm, "swarm"), ("irl_single", k_single, "single")):
    learned[name] = swarm_irl(
        k,
        system,
        demo.observations,
        discount=GAMMA,
        num_iterations=IRL_ITERATIONS,
        estimator=estimator,
        patience=3,
        q_learning={"num_iterations": Q_ITERATIONS},
        log=print,
    )
hand_reward = system.handcrafted_reward()  # 1 in the 0° bin, 0 elsewhere
hand = irl.heterogeneous_q_learning(
    k_hand, system, hand_reward, discount=GAMMA, num_iterations=Q_ITERATIONS
)
for name, res in learned.items():
    rel = res.distances / np.linalg.norm(res.expert_mu)
    print(f"{name}: ‖μ_E − μ_j‖/‖μ_E‖ per iteration {np.round(rel, 3)}, best j = {res.best_index}")

# %% [markdown]
# ### What each iteration's policy does
#
# The feature distance `‖μ_E − μ_j‖ / ‖μ_E‖` of every iteration's policy and its order
# parameter in a few short rollouts.  The start `w₀ = μ_E / ‖μ_E‖` is already a reward that
# favours the small misalignments the expert sees, so iteration 0 usually flocks; the
# max-margin updates after it put negative weight on the bins the previous policies visited
# too often, and a single (one-shot) Q-learning run on such a reward can fail to flock.  This is
# why the loop returns the *best* policy (smallest distance), not the last one.

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
for i, (name, res) in enumerate(learned.items()):
    key, k = jax.random.split(key)
    omega_j = [
        float(
            np.asarray(sw.simulate_runs(kj, system, p, EVAL_STEPS, ROLLOUTS).metric_t)[
                :, -20:
            ].mean()
        )
        for kj, p in zip(jax.random.split(k, len(res.policies)), res.policies, strict=True)
    ]
    j = np.arange(len(res.distances))
    axes[0].plot(j, res.distances / np.linalg.norm(res.expert_mu), "o-", color=f"C{i}", label=name)
    axes[1].plot(j, omega_j, "o-", color=f"C{i}", label=name)
    print(f"{name}: ω of each iteration's policy {np.round(omega_j, 3)}")
axes[0].set(xlabel="IRL iteration j", ylabel="‖μ_E − μ_j‖ / ‖μ_E‖")
axes[1].set(xlabel="IRL iteration j", ylabel="ω, last 20 steps", ylim=(0, 1.02))
axes[0].legend(fontsize=8)
figures["IRL iterations: feature distance and order parameter of each iteration's policy"] = fig

# %% [markdown]
# ## The learned reward over the 36 misalignment bins
#
# The reward each estimator's best policy was trained on.  The paper's learned reward peaks
# sharply at 0° misalignment.

# %%
deg = np.arange(system.num_observations) * 10
deg = np.where(deg > 180, deg - 360, deg)  # misalignment in (−180°, 180°]
order = np.argsort(deg)
fig, ax = plt.subplots(figsize=(8, 3.8))
for i, (name, res) in enumerate(learned.items()):
    ax.plot(deg[order], res.best_weights[order], "o-", ms=3, color=f"C{i}", label=name)
ax.axhline(0, color="k", lw=0.5)
ax.set(xlabel="misalignment o (degrees)", ylabel="learned reward R(o) = w_o")
ax.legend(fontsize=8)
figures["learned reward w (best policy of each estimator) over the misalignment"] = fig
print(
    "swarm estimator, reward at −20°…+20°:",
    np.round(learned["irl_swarm"].best_weights[[34, 35, 0, 1, 2]], 3),
)

# %% [markdown]
# ## Does the learned policy flock?
#
# Fresh Monte Carlo rollouts of each policy from random starts.  The paper's ranking is
# expert ≳ IRL-swarm ≫ IRL-single ≫ hand-crafted > random.

# %%
policies = {
    "irl_swarm": learned["irl_swarm"].best_policy,
    "irl_single": learned["irl_single"].best_policy,
    "handcrafted": np.asarray(hand.policy),
}
for name, policy in policies.items():
    key, k = jax.random.split(key)
    curves[name] = np.asarray(sw.simulate_runs(k, system, policy, EVAL_STEPS, ROLLOUTS).metric_t)

# %% [markdown]
# ## Beyond the paper: a Bayesian posterior over the reward
#
# Successor features `ψ(o, a)` estimated once under the expert's swarm (a few agents try random
# actions among expert neighbours) make the action values linear in the weights,
# `Q_w(o, a) = wᵀψ(o, a)`.  With a Gaussian prior on `w` and Boltzmann expert actions,
# `p(a | o, w) ∝ exp(β wᵀψ(o, a))`, NUTS samples the posterior over `w` given the observed
# (observation, action) pairs of the demonstration.  Only action *contrasts* of `Q` enter the
# likelihood, so adding a constant to `w` is not identified; we compare *directions*: each
# draw and the max-margin solution are centred and scaled to unit norm.

# %%
key, k_psi, k_pairs, k_mcmc = jax.random.split(key, 4)
psi, counts = irl.successor_features(
    k_psi, system, expert, discount=GAMMA, num_steps=DEMO_STEPS * 4, explore_fraction=0.2
)
obs_all = np.asarray(demo.observations[:-1]).ravel()
act_all = np.asarray(demo.actions).ravel()
pick = np.asarray(jax.random.choice(k_pairs, obs_all.size, (NUM_PAIRS,), replace=False))
mcmc = MCMC(
    NUTS(sm.swarm_reward_model),
    num_warmup=NUM_DRAWS,
    num_samples=NUM_DRAWS,
    num_chains=2,
    chain_method="parallel" if jax.local_device_count() >= 2 else "sequential",
    progress_bar=True,
)
mcmc.run(k_mcmc, psi, obs_all[pick], act_all[pick], beta=1.0)
idata = az.from_numpyro(mcmc)  # posterior, sample_stats, log_likelihood (one term per pair)
max_rhat = float(az.rhat(idata, var_names=["w"])["w"].max())
min_ess = float(az.ess(idata, var_names=["w"])["w"].min())
print(f"over the 36 weights: max R-hat {max_rhat:.3f}, min bulk ESS {min_ess:.0f}")
near_zero = {"w_dim_0": [34, 35, 0, 1, 2]}  # the bins −20°, −10°, 0°, +10°, +20°
print(az.summary(idata, var_names=["w"], coords=near_zero, round_to=3).to_string())
draws = np.asarray(mcmc.get_samples()["w"])  # [S, 36]


def direction(w):
    """Centre (the unidentified constant) and scale to unit norm, over the last axis."""
    c = w - w.mean(-1, keepdims=True)
    return c / np.linalg.norm(c, axis=-1, keepdims=True)


az.plot_trace(idata, var_names=["w"], coords=near_zero, compact=True, figsize=(10, 3))
plt.gcf().suptitle("reward weights of the bins −20° … +20°: trace and density per chain")
plt.tight_layout()
post = direction(draws)
lo, hi = np.quantile(post, [0.05, 0.95], axis=0)
mm = direction(learned["irl_swarm"].best_weights)
inside = np.mean((lo <= mm) & (mm <= hi))
print(f"max-margin reward inside the 90 % band in {inside:.0%} of the bins")
fig, ax = plt.subplots(figsize=(8, 4))
ax.fill_between(deg[order], lo[order], hi[order], alpha=0.3, label="posterior 90 % interval")
ax.plot(deg[order], post.mean(0)[order], label="posterior mean")
ax.plot(deg[order], mm[order], "k--", label="max margin (swarm estimator)")
ax.set(xlabel="misalignment (degrees)", ylabel="centred, unit-norm reward")
ax.legend(fontsize=8)
figures["Bayesian reward posterior (mean, 90 % interval) against the max-margin reward"] = fig

# The posterior predictive policy, averaged over draws, is a stochastic table: roll it out too.
bayes_policy = np.asarray(sm.reward_policy(psi, draws).mean(0), dtype=np.float64)
bayes_policy /= bayes_policy.sum(-1, keepdims=True)
key, k = jax.random.split(key)
curves["bayes_posterior"] = np.asarray(
    sw.simulate_runs(k, system, bayes_policy, EVAL_STEPS, ROLLOUTS).metric_t
)

# %% [markdown]
# How to read the numbers of this section: R-hat (above 1.01: the chains disagree) and bulk
# ESS (effective draws; aim for 100 per chain) are taken over all 36 weights, worst case;
# the ArviZ table shows the five bins around 0° (`mean`, `sd` and the 94 % interval
# `hdi_3%`–`hdi_97%` in reward units, Monte Carlo errors, ESS, R-hat).  Every element of `w`
# is label-invariant (there are no tables here), but only the prior pins the constant that
# the likelihood cannot see, so the raw weights mix more slowly than their centred direction.
# The last number is the fraction of bins where the max-margin direction lies inside the
# 90 % posterior band of the direction.

# %% [markdown]
# ## The comparison and the report
#
# A caveat on the ranking: this is one learning run on a small swarm with a handful of
# rollouts.  At this size the expert and the IRL policies end within noise of each other, and
# the single-agent estimator's best policy is often its iteration 0 (the start `w₀` alone
# flocks), so the paper's gap IRL-swarm ≫ IRL-single need not show here; the hand-crafted and
# random baselines stay clearly behind.  `behaviorzoo reproduce swarm-vicsek` averages over
# many learning runs and rollouts.

# %%
tail = min(100, EVAL_STEPS // 2)
ending = {m: c[:, -tail:].mean() for m, c in curves.items()}
for m in sorted(ending, key=ending.get, reverse=True):
    print(f"{m:<16} ω over the last {tail} steps: {ending[m]:.3f}")
ax = plots.plot_order_parameter(
    curves, ylabel="order parameter ω_t", title=f"Vicsek, N = {N}: all policies"
)
figures["order parameter of every policy (mean, 10/90 % band)"] = ax.figure

# %% [markdown]
# Each printed number is the order parameter ω averaged over the last steps of every
# rollout and over the rollouts (0: disordered, 1: all agents aligned).
#
# ### One start, two policies
#
# The same start state rolled out under the expert and under the learned policy (swarm
# estimator): agents as arrows along their headings, coloured by heading.

# %%
k_start = jax.random.key(1)
initial = system.init(k_start)
snapshots = {
    name: sw.simulate(k_start, system, policy, 50, initial=initial, keep="all")
    for name, policy in (("expert", expert), ("IRL, swarm", learned["irl_swarm"].best_policy))
}
fig, axes = plt.subplots(2, 3, figsize=(15, 8.4))
for row, (name, traj) in enumerate(snapshots.items()):
    for col, t in enumerate((0, 10, 50)):
        plots.plot_swarm(traj, t=t, box=system.box, ax=axes[row, col], title=f"{name}, t = {t}")
fig.tight_layout()
figures["snapshots from one start: expert (top) vs IRL with the swarm estimator (bottom)"] = fig
gif = plots.animate_swarm(snapshots["expert"], OUT / "expert.gif", box=system.box, fps=8)

# %% [markdown]
# ## The report
#
# One page in the style of every behaviorzoo report (the shared writer of
# `behaviorzoo.inference.workflows.report`): the settings, the table of order parameters and
# the figures above.

# %%
settings = {
    "size": f"{'toy' if TOY else 'full'}: N = {N} agents, box side {system.box:.3f}",
    "demonstration": f"{DEMO_STEPS} steps of the binned alignment expert",
    "IRL": f"at most {IRL_ITERATIONS} iterations, {Q_ITERATIONS} Q-learning steps, γ = {GAMMA}",
    "evaluation": f"{ROLLOUTS} rollouts of {EVAL_STEPS} steps per policy",
    "Bayesian reward": f"NUTS, 2 chains × {NUM_DRAWS} draws on {NUM_PAIRS} pairs",
}
rows = [
    {"policy": m, f"ω over the last {tail} steps": ending[m]}
    for m in sorted(ending, key=ending.get, reverse=True)
]
blocks = [
    "<h2>Does the learned policy flock?</h2>",
    report.table_html(rows),
    f"<p class='note'>Reward posterior: max R-hat {max_rhat:.3f}, min bulk ESS {min_ess:.0f} "
    f"over the 36 weights; the max-margin reward lies inside the 90 % posterior band in "
    f"{inside:.0%} of the bins.</p>",
]
for caption, fig in figures.items():
    blocks.append(report.figure_html(fig, caption))
blocks += ["<h2>The expert swarm</h2>", report.animation_html(gif, "expert, one start, 50 steps")]
page = report.html_page(
    "Swarm IRL on a Vicsek swarm (Šošić et al., AAMAS 2017)", blocks, settings=settings
)
report.write_page(OUT / "report.html", page)
print(f"report in {OUT / 'report.html'}; {time.perf_counter() - START:.1f} s")
