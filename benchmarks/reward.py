"""Bayesian IRL benchmark: the gradient of the soft-value-iteration likelihood, and NUTS.

Run with ``env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE .venv/bin/python benchmarks/reward.py``.
Everything is float32, JAX's default.  All figures are measured in this one run:

* gradient of the log likelihood ``Σ_t log softmax(Q_R)(a_t | s_t)`` of ``models/reward.py``
  with respect to the reward, at S = 2000, A = 8 (a dense MDP and a sparse one with K = 8
  successors), against the forward solve alone: implicit differentiation at the fixed point
  (``planning.soft_bellman_fixed_point``, target ≤ 3×) and the unrolled loop;
* compiled temporary memory (XLA ``memory_analysis``) of both gradients at 1×, 2× and 4× the
  default number of backups (implicit: flat; unrolled: grows with the iteration count);
* NUTS on ``boltzmann_irl_model`` with one-hot state features on the circular grid task
  (state-only demonstrations of the bundled ``circular-grid`` dataset at radius 10, S = 441;
  re-simulated demonstrations of the circling expert on smaller grids for the scaling): wall
  time, minimum and median bulk ESS over the weights, ESS per second.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets import (
    MDP,
    Trajectories,
    circular_grid_expert,
    circular_task_grid,
    load_dataset,
    random_mdp,
    sample_trajectories,
)
from behaviorzoo.inference import diagnostics, planning


def best_of(fn, args, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def dense_random_mdp(rng, S, A, K):
    """A dense ``[S, A, S]`` MDP with K random successors per (s, a)."""
    T = np.zeros((S, A, S), np.float32)
    for a in range(A):
        idx = np.argsort(rng.random((S, S)), axis=1)[:, :K]
        T[np.arange(S)[:, None], a, idx] = rng.dirichlet(np.ones(K), size=S)
    return MDP(transitions=T)


def log_likelihood_fn(states, actions, discount, num_iterations, gradient):
    """``(mdp, reward) -> Σ_t log softmax(Q)(a_t | s_t)``; the MDP is an argument of the
    compiled function (a closed-over [S, A, S] constant would be constant-folded by XLA)."""

    def ll(reward, mdp):
        _, q = planning.soft_bellman_fixed_point(
            mdp, reward, discount, num_iterations=num_iterations, gradient=gradient
        )
        return jnp.sum(jax.nn.log_softmax(q, -1)[states, actions])

    return ll


def temp_bytes(fn, *args) -> float:
    analysis = jax.jit(fn).lower(*args).compile().memory_analysis()
    return float("nan") if analysis is None else float(analysis.temp_size_in_bytes)


def gradient_benchmark(num_states, num_actions, discount, repeats):
    rng = np.random.default_rng(0)
    n = planning.default_num_iterations(discount)
    reward = jnp.asarray(rng.normal(size=num_states), jnp.float32)
    states = jnp.asarray(rng.integers(num_states, size=2000))
    actions = jnp.asarray(rng.integers(num_actions, size=2000))
    mdps = {
        "sparse K=8": random_mdp(jax.random.PRNGKey(0), num_states, num_actions, 8),
        "dense": dense_random_mdp(rng, num_states, num_actions, 8),
    }
    print(
        f"\n== gradient of the log likelihood, S = {num_states}, A = {num_actions}, "
        f"γ = {discount}, {n} backups (float32) =="
    )
    fwd = jax.jit(lambda r, mdp: planning.soft_value_iteration(mdp, r, discount)[1])
    g_imp = jax.jit(jax.value_and_grad(log_likelihood_fn(states, actions, discount, n, "implicit")))
    g_unr = jax.jit(jax.value_and_grad(log_likelihood_fn(states, actions, discount, n, "unrolled")))
    for name, mdp in mdps.items():
        args = (reward, mdp)
        for f in (fwd, g_imp, g_unr):
            jax.block_until_ready(f(*args))
        t_fwd = best_of(fwd, args, repeats)
        t_imp = best_of(g_imp, args, repeats)
        t_unr = best_of(g_unr, args, repeats)
        diff = float(jnp.max(jnp.abs(g_imp(*args)[1] - g_unr(*args)[1])))
        scale = float(jnp.max(jnp.abs(g_unr(*args)[1])))
        print(
            f"[{name}] forward solve {t_fwd * 1e3:.1f} ms; value+gradient: implicit "
            f"{t_imp * 1e3:.1f} ms ({t_imp / t_fwd:.2f}x forward), unrolled "
            f"{t_unr * 1e3:.1f} ms ({t_unr / t_fwd:.2f}x forward); max |implicit - unrolled| "
            f"= {diff:.2e} (max |grad| {scale:.2e})"
        )
        mem = {}
        for k in (1, 2, 4):
            for grad in ("implicit", "unrolled"):
                ll = log_likelihood_fn(states, actions, discount, k * n, grad)
                mem[grad, k] = temp_bytes(jax.grad(ll), *args)
        for grad in ("implicit", "unrolled"):
            row = ", ".join(f"{k * n} backups {mem[grad, k] / 2**20:.2f} MiB" for k in (1, 2, 4))
            print(f"[{name}] compiled temporary memory of the {grad} gradient: {row}")


def circular_demos(radius, num_trajectories, length, seed):
    if radius == 10:
        ds = load_dataset("circular-grid")
        return ds.mdp, ds.demos
    mdp = circular_task_grid(radius)
    policy = circular_grid_expert(mdp)
    demos = sample_trajectories(jax.random.PRNGKey(seed), mdp, policy, num_trajectories, length)
    return mdp, Trajectories(states=demos.states, mask=demos.mask)


def nuts_benchmark(radii, num_warmup, num_samples, discount):
    from numpyro.infer import MCMC, NUTS

    from behaviorzoo.models.reward import boltzmann_irl_model

    print(
        f"\n== NUTS on boltzmann_irl_model, circular grid, one-hot state features, "
        f"state-only demonstrations, γ = {discount}, {num_warmup} warm-up + {num_samples} "
        "draws, 1 chain =="
    )
    for radius in radii:
        mdp, demos = circular_demos(radius, 100, 10, seed=radius)
        S = mdp.num_states
        mcmc = MCMC(
            NUTS(boltzmann_irl_model),
            num_warmup=num_warmup,
            num_samples=num_samples,
            num_chains=1,
            progress_bar=False,
        )
        t0 = time.perf_counter()
        mcmc.warmup(
            jax.random.PRNGKey(0), demos, mdp=mdp, discount=discount, extra_fields=("num_steps",)
        )
        # Dispatch is asynchronous: wait for the warm-up's state, or its tail is timed as
        # sampling (which would understate ESS/s).
        jax.block_until_ready(mcmc.post_warmup_state)
        t_warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        mcmc.run(
            mcmc.post_warmup_state.rng_key,
            demos,
            mdp=mdp,
            discount=discount,
            extra_fields=("num_steps", "diverging"),
        )
        w = np.asarray(mcmc.get_samples(group_by_chain=True)["w"])
        t_run = time.perf_counter() - t0
        ess = np.array([diagnostics.effective_sample_size(w[..., f]) for f in range(S)])
        steps = np.asarray(mcmc.get_extra_fields()["num_steps"])
        div = int(np.asarray(mcmc.get_extra_fields()["diverging"]).sum())
        print(
            f"S = {S:4d}: warm-up {t_warm:.1f} s (incl. compile), sampling {t_run:.1f} s; "
            f"leapfrog steps per draw {steps.mean():.1f}; divergences {div}; bulk ESS of w "
            f"min {ess.min():.0f} / median {np.median(ess):.0f}; ESS/s min "
            f"{ess.min() / t_run:.2f} / median {np.median(ess) / t_run:.2f}; "
            f"ms per gradient ≈ {t_run / max(steps.sum(), 1) * 1e3:.1f}"
        )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=2000)
    p.add_argument("--actions", type=int, default=8)
    p.add_argument("--discount", type=float, default=0.9)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--radii", type=int, nargs="*", default=[3, 5, 7, 10])
    p.add_argument("--num-warmup", type=int, default=200)
    p.add_argument("--num-samples", type=int, default=200)
    p.add_argument("--skip-gradient", action="store_true")
    p.add_argument("--skip-nuts", action="store_true")
    args = p.parse_args()
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    if not args.skip_gradient:
        gradient_benchmark(args.states, args.actions, args.discount, args.repeats)
    if not args.skip_nuts:
        nuts_benchmark(args.radii, args.num_warmup, args.num_samples, args.discount)


if __name__ == "__main__":
    main()
