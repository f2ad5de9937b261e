"""Collapsed Gibbs benchmark: ddCRP link sweeps, scaling, a NumPy reference, numpyro's sampler.

Run with ``make bench`` (OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE unset for this command only).
Printed, all measured in this one run:

* ddCRP sweeps per second for M = 441 (the circular grid), 2 000 and 10 000 customers on a
  square grid, with exponential decay (dense candidate lists) and window decay (sparse,
  the 8-neighbourhood), the log-log slope of the cost in M, compile time, and a check that
  repeated sweeps do not recompile;
* the speed-up over a plain NumPy/Python implementation of the same collapsed link sweep;
* effective samples per second of the log joint: our collapsed partition+action kernel
  against numpyro's ``DiscreteHMCGibbs`` (NUTS on the continuous sites, Gibbs on the
  discrete ones) on the finite-K clustering model, written as the uncollapsed NumPyro program
  a user would write for it;
* compile once: two fits of the demo model on different data of the same shapes, wall time
  and XLA compile time of each;
* the demo's mixing: bulk/tail ESS, R-hat and ESS/s of the log joint with one latent-action
  sweep per iteration and with the kernel's default (``components.LATENT_SWEEPS``).

``--only ddcrp --decay exponential`` (and the other parts) runs a part alone; before/after
figures against an earlier commit: ``python benchmarks/compare.py REV benchmarks/gibbs.py
--only compile``.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import gammaln

from behaviorzoo.datasets import gridworld, sample_trajectories
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference.samplers import partition
from behaviorzoo.models import policy_recognition, priors

A = 8
ALPHA = 0.5


def grid_customers(M):
    side = int(np.ceil(np.sqrt(M)))
    xy = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:M]
    return xy.astype(np.float32)


def make_prior(coords, decay):
    d = np.sqrt(((coords[:, None, :] - coords[None, :, :]) ** 2).sum(-1))
    return priors.DistanceDependentCRP(1.0, decay, d)


def random_stats(M, seed=0):
    rng = np.random.default_rng(seed)
    return rng.multinomial(3, np.full(A, 1 / A), size=M).astype(np.float32)


def jax_sweeper(prior, stats, num_sweeps):
    """The fitting kernel's partition sweep for ``prior`` (its own choice of sweep)."""
    # As in the fitting kernel: log-gamma values read from a table (a table's total count is
    # at most every customer's three actions).
    ev = partition.dirichlet_multinomial_evidence(jnp.full(A, ALPHA), 3 * stats.shape[0])
    kind, inputs = prior.sampler_sweep(), partition.sweep_inputs(prior)

    @jax.jit
    def run(key, st):
        def body(st, k):
            return partition.step(kind, k, st, stats, ev, **inputs)[0], None

        return jax.lax.scan(body, st, jax.random.split(key, num_sweeps))[0]

    M = stats.shape[0]
    st = partition.init(jnp.arange(M), jnp.arange(M), stats, M, ev)
    return run, st


def bench_ddcrp(M, decay, num_sweeps):
    coords = grid_customers(M)
    prior = make_prior(coords, decay)
    stats = jnp.asarray(random_stats(M))
    run, st = jax_sweeper(prior, stats, num_sweeps)
    t0 = time.perf_counter()
    st = run(jax.random.PRNGKey(0), st)
    jax.block_until_ready(st)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(2):
        st = run(jax.random.PRNGKey(k + 1), st)
    jax.block_until_ready(st)
    per_sweep = (time.perf_counter() - t0) / (2 * num_sweeps)
    return per_sweep, compile_s - per_sweep * num_sweeps, run._cache_size(), st


# -- a plain NumPy/Python reference of the same collapsed link sweep --------------------------
def _log_ev(counts):
    a = ALPHA + counts
    return (gammaln(a).sum(-1) - gammaln(a.sum(-1))) - (A * gammaln(ALPHA) - gammaln(A * ALPHA))


def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]  # path halving
        a = parent[a]
    return a


def numpy_ddcrp_sweep(rng, links, stats, cand, cand_lw):
    M = len(links)
    for i in range(M):
        links[i] = i
        # Tables = connected components of the undirected link graph (union-find).
        parent = np.arange(M)
        for u in range(M):
            ru, rv = _find(parent, u), _find(parent, links[u])
            if ru != rv:
                parent[ru] = rv
        labels = np.array([_find(parent, u) for u in range(M)])
        table_stats = np.zeros((M, A))
        np.add.at(table_stats, labels, stats)
        ev = _log_ev(table_stats)
        c = cand[i][cand[i] >= 0]
        lw = cand_lw[i][cand[i] >= 0]
        t_i, t_j = labels[i], labels[c]
        merged = _log_ev(table_stats[t_i] + table_stats[t_j])
        delta = np.where(t_j == t_i, 0.0, merged - ev[t_i] - ev[t_j])
        logits = lw + delta
        p = np.exp(logits - logits.max())
        links[i] = c[rng.choice(len(c), p=p / p.sum())]
    return links


def bench_numpy_reference(M, decay):
    coords = grid_customers(M)
    prior = make_prior(coords, decay)
    cand, lw = prior.link_log_weights(prior.sampler_data(), prior.sampler_params())
    stats = random_stats(M)
    rng = np.random.default_rng(0)
    links = np.arange(M)
    t0 = time.perf_counter()
    numpy_ddcrp_sweep(rng, links, stats, np.asarray(cand), np.asarray(lw))
    return time.perf_counter() - t0


# -- against numpyro's DiscreteHMCGibbs on the finite clustering model --------------------------
def uncollapsed_clustering_model(states, next_states, mdp, num_clusters, alpha, gamma):
    import numpyro
    import numpyro.distributions as dist

    from behaviorzoo.models.distributions import TransitionDistribution

    S, Am = mdp.num_states, mdp.num_actions
    w = numpyro.sample("weights", dist.Dirichlet(jnp.full(num_clusters, gamma / num_clusters)))
    with numpyro.plate("tables", num_clusters):
        theta = numpyro.sample("policy", dist.Dirichlet(jnp.full(Am, alpha)))
    with numpyro.plate("states", S):
        z = numpyro.sample("z", dist.Categorical(w))
    with numpyro.plate("steps", states.shape[0]):
        a = numpyro.sample("a", dist.Categorical(theta[z[states]]))
        numpyro.sample("next", TransitionDistribution(mdp, states, a), obs=next_states)


def bench_vs_discrete_hmc_gibbs(num_samples):
    from numpyro.infer import MCMC, NUTS, DiscreteHMCGibbs

    mdp = gridworld(5, 5, actions=4, slip=0.1)
    rng = np.random.default_rng(0)
    policy = np.where(
        np.asarray(mdp.coords)[:, :1] < 2.5, [[0.7, 0.1, 0.1, 0.1]], [[0.1, 0.1, 0.1, 0.7]]
    )
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, jnp.asarray(policy), 10, 10)
    demos = demos.replace(actions=None)
    K = 3
    from numpyro.infer import MCMC as _MCMC

    from behaviorzoo.inference import kernel_for

    kw = {"mdp": mdp, "num_clusters": K, "alpha": 1.0}
    ours, fields = kernel_for(policy_recognition.clustering_model, (demos,), kw)
    m_ours = _MCMC(
        ours,
        num_warmup=num_samples // 4,
        num_samples=num_samples,
        num_chains=2,
        chain_method="sequential",
        progress_bar=False,
    )
    t0 = time.perf_counter()
    m_ours.run(jax.random.PRNGKey(0), demos, extra_fields=fields, **kw)
    t_ours_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    m_ours.run(jax.random.PRNGKey(1), demos, extra_fields=fields, **kw)  # compiled already
    t_ours = time.perf_counter() - t0
    lj_ours = np.asarray(m_ours.get_extra_fields(group_by_chain=True)["log_joint"])
    ess_ours = diagnostics.effective_sample_size(lj_ours)
    steps = policy_recognition.demo_steps(demos)
    sel = np.flatnonzero(np.asarray(steps.latent))
    states = jnp.asarray(np.asarray(steps.state)[sel])
    nxt = jnp.asarray(np.asarray(steps.next_state)[sel])
    del rng
    n_ref = max(num_samples // 4, 100)
    kernel = DiscreteHMCGibbs(NUTS(uncollapsed_clustering_model))
    mcmc = MCMC(
        kernel,
        num_warmup=n_ref // 2,
        num_samples=n_ref,
        num_chains=2,
        chain_method="sequential",
        progress_bar=False,
    )
    args = (states, nxt, mdp, K, 1.0, 1.0)
    t0 = time.perf_counter()
    mcmc.run(jax.random.PRNGKey(0), *args)
    t_ref_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    mcmc.run(jax.random.PRNGKey(1), *args)  # compiled already
    t_ref = time.perf_counter() - t0
    # Its log joint: the model's full log density at every draw (a label-invariant scalar).
    from numpyro.infer.util import log_density

    samples = mcmc.get_samples(group_by_chain=True)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), samples)
    lj = jax.vmap(lambda p: log_density(uncollapsed_clustering_model, args, {}, p)[0])(flat)
    ess_ref = diagnostics.effective_sample_size(np.asarray(lj).reshape(2, -1))
    print("\n[finite-K clustering, 5x5 grid, K = 3, 100 steps; 2 chains; compiled runs]")
    print(
        f"  ours (collapsed)       {num_samples} draws/chain in {t_ours:6.1f} s "
        f"(first run, with compilation: {t_ours_cold:.1f} s), ESS(log joint) "
        f"{ess_ours:7.0f} -> {ess_ours / t_ours:8.1f} ESS/s"
    )
    print(
        f"  DiscreteHMCGibbs(NUTS) {n_ref} draws/chain in {t_ref:6.1f} s "
        f"(first run, with compilation: {t_ref_cold:.1f} s), ESS(log joint) "
        f"{ess_ref:7.0f} -> {ess_ref / t_ref:8.1f} ESS/s"
    )
    cold = (ess_ours / t_ours_cold) / (ess_ref / t_ref_cold)
    print(
        f"  ratio                  {(ess_ours / t_ours) / (ess_ref / t_ref):8.1f}x   "
        f"(target >= 10; {cold:.1f}x if compilation is counted)"
    )


# -- the demo's mixing: latent-action sweeps per iteration ---------------------------------------
def bench_demo_mixing(num_samples):
    """ESS/s of the log joint on the demo problem (ddCRP, circular grid), with one latent-action
    sweep per iteration (the kernel before this change) and with the default; same seed.  The
    kernel runs under ``numpyro.infer.MCMC`` as ``fit`` runs it (two chains, parallel where
    there are devices for them, the process compilation cache on)."""
    from numpyro.infer import MCMC

    from behaviorzoo.datasets import load_dataset
    from behaviorzoo.inference.compile_cache import use_process_cache
    from behaviorzoo.inference.diagnostics import draw_diagnostics
    from behaviorzoo.inference.keys import seed_key
    from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs
    from behaviorzoo.inference.samplers.components import LATENT_SWEEPS

    ds = load_dataset("circular-grid")
    use_process_cache()
    chain_method = "parallel" if jax.local_device_count() >= 2 else "sequential"
    print(f"\n[demo mixing: ddCRP on circular-grid, 2 chains x {num_samples} draws, 200 warm-up]")

    def run(sweeps, samples, warmup):
        mcmc = MCMC(
            CollapsedGibbs(pr_ddcrp(), latent_sweeps=sweeps),
            num_warmup=warmup,
            num_samples=samples,
            num_chains=2,
            chain_method=chain_method,
            progress_bar=False,
        )
        mcmc.run(seed_key(0), ds.demos, mdp=ds.mdp, extra_fields=("log_joint",))
        return np.asarray(mcmc.get_extra_fields(group_by_chain=True)["log_joint"])

    for sweeps in (1, LATENT_SWEEPS):
        run(sweeps, 200, 20)  # compile (the timed run below reads the compiled sampler)
        t0 = time.perf_counter()
        log_joint = run(sweeps, num_samples, 200)
        wall = time.perf_counter() - t0
        diag = draw_diagnostics(log_joint)
        ess = float(diag["ess_bulk"])
        print(
            f"  latent sweeps {sweeps:2d}: {wall:6.1f} s, log joint R-hat "
            f"{float(diag['r_hat']):.4f}, bulk ESS {ess:6.0f}, tail ESS "
            f"{float(diag['ess_tail']):6.0f}, ESS/s {ess / wall:6.1f}"
        )


def pr_ddcrp():
    return policy_recognition.ddcrp_model


# -- compile once: a second fit of the same shapes ------------------------------------------------
def bench_compile_once():
    from jax import monitoring

    from behaviorzoo.datasets import load_dataset
    from behaviorzoo.datasets.core import Trajectories
    from behaviorzoo.inference import fit

    compile_s = []
    monitoring.register_event_duration_secs_listener(
        lambda name, dur, **kw: compile_s.append(dur) if "backend_compile" in name else None
    )
    ds = load_dataset("circular-grid")
    perm = np.random.default_rng(1).permutation(ds.demos.num_trajectories)
    other = Trajectories(
        states=np.asarray(ds.demos.states)[perm], mask=np.asarray(ds.demos.mask)[perm]
    )
    print("\n[compile once: two fits of the demo model, other data of the same shapes]")
    for k, demos in enumerate((ds.demos, other)):
        compile_s.clear()
        t0 = time.perf_counter()
        fit(pr_ddcrp(), demos, mdp=ds.mdp, num_samples=300, num_warmup=50, progress_bar=False)
        print(
            f"  fit {k + 1}: {time.perf_counter() - t0:6.1f} s, of which XLA compilation "
            f"{sum(compile_s):5.1f} s ({len(compile_s)} programs)"
        )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    p.add_argument(
        "--only",
        action="append",
        choices=PARTS,
        help="run only these parts (repeatable; default all): " + ", ".join(PARTS),
    )
    p.add_argument(
        "--decay", choices=("window", "exponential"), help="ddCRP sweeps of one decay only"
    )
    args = p.parse_args()
    parts = args.only or PARTS
    sizes = (441, 2000) if args.quick else (441, 2000, 10_000)
    print(f"jax {jax.__version__}, {jax.local_device_count()} device(s), float32")
    decays = {"window": priors.WindowDecay(1.5), "exponential": priors.ExponentialDecay(1.5)}
    if "ddcrp" in parts:
        bench_ddcrp_sizes([decays[args.decay]] if args.decay else list(decays.values()), sizes)
    if "clustering" in parts:
        bench_vs_discrete_hmc_gibbs(400 if args.quick else 2000)
    if "compile" in parts:
        bench_compile_once()
    if "mixing" in parts:
        bench_demo_mixing(300 if args.quick else 1000)


#: The parts of this benchmark, for ``--only``.
PARTS = ("ddcrp", "clustering", "compile", "mixing")


def bench_ddcrp_sizes(decays, sizes):
    for decay in decays:
        print(f"\n[ddCRP link sweeps, {decay}, A = {A} actions, stats of 3 actions per customer]")
        times = []
        for M in sizes:
            sweeps = 1 if M >= 10_000 else 5
            per, compile_s, cache, _ = bench_ddcrp(M, decay, sweeps)
            times.append(per)
            print(
                f"  M = {M:6d}: {1 / per:9.2f} sweeps/s ({per * 1e3:9.1f} ms/sweep), "
                f"compile {compile_s:5.1f} s, compiled versions after 3 calls: {cache}"
            )
        slope = np.polyfit(np.log(sizes), np.log(times), 1)[0]
        print(f"  log-log slope of the sweep cost in M: {slope:.2f}")
        t_np = bench_numpy_reference(441, decay)
        print(
            f"  NumPy/Python reference, M = 441: {t_np:.2f} s/sweep -> speed-up "
            f"{t_np / times[0]:.0f}x   (target >= 20; the reference calls scipy's gammaln, "
            "the kernel reads a log-gamma table)"
        )


if __name__ == "__main__":
    main()
