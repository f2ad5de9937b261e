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
# **Run time:** about 3 min (157 s measured) at the default size on a 2-core CPU machine
# shared with other jobs; 3 min to 5 min with `BEHAVIORZOO_TOY=1` (the size the tests run:
# five fits, so compilation dominates).
#
# The circling expert of the thesis' ch. 6, seen only through its states.  We fit four
# partition priors on the **finite** circular grid (the static model, a CRP mixture, the
# distance-dependent CRP and a Potts clustering), rank them with PSIS-LOO, and look at the
# posterior: the predicted policy, the partition of the state space (the learned state
# representation) and its uncertainty.  Then the ddCRP on the **continuous** task.
# `BEHAVIORZOO_TOY=1` shrinks every size (the tests run the notebook that way).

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
    circular_continuous_expert,
    circular_grid_expert,
    circular_task_continuous,
    circular_task_grid,
    sample_trajectories,
)
from behaviorzoo.inference import coclustering, fit, predictive_policy  # noqa: E402
from behaviorzoo.inference.metrics import circular_emd  # noqa: E402
from behaviorzoo.inference.workflows.report import write_report  # noqa: E402
from behaviorzoo.models import policy_recognition, priors  # noqa: E402

START = time.perf_counter()
TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = os.environ.get("BEHAVIORZOO_OUT", "out/policy_recognition")
os.makedirs(OUT, exist_ok=True)
num_trajectories, num_samples = (5, 30) if TOY else (30, 300)
sampling = dict(num_samples=num_samples, num_warmup=num_samples // 4, num_chains=2, seed=0)

# %% [markdown]
# ## The finite circular task, four priors
#
# The same demonstrations (a smaller version of the bundled `circular-grid` dataset) under
# four partition priors over the 441 states.  Swapping the prior is a change of the model
# function or of one argument:
#
# * `static_model`: every state its own table (no sharing);
# * `dpmm_model`: a Chinese restaurant process (exchangeable: no notion of space);
# * `ddcrp_model`: the distance-dependent CRP, states link to nearby states
#   (`decay=priors.ExponentialDecay(1.5)`; try `priors.WindowDecay(1.0)` for sparse links);
# * `clustering_model` with a Potts prior on the grid graph (8 clusters, neighbours agree).

# %%
mdp = circular_task_grid()
expert = np.asarray(circular_grid_expert(mdp))
demos = sample_trajectories(jax.random.PRNGKey(0), mdp, expert, num_trajectories, 10)
demos = demos.replace(actions=None)
print(demos)

fits = {
    "static": fit(policy_recognition.static_model, demos, mdp=mdp, progress_bar=True, **sampling),
    "CRP": fit(policy_recognition.dpmm_model, demos, mdp=mdp, progress_bar=True, **sampling),
    "ddCRP": fit(
        policy_recognition.ddcrp_model,
        demos,
        mdp=mdp,
        self_weight=1.0,
        decay=priors.ExponentialDecay(1.5),
        progress_bar=True,
        **sampling,
    ),
    "Potts K=8": fit(
        policy_recognition.clustering_model,
        demos,
        mdp=mdp,
        num_clusters=8,
        partition_prior=priors.PottsPartition(8, 1.0, priors.grid_neighbours(mdp.coords)),
        progress_bar=True,
        **sampling,
    ),
}
for name, idata in fits.items():
    emd = circular_emd(predictive_policy(idata), expert).mean()
    print(f"{name:>9}: mean EMD to the expert {emd:.3f} rad")

# %% [markdown]
# The EMD is the earth mover's distance between the predicted and the expert's action
# distributions at a state, on the circle of the 8 move directions (in radians: 0 is a
# perfect prediction, π/2 ≈ 1.57 the distance of a uniform prediction to a sharp one),
# averaged over all 441 states, visited or not.  The spatial priors (ddCRP, Potts) carry
# what was seen to states never visited; the static model and the exchangeable CRP cannot.

# %% [markdown]
# ## Which prior predicts new trajectories best?  PSIS-LOO with `az.compare`
#
# Every fit carries a `log_likelihood` group with one term per **trajectory**,
# `log p(trajectory i | draw)` (latent actions summed out, each table's policy drawn from its
# full conditional), so `az.compare` ranks the priors by how well they predict a left-out
# trajectory.

# %%
table = az.compare(fits)
columns = ["rank", "elpd_loo", "p_loo", "elpd_diff", "dse", "weight", "warning"]
print(table[columns].round(2).to_string())

# %% [markdown]
# How to read the table: `elpd_loo` estimates `Σ_i log p(trajectory i | the other
# trajectories)`, the log predictive density of each trajectory when it is left out, summed
# (higher is better; the unit left out is a whole trajectory); `p_loo` is the effective number
# of parameters; `elpd_diff` is the gap to the best prior and `dse` its standard error (a gap
# below about two `dse` is no clear preference); `weight` is the stacking weight; `warning`
# is `True` when some trajectory's Pareto k is large (that trajectory is very influential and
# the estimate for it is unreliable; with few trajectories this is common).

# %% [markdown]
# ## Convergence of the ddCRP fit, with ArviZ
#
# Partition labels, links and latent actions switch labels from draw to draw, so their R-hat
# means nothing: `fit` keeps them in the group `assignments` (`draws(idata, "partition")`
# reads them).  The `posterior` group holds the label-invariant quantities -- the number of
# tables, the log joint density and the mean policy entropy -- and `az.summary` reports them.

# %%
ddcrp = fits["ddCRP"]
print(az.summary(ddcrp, round_to=3).to_string())
az.plot_rank(ddcrp, figsize=(12, 3))

# %% [markdown]
# `mean` and `sd` are the posterior mean and standard deviation (tables: a count; log joint:
# nats; entropy: nats, at most log 8 ≈ 2.08); `hdi_3%`–`hdi_97%` the 94 % interval;
# `mcse_mean` the Monte Carlo error of the mean; `ess_bulk`, `ess_tail` the effective sample
# sizes (aim for 100 per chain); `r_hat` above 1.01 says the chains disagree.  In the rank
# plots each chain's histogram should be flat.

# %% [markdown]
# ## The ddCRP posterior in pictures
#
# The predictive policy against the expert, the best draw's partition (one colour a table),
# the co-clustering matrix `P(z_i = z_j | data)` of the visited states, and the posterior of
# the number of tables.

# %%
fig, axes = plt.subplots(2, 2, figsize=(13, 11))
plots.plot_policy(ddcrp, expert=expert, ax=axes[0, 0], title="ddCRP: predictive policy vs expert")
plots.plot_partition(ddcrp, ax=axes[0, 1])
visited = np.unique(np.asarray(demos.states)[np.asarray(demos.mask)])
co = coclustering(ddcrp)
xy = np.asarray(mdp.coords)[visited]
order = visited[np.argsort(np.arctan2(xy[:, 1], xy[:, 0]))]
plots.plot_coclustering(
    co[np.ix_(order, order)], ax=axes[1, 0], title="co-clustering of the visited states"
)
axes[1, 0].set(xlabel="visited state (sorted by angle)", ylabel="visited state (sorted by angle)")
plots.plot_num_tables(ddcrp, ax=axes[1, 1])
fig.tight_layout()
tables = ddcrp.posterior["num_tables"].values.ravel()
lo, hi = np.quantile(tables, [0.05, 0.95])
centre = int(np.argmin(np.abs(np.asarray(mdp.coords)).sum(1)))
print(f"tables: mean {tables.mean():.1f}, 90% interval [{lo:.0f}, {hi:.0f}]")
print(f"P(the centre shares a table with its east neighbour): {co[centre, centre + 1]:.3f}")

# %% [markdown]
# The expert turns its heading with the angle around the origin, so nearby states share a
# policy: the partition is a set of angular sectors, and the co-clustering matrix (states
# sorted by their angle) is block-diagonal.  The numbers: the posterior mean and 90 %
# interval of the number of tables (a count of occupied tables out of 441 states), and the
# posterior probability that the centre state and its east neighbour sit at the same table.

# %%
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
    progress_bar=True,
    **sampling,
)
xs = np.linspace(-8, 8, 5)
query = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
pred = predictive_policy(cont, query_points=query)
truth = np.asarray(circular_continuous_expert(env)(query))
emd = circular_emd(pred, truth).mean()
uniform = circular_emd(np.full_like(truth, 1 / truth.shape[1]), truth).mean()
print(
    f"continuous ddCRP: mean EMD at {len(query)} query points {emd:.3f} rad (uniform {uniform:.3f})"
)
plots.plot_partition(cont, title="continuous ddCRP: best draw's tables over the data points")

# %% [markdown]
# The EMD (radians, on the circle of the 16 move directions) of the predictive policy at a
# 5 × 5 grid of query points, against that of a uniform prediction: below the uniform's means
# the fit transfers what it saw to new points.

# %%
print(f"notebook run time {time.perf_counter() - START:.0f} s")
