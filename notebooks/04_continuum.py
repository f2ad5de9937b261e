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
# # Part IV: a continuum of agents
#
# **Run time:** about 4 min (248 s measured) at the default size on a 2-core CPU machine
# shared with other jobs; 100 s to 150 s with `BEHAVIORZOO_TOY=1` (the size the tests run).
# The default size is a demonstration size; the paper-size runs (10 000 agents, 512 cells,
# 20 swarms with D inferred) take about half an hour and are `behaviorzoo reproduce`'s
# continuum experiments.
#
# Šošić, Zoubir & Koeppl ("Reinforcement learning in a continuum of agents", Swarm
# Intelligence 2018; thesis ch. 18–22) replace a swarm of N agents by its density and learn a
# controller for all of them through the density's evolution equation.  This notebook (1)
# checks the density equation against agents and against an exact result (the noisy Kuramoto
# model), (2) learns an aggregation controller by gradient ascent through the equation, and
# (3) goes beyond the paper: from a few snapshots of a swarm's angles it infers the swarm's
# local rule with NUTS.  `BEHAVIORZOO_TOY=1` shrinks every size (the tests run the notebook
# that way).
#
# **The paper's model.** Agents live on the circle of angles,
# `dX_n = u_n dt + √(2D) dW_n`, with a deterministic reactive policy `u_n = π_θ(Y_n)` (an RBF
# network) of the observation `Y_n`, the average of `sin(X_m − X_n)` over the neighbours in
# the angular window `|∠(X_m, X_n)| ≤ ε`, ε ∈ (0, π] (ε = π: every agent sees all others).
# The reward is the global order parameter `r_G(t) = |∫ e^{ix} p(x, t) dx|` (1: all agents at
# one angle, 0: uniform).  Without interaction the density equation is the ordinary
# Fokker–Planck equation.
#
# **What is ours** (the paper's equations, solver, algorithm and numbers are not available):
# the mean-field (McKean–Vlasov) equation in the form
# `∂_t p = −∂_x(p · π_θ(ξ(x, p))) + D ∂²_x p`, with `ξ(x, p)` the p-weighted window average
# of `sin(x' − x)`; its solver (Strang splitting: diffusion exact in time by FFT,
# finite-volume MUSCL advection with a van Leer limiter, the window average by FFT circular
# correlation; mass conserved, density kept non-negative, a CFL-violating step is an error);
# the half-open window that includes the agent itself; the `u_max · tanh` bound on the RBF
# output; D = 0.1, u_max = 1, 7 RBF centres; learning by Adam on the exact gradient through
# the solver and OpenES as a gradient-free baseline; and the behavioural-inference model
# (`models/continuum.py`) — none of which is in the paper.

# %%
import math
import os
import time
from pathlib import Path

import numpyro

numpyro.set_host_device_count(2)  # two CPU devices: the two NUTS chains run side by side

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the physics checks below are at the 1e-3 level

import arviz as az  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpyro.infer import MCMC, NUTS  # noqa: E402
from scipy import optimize, special  # noqa: E402

from behaviorzoo import plots  # noqa: E402
from behaviorzoo.datasets import continuum as dc  # noqa: E402
from behaviorzoo.inference import continuum as ic  # noqa: E402
from behaviorzoo.inference.keys import seed_key  # noqa: E402
from behaviorzoo.inference.workflows import report  # noqa: E402
from behaviorzoo.inference.workflows.experiments import continuum_common as cc  # noqa: E402
from behaviorzoo.models import continuum as mc  # noqa: E402

TOY = os.environ.get("BEHAVIORZOO_TOY") == "1"
OUT = Path(os.environ.get("BEHAVIORZOO_OUT", "out/continuum"))
OUT.mkdir(parents=True, exist_ok=True)
START = time.perf_counter()
if TOY:
    CELLS, AGENTS, AGENT_RUNS, KURAMOTO_T, GRID_SIZES = 64, 1000, 4, 8.0, (64, 128)
    HORIZON, ITERATIONS, ES_ITERATIONS, EVAL_AGENTS, EVAL_RUNS = 5.0, 30, 10, 1000, 4
    SNAP_CELLS, SNAP_AGENTS, NUM_DRAWS, NUM_SWARMS, NUM_CHAINS = 32, 1000, 80, 3, 2
    SNAP_TIMES, INFER_D = (0.5, 1.0, 2.0), False  # D known: NUTS on a ridge is slow
else:
    CELLS, AGENTS, AGENT_RUNS, KURAMOTO_T, GRID_SIZES = 128, 4000, 8, 20.0, (64, 128, 256)
    HORIZON, ITERATIONS, ES_ITERATIONS, EVAL_AGENTS, EVAL_RUNS = 10.0, 60, 30, 4000, 10
    SNAP_CELLS, SNAP_AGENTS, NUM_DRAWS, NUM_SWARMS, NUM_CHAINS = 32, 2000, 200, 4, 2
    SNAP_TIMES, INFER_D = (0.5, 1.0, 2.0), False
figures = {}  # caption -> figure, for the report
facts = {}  # name -> printed number, for the report
key = seed_key(0)

# %% [markdown]
# ## Agents vs the density equation: the noisy Kuramoto model
#
# With ε = π and the linear policy `u = K·y` the agents are the noisy Kuramoto model
# `dX_n = (K/N) Σ_m sin(X_m − X_n) dt + √(2D) dW_n`.  Its mean-field density has an exact
# theory: the uniform state is stable iff `K < 2D` (the first Fourier mode grows at rate
# `K/2 − D`), and above the threshold the stationary state is a von Mises density whose order
# parameter is the non-zero root of `r = I₁(Kr/D) / I₀(Kr/D)`.  We propagate the density from
# a von Mises start and simulate agents drawn from the same start, at one gain above and one
# below the threshold `2D = 1`.

# %%
D_K = 0.5
kuramoto = dc.circle_system(num_cells=CELLS, diffusion=D_K)  # window ε = π
p0 = ic.von_mises_density(CELLS, 0.0, 1.0)
curves = {}
dt = ic.cfl_max_dt(kuramoto, dc.linear_policy(2.0))  # one step for both gains: one compilation
steps = 4 * int(math.ceil(KURAMOTO_T / dt / 4))  # positions kept at 5 times
dt, every = KURAMOTO_T / steps, steps // 4
for gain in (2.0, 0.4):
    pol = dc.linear_policy(gain)
    p_t = np.asarray(ic.propagate(kuramoto, pol, p0, num_steps=steps, dt=dt))
    key, k = jax.random.split(key)
    traj = dc.simulate_agents(
        k, kuramoto, pol, AGENTS, steps, dt,
        initial_density=p0, num_runs=AGENT_RUNS, record_every=every,
    )  # fmt: skip
    curves[gain] = (
        np.arange(steps + 1) * dt,
        np.asarray(ic.order_parameter(p_t)),
        np.asarray(traj.order_t),
        p_t,
        np.asarray(traj.positions_t[0]),
    )


def kuramoto_root(a):
    """The non-zero root of r = I₁(ar)/I₀(ar), a = K/D > 2 (0 for a ≤ 2)."""
    if a <= 2:
        return 0.0
    return optimize.brentq(lambda r: r - special.i1(a * r) / special.i0(a * r), 1e-6, 1 - 1e-12)


for gain, (_t, r_pde, r_agents, *_) in curves.items():
    root = kuramoto_root(gain / D_K)
    print(
        f"K = {gain} (K/2 − D = {gain / 2 - D_K:+.2f}): r_G(T) PDE {r_pde[-1]:.4f}, "
        f"agents {r_agents[:, -1].mean():.4f} ± {r_agents[:, -1].std():.4f} "
        f"(N = {AGENTS}, {AGENT_RUNS} runs), Bessel root {root:.4f}"
    )
    facts[f"K = {gain}: r_G(T) PDE / agents / Bessel root"] = (
        f"{r_pde[-1]:.4f} / {r_agents[:, -1].mean():.4f} / {root:.4f}"
    )
t, r_pde, r_agents, p_t, pos = curves[2.0]
# RMS gap between the agents' r_G(t) and the PDE's, over time and runs
gap = np.sqrt(np.mean((r_agents - r_pde) ** 2))
print(
    f"RMS |r_G agents − r_G PDE| at K = 2: {gap:.4f} (finite-N noise ≈ 1/√N = {AGENTS**-0.5:.4f})"
)
facts["RMS r_G gap agents vs PDE (K = 2)"] = f"{gap:.4f}"

# the stationary r_G against the Bessel root, by grid size (the error is the grid's)
root = kuramoto_root(2.0 / D_K)
for m in GRID_SIZES:
    s_m = kuramoto.replace(num_cells=m)
    dt_m = ic.cfl_max_dt(s_m, dc.linear_policy(2.0))
    n_m = int(math.ceil(KURAMOTO_T / dt_m))
    z = ic.first_moment_trajectory(s_m, dc.linear_policy(2.0), ic.von_mises_density(m, 0.0, 1.0),
                                   num_steps=n_m, dt=KURAMOTO_T / n_m)  # fmt: skip
    err = float(np.hypot(*np.asarray(z[-1]))) - root
    print(f"K = 2, {m:>3} cells: r_G(T) − r* = {err:+.1e}")
    facts[f"K = 2, {m} cells: r_G(T) − Bessel root {root:.4f}"] = f"{err:+.1e}"

fig, axes = plt.subplots(1, 2, figsize=(13, 4))
order_curves = {}
for gain, (_t, r_pde, r_agents, *_) in curves.items():
    order_curves[f"PDE, K = {gain}"] = r_pde
    order_curves[f"agents, K = {gain}"] = r_agents  # [runs, steps + 1]: a 10–90 % band
plots.plot_order_parameter(
    order_curves, times=np.arange(steps + 1) * dt, ylabel="order parameter r_G(t)",
    ax=axes[0], title=f"noisy Kuramoto, D = {D_K} (dotted: Bessel root at K = 2)",
)  # fmt: skip
axes[0].axhline(kuramoto_root(2.0 / D_K), color="k", ls=":", lw=1)
axes[0].set(xlabel="time t", ylim=(0, 1))
snap_labels = [f"t = {j * every * dt:.1f}" for j in range(pos.shape[0])]
plots.plot_density(
    p_t[::every][: pos.shape[0]], labels=snap_labels, ax=axes[1],
    title="K = 2: PDE density (lines) vs agents (histograms)",
)  # fmt: skip
for j, line in enumerate(axes[1].lines[: pos.shape[0]]):
    axes[1].hist(pos[j], bins=32, range=(0, 2 * np.pi), density=True, histtype="step",
                 color=line.get_color(), alpha=0.7)  # fmt: skip
fig.tight_layout()
figures["Noisy Kuramoto: order parameter over time (PDE vs agents) and densities"] = fig

# %% [markdown]
# Above the threshold the density settles near the Bessel root (the grid error shrinks at
# second order in the cell width; at 256 cells it is ~1e-4); below it the density returns to
# uniform.  The agents follow the PDE up to finite-N fluctuations — note that a finite swarm
# starting uniform has `r_G ≈ √π/(2√N)`, a bias that does not average away over runs, and the
# agents' mean phase wanders slowly, so their histograms drift relative to the PDE density.

# %% [markdown]
# ## Learning an aggregation controller through the PDE
#
# The return is the time-averaged order parameter over `[0, T]` from a near-uniform start
# `p_0 ∝ 1 + 0.1 cos x`; the controller is `u(y) = u_max tanh(Σ_c w_c exp(−(y − c)²/2σ²))`
# with 7 centres in `[−1, 1]`.  The PDE's return is a deterministic, differentiable function
# of `w`, so Adam on its exact gradient (`jax.grad` through the solver) is our learning
# method; OpenES (antithetic pairs, centred ranks) is the gradient-free baseline.

# %%
system = dc.circle_system(num_cells=CELLS, diffusion=cc.DIFFUSION)  # ε = π
centers = jnp.linspace(-1.0, 1.0, cc.RBF_CENTERS)
density0 = cc.near_uniform(CELLS)


def controller(w):
    return dc.rbf_policy(w, centers=centers, width=cc.RBF_WIDTH, u_max=cc.U_MAX)


rl_steps = int(math.ceil(HORIZON / ic.cfl_max_dt(system, controller(jnp.zeros(7)))))
rl_dt = HORIZON / rl_steps


def pde_return(w, key=None):
    return ic.continuum_return(system, controller(w), density0, horizon=HORIZON, dt=rl_dt)


key, k0, k1, k2 = jax.random.split(key, 4)
w0 = 0.1 * jax.random.normal(k0, (cc.RBF_CENTERS,))
t0 = time.perf_counter()
grad_fit = ic.gradient_ascent(k1, pde_return, w0, num_iterations=ITERATIONS, learning_rate=0.1)
t_grad = time.perf_counter() - t0
t0 = time.perf_counter()
es_fit = ic.openes(
    k2, pde_return, w0, num_iterations=ES_ITERATIONS, population=8, sigma=0.2, learning_rate=0.1
)
t_es = time.perf_counter() - t0
for name, res, secs in (("gradient", grad_fit, t_grad), ("OpenES", es_fit, t_es)):
    v = np.asarray(res.value_t)
    print(
        f"{name:<8} return {v[0]:.3f} → {float(pde_return(res.params)):.3f} in {v.size} "
        f"iterations ({secs:.1f} s with compilation)"
    )
    facts[f"{name}: PDE return, start → learned ({v.size} iterations)"] = (
        f"{v[0]:.3f} → {float(pde_return(res.params)):.3f}"
    )

y = jnp.linspace(-1, 1, 201)
u_grad = np.asarray(controller(grad_fit.params)(y, 0 * y))
odd = np.max(np.abs(u_grad + u_grad[::-1]))
slope0 = float(jax.grad(lambda s: controller(grad_fit.params)(s, 0.0))(0.0))
print(f"learned u(y): u'(0) = {slope0:.2f}, max |u(y) + u(−y)| = {odd:.3f}")
facts["learned controller: u'(0), max |u(y) + u(−y)|"] = f"{slope0:.2f}, {odd:.3f}"
fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
axes[0].plot(y, u_grad, lw=2, label="gradient through the PDE")
axes[0].plot(y, np.asarray(controller(es_fit.params)(y, 0 * y)), lw=2, label="OpenES")
axes[0].plot(y, np.asarray(controller(w0)(y, 0 * y)), "k:", label="initial")
axes[0].axhline(0, color="k", lw=0.5)
axes[0].axvline(0, color="k", lw=0.5)
axes[0].set(xlim=(-1, 1), ylim=(-1.05 * cc.U_MAX, 1.05 * cc.U_MAX), xlabel="observation y",
            ylabel="control u", title="learned aggregation controllers")  # fmt: skip
axes[0].legend(fontsize=8)
axes[1].plot(np.asarray(grad_fit.value_t), label="gradient")
axes[1].plot(np.asarray(es_fit.value_t), label="OpenES")
axes[1].set(xlabel="iteration", ylabel="PDE return (mean r_G over [0, T])")
axes[1].legend(fontsize=8)
figures["Learned controllers u(y) and the return while learning"] = fig

# %% [markdown]
# ## The learned controller in the PDE and in agents
#
# A positive `u` drifts an agent toward larger angles, and `y > 0` means the neighbours lie
# ahead: an aggregating controller is odd and increasing.  We evaluate it in the PDE and in
# fresh agent simulations drawn from the same start.

# %%
p_learned = np.asarray(ic.propagate(system, controller(grad_fit.params), density0,
                                    num_steps=rl_steps, dt=rl_dt))  # fmt: skip
r_learned = np.asarray(ic.order_parameter(p_learned))
every = max(1, rl_steps // 10)  # positions at about 10 times, for the heat map
while rl_steps % every:
    every -= 1
key, k = jax.random.split(key)
eval_traj = dc.simulate_agents(
    k, system, controller(grad_fit.params), EVAL_AGENTS, rl_steps, rl_dt,
    initial_density=density0, num_runs=EVAL_RUNS, record_every=every,
)  # fmt: skip
r_eval = np.asarray(eval_traj.order_t)  # [runs, steps + 1]
ret_agents = np.asarray(ic.return_of(r_eval, dt=rl_dt))
print(
    f"PDE: return {float(ic.return_of(r_learned, dt=rl_dt)):.3f}, r_G(T) = {r_learned[-1]:.3f}; "
    f"agents (N = {EVAL_AGENTS}, {EVAL_RUNS} runs): return {ret_agents.mean():.3f} ± "
    f"{ret_agents.std():.3f}, r_G(T) = {r_eval[:, -1].mean():.3f} ± {r_eval[:, -1].std():.3f}"
)
facts["learned controller, r_G(T): PDE / agents"] = (
    f"{r_learned[-1]:.3f} / {r_eval[:, -1].mean():.3f} ± {r_eval[:, -1].std():.3f}"
)
fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), gridspec_kw={"width_ratios": [2, 1]})
im = axes[0].imshow(p_learned.T, origin="lower", aspect="auto", cmap="magma",
                    extent=(0, HORIZON, 0, 2 * np.pi))  # fmt: skip
fp = np.asarray(eval_traj.positions_t[0, :, :200])  # 200 agents of the first run
ta = np.arange(fp.shape[0]) * every * rl_dt
axes[0].scatter(np.repeat(ta, fp.shape[1]), fp.ravel(), s=1.5, c="c", alpha=0.5,
                label="200 agents")  # fmt: skip
axes[0].set(xlabel="time t", ylabel="angle x", title="PDE density under the learned controller")
axes[0].legend(loc="upper right", fontsize=7)
fig.colorbar(im, ax=axes[0], label="p(x, t)")
tt = np.arange(rl_steps + 1) * rl_dt
axes[1].plot(tt, r_learned, lw=2, label="PDE")
axes[1].plot(tt, r_eval.mean(0), "--", label=f"agents, N = {EVAL_AGENTS} (mean)")
axes[1].set(xlabel="time t", ylabel="r_G(t)", ylim=(0, 1))
axes[1].legend(fontsize=8)
figures["Density from a near-uniform start under the learned controller; r_G in PDE and agents"] = (
    fig
)
frames = np.arange(0, rl_steps + 1, max(1, rl_steps // 60))  # about 60 frames
gif = plots.animate_density(p_learned[frames], OUT / "density.gif", times=frames * rl_dt, fps=12)

# %% [markdown]
# ## Beyond the paper: behavioural inference from snapshots
#
# Someone watches swarms that follow `u = K·y` with unknown gain K and noise D, from a known
# von Mises start, and records all agents' angles at three times.  The model
# (`models/continuum.py`) puts `K ~ Uniform(0, 3)` and a log-normal prior on D, and scores
# every observed angle under the PDE density at its snapshot time (an N → ∞ approximation:
# the angles within a snapshot are treated as independent).  NUTS differentiates through the
# solver.  We plant K = 1.5, D = 0.3 in a few independent swarms, simulated with *agents*, not
# with the PDE; the model's plate `swarms` gives each swarm its own (K, D) and fits them all in
# one NUTS run (the posterior factorises over swarms).

# %%
K_TRUE, D_TRUE = 1.5, 0.3
snap_system = dc.circle_system(num_cells=SNAP_CELLS, diffusion=D_TRUE)
snap_p0 = ic.von_mises_density(SNAP_CELLS, 0.0, 1.0)
snap_dt = mc.model_dt(snap_system, max_speed=3.0)  # CFL at the prior's largest gain
snap_steps = tuple(round(t / snap_dt) for t in SNAP_TIMES)
key, k_sim, k_mcmc = jax.random.split(key, 3)
swarms = dc.simulate_agents(k_sim, snap_system, dc.linear_policy(K_TRUE), SNAP_AGENTS,
                            snap_steps[-1], snap_dt, initial_density=snap_p0,
                            num_runs=NUM_SWARMS)  # fmt: skip
snapshots = swarms.positions_t[:, jnp.array(snap_steps)]  # [B, 3, n]
mcmc = MCMC(NUTS(mc.continuum_model), num_warmup=NUM_DRAWS, num_samples=NUM_DRAWS,
            num_chains=NUM_CHAINS, progress_bar=True,
            chain_method="parallel" if jax.local_device_count() >= NUM_CHAINS else "sequential",
            )  # fmt: skip
t0 = time.perf_counter()
mcmc.run(k_mcmc, snapshots, system=snap_system, density0=snap_p0, snapshot_steps=snap_steps,
         dt=snap_dt, gain_max=3.0, infer_diffusion=INFER_D)  # fmt: skip
samples = jax.block_until_ready(mcmc.get_samples())  # dispatch is asynchronous: wait
t_mcmc = time.perf_counter() - t0
idata = az.from_numpyro(mcmc)  # posterior [chain, draw, swarm], sample_stats, log_likelihood
parameters = ["gain", "diffusion"] if INFER_D else ["gain"]
summary = az.summary(idata, var_names=parameters, round_to=3)
print(summary.to_string())
az.plot_trace(idata, var_names=parameters, figsize=(10, 2.5 * len(parameters)))
plt.gcf().suptitle("NUTS: trace and density of every swarm's parameters, per chain")
plt.tight_layout()
k_draws = np.asarray(samples["gain"])  # [S, B]
d_draws = np.asarray(samples["diffusion"]) if INFER_D else np.full_like(k_draws, D_TRUE)
k_lo, k_hi = np.quantile(k_draws, [0.05, 0.95], axis=0)
covered = (k_lo <= K_TRUE) & (K_TRUE <= k_hi)
print(
    f"NUTS {NUM_CHAINS} chain(s) × ({NUM_DRAWS} + {NUM_DRAWS}) draws, {NUM_SWARMS} swarms of "
    f"{SNAP_AGENTS} agents, {t_mcmc:.1f} s; planted K = {K_TRUE}, D = {D_TRUE} "
    f"({'inferred' if INFER_D else 'known'})"
)
for b in range(NUM_SWARMS):
    line = f"{k_draws[:, b].mean():.3f} ± {k_draws[:, b].std():.3f}"
    if INFER_D:
        line += f"; D = {d_draws[:, b].mean():.3f} ± {d_draws[:, b].std():.3f}, corr(K, D) = "
        line += f"{np.corrcoef(k_draws[:, b], d_draws[:, b])[0, 1]:.2f}"
    print(f"  swarm {b}: K = {line} (90 % interval of K [{k_lo[b]:.2f}, {k_hi[b]:.2f}])")
    facts[f"swarm {b}: posterior K (planted {K_TRUE})"] = line
print(f"90 % intervals of K cover the planted gain in {covered.sum()} of {NUM_SWARMS} swarms")
spread = k_draws.mean(0).std(ddof=1) if NUM_SWARMS > 1 else float("nan")
print(
    f"spread of posterior means over swarms {spread:.3f}; "
    f"mean posterior sd {k_draws.std(0).mean():.3f}"
)
facts["K: spread of posterior means over swarms / mean posterior sd"] = (
    f"{spread:.3f} / {k_draws.std(0).mean():.3f}"
)
facts["90 % intervals of K covering the planted gain"] = f"{covered.sum()} of {NUM_SWARMS}"
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for b in range(NUM_SWARMS):
    axes[0].hist(k_draws[:, b], bins=20, density=True, alpha=0.5, label=f"swarm {b}")
    if INFER_D:
        axes[1].scatter(k_draws[:, b], d_draws[:, b], s=4, alpha=0.5)
if not INFER_D:  # D known: the intervals of K per swarm
    mid = k_draws.mean(0)
    axes[1].errorbar(mid, np.arange(NUM_SWARMS), xerr=[mid - k_lo, k_hi - mid], fmt="o",
                     capsize=3)  # fmt: skip
    axes[1].axvline(K_TRUE, color="k", ls="--", label="planted K")
    axes[1].set_yticks(range(NUM_SWARMS))
axes[0].axvline(K_TRUE, color="k", ls="--", label="planted K")
axes[0].axhline(1 / 3, color="grey", ls=":", label="prior")
axes[0].set(xlabel="gain K", ylabel="posterior density")
axes[0].legend(fontsize=7)
if INFER_D:
    axes[1].plot([K_TRUE], [D_TRUE], "k*", ms=12, label="planted")
    axes[1].set(xlabel="gain K", ylabel="diffusion D", title="joint posteriors (a colour a swarm)")
else:
    axes[1].set(xlabel="gain K", ylabel="swarm", title="posterior mean and 90 % interval of K")
axes[1].legend(fontsize=8)
xs = dc.cell_centers(SNAP_CELLS)
p_hat = np.asarray(ic.propagate(snap_system.replace(diffusion=float(d_draws[:, 0].mean())),
                                dc.linear_policy(float(k_draws[:, 0].mean())), snap_p0,
                                num_steps=snap_steps[-1], dt=snap_dt))  # fmt: skip
for i, s in enumerate(snap_steps):
    axes[2].hist(np.asarray(snapshots[0, i]), bins=24, range=(0, 2 * np.pi), density=True,
                 histtype="step", color=f"C{i}")  # fmt: skip
    axes[2].plot(xs, p_hat[s], color=f"C{i}", lw=2, label=f"t = {s * snap_dt:.2f}")
axes[2].set(xlabel="angle x", ylabel="density", title="swarm 0: snapshots vs fitted PDE")
axes[2].legend(fontsize=8)
figures["Behavioural inference: posteriors of K and D against the planted values"] = fig

# %% [markdown]
# How to read the summary: one row per swarm (`gain[b]` is swarm b's K; with D inferred also
# `diffusion[b]`): `mean`, `sd` and the 94 % interval `hdi_3%`–`hdi_97%` of the posterior,
# the Monte Carlo errors, the effective sample sizes `ess_bulk`, `ess_tail` (aim for 100 per
# chain) and `r_hat` (above 1.01: the chains disagree).  K and D are identifiable
# parameters, so their summary is meaningful as it is.  The lines after it give each swarm's
# posterior mean ± sd of K with its 90 % interval, how many of these intervals cover the
# planted K, the spread of the posterior means across swarms and the typical posterior sd
# (if the posterior is calibrated, the two are about equal).

# %% [markdown]
# K and D are far from independent in the posterior: the snapshots mostly constrain how fast
# the swarm contracts, and a larger gain with more noise contracts at a similar rate (near the
# uniform state the first mode grows at `K/2 − D`), so each posterior is a tilted ridge and a
# swarm's estimate can sit well off the planted point along it (NUTS on such a ridge needs
# deep trees, which is why the toy run fixes D with `infer_diffusion=False`; K alone is
# sharply identified).
#
# A caveat on calibration: the likelihood treats a snapshot's angles as independent draws from
# the mean-field density started at the *known* `p_0`, but a real swarm of N agents starts
# from an N-sample of `p_0` whose order parameter is off by O(1/√N), and aggregation amplifies
# that deviation — the same order as the posterior width that N angles give.  On
# agent-simulated swarms the intervals can therefore cover the planted value less often than
# their nominal 90 %, most visibly with D known (narrow intervals); simulation-based
# calibration on data drawn from the model itself does not see this.

# %% [markdown]
# ## The report
#
# One page in the style of every behaviorzoo report (the shared writer of
# `behaviorzoo.inference.workflows.report`): the settings, the printed numbers, the ArviZ
# summary, the figures and an animation of the density under the learned controller.

# %%
settings = {
    "size": f"{'toy' if TOY else 'default'}: {CELLS} cells",
    "Kuramoto check": f"D = {D_K}, {AGENTS} agents × {AGENT_RUNS} runs, T = {KURAMOTO_T}",
    "aggregation": f"D = {cc.DIFFUSION}, u_max = {cc.U_MAX}, T = {HORIZON}, "
    f"{ITERATIONS} gradient / {ES_ITERATIONS} OpenES iterations, evaluated with "
    f"{EVAL_AGENTS} agents × {EVAL_RUNS} runs",
    "inference": f"{NUM_SWARMS} swarms of {SNAP_AGENTS} agents at t = {SNAP_TIMES}, D "
    f"{'inferred' if INFER_D else 'known'}, {SNAP_CELLS} cells, NUTS {NUM_CHAINS} chain(s) × "
    f"{NUM_DRAWS} draws",
}
summary_rows = [{"variable": name, **row} for name, row in summary.to_dict("index").items()]
blocks = [
    "<h2>Numbers</h2>",
    report.table_html([{"quantity": k, "value": v} for k, v in facts.items()]),
    "<h2>Behavioural inference: posterior summary (ArviZ)</h2>",
    report.table_html(summary_rows),
]
blocks += [report.figure_html(fig, caption) for caption, fig in figures.items()]
blocks.append(report.animation_html(gif, "density under the learned controller"))
page = report.html_page(
    "A continuum of agents (Šošić, Zoubir, Koeppl, Swarm Intelligence 2018)",
    blocks,
    settings=settings,
)
report.write_page(OUT / "report.html", page)
print(f"report in {OUT / 'report.html'}; {time.perf_counter() - START:.1f} s")
