"""Planning benchmark: soft value iteration against plain NumPy and the memory bandwidth.

Run with ``make bench`` (which unsets OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE for this command
only: on some processors they are set to work around old OpenBLAS bugs and slow a current
NumPy down, which would flatter us).  Everything is float32, JAX's default.

Printed, all measured in this one run:
* dense soft VI (S = 2000, A = 8, 200 backups): time per backup; effective bandwidth (bytes of
  transition data read per second) as a fraction of the bandwidth that NumPy's BLAS
  matrix-vector product of the same size achieves; speed-up over NumPy's BLAS form and over
  its ``einsum`` form of the same backup;
* sparse soft VI (S = 100 000, A = 8, K = 4): the same, against NumPy fancy indexing;
* batched ``subgoal_q_values`` for all G = S = 441 goals of the circular grid against a
  Python loop over single (jitted) solves;
* compile times.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets import MDP, circular_task_grid, random_mdp
from behaviorzoo.inference import planning


def best_of(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def numpy_soft_backup_blas(T2, R, V, gamma, S, A):
    Q = R[:, None] + gamma * (T2 @ V).reshape(S, A)
    m = Q.max(1)
    return m + np.log(np.exp(Q - m[:, None]).sum(1))


def numpy_soft_backup_einsum(T, R, V, gamma):
    Q = R[:, None] + gamma * np.einsum("sak,k->sa", T, V)
    m = Q.max(1)
    return m + np.log(np.exp(Q - m[:, None]).sum(1))


def numpy_soft_backup_sparse(succ, probs, R, V, gamma):
    Q = R[:, None] + gamma * (probs * V[succ]).sum(-1)
    m = Q.max(1)
    return m + np.log(np.exp(Q - m[:, None]).sum(1))


def blas_info() -> str:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return "threadpoolctl not installed"
    rows = [
        f"{d.get('internal_api')} {d.get('version')} {d.get('architecture')} "
        f"threads={d.get('num_threads')}"
        for d in threadpool_info()
        if d.get("user_api") == "blas"
    ]
    return "; ".join(rows) or "no BLAS found"


def soft_vi_fn(num_iterations):
    @jax.jit
    def run(mdp, reward):
        return planning.soft_value_iteration(
            mdp, reward, 0.95, temperature=1.0, num_iterations=num_iterations
        )[0]

    return run


def bench_dense(S, A, iters, numpy_iters):
    rng = np.random.default_rng(0)
    T = rng.random((S, A, S), dtype=np.float32)
    T /= T.sum(-1, keepdims=True)
    mdp = MDP(transitions=T)
    R = rng.normal(size=S).astype(np.float32)
    V0 = np.zeros(S, np.float32)
    run = soft_vi_fn(iters)
    t0 = time.perf_counter()
    run(mdp, jnp.asarray(R)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t_jax = best_of(lambda: run(mdp, jnp.asarray(R)).block_until_ready(), 3) / iters
    T2 = T.reshape(S * A, S)
    t_matvec = best_of(lambda: T2 @ V0, 10)
    t_blas = (
        best_of(
            lambda: [numpy_soft_backup_blas(T2, R, V0, 0.95, S, A) for _ in range(numpy_iters)], 3
        )
        / numpy_iters
    )
    t_einsum = (
        best_of(lambda: [numpy_soft_backup_einsum(T, R, V0, 0.95) for _ in range(numpy_iters)], 2)
        / numpy_iters
    )
    nbytes = T.nbytes
    ours = np.asarray(run(mdp, jnp.asarray(R)))
    V = V0
    for _ in range(iters):
        V = numpy_soft_backup_blas(T2, R, V, 0.95, S, A)
    err = float(np.max(np.abs(ours - V)) / np.max(np.abs(V)))
    print(
        f"\n[dense soft VI] S={S} A={A}, transition data {nbytes / 2**20:.0f} MiB, {iters} backups"
    )
    print(f"  time per backup            {t_jax * 1e3:8.2f} ms   (compile {compile_s:.2f} s)")
    print(
        f"  BLAS matvec alone          {t_matvec * 1e3:8.2f} ms   "
        f"-> machine bandwidth {nbytes / t_matvec / 1e9:.2f} GB/s"
    )
    print(
        f"  effective bandwidth        {nbytes / t_jax / 1e9:8.2f} GB/s = "
        f"{t_matvec / t_jax:.2f} of the BLAS matvec   (target >= 0.7)"
    )
    print(f"  speed-up vs NumPy BLAS form {t_blas / t_jax:7.2f}x   (target >= 1)")
    print(f"  speed-up vs NumPy einsum    {t_einsum / t_jax:7.2f}x   (target >= 2)")
    print(f"  max relative difference to NumPy after {iters} backups: {err:.1e}")
    return t_matvec, nbytes


def bench_sparse(S, A, K, iters, numpy_iters, machine_bw):
    mdp = random_mdp(jax.random.PRNGKey(0), S, A, K)
    succ = np.asarray(mdp.successors)
    probs = np.asarray(mdp.probs, np.float32)
    rng = np.random.default_rng(1)
    R = rng.normal(size=S).astype(np.float32)
    V0 = np.zeros(S, np.float32)
    run = soft_vi_fn(iters)
    t0 = time.perf_counter()
    run(mdp, jnp.asarray(R)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t_jax = best_of(lambda: run(mdp, jnp.asarray(R)).block_until_ready(), 3) / iters
    t_np = (
        best_of(
            lambda: [
                numpy_soft_backup_sparse(succ, probs, R, V0, 0.95) for _ in range(numpy_iters)
            ],
            3,
        )
        / numpy_iters
    )
    nbytes = succ.nbytes + probs.nbytes
    ours = np.asarray(run(mdp, jnp.asarray(R)))
    V = V0
    for _ in range(iters):
        V = numpy_soft_backup_sparse(succ, probs, R, V, 0.95)
    err = float(np.max(np.abs(ours - V)) / np.max(np.abs(V)))
    print(
        f"\n[sparse soft VI] S={S} A={A} K={K}, successor lists {nbytes / 2**20:.0f} MiB, "
        f"{iters} backups"
    )
    print(f"  time per backup            {t_jax * 1e3:8.2f} ms   (compile {compile_s:.2f} s)")
    print(
        f"  effective bandwidth        {nbytes / t_jax / 1e9:8.2f} GB/s = "
        f"{nbytes / t_jax / machine_bw:.2f} of the BLAS matvec bandwidth (reported)"
    )
    print(f"  speed-up vs NumPy indexing {t_np / t_jax:7.2f}x   (target >= 5)")
    print(f"  max relative difference to NumPy after {iters} backups: {err:.1e}")


def bench_subgoals(mdp, label, iters):
    S = mdp.num_states
    t0 = time.perf_counter()
    planning.subgoal_q_values(mdp, discount=0.9, num_iterations=iters).block_until_ready()
    compile_s = time.perf_counter() - t0
    t_batched = best_of(
        lambda: planning.subgoal_q_values(
            mdp, discount=0.9, num_iterations=iters
        ).block_until_ready(),
        3,
    )

    single = jax.jit(lambda m, r: planning.value_iteration(m, r, 0.9, num_iterations=iters)[1])
    rewards = [jax.nn.one_hot(g, S) for g in range(S)]
    single(mdp, rewards[0]).block_until_ready()

    def loop():
        for r in rewards:
            single(mdp, r).block_until_ready()

    t_loop = best_of(loop, 1)
    print(f"\n[subgoal_q_values] {label}, G = S = {S}, A = {mdp.num_actions}, {iters} backups each")
    print(f"  batched (one call)         {t_batched:8.3f} s    (compile {compile_s:.2f} s)")
    print(f"  Python loop of {S} solves {t_loop:8.3f} s")
    print(f"  speed-up                   {t_loop / t_batched:8.2f}x   (target >= 5)")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    args = p.parse_args()
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}, {jax.local_device_count()} "
        f"device(s); numpy {np.__version__}; BLAS: {blas_info()}"
    )
    if args.quick:
        t_mv, nbytes = bench_dense(300, 8, 20, 5)
        bench_sparse(5000, 8, 4, 20, 5, nbytes / t_mv)
        return
    t_mv, nbytes = bench_dense(2000, 8, 200, 20)
    bench_sparse(100_000, 8, 4, 200, 20, nbytes / t_mv)
    bench_subgoals(circular_task_grid(), "circular grid (dense)", 200)
    bench_subgoals(
        random_mdp(jax.random.PRNGKey(1), 1000, 4, (3, 5)),
        "random MDP (sparse, 3-5 successors)",
        200,
    )


if __name__ == "__main__":
    main()
