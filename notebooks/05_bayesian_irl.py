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
# # Bayesian inverse reinforcement learning with a Boltzmann expert
#
# **Run time:** about 3 min (166 s measured) at the default size on a 2-core CPU machine shared with
# other jobs; 50 s to 105 s with `BEHAVIORZOO_TOY=1` (the size the tests run).
#
# The baseline that Part II of the thesis measures its subgoal models against (ch. 11):
# Bayesian IRL (Ramachandran & Amir 2007) with the soft (maximum-entropy) planner.  The model
# (`behaviorzoo.models.reward.boltzmann_irl_model`) says
#
# * a reward `R(s) = φ(s)ᵀ w` with weights `w ~ N(0, I)`;
# * `Q` from soft value iteration of `R` (discount γ = 0.9, temperature 1);
# * each observed action `a_t ~ Categorical(softmax(β Q(s_t, ·)))` with β = 1.
#
# It has no collapsed site, so `fit` runs NUTS on `w`.  We apply it to the bundled
# `subgoal-grid` dataset: a 10 × 10 grid world whose expert heads for one of **three**
# subgoals depending on the region it is in.  A single reward cannot say "which goal depends
# on where you are", so the question is what one reward map makes of that behaviour.
#
# Open with `jupytext --to notebook notebooks/05_bayesian_irl.py`, or run it as a script.
# `BEHAVIORZOO_TOY=1` shrinks every size (the test suite runs it that way).

# %%
import os
import time

import numpyro

numpyro.set_host_device_count(2)  # two CPU devices: the two chains run side by side

import arviz as az  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from behaviorzoo import plots  # noqa: E402
from behaviorzoo.datasets import load_dataset  # noqa: E402
from behaviorzoo.datasets import subgoal_tasks as tasks  # noqa: E402
from behaviorzoo.inference import fit, predictive_policy  # noqa: E402
from behaviorzoo.inference.metrics import policy_error  # noqa: E402
from behaviorzoo.inference.workflows.report import write_report  # noqa: E402
from behaviorzoo.models.reward import boltzmann_irl_model  # noqa: E402

START = time.perf_counter()
TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = os.environ.get("BEHAVIORZOO_OUT", "out/bayesian_irl")
os.makedirs(OUT, exist_ok=True)
num_trajectories, num_samples = (5, 40) if TOY else (20, 400)
sampling = dict(num_samples=num_samples, num_warmup=num_samples, num_chains=2, seed=0)

# %% [markdown]
# ## The data and the ground truth
#
# The bundled demonstrations are state-action trajectories.  The task object that generated
# them also knows the three true subgoals and the expert's policy `π_E(a | s)`; we use both
# only to check the posterior, never to fit it.

# %%
data = load_dataset("subgoal-grid")
mdp, demos = data.mdp, data.demos[:num_trajectories]
task = tasks.subgoal_gridworld()
coords = np.asarray(mdp.coords)
visited = np.bincount(np.asarray(demos.states)[np.asarray(demos.mask)], minlength=mdp.num_states)
print(demos)
print(f"true subgoals (state index): {task.goals.tolist()}; states visited: {(visited > 0).sum()}")

# %% [markdown]
# `demos` holds `num_trajectories` trajectories of 12 steps.  The three numbers are the state
# indices of the subgoals (state `x + 10 y`), and the last number counts the states the
# demonstrations ever reach, out of 100.

# %% [markdown]
# ## Fit: NUTS on one weight per state
#
# One-hot state features give one free reward per state (`R = w`, 100 weights).  Swapping
# the features or the prior is a change of an argument: `features="coords"` (a reward linear
# in position), `weight_prior=dist.Laplace(0, 1).expand([100]).to_event(1)` (sparse rewards),
# or `beta=dist.Gamma(2.0, 2.0)` (an unknown rationality, sampled with `w`).

# %%
idata = fit(boltzmann_irl_model, demos, mdp=mdp, features="one-hot", progress_bar=True, **sampling)
print(idata.posterior["w"].shape, "draws of w: (chain, draw, state)")

# %% [markdown]
# ## Convergence, with ArviZ
#
# All of `w` is label-invariant (there is no partition here), but not all of it is
# *identified*: adding a constant to every weight adds a constant to every `Q` and leaves
# the policy unchanged, so only the prior pins the overall level.  We therefore summarise the
# log joint density and the weights at the three true subgoals, rather than print 100 rows.

# %%
at_goals = {"w_dim_0": task.goals}
summary = az.summary(idata, var_names=["w"], coords=at_goals, kind="all", round_to=3)
print(summary.to_string())
print(az.summary(idata.sample_stats, var_names=["log_joint"], round_to=2).to_string())

# %% [markdown]
# How to read these rows: `mean` and `sd` are the posterior mean and standard deviation of
# each weight (the reward at that subgoal, in reward units; the prior is mean 0, sd 1);
# `hdi_3%`–`hdi_97%` is the 94 % highest-density interval; `mcse_mean` is the Monte Carlo
# error of the mean; `ess_bulk` and `ess_tail` are effective sample sizes (aim for more than
# 100 per chain); `r_hat` compares the chains (above 1.01 says they disagree).  The second
# table is the same for the log joint density `log p(w, data)` of the draws.

# %%
az.plot_trace(idata, var_names=["w"], coords=at_goals, compact=True, figsize=(10, 3))
plt.gcf().suptitle("reward at the three true subgoals: trace and density per chain")
plt.tight_layout()
az.plot_rank(idata.sample_stats, var_names=["log_joint"], figsize=(7, 3))

# %% [markdown]
# The trace plot should show both chains overlapping with no trend; in the rank plot every
# chain's histogram of ranks should be flat.

# %% [markdown]
# ## The reward posterior
#
# The posterior mean reward map, and its posterior standard deviation.  Stars mark the true
# subgoals (the expert never saw a reward; the map is the model's explanation).

# %%
reward_mean = idata.predictive["reward_mean"].values
reward_sd = idata.predictive["reward_sd"].values
fig, axes = plt.subplots(1, 2, figsize=(13, 5))
for ax, values, label, symmetric in (
    (axes[0], reward_mean, "posterior mean reward E[R(s)] (reward units)", True),
    (axes[1], reward_sd, "posterior sd of R(s) (reward units)", False),
):
    cmap = "RdBu_r" if symmetric else "viridis"
    plots.plot_state_map(values, coords, label=label, cmap=cmap, symmetric=symmetric, ax=ax)
    ax.scatter(*coords[task.goals].T, marker="*", s=300, c="gold", edgecolors="k", zorder=3)
axes[0].set_title("posterior mean reward (stars: true subgoals)")
axes[1].set_title("posterior uncertainty of the reward")
top = np.argsort(reward_mean)[::-1][:5]
print("five states of highest posterior mean reward:", top.tolist())
print("their mean reward:", [round(float(r), 2) for r in reward_mean[top]])

# %% [markdown]
# The printed states are the five of largest posterior mean reward, with their means.  On
# visited states the sd is below the prior's 1; on states no demonstration reached the
# posterior stays close to the prior.

# %% [markdown]
# ## The posterior predictive policy against the expert
#
# `predictive_policy` averages the Boltzmann policy `softmax(β Q_w)` over the draws.
# Black arrows: its mean move; red arrows: the expert's; the colour is the policy's entropy.

# %%
pi = predictive_policy(idata)
plots.plot_policy(idata, expert=task.expert, title="Boltzmann IRL: predictive policy vs expert")
err_all = policy_error(pi, task.expert)
err_visited = policy_error(pi, task.expert, visited > 0)
err_unvisited = policy_error(pi, task.expert, visited == 0)
print(f"policy error (mean total variation to the expert): all states {err_all:.3f}")
print(f"  visited states {err_visited:.3f}, unvisited states {err_unvisited:.3f}")

# %% [markdown]
# The policy error is the total-variation distance `½ Σ_a |π(a|s) − π_E(a|s)|` between the
# predicted and the expert's action distributions, averaged over states (0: the same policy,
# 1: disjoint).  A single reward transfers to unvisited states (the planner moves the agent
# toward high reward from anywhere), but it cannot send agents of different regions to
# different goals, which is what the subgoal models of notebook 02 can.

# %% [markdown]
# ## Comparing feature sets with PSIS-LOO
#
# A reward linear in position (`features="coords"`, two weights) is the cheapest alternative.
# `az.compare` ranks the two fits by their estimated expected log predictive density of
# left-out data.  As for every model of the zoo, the pointwise term is one **trajectory**
# (the model's `trajectories` site: its observed actions, and the summed-out action of any
# step whose action is missing), so the unit left out is a trajectory.

# %%
linear = fit(boltzmann_irl_model, demos, mdp=mdp, features="coords", progress_bar=True, **sampling)
table = az.compare({"one-hot": idata, "linear in x, y": linear})
columns = ["rank", "elpd_loo", "p_loo", "elpd_diff", "dse", "weight", "warning"]
print(table[columns].round(2).to_string())

# %% [markdown]
# How to read the table: `elpd_loo` is the sum over left-out trajectories of `log p(trajectory
# | other trajectories)` (higher is better); `p_loo` the effective number of parameters; `elpd_diff`
# the gap to the best model and `dse` the standard error of that gap (a gap of less than
# about two `dse` is not a clear preference); `weight` the stacking weight; `warning` is
# `True` when some Pareto k is large, i.e. some trajectory is very influential and the estimate is
# unreliable.  With one reward per state the model can bend toward all three subgoals, so we
# expect it to win clearly.

# %% [markdown]
# ## Report

# %%
write_report(idata, f"{OUT}/report.html", title="Bayesian IRL (one-hot reward), subgoal grid")
print("wrote", f"{OUT}/report.html", f"in {time.perf_counter() - START:.0f} s")
