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
# # Part I: policy recognition with partition priors
#
# The circling expert of the thesis' ch. 6, seen only through its states.  We fit the
# distance-dependent CRP model on the **finite** circular grid and on the **continuous**
# task, swap priors in the model call, and look at the posterior: the predicted policy, the
# partition of the state space (the learned state representation), and its uncertainty.
# `BEHAVIORZOO_TOY=1` shrinks every size (the tests run the notebook that way).

# %%
import os

import jax
import numpy as np

from behaviorzoo.datasets import (
    circular_continuous_expert,
    circular_grid_expert,
    circular_task_continuous,
    circular_task_grid,
    sample_trajectories,
)
from behaviorzoo.inference import coclustering, fit, predictive_policy, summary_table
from behaviorzoo.inference.metrics import circular_emd
from behaviorzoo.inference.workflows.report import write_report
from behaviorzoo.models import policy_recognition, priors

TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = os.environ.get("BEHAVIORZOO_OUT", "out/policy_recognition")
os.makedirs(OUT, exist_ok=True)
num_trajectories, num_samples = (5, 30) if TOY else (50, 500)
sampling = dict(
    num_samples=num_samples, num_warmup=num_samples // 4, num_chains=2, progress_bar=False
)

# %% [markdown]
# ## The finite circular task: static model vs ddCRP

# %%
mdp = circular_task_grid()
expert = np.asarray(circular_grid_expert(mdp))
demos = sample_trajectories(jax.random.PRNGKey(0), mdp, expert, num_trajectories, 10)
demos = demos.replace(actions=None)

static = fit(policy_recognition.static_model, demos, mdp=mdp, seed=0, **sampling)
ddcrp = fit(
    policy_recognition.ddcrp_model,
    demos,
    mdp=mdp,
    alpha=1.0,
    self_weight=1.0,
    decay=priors.ExponentialDecay(1.5),
    seed=0,
    **sampling,
)
for name, idata in [("static", static), ("ddCRP", ddcrp)]:
    emd = circular_emd(predictive_policy(idata), expert).mean()
    print(f"{name:>7}: mean EMD to the expert {emd:.3f} rad")

# %% [markdown]
# ## Swapping the prior is a change of one argument
#
# A window decay links only neighbouring states (sparse link lists, cheaper sweeps); a
# Potts prior on the grid graph gives the finite clustering model a spatial prior.

# %%
window = fit(
    policy_recognition.ddcrp_model,
    demos,
    mdp=mdp,
    decay=priors.WindowDecay(1.0),
    seed=0,
    **sampling,
)
potts = fit(
    policy_recognition.clustering_model,
    demos,
    mdp=mdp,
    num_clusters=8,
    partition_prior=priors.PottsPartition(8, 1.0, priors.grid_neighbours(mdp.coords)),
    seed=0,
    **sampling,
)
for name, idata in [("ddCRP window", window), ("Potts K=8", potts)]:
    emd = circular_emd(predictive_policy(idata), expert).mean()
    print(f"{name:>12}: mean EMD {emd:.3f} rad")

# %% [markdown]
# ## The posterior partition and its uncertainty

# %%
tables = ddcrp.posterior["num_tables"].values.ravel()
print(f"tables: mean {tables.mean():.1f}, 90% interval {np.quantile(tables, [0.05, 0.95])}")
co = coclustering(ddcrp)
centre = int(np.argmin(np.abs(np.asarray(mdp.coords)).sum(1)))
print(
    "P(the centre shares a table with its east neighbour):", round(float(co[centre, centre + 1]), 3)
)
for row in summary_table(ddcrp):
    print(f"{row['name']:>15}: R-hat {row['r_hat']:.3f}, bulk ESS {row['ess_bulk']:.0f}")
write_report(ddcrp, f"{OUT}/report.html", title="ddCRP on the circular grid")

# %% [markdown]
# ## The continuous task
#
# Customers are now the data points; predictions at new points follow the ddCRP rule (a
# virtual customer linking to nearby data points, or to itself with weight η).

# %%
env = circular_task_continuous()
cdemos = sample_trajectories(
    jax.random.PRNGKey(1), env, circular_continuous_expert(env), num_trajectories, 10
).replace(actions=None)
cont = fit(
    policy_recognition.ddcrp_model,
    cdemos,
    mdp=env,
    decay=priors.ExponentialDecay(2.0),
    seed=0,
    **sampling,
)
xs = np.linspace(-8, 8, 5)
query = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
pred = predictive_policy(cont, query_points=query)
truth = np.asarray(circular_continuous_expert(env)(query))
print(
    f"continuous ddCRP: mean EMD at {len(query)} query points "
    f"{circular_emd(pred, truth).mean():.3f} rad (uniform: "
    f"{circular_emd(np.full_like(truth, 1 / 16), truth).mean():.3f})"
)
