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
# # behaviorzoo quick start: the static policy-recognition model
#
# **Run time:** about 2 min (115 s measured) at the default size on a 2-core CPU machine shared with
# other jobs; 40 s to 100 s with `BEHAVIORZOO_TOY=1` (the size the tests run).
#
# We watch an expert circle the origin on a 21 × 21 grid (the thesis' finite circular task,
# thesis ch. 6.2).  Only its **states** are recorded; its actions are latent.  The static
# model (thesis ch. 4.1) puts an independent Dirichlet prior on the policy of every state and
# integrates it out; a collapsed Gibbs sampler draws the latent actions.
#
# Open with `jupytext --to notebook notebooks/00_quickstart.py`, or run it as a script.
# `BEHAVIORZOO_TOY=1` shrinks every size (the test suite runs it that way).

# %%
import os
import time

import numpyro

numpyro.set_host_device_count(2)  # two CPU devices: the two chains run side by side

import arviz as az  # noqa: E402
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from behaviorzoo import plots  # noqa: E402
from behaviorzoo.datasets import (  # noqa: E402
    circular_grid_expert,
    circular_task_grid,
    load_trajectories,
    sample_trajectories,
    save_trajectories,
)
from behaviorzoo.inference import fit, planning, predictive_policy  # noqa: E402
from behaviorzoo.inference.workflows.report import write_report  # noqa: E402
from behaviorzoo.models import policy_recognition  # noqa: E402

START = time.perf_counter()
TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = os.environ.get("BEHAVIORZOO_OUT", "out/quickstart")
num_trajectories, num_samples = (10, 100) if TOY else (100, 1000)

# %% [markdown]
# ## The environment and the expert

# %%
mdp = circular_task_grid()  # 441 states, 8 compass actions, Gaussian motion with σ = 1
expert_policy = circular_grid_expert(mdp)  # π(a|s) ∝ exp(κ cos(∠u_a − φ(s) − π/2)), κ = 2
key = jax.random.PRNGKey(0)
demos = sample_trajectories(key, mdp, expert_policy, num_trajectories=num_trajectories, length=10)
demos = demos.replace(actions=None)  # the actions are latent
print(demos)

# %% [markdown]
# `demos` holds `num_trajectories` state sequences of 10 steps each; "actions latent" means
# the model has to infer which action moved the agent from one state to the next.
# Demonstrations go to and come back from `.npz` or `.csv` files:

# %%
os.makedirs(OUT, exist_ok=True)
save_trajectories(f"{OUT}/demos.csv", demos)
demos = load_trajectories(f"{OUT}/demos.csv")

# %% [markdown]
# ## Fit the static model
#
# `fit` reads the model, picks the collapsed Gibbs kernel and runs it under
# `numpyro.infer.MCMC` (the progress bar is numpyro's); it returns an `arviz.InferenceData`.

# %%
idata = fit(
    policy_recognition.static_model,
    demos,
    mdp=mdp,
    alpha=1.0,
    num_samples=num_samples,
    num_warmup=num_samples // 5,
    num_chains=2,
    seed=0,
    progress_bar=True,
)
print(idata)

# %% [markdown]
# ## Convergence, with ArviZ
#
# The latent actions, one per step, are discrete and per-step draws whose R-hat says little:
# `fit` keeps them in a group of their own, `idata.assignments`.  The `posterior` group holds
# two scalars per draw on which to judge convergence: the log joint density
# `log p(actions, states)` and the mean policy entropy over the states.  (The static model has
# no partition to summarise: one table per state.)

# %%
print(az.summary(idata, round_to=3).to_string())

# %% [markdown]
# How to read the rows: `mean`, `sd` and the 94 % interval `hdi_3%`–`hdi_97%` describe the
# posterior of the quantity (the entropy is in nats, at most log 8 ≈ 2.08 for a uniform
# policy); `mcse_mean` is the Monte Carlo error of the mean; `ess_bulk` and `ess_tail` are
# the effective sample sizes (aim for 100 or more per chain); `r_hat` compares the two chains
# (above 1.01: they disagree, run longer).

# %%
az.plot_trace(idata, var_names=["log_joint"], figsize=(10, 2.5))
plt.tight_layout()
az.plot_rank(idata, var_names=["policy_entropy"], figsize=(7, 3))

# %% [markdown]
# Both chains' traces should overlap with no trend, and each chain's rank histogram should be
# flat.

# %% [markdown]
# ## Posterior predictive policy and its error
#
# The posterior predictive policy (black arrows: the mean move under `π(·|s)`; colour: its
# entropy) against the expert's (red).  The static model cannot generalise: where the expert
# never went the prediction stays uniform (entropy 1, no arrow).

# %%
pi_hat = predictive_policy(idata)
plots.plot_policy(idata, expert=np.asarray(expert_policy), title="static model vs expert")
visited = np.zeros(mdp.num_states, bool)
visited[np.asarray(demos.states)[np.asarray(demos.mask)]] = True
tv = 0.5 * np.abs(pi_hat - np.asarray(expert_policy)).sum(-1)
print(f"states visited: {visited.sum()} of {mdp.num_states}")
print(f"TV error, visited states:   {tv[visited].mean():.3f}")
print(f"TV error, unvisited states: {tv[~visited].mean():.3f} (uniform prediction)")

# %% [markdown]
# The TV error is the total-variation distance `½ Σ_a |π̂(a|s) − π_E(a|s)|` between the
# predicted and the expert's action distributions (0: identical, 1: disjoint), averaged over
# the visited and over the unvisited states.  On unvisited states it is the distance of the
# uniform policy to the expert: the static model learns nothing there.

# %% [markdown]
# ## Planning: the same MDP with a reward
#
# `planning` holds value iteration, its soft (log-sum-exp) variant, Boltzmann policies and the
# subgoal machinery of Part II.  Soft value iteration is differentiable in the reward:

# %%
reward = np.zeros(mdp.num_states)
reward[np.argmin(np.abs(np.asarray(mdp.coords)).sum(1))] = 1.0  # the origin
V, Q = planning.soft_value_iteration(mdp, reward, 0.9, temperature=0.1)
grad = jax.grad(lambda r: planning.soft_value_iteration(mdp, r, 0.9, temperature=0.1)[0].sum())(
    reward
)
print(f"value range [{float(V.min()):.3f}, {float(V.max()):.3f}]")
print(f"gradient norm {float(np.linalg.norm(grad)):.3f}")
plots.plot_state_map(
    np.asarray(V),
    mdp.coords,
    label="soft value V(s) (reward units)",
    title="reward 1 at the origin",
)

# %% [markdown]
# The value range is the smallest and largest soft value `V(s)` (discount 0.9, temperature
# 0.1) of a reward of 1 at the origin; the gradient norm is `‖∂ Σ_s V(s) / ∂R‖`, computed by
# `jax.grad` through the planner (how much the total value moves per unit of reward).

# %% [markdown]
# ## Report
#
# The same pictures and diagnostics as one self-contained HTML page (what `behaviorzoo
# report` writes for a saved posterior).

# %%
write_report(idata, f"{OUT}/report.html", title="quick start: static model, circular grid")
print("wrote", f"{OUT}/report.html", f"in {time.perf_counter() - START:.0f} s")
