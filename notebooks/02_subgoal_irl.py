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
# # Part II: subgoal inverse reinforcement learning
#
# **Run time:** about 4 min (231 s measured) at the default size on a 2-core CPU machine shared with
# other jobs; 2 min to 3.5 min with `BEHAVIORZOO_TOY=1` (the size the tests run).
#
# An expert that explains its behaviour by *subgoals*: in each context it heads for one
# state.  We fit BNIRL and ddBNIRL-S on a grid world with three regions (time-invariant
# intentions) and look at the subgoal posterior against the true subgoals; then we rank
# BNIRL, ddBNIRL-S and ddBNIRL-T with PSIS-LOO on the loop task, a corridor walked back and
# forth, where every state is passed with two different intentions.  Priors, likelihoods and
# distances are arguments of the model call.  `BEHAVIORZOO_TOY=1` shrinks every size (the
# tests run the notebook that way).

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
from behaviorzoo.datasets import sample_trajectories  # noqa: E402
from behaviorzoo.datasets import subgoal_tasks as tasks  # noqa: E402
from behaviorzoo.inference import fit, predictive_policy  # noqa: E402
from behaviorzoo.inference.metrics import adjusted_rand_index, policy_error  # noqa: E402
from behaviorzoo.inference.workflows.report import write_report  # noqa: E402
from behaviorzoo.models import priors, subgoal  # noqa: E402

START = time.perf_counter()
TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = os.environ.get("BEHAVIORZOO_OUT", "out/subgoal_irl")
os.makedirs(OUT, exist_ok=True)
num_demos, num_samples = (4, 30) if TOY else (12, 300)
sampling = dict(
    num_samples=num_samples, num_warmup=num_samples // 4, num_chains=2, seed=0, progress_bar=True
)

# %% [markdown]
# ## Time-invariant intentions: BNIRL vs ddBNIRL-S
#
# BNIRL's customers are the observed (state, action) pairs, exchangeable under a CRP;
# ddBNIRL-S's customers are the states, linked by a distance-dependent CRP (here the
# hitting-time distance of the MDP).  The subgoal Q tables of all candidates come from one
# batched planning call and are cached, so the second model plans nothing.

# %%
task = tasks.subgoal_gridworld()
mdp = task.mdp
demos = sample_trajectories(jax.random.PRNGKey(0), mdp, task.expert, num_demos, 12)
visited = np.bincount(np.asarray(demos.states).ravel(), minlength=mdp.num_states) > 0

bnirl = fit(subgoal.bnirl_model, demos, mdp=mdp, **sampling)
ddbnirl_s = fit(
    subgoal.ddbnirl_s_model,
    demos,
    mdp=mdp,
    decay=priors.ExponentialDecay(2.0),  # swap: priors.WindowDecay(3), LogisticDecay(...)
    distances="hitting-time",  # swap: "grid", or a [S, S] matrix
    **sampling,  # swap the likelihood: likelihood="bnirl", beta=4.6 (BNIRL's exp(α Q*))
)
for name, idata in (("BNIRL", bnirl), ("ddBNIRL-S", ddbnirl_s)):
    pi = predictive_policy(idata)  # [S, A] at every state, visited or not
    print(
        f"{name:<10} policy error: all states {policy_error(pi, task.expert):.3f}, "
        f"unvisited {policy_error(pi, task.expert, ~visited):.3f}"
    )

# %% [markdown]
# The policy error is the total-variation distance `½ Σ_a |π̂(a|s) − π_E(a|s)|` between the
# posterior predictive and the expert's action distributions (0: identical, 1: disjoint),
# averaged over all 100 states and over the states no demonstration visited.  BNIRL has
# nothing to say at unvisited states (its customers are observations); ddBNIRL-S assigns every
# state to a subgoal through its links.

# %% [markdown]
# ### The subgoal posterior, the partition and the policy
#
# Left: the posterior subgoal mass `P(g)` (the states' average of `p(g | their table's
# data)`), stars at the true subgoals.  Middle: the best draw's partition of the states, with
# the true regions' boundaries in black.  Right: the predictive policy against the expert.

# %%
fig, axes = plt.subplots(1, 3, figsize=(19, 5.5))
plots.plot_subgoals(ddbnirl_s, true_subgoals=task.goals, ax=axes[0], title="ddBNIRL-S subgoals")
plots.plot_partition(ddbnirl_s, truth=task.assignment, ax=axes[1])
plots.plot_policy(ddbnirl_s, expert=task.expert, ax=axes[2], title="ddBNIRL-S vs expert")
fig.tight_layout()
post = ddbnirl_s.predictive["subgoal_posterior"].values  # [S, G]: p(g | the table of s)
candidates = ddbnirl_s.constant_data["candidates"].values  # candidate g -> state index
centre = 5 + 10 * 5
top = np.argsort(post[centre])[::-1][:3]
print(f"true subgoal of state {centre}: {task.goals[task.assignment[centre]]}")
print(f"its three most probable subgoals: {candidates[top].tolist()}")
print(f"with posterior probabilities {[round(float(p), 3) for p in post[centre, top]]}")

# %% [markdown]
# The printed numbers are, for the state at (5, 5) in the middle of the grid: the index of
# the subgoal the expert pursues there, the three candidate subgoals of largest posterior
# probability for it, and those probabilities.

# %% [markdown]
# ## Convergence, with ArviZ
#
# The partition labels and each customer's subgoal switch labels between draws: `fit` keeps
# them in the group `assignments`.  The `posterior` group holds the label-invariant
# quantities -- the number of tables and the log joint density -- which `az.summary` reports.

# %%
print(az.summary(ddbnirl_s, round_to=2).to_string())
az.plot_trace(ddbnirl_s, figsize=(10, 4))
plt.tight_layout()

# %% [markdown]
# `mean`, `sd` and `hdi_3%`–`hdi_97%` describe the posterior (tables: a count; log joint:
# nats); `mcse_mean` is the Monte Carlo error of the mean; `ess_bulk`, `ess_tail` are
# effective sample sizes (aim for 100 per chain); `r_hat` above 1.01 says the chains disagree.
# The two chains' traces should overlap with no trend.

# %% [markdown]
# ## Time-varying intentions: the loop task and ddBNIRL-T
#
# Customers of ddBNIRL-T are the time steps; each links back to an earlier step of its
# trajectory, so the tables segment every demonstration into intentions, which the per-state
# models cannot do.  We fit all three models to the same demonstrations.

# %%
loop = tasks.loop_task()
ldemos, intent = tasks.sample_intention_trajectories(jax.random.PRNGKey(1), loop, num_demos, 20)
loop_fits = {
    "BNIRL": fit(subgoal.bnirl_model, ldemos, mdp=loop.mdp, **sampling),
    "ddBNIRL-S": fit(subgoal.ddbnirl_s_model, ldemos, mdp=loop.mdp, **sampling),
    "ddBNIRL-T": fit(
        subgoal.ddbnirl_t_model,
        ldemos,
        mdp=loop.mdp,
        decay=priors.ExponentialDecay(10.0),  # the prior chosen on held-out loop tasks
        self_weight=0.001,  # (subgoal_time_varying.TIME_VARYING_SETTINGS)
        **sampling,
    ),
}

# %% [markdown]
# ### Which model predicts a new demonstration best?  PSIS-LOO with `az.compare`
#
# Each fit's `log_likelihood` group has one term per **trajectory**, `log p(trajectory i |
# draw)`, with every table's subgoal drawn from its full conditional at the stored draw.

# %%
table = az.compare(loop_fits)
columns = ["rank", "elpd_loo", "p_loo", "elpd_diff", "dse", "weight", "warning"]
print(table[columns].round(2).to_string())

# %% [markdown]
# How to read the table: `elpd_loo` estimates `Σ_i log p(trajectory i | the other
# trajectories)` — the unit left out is a whole demonstration — so higher is better;
# `p_loo` is the effective number of parameters; `elpd_diff` is the gap to the best model and
# `dse` its standard error (a gap below about two `dse` is no clear preference); `weight` is
# the stacking weight; `warning` is `True` when a trajectory's Pareto k is large (it is very
# influential and its estimate unreliable, common with a handful of demonstrations; ArviZ
# also says so in a warning).  ddBNIRL-S, whose customers are the states, must explain a
# state's eastward and westward passes by one subgoal, so it comes last; BNIRL's customers
# are single observations, so it can, like ddBNIRL-T, give the two passes different subgoals.

# %% [markdown]
# ### The segmentation into intentions
#
# The best draw's tables of ddBNIRL-T (one colour a table) over (trajectory, time step),
# beside the true intention of every step.

# %%
ddbnirl_t = loop_fits["ddBNIRL-T"]
fig, axes = plt.subplots(1, 2, figsize=(13, 3.8))
plots.plot_partition(ddbnirl_t, ax=axes[0], title="ddBNIRL-T: best draw's segmentation")
axes[1].imshow(intent, aspect="auto", cmap="coolwarm", interpolation="nearest")
axes[1].set(xlabel="time step", ylabel="trajectory", title="true intention (red: east end)")
fig.tight_layout()
z = ddbnirl_t.assignments["partition"].values.reshape(-1, intent.size)
# links stay inside a demonstration, so a table never spans two: the reference segmentation
# labels every step by its (trajectory, intention) pair
segments = (intent + len(loop.goals) * np.arange(num_demos)[:, None]).ravel()
ari = np.array([adjusted_rand_index(zi, segments) for zi in z])
truth = loop.policies[intent[:, -1]]  # the intention at each demonstration's last step
current = ddbnirl_t.predictive["current_policy"].values  # [trajectories, S, A]
pi_s = predictive_policy(loop_fits["ddBNIRL-S"])
err_t = np.mean([policy_error(current[r], truth[r]) for r in range(num_demos)])
err_s = np.mean([policy_error(pi_s, truth[r]) for r in range(num_demos)])
print(f"segmentation ARI over the draws: mean {ari.mean():.3f}, last draw {ari[-1]:.3f}")
print(f"current-intention policy error: ddBNIRL-T {err_t:.3f}, ddBNIRL-S {err_s:.3f}")
print(az.summary(ddbnirl_t, round_to=2).to_string())

# %% [markdown]
# The ARI (adjusted Rand index) compares a draw's segmentation of the steps with the true
# one, each step labelled by its (trajectory, intention) pair: 1 is a perfect match up to
# relabelling, 0 what random labels would give.  The
# current-intention error is the total-variation distance between the policy a model predicts
# for each demonstration's *current* intention (its last step) and that intention's true
# policy, averaged over states and demonstrations: ddBNIRL-T knows which intention is active,
# ddBNIRL-S can only offer a mixture.  The last table is the convergence summary of
# ddBNIRL-T's label-invariant quantities (read as above): an R-hat above 1.01 there says
# the chains have not mixed yet, and `num_samples` should grow before these numbers are
# trusted.

# %%
write_report(ddbnirl_s, os.path.join(OUT, "ddbnirl_s.html"), title="ddBNIRL-S, subgoal grid")
write_report(ddbnirl_t, os.path.join(OUT, "report.html"), title="ddBNIRL-T, loop task")
print("reports in", OUT, f"after {time.perf_counter() - START:.0f} s")
