"""Continuum of agents: solver cost, its gradient, cost at equal error against agent Monte
Carlo, and the O(N log N) window against the dense one.

    python benchmarks/continuum.py [--quick] [--only PART ...] [--csv FILE]

``--csv`` writes the cost-at-equal-error lines (one row per PDE grid and one for the agents)
to FILE; the load average is printed before and after, since timings on a shared machine
move with it.

Everything is measured in one run, after compilation, in the library's default precision
(float32 unless JAX_ENABLE_X64 is set).  Timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.inference import continuum as ic


def _best_time(fn, repeats=5):
    jax.block_until_ready(fn())  # compile
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def solve_and_gradient(num_cells=256, num_steps=500):
    system = dc.circle_system(num_cells=num_cells, diffusion=0.1, window=math.pi / 2)
    centers = jnp.linspace(-1, 1, 7)

    def policy(w):
        return dc.rbf_policy(w, centers=centers, width=0.3, u_max=1.0)

    w0 = jnp.linspace(-2.0, 2.0, 7)
    p0 = ic.von_mises_density(num_cells, 0.0, 0.3)
    dt = ic.cfl_max_dt(system, policy(w0))
    solve = jax.jit(lambda w: ic.propagate(system, policy(w), p0, num_steps=num_steps, dt=dt))
    value = jax.jit(
        lambda w: ic.continuum_return(system, policy(w), p0, horizon=num_steps * dt, dt=dt)
    )
    grad = jax.jit(jax.value_and_grad(lambda w: ic.continuum_return(
        system, policy(w), p0, horizon=num_steps * dt, dt=dt)))  # fmt: skip
    t_solve = _best_time(lambda: solve(w0))
    t_value = _best_time(lambda: value(w0))
    t_grad = _best_time(lambda: grad(w0))
    print(f"PDE solve, {num_cells} cells x {num_steps} steps (densities kept): "
          f"{t_solve * 1e3:.2f} ms")  # fmt: skip
    print(f"  return only: {t_value * 1e3:.2f} ms; value and gradient (7 RBF weights): "
          f"{t_grad * 1e3:.2f} ms; ratio gradient/forward = {t_grad / t_value:.2f} "
          f"(vs the densities-kept solve {t_grad / t_solve:.2f}); target <= 5")  # fmt: skip


def equal_error(quick=False, tol=1e-3, rows=None):
    """Time-average r_G over T = 5 of the noisy Kuramoto model (D = 0.5, K = 2) from a von
    Mises start: coarsest PDE grid within ``tol`` of a fine reference, against the runs of
    N = 10⁴ agents whose standard error reaches ``tol``."""
    D, K, T = 0.5, 2.0, 5.0
    pol = dc.linear_policy(K)

    def pde_value(m, refine=1):
        system = dc.circle_system(num_cells=m, diffusion=D)
        dt = ic.cfl_max_dt(system, pol) / refine
        n = math.ceil(T / dt)
        p0 = ic.von_mises_density(m, 0.0, 1.0)
        f = jax.jit(lambda: ic.continuum_return(system, pol, p0, horizon=T, dt=T / n))
        return float(f()), f

    ref, _ = pde_value(1024, refine=2)
    print(f"\nEqual error (tol {tol:g}): fine-grid reference V = {ref:.6f} (1024 cells)")
    chosen = None
    for m in (16, 32, 64, 128, 256, 512):
        v, f = pde_value(m)
        err = abs(v - ref)
        seconds = _best_time(f)
        print(f"  PDE {m:4d} cells: V = {v:.6f}, |error| = {err:.2e}, {seconds * 1e3:.2f} ms")
        if rows is not None:
            rows.append({"method": "pde", "size": m, "value": v, "abs_error": err,
                         "seconds_each": seconds, "repeats": 1, "cost_s": seconds})  # fmt: skip
        if err <= tol and chosen is None:
            chosen = (m, seconds)
    m, t_pde = chosen
    print(f"  coarsest grid within tol: {m} cells, {t_pde * 1e3:.2f} ms per solve")

    n, dt, runs = 10_000, 0.005, 8 if quick else 32
    system = dc.circle_system(num_cells=64, diffusion=D)
    p0 = ic.von_mises_density(64, 0.0, 1.0)
    steps = round(T / dt)

    def mc(key):
        traj = dc.simulate_agents(key, system, pol, n, steps, dt, initial_density=p0,
                                  num_runs=runs, record_every=steps)  # fmt: skip
        return ic.return_of(traj.order_t, dt=dt)

    mc_jit = jax.jit(mc)
    vals = np.asarray(mc_jit(jax.random.key(0)))
    t_batch = _best_time(lambda: mc_jit(jax.random.key(1)), repeats=2)
    sd = vals.std(ddof=1)
    need = math.ceil((sd / tol) ** 2)
    bias = vals.mean() - ref
    t_mc = need * t_batch / runs
    print(f"  agents N = {n}: per-run sd {sd:.2e}; runs for standard error {tol:g}: {need}; "
          f"{t_batch / runs * 1e3:.1f} ms per run; cost {t_mc:.3f} s")  # fmt: skip
    print(
        f"  mean over {runs} runs - reference = {bias:+.2e} ± {sd / math.sqrt(runs):.1e} "
        "(finite-N and Euler-Maruyama bias do not average away)"
    )
    print(f"  cost ratio agents/PDE at equal error: {t_mc / t_pde:.0f}x (goal >= 100x)")
    if rows is not None:
        rows.append({"method": f"agents N={n}", "size": n, "value": float(vals.mean()),
                     "abs_error": abs(bias), "seconds_each": t_batch / runs, "repeats": need,
                     "cost_s": t_mc, "sd_per_run": float(sd), "pde_cells": m,
                     "pde_cost_s": t_pde, "ratio": t_mc / t_pde})  # fmt: skip


def agent_throughput(quick=False):
    print("\nAgent simulation, window ε = 1, 20 steps: agent-steps per second")
    system = dc.circle_system(diffusion=0.2, window=1.0)
    pol = dc.linear_policy(1.0)
    sizes = (1000, 10_000) if quick else (1000, 10_000, 100_000)
    for n in sizes:
        line = f"  N = {n:6d}:"
        for method in ("sorted", "dense"):
            if method == "dense" and n > 20_000:
                line += "  dense: not run (N² pair matrix does not fit in memory)"
                continue
            f = jax.jit(lambda k, method=method, n=n: dc.simulate_agents(
                k, system, pol, n, 20, 0.01, record_every=20, method=method).order_t)  # fmt: skip
            t = _best_time(lambda f=f: f(jax.random.key(0)), repeats=3)
            line += f"  {method}: {n * 20 / t:.3g}/s"
        print(line)
    # ε = π: every agent sees every other; the simulator uses the totals (O(N), no sort).
    # A window just below π takes the sorted path on the same data: their ratio is the saving.
    print("\nAgent simulation, ε = π (totals) against ε = π − 1e-6 (sorted), 20 steps")
    for n in sizes:
        rates = []
        for eps in (math.pi, math.pi - 1e-6):
            sys_eps = dc.circle_system(diffusion=0.2, window=eps)
            f = jax.jit(lambda k, s=sys_eps, n=n: dc.simulate_agents(
                k, s, pol, n, 20, 0.01, record_every=20).order_t)  # fmt: skip
            rates.append(n * 20 / _best_time(lambda f=f: f(jax.random.key(0)), repeats=3))
        print(f"  N = {n:6d}:  totals {rates[0]:.3g}/s  sorted {rates[1]:.3g}/s  "
              f"ratio {rates[0] / rates[1]:.1f}x")  # fmt: skip


PARTS = ("solve", "equal-error", "throughput")


def _load():
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and sizes")
    ap.add_argument("--only", nargs="+", choices=PARTS, default=PARTS, help="parts to run")
    ap.add_argument("--csv", help="write the cost-at-equal-error rows to this file")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, device {jax.devices()[0]}, x64 = {jax.config.jax_enable_x64}")
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, {os.cpu_count()} CPUs, "
          f"{_load()}")  # fmt: skip
    rows = []
    if "solve" in args.only:
        solve_and_gradient()
    if "equal-error" in args.only:
        equal_error(args.quick, rows=rows)
    if "throughput" in args.only:
        agent_throughput(args.quick)
    print(f"\n{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, {_load()}")
    if args.csv and rows:
        fields = list(dict.fromkeys(k for r in rows for k in r))
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
