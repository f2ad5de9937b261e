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
# An expert that explains its behaviour by *subgoals*: in each context it heads for one
# state.  We fit BNIRL and ddBNIRL-S on a grid world with three regions (time-invariant
# intentions), then ddBNIRL-T on the loop task, a corridor walked back and forth, where every
# state is passed with two different intentions.  Priors, likelihoods and distances are
# arguments of the model call.  `BEHAVIORZOO_TOY=1` shrinks every size (the tests run the
# notebook that way).

# %%
import os

import jax
import numpy as np

from behaviorzoo.datasets import sample_trajectories
from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference import fit, predictive_policy, summary_table
from behaviorzoo.inference.metrics import adjusted_rand_index, policy_error
from behaviorzoo.inference.workflows.report import write_report
from behaviorzoo.models import priors, subgoal

TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = os.environ.get("BEHAVIORZOO_OUT", "out/subgoal_irl")
os.makedirs(OUT, exist_ok=True)
num_demos, num_samples = (4, 30) if TOY else (12, 500)
sampling = dict(
    num_samples=num_samples, num_warmup=num_samples // 4, num_chains=2, progress_bar=False
)

# %% [markdown]
# ## Time-invariant intentions: BNIRL vs ddBNIRL-S
#
# The subgoal Q tables of all candidates come from one batched planning call and are cached,
# so the second model plans nothing.

# %%
task = tasks.subgoal_gridworld()
mdp = task.mdp
demos = sample_trajectories(jax.random.PRNGKey(0), mdp, task.expert, num_demos, 12)
visited = np.bincount(np.asarray(demos.states).ravel(), minlength=mdp.num_states) > 0

bnirl = fit(subgoal.bnirl_model, demos, mdp=mdp, seed=0, **sampling)
ddbnirl_s = fit(
    subgoal.ddbnirl_s_model,
    demos,
    mdp=mdp,
    seed=0,
    decay=priors.ExponentialDecay(2.0),  # swap: priors.WindowDecay(3), LogisticDecay(...)
    distances="hitting-time",  # swap: "grid", or a [S, S] matrix
    **sampling,
)
for name, idata in (("BNIRL", bnirl), ("ddBNIRL-S", ddbnirl_s)):
    pi = predictive_policy(idata)  # [S, A] at every state, visited or not
    print(
        f"{name:<10} error all {policy_error(pi, task.expert):.3f}, "
        f"unvisited {policy_error(pi, task.expert, ~visited):.3f}"
    )

# %% [markdown]
# The posterior over each state's subgoal (ddBNIRL-S's customers are the states): where does
# the expert at the centre of the grid head?

# %%
post = ddbnirl_s.predictive["subgoal_posterior"].values  # [S, G]
centre = 5 + 10 * 5
top = np.argsort(post[centre])[::-1][:3]
print(
    "true subgoal:", task.goals[task.assignment[centre]], "posterior top 3:", top, post[centre, top]
)
print(summary_table(ddbnirl_s)[:2])

# %% [markdown]
# ## Swapping the likelihood: BNIRL's `exp(α Q*)` instead of the normalised `exp(β Q•)`

# %%
bnirl_lik = fit(
    subgoal.ddbnirl_s_model, demos, mdp=mdp, seed=0, likelihood="bnirl", beta=4.6, **sampling
)
pi = predictive_policy(bnirl_lik)
print(f"ddBNIRL-S with BNIRL's likelihood: error all {policy_error(pi, task.expert):.3f}")

# %% [markdown]
# ## Time-varying intentions: the loop task and ddBNIRL-T
#
# Customers are the time steps; each links back to an earlier step of its trajectory.  The
# tables segment every demonstration into intentions, which the per-state models cannot do.

# %%
loop = tasks.loop_task()
ldemos, intent = tasks.sample_intention_trajectories(jax.random.PRNGKey(1), loop, num_demos, 20)
ddbnirl_t = fit(
    subgoal.ddbnirl_t_model,
    ldemos,
    mdp=loop.mdp,
    seed=0,
    decay=priors.ExponentialDecay(10.0),  # the prior chosen on held-out loop tasks
    self_weight=0.001,  # (subgoal_time_varying.TIME_VARYING_SETTINGS)
    **sampling,
)
per_state = fit(subgoal.ddbnirl_s_model, ldemos, mdp=loop.mdp, seed=0, **sampling)
truth = loop.policies[intent[:, -1]]  # the intention at each demonstration's last step
current = ddbnirl_t.predictive["current_policy"].values  # [trajectories, S, A]
pi_s = predictive_policy(per_state)
err_t = np.mean([policy_error(current[r], truth[r]) for r in range(num_demos)])
err_s = np.mean([policy_error(pi_s, truth[r]) for r in range(num_demos)])
print(f"current-intention error: ddBNIRL-T {err_t:.3f}, ddBNIRL-S {err_s:.3f}")
z = ddbnirl_t.posterior["partition"].values.reshape(-1, intent.size)
print("segmentation ARI (last draw):", round(adjusted_rand_index(z[-1], intent.ravel()), 3))
next_step = predictive_policy(ddbnirl_t, trajectory=0)  # next-step predictive of trajectory 0
print("next-step predictive at the start state of trajectory 0:", next_step[ldemos.states[0, 0]])

# %%
write_report(ddbnirl_s, os.path.join(OUT, "ddbnirl_s.html"), title="ddBNIRL-S, subgoal grid")
write_report(ddbnirl_t, os.path.join(OUT, "report.html"), title="ddBNIRL-T, loop task")
print("reports in", OUT)
