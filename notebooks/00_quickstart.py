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
# We watch an expert circle the origin on a 21 × 21 grid (the thesis' finite circular task,
# thesis ch. 6.2).  Only its **states** are recorded; its actions are latent.  The static
# model (thesis ch. 4.1) puts an independent Dirichlet prior on the policy of every state and
# integrates it out; a collapsed Gibbs sampler draws the latent actions.
#
# Open with `jupytext --to notebook notebooks/00_quickstart.py`, or run it as a script.
# `BEHAVIORZOO_TOY=1` shrinks every size (the test suite runs it that way).

# %%
import os

import jax
import numpy as np

from behaviorzoo.datasets import (
    circular_grid_expert,
    circular_task_grid,
    load_trajectories,
    sample_trajectories,
    save_trajectories,
)
from behaviorzoo.inference import fit, planning, predictive_policy, summary_table
from behaviorzoo.inference.workflows.report import write_report
from behaviorzoo.models import policy_recognition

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
# Demonstrations go to and come back from `.npz` or `.csv` files:

# %%
os.makedirs(OUT, exist_ok=True)
save_trajectories(f"{OUT}/demos.csv", demos)
demos = load_trajectories(f"{OUT}/demos.csv")

# %% [markdown]
# ## Fit the static model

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
    progress_bar=False,
)
for row in summary_table(idata):
    print(f"{row['name']:>15}: R-hat {row['r_hat']:.3f}, bulk ESS {row['ess_bulk']:.0f}")

# %% [markdown]
# ## Posterior predictive policy and its error
#
# The static model cannot generalise: where the expert never went the prediction stays
# uniform.  We measure the total-variation distance to the expert over visited and unvisited
# states.

# %%
pi_hat = predictive_policy(idata)
visited = np.zeros(mdp.num_states, bool)
visited[np.asarray(demos.states)[np.asarray(demos.mask)]] = True
tv = 0.5 * np.abs(pi_hat - np.asarray(expert_policy)).sum(-1)
print(f"TV error, visited states:   {tv[visited].mean():.3f}")
print(f"TV error, unvisited states: {tv[~visited].mean():.3f} (uniform prediction)")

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
print("value range", float(V.min()), float(V.max()), "| gradient norm", float(np.linalg.norm(grad)))

# %% [markdown]
# ## Report

# %%
write_report(idata, f"{OUT}/report.html", title="quick start: static model, circular grid")
print("wrote", f"{OUT}/report.html")
