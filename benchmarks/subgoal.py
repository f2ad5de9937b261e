"""Part II performance: subgoal Q tables, subgoal-kernel sweeps, and the memory they hold.

* ``subgoal_q_values`` for a 20 × 20 grid world (G = S = 400, 4 actions) and a sparse random
  MDP (S = 1 000, 4 actions, 3-5 successors): one batched call against a Python loop of
  single jitted solves (the same measurement as ``benchmarks/planning.py``);
* sweeps per second of the BNIRL, ddBNIRL-S and ddBNIRL-T kernels at those sizes (jitted
  kernel step, one chain, after compilation);
* bytes of the subgoal score tables and of what each kernel keeps.

Run: ``make bench`` (or ``python benchmarks/subgoal.py [--quick]``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

from behaviorzoo.datasets import gridworld, sample_trajectories
from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.numpyro.kernels import kernel_for
from behaviorzoo.models import subgoal as sg

sys.path.insert(0, str(Path(__file__).parent))
from planning import bench_subgoals  # noqa: E402  (the shared batched-vs-loop measurement)

MODELS = {
    "bnirl": sg.bnirl_model,
    "ddbnirl-s": sg.ddbnirl_s_model,
    "ddbnirl-t": sg.ddbnirl_t_model,
}


def mib(nbytes: float) -> str:
    return f"{nbytes / 2**20:7.2f} MiB"


def bench_sweeps(label, mdp, demos, num_sweeps):
    print(
        f"\n[kernel sweeps] {label}: S = {mdp.num_states}, A = {mdp.num_actions}, "
        f"{int(np.asarray(demos.mask).sum())} observed steps"
    )
    for name, model in MODELS.items():
        kw = {"mdp": mdp}
        kernel, _ = kernel_for(model, (demos,), kw)
        problem = kernel.problem  # the one read of the model
        state = kernel.init(jax.random.PRNGKey(0), 0, None, (demos,), kw)
        step = jax.jit(lambda s, k=kernel, kw=kw: k.sample(s, (demos,), kw))
        t0 = time.perf_counter()
        state = step(state)
        jax.block_until_ready(state)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(num_sweeps):
            state = step(state)
        jax.block_until_ready(state)
        dt = (time.perf_counter() - t0) / num_sweeps
        stats = np.asarray(state.inner.stats)
        prior_bytes = sum(np.asarray(x).nbytes for x in jax.tree.leaves(problem.data.prior))
        print(
            f"  {name:<10} M = {problem.spec.num_customers:5d} customers, "
            f"sweep {problem.spec.sweep:<11}"
            f" {1 / dt:8.1f} sweeps/s  ({dt * 1e3:7.2f} ms/sweep, compile {compile_s:.1f} s, "
            f"{int(state.num_tables)} tables)"
        )
        print(f"  {'':<10} holds: statistics {mib(stats.nbytes)}, link prior {mib(prior_bytes)}")


def memory_report(label, mdp, demos):
    steps = sg.observed_steps(demos, mdp)
    cand = sg.candidate_states(None, mdp, steps)
    scores = sg.subgoal_scores(mdp, cand)
    G, S, A = scores.shape
    n = steps.state.shape[0]
    visited = sg.candidate_states("visited", mdp, steps)
    print(f"\n[memory] {label}: G = {G}, S = {S}, A = {A}, N = {n} steps")
    print(
        f"  score table Q• [G, S, A]        {mib(scores.nbytes)}  (one copy per fit, or passed in;"
        " Q* itself is not kept)"
    )
    print(
        f"  per-step gather [G, N, A]        {mib(G * n * A * scores.itemsize)}  (transient, "
        "only when β is sampled)"
    )
    itemsize = np.dtype(np.float64 if jax.config.jax_enable_x64 else np.float32).itemsize
    print(f"  statistics ℓ [M, G], M = S       {mib(S * G * itemsize)}  (ddBNIRL-S)")
    print(
        f"  with candidates='visited' G = {len(visited)}: score table "
        f"{mib(len(visited) * S * A * scores.itemsize)}"
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    args = p.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; x64 {jax.config.jax_enable_x64}")
    side, S_rand, sweeps = (8, 100, 5) if args.quick else (20, 1000, 20)
    grid = gridworld(side, side, actions=4, slip=0.1)
    rand_task = tasks.random_subgoal_task(jax.random.PRNGKey(1), S_rand)
    if not args.quick:
        bench_subgoals(grid, f"grid world {side}x{side} (sparse)", 200)
        bench_subgoals(rand_task.mdp, f"random MDP S = {S_rand} (sparse)", 200)
    xy = np.asarray(grid.coords)
    goals = [0, side - 1, side * (side - 1), side * side - 1]  # the four corners
    assign = (xy[:, 0] >= side / 2).astype(int) + 2 * (xy[:, 1] >= side / 2).astype(int)
    pol = tasks.subgoal_policies(grid, goals)
    expert = pol[assign, np.arange(grid.num_states)]
    gdemos = sample_trajectories(jax.random.PRNGKey(2), grid, expert, 20, 20)
    uniform = np.full(S_rand, 1.0 / S_rand)
    rdemos = sample_trajectories(
        jax.random.PRNGKey(3), rand_task.mdp, rand_task.expert, 50, 10, initial=uniform
    )
    memory_report(f"grid world {side}x{side}", grid, gdemos)
    memory_report(f"random MDP S = {S_rand}", rand_task.mdp, rdemos)
    bench_sweeps(f"grid world {side}x{side}, 20 x 20 steps", grid, gdemos, sweeps)
    bench_sweeps(f"random MDP S = {S_rand}, 50 x 10 steps", rand_task.mdp, rdemos, sweeps)


if __name__ == "__main__":
    main()
