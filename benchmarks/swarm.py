"""Swarm benchmark (Part III): Vicsek and Ising steps per second, all measured in this run.

Run with ``env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE python benchmarks/swarm.py`` (the SciPy
reference must not be slowed by those work-arounds).  float32 throughout (JAX's default).

Printed:
* Vicsek steps/s at constant density (box side ``√(N/200)``, ρ = 0.1, ≈ 6 neighbours per
  agent) for N = 200, 2 000, 10 000, 100 000: our cell lists, the dense ``O(N²)`` path (where
  its ``N × N`` arrays fit the memory budget) and a NumPy/SciPy step of the same model whose
  neighbour pairs come from ``scipy.spatial.cKDTree(boxsize=...)`` (periodic).  Ratios
  cells / k-d tree and the log–log slope of the cell-list cost from 2 000 to 100 000 agents.
  Every timing runs the expert for ``--steps`` steps from a uniform random start; clusters
  start to form within them (the mean neighbourhood size at the first and the last step, from
  the k-d tree run, is printed: ≈ 7 at the start, ≈ 30 after 20 steps).  The cell lists use
  the default capacity (N: no overflow; their cost follows the candidates present).  Also
  the same step without any neighbour search (:class:`SelfOnlyVicsek`): what the rest of the
  step costs bounds the speed-up any neighbour search can give the whole step; and that step
  plus the cell sort alone (:class:`SortOnlyVicsek`), the bound of any sort-based cell list.
* ``vmap`` over 100 Monte Carlo runs at N = 200: agent-steps/s.
* The Vicsek rollouts of the experiments (N = 200, 100 runs in one ``vmap``,
  ``--vicsek-rollout-steps`` steps) of the expert and the random policy: the rollout path
  (simulator 2) with dense and with cell-list neighbour sums against the path before it (kept
  here as the reference: a categorical draw, ``atan2`` / ``mod`` wraps, the cell lists the
  full experiment used), in process CPU seconds (``--vicsek-rollouts-only`` runs just this).
* Ising 100 × 100: steps/s, one run and 100 runs under ``vmap``; and the rollouts of the
  experiments (100 runs in one ``vmap``, ``--ising-steps`` steps) of the expert and the
  random policy, the fast path against the path before it (kept here as the reference:
  cumulative-sum box sums in int32, a categorical draw), in process CPU seconds, with the
  ratio new/old (``--ising-only`` runs just this).
* One IRL iteration (heterogeneous Q-learning + one rollout + the max-margin step) at the
  paper's sizes, and how Q-learning scales with N.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.spatial import cKDTree

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.datasets.swarm import neighbours as nb
from behaviorzoo.inference import swarm as irl
from behaviorzoo.inference import swarm_irl as mm


def best_of(fn, repeats=3):
    fn()  # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    return min(times)


class KDTreeVicsek:
    """The same Vicsek step in NumPy, neighbour pairs from a periodic ``cKDTree``."""

    def __init__(self, system, expert, seed=0):
        self.s = system
        self.expert = np.asarray(expert)
        self.turns = system.turns
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.pos = rng.uniform(0, system.box, (system.num_agents, 2))
        self.head = rng.uniform(-np.pi, np.pi, system.num_agents)
        self.neighbours = []  # mean neighbourhood size (self included) at each step

    def step(self):
        s, L = self.s, self.s.box
        pos = np.where(self.pos >= L, self.pos - L, self.pos)
        pairs = cKDTree(pos, boxsize=L).query_pairs(s.radius, output_type="ndarray")
        self.neighbours.append(1 + 2 * len(pairs) / s.num_agents)
        c, sn = np.cos(self.head), np.sin(self.head)
        sx = c + np.bincount(pairs[:, 0], c[pairs[:, 1]], s.num_agents)
        sx += np.bincount(pairs[:, 1], c[pairs[:, 0]], s.num_agents)
        sy = sn + np.bincount(pairs[:, 0], sn[pairs[:, 1]], s.num_agents)
        sy += np.bincount(pairs[:, 1], sn[pairs[:, 0]], s.num_agents)
        delta = np.arctan2(-sx * sn + sy * c, sx * c + sy * sn)
        obs = np.round(delta / s.bin_width).astype(int) % s.num_observations
        noise = np.deg2rad(s.noise_deg) * self.rng.normal(size=s.num_agents)
        self.head = np.angle(np.exp(1j * (self.head + self.turns[self.expert[obs]] + noise)))
        self.pos = np.mod(pos + s.speed * np.stack([np.cos(self.head), np.sin(self.head)], 1), L)
        return obs


@dataclasses.dataclass(frozen=True)
class SelfOnlyVicsek(sw.VicsekSystem):
    """The same step with every agent its own only neighbour: what a step costs besides the
    neighbour search (the noise draw, the trigonometry, the two ``atan2``, the move), an upper
    bound on any neighbour search's speed-up of the whole step."""

    def vector_sums(self, positions, vectors):
        return vectors, jnp.asarray(False)


@dataclasses.dataclass(frozen=True)
class SortOnlyVicsek(sw.VicsekSystem):
    """The step of :class:`SelfOnlyVicsek` plus what any sort-based cell list must do before
    its pair tests: the cell keys, their sort, the gather into cell order and the scatter back.
    Its cost bounds the speed-up of every cell list built on XLA's sort."""

    def vector_sums(self, positions, vectors):
        M = self.num_cells
        ij = jnp.floor(positions / (self.box / M)).astype(jnp.int32) % M
        order = nb.sort_packed(ij[:, 0] * M + ij[:, 1], M * M)
        return jnp.zeros_like(vectors).at[order].set(vectors[order]), jnp.asarray(False)


def _timed_rollout(system, expert, steps, key):
    return best_of(lambda: sw.simulate(key, system, expert, steps, keep="metric").metric_t)


def _kdtree_rollout(system, expert, steps, seed):
    """``steps`` steps of a fresh :class:`KDTreeVicsek` from its uniform random start."""
    ref = KDTreeVicsek(system, expert, seed)
    for _ in range(steps):
        ref.step()
    return ref


def vicsek_rates(sizes, steps, dense_max_bytes, capacity):
    rows = []
    for N in sizes:
        box = math.sqrt(N / 200)
        cells = sw.vicsek_system(N, box=box, neighbours="cells", cell_capacity=capacity)
        expert = sw.vicsek_expert(cells)
        key = jax.random.key(0)
        t_cells = _timed_rollout(cells, expert, steps, key)
        t_floor = _timed_rollout(SelfOnlyVicsek(**dataclasses.asdict(cells)), expert, steps, key)
        t_sort = _timed_rollout(SortOnlyVicsek(**dataclasses.asdict(cells)), expert, steps, key)
        dense_bytes = 16 * N * N  # a few float32 [N, N] temporaries
        if dense_bytes <= dense_max_bytes:
            dense = sw.vicsek_system(N, box=box, neighbours="dense")
            t_dense = _timed_rollout(dense, expert, steps, key)
        else:
            t_dense = float("nan")
        # fresh rollouts from a uniform start, like the JAX timings (steps 0..T-1 each)
        t_tree, nb = float("inf"), None
        for seed in range(3):
            t0 = time.perf_counter()
            ref = _kdtree_rollout(cells, expert, steps, seed)
            t_tree = min(t_tree, time.perf_counter() - t0)
            nb = nb or ref.neighbours
        rows.append({"N": N, "cells": steps / t_cells, "dense": steps / t_dense})
        r = rows[-1]
        r["kdtree"] = steps / t_tree
        r["floor"] = steps / t_floor
        r["sort"] = steps / t_sort
        print(
            f"Vicsek N={N:>6}: cells {r['cells']:9.1f} steps/s, dense {r['dense']:9.1f}, "
            f"cKDTree {r['kdtree']:8.1f}; cells/kdtree {r['cells'] / r['kdtree']:6.1f}x, "
            f"cells/dense {r['cells'] / r['dense']:6.2f}x "
            f"(neighbours per agent {nb[0]:.1f} -> {nb[-1]:.1f}); without any neighbour "
            f"search {r['floor']:9.1f} steps/s = {r['floor'] / r['kdtree']:.1f}x the k-d tree; "
            f"with only the cell sort {r['sort']:9.1f} steps/s = {r['sort'] / r['kdtree']:.1f}x "
            f"(no pair test at all: the most a sort-based cell list can reach)",
            flush=True,
        )
    big = [r for r in rows if r["N"] >= 2000]
    if len(big) >= 2:
        x = np.log([r["N"] for r in big])
        y = np.log([1.0 / r["cells"] for r in big])
        print(
            f"cell-list cost log-log slope (N = {big[0]['N']}..{big[-1]['N']}): "
            f"{np.polyfit(x, y, 1)[0]:.2f}"
        )
    both = [r for r in rows if np.isfinite(r["dense"])]
    faster = [r["N"] for r in both if r["cells"] > r["dense"]]
    print(
        "dense/cell-list crossover: cells faster from N = "
        + (str(min(faster)) if faster else "(not within the sizes where dense ran)")
    )
    return rows


def vmap_rate(runs, steps):
    # N = 200 uses the dense path ("auto"): a flock of 200 packs most of itself into a few of
    # the 81 cells, so a safe cell capacity would scan more candidates than there are agents
    system = sw.vicsek_system(200)
    expert = sw.vicsek_expert(system)
    key = jax.random.key(1)
    t = best_of(lambda: sw.simulate_runs(key, system, expert, steps, runs).metric_t)
    print(
        f"Vicsek N=200, vmap over {runs} runs ({system.neighbours}): "
        f"{runs * steps * 200 / t:.3g} agent-steps/s ({runs * steps / t:.1f} run-steps/s)"
    )


def ising_rates(steps):
    system = sw.ising_system(100)
    expert = sw.ising_expert(system)
    key = jax.random.key(2)
    t1 = best_of(lambda: sw.simulate(key, system, expert, steps, keep="metric").metric_t)
    t100 = best_of(lambda: sw.simulate_runs(key, system, expert, steps, 100).metric_t)
    print(
        f"Ising 100x100: {steps / t1:.1f} steps/s (one run), "
        f"{100 * steps / t100:.1f} run-steps/s over 100 runs in vmap "
        f"({100 * steps * 10_000 / t100:.3g} agent-steps/s)"
    )


def _old_disagreements(system, spins):
    """Disagreements as ``IsingSystem.disagreements`` computed them before the fast path:
    int32 spins, box sums by cumulative sums (``neighbours.box_sum``)."""
    spins = spins.astype(jnp.int32)
    total = nb.box_sum(nb.box_sum(spins, system.block, 0), system.block, 1) - spins
    return (system.num_neighbours - spins * total) // 2


def _old_ising_rollout(key, system, table, num_steps):
    """The metric curve of one Ising rollout as ``simulate`` computed it before the fast
    path: int32 spins, the disagreements of each state for the observations and again for
    the metric, actions looked up (deterministic table) or drawn by ``jax.random.categorical``
    from log-probabilities (stochastic), keys split as there."""
    k0, krun = jax.random.split(key)
    spins = system.init(k0)
    obs = _old_disagreements(system, spins).reshape(-1)

    def body(carry, k):
        spins, obs = carry
        ka, _ = jax.random.split(k)
        if table.ndim == 1:
            actions = table[obs]
        else:
            actions = jax.random.categorical(ka, table[obs]).astype(jnp.int32)
        spins = spins * (1 - 2 * actions.reshape(spins.shape))
        new_obs = _old_disagreements(system, spins).reshape(-1)
        return (spins, new_obs), jnp.sum(_old_disagreements(system, spins))

    _, metric = lax.scan(body, (spins, obs), jax.random.split(krun, num_steps))
    return metric


def cpu_seconds(fn, repeats=2):
    """Least process CPU time of ``repeats`` calls after a warm-up (compilation) call: on a
    shared machine, CPU time is what a run costs, wall time what the neighbours leave."""
    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        jax.block_until_ready(fn())
        best = min(best, time.process_time() - t0)
    return best


def ising_fast_path(steps, runs=100):
    """The Ising rollouts of the experiments (``runs`` Monte Carlo runs in one ``vmap``,
    100 × 100 grid): the fast path (``sw.simulate_runs``) against the path before it
    (``_old_ising_rollout``), both measured here, for the expert and the random policy; CPU
    seconds, and the projection to the experiments' 100 runs x 1000 steps."""
    system = sw.ising_system(100)
    old = jax.jit(jax.vmap(lambda k, t: _old_ising_rollout(k, system, t, steps), (0, None)))
    keys = jax.random.split(jax.random.key(2), runs)
    for name, policy in (("expert", sw.ising_expert(system)), ("random", sw.random_policy(system))):
        table = sw.policy_table(system, policy)
        key = jax.random.key(3)
        t_new = cpu_seconds(
            lambda p=policy, k=key: sw.simulate_runs(k, system, p, steps, runs).metric_t
        )
        t_old = cpu_seconds(lambda t=table: old(keys, t))
        per_eval = 1000 / steps * 100 / runs  # to 100 runs x 1000 steps
        print(
            f"Ising 100x100, {name:6s} policy, {runs} runs x {steps} steps: fast path "
            f"{t_new:.2f} CPU-s, before {t_old:.2f} CPU-s, ratio new/old {t_new / t_old:.3f} "
            f"({t_old / t_new:.1f}x faster); {runs * steps / t_new:.0f} run-steps/s; "
            f"100 runs x 1000 steps: {t_new * per_eval:.1f} CPU-s (before {t_old * per_eval:.1f})",
            flush=True,
        )


def _old_vicsek_rollout(key, system, table, num_steps):
    """The metric curve of one Vicsek rollout as ``simulate`` computed it before simulator 2
    (kept here as the reference): a categorical draw for a stochastic table (``[O, A]``
    log-probabilities; ``[O]`` actions are looked up), headings wrapped by ``atan2``,
    positions by ``mod``, heading vectors recomputed for each use, the dense neighbour sums
    from minimum-image distances with their division (or the same cell lists)."""

    def observe(pos, head):
        vec = jnp.stack([jnp.cos(head), jnp.sin(head)], -1)
        if system.neighbours == "dense":
            sums = nb.dense_within(system.box, system.radius, pos).astype(vec.dtype) @ vec
        else:
            M, K = system.num_cells, system.cell_capacity
            sums = nb.cell_sums(system.box, system.radius, M, K, pos, vec)[0]
        c, s = jnp.cos(head), jnp.sin(head)
        delta = jnp.arctan2(-sums[:, 0] * s + sums[:, 1] * c, sums[:, 0] * c + sums[:, 1] * s)
        return jnp.round(delta / system.bin_width).astype(jnp.int32) % system.num_observations

    def order(head):
        return jnp.hypot(jnp.mean(jnp.cos(head)), jnp.mean(jnp.sin(head)))

    k0, krun = jax.random.split(key)
    state = system.init(k0)
    turns = jnp.asarray(system.turns, state.headings.dtype)

    def body(carry, k):
        pos, head, obs = carry
        ka, kt = jax.random.split(k)
        if table.ndim == 1:
            actions = table[obs]
        else:
            actions = jax.random.categorical(ka, table[obs]).astype(jnp.int32)
        noise = jnp.deg2rad(system.noise_deg) * jax.random.normal(kt, (system.num_agents,))
        head = head + turns[actions] + noise
        head = jnp.arctan2(jnp.sin(head), jnp.cos(head))
        step = system.speed * jnp.stack([jnp.cos(head), jnp.sin(head)], -1)
        pos = jnp.mod(pos + step, system.box)
        return (pos, head, observe(pos, head)), order(head)

    carry = (state.positions, state.headings, observe(state.positions, state.headings))
    _, metric = lax.scan(body, carry, jax.random.split(krun, num_steps))
    return metric


def vicsek_fast_path(steps, runs=100):
    """The Vicsek rollouts of the experiments (``runs`` Monte Carlo runs in one ``vmap``,
    N = 200): the rollout path (``sw.simulate_runs``, simulator 2) with the dense and the
    cell-list neighbour sums against the path before it (``_old_vicsek_rollout``, cell lists
    as the full experiment used them), for the expert and the random policy; CPU seconds and
    the projection to the experiments' 100 runs x 500 steps."""
    new = {nb: sw.vicsek_system(200, neighbours=nb) for nb in ("dense", "cells")}
    ref = new["cells"]
    old = jax.jit(jax.vmap(lambda k, t: _old_vicsek_rollout(k, ref, t, steps), (0, None)))
    keys = jax.random.split(jax.random.key(2), runs)
    per_eval = 500 / steps * 100 / runs  # to 100 runs x 500 steps
    for name, policy in (("expert", sw.vicsek_expert(ref)), ("random", sw.random_policy(ref))):
        table = sw.policy_table(ref, policy)
        t_old = cpu_seconds(lambda t=table: old(keys, t))
        times = {
            nb: cpu_seconds(
                lambda p=policy, s=system: (
                    sw.simulate_runs(jax.random.key(3), s, p, steps, runs).metric_t
                )
            )
            for nb, system in new.items()
        }
        print(
            f"Vicsek N=200, {name:6s} policy, {runs} runs x {steps} steps: before (cells) "
            f"{t_old:.2f} CPU-s; now dense {times['dense']:.2f} CPU-s "
            f"({t_old / times['dense']:.1f}x faster), cells {times['cells']:.2f} CPU-s "
            f"({t_old / times['cells']:.1f}x); 100 runs x 500 steps: dense "
            f"{times['dense'] * per_eval:.1f} CPU-s (before {t_old * per_eval:.1f})",
            flush=True,
        )


def irl_iteration(system, label, horizon=50):
    expert = system.expert_policy()
    demo = sw.simulate(jax.random.key(3), system, expert, horizon, keep="observations")
    O = system.num_observations
    mu_e = np.asarray(irl.feature_expectations(demo.observations, O, 0.9))
    w = mu_e / np.linalg.norm(mu_e)
    mus = [np.asarray(irl.feature_expectations(demo.observations, O, 0.9)) * 0.9]

    def one():
        res = irl.heterogeneous_q_learning(jax.random.key(4), system, w)
        obs = irl.rollout_observations(jax.random.key(5), system, np.asarray(res.policy), horizon)
        mu = np.asarray(irl.feature_expectations(obs, O, 0.9))
        return mm.max_margin(mu_e, np.stack([*mus, mu]))

    def q_only():
        return irl.heterogeneous_q_learning(jax.random.key(4), system, w).q

    t = best_of(one, repeats=2)
    tq = best_of(q_only, repeats=2)
    print(
        f"one IRL iteration, {label} (N={system.num_agents}): {t:.3f} s "
        f"(Q-learning {tq:.3f} s = {200 * system.num_agents / tq:.3g} sequential updates/s)"
    )
    return t


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="Vicsek steps per timing")
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 2000, 10_000, 100_000])
    parser.add_argument("--dense-max-gb", type=float, default=2.0)
    parser.add_argument(
        "--capacity",
        type=int,
        default=None,
        help="cell_capacity (agents in the 3 x 3 cells around an agent); default N",
    )
    parser.add_argument("--vicsek-only", action="store_true", help="only the N sweep")
    parser.add_argument(
        "--ising-only", action="store_true", help="only the Ising fast path against the old one"
    )
    parser.add_argument("--ising-steps", type=int, default=100, help="steps per Ising rollout")
    parser.add_argument(
        "--vicsek-rollouts-only",
        action="store_true",
        help="only the Vicsek rollout path (simulator 2) against the old one",
    )
    parser.add_argument(
        "--vicsek-rollout-steps", type=int, default=100, help="steps per Vicsek rollout"
    )
    args = parser.parse_args(argv)
    if args.ising_only:
        ising_fast_path(args.ising_steps)
        return
    if args.vicsek_rollouts_only:
        vicsek_fast_path(args.vicsek_rollout_steps)
        return
    print(f"devices: {jax.devices()}; cell capacity {args.capacity or 'N'}")
    vicsek_rates(args.sizes, args.steps, args.dense_max_gb * 2**30, args.capacity)
    if args.vicsek_only:
        return
    vmap_rate(100, 100)
    vicsek_fast_path(args.vicsek_rollout_steps)
    ising_rates(100)
    ising_fast_path(args.ising_steps)
    irl_iteration(sw.vicsek_system(200), "Vicsek")
    irl_iteration(sw.ising_system(100), "Ising 100x100")
    for N in (2000, 10_000):
        irl_iteration(sw.vicsek_system(N, box=math.sqrt(N / 200)), "Vicsek, constant density")


if __name__ == "__main__":
    main()
