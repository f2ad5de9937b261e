"""The topological Vicsek swarm (Ballerini et al. 2008): the k-nearest search against a NumPy
oracle, its observations, its expert, and its rollouts through the generic path."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import swarm as sw


def _oracle_neighbours(box, positions, k):
    """Brute force in NumPy: every minimum-image distance ``d - box · round(d / box)``, the k
    smallest of each row by a stable sort of (distance², index), the agent itself left out."""
    p = np.mod(np.asarray(positions, dtype=float), box)
    d = p[None, :, :] - p[:, None, :]
    d = d - box * np.round(d / box)
    d2 = np.sum(d * d, -1)
    np.fill_diagonal(d2, np.inf)
    return np.argsort(d2, axis=1, kind="stable")[:, :k], d2


def test_nearest_neighbours_match_the_oracle_across_the_seam():
    rng = np.random.default_rng(0)
    N, box, k = 90, 1.7, 7
    pos = rng.uniform(0, box, (N, 2))
    pos[:10, 0] = rng.uniform(0, 0.02, 10)  # a band on each side of the seam
    pos[10:20, 0] = box - rng.uniform(0, 0.02, 10)
    pos[20:25] = rng.uniform(0, 0.02, (5, 2)) + box - 0.01  # around the corner
    pos %= box
    got = np.asarray(jax.jit(sw.nearest_neighbours, static_argnums=(0, 2))(box, pos, k))
    expected, d2 = _oracle_neighbours(box, pos, k)
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.int32
    # the wrap is used: some neighbour is nearer through the seam than across the box
    plain = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    rows = np.arange(N)[:, None]
    assert np.any(plain[rows, got] > np.sqrt(d2[rows, got]) + 0.5)
    assert not np.any(got == rows)  # never itself


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_equal_distances_go_to_the_lower_index(dtype):
    """A periodic 8 × 8 lattice of spacing 1/8 (every distance exact in binary): each agent
    has 4 neighbours at 1/8, 4 at √2/8, 4 at 2/8, so k = 6 takes the 4 nearest and the two
    lowest-index diagonal ones; two agents share a site (distance 0, each the other's
    nearest).  The oracle sorts (distance², index)."""
    g = np.arange(8) / 8
    pos = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    pos = np.concatenate([pos, pos[[9]]])  # agent 64 sits on agent 9
    pos = pos[np.random.default_rng(1).permutation(65)].astype(dtype)  # indices unordered
    got = np.asarray(sw.nearest_neighbours(1.0, jnp.asarray(pos), 6))
    expected, d2 = _oracle_neighbours(1.0, pos, 6)
    np.testing.assert_array_equal(got, expected)
    rows = np.arange(65)[:, None]
    ties = d2[rows, got]
    assert np.sum(ties[:, 4] == ties[:, 5]) > 30  # the lattice is full of ties
    dup = np.flatnonzero(np.sum(np.all(pos[:, None] == pos[None], -1), 1) == 2)
    assert len(dup) == 2 and got[dup[0], 0] == dup[1] and got[dup[1], 0] == dup[0]


def _observations_by_hand(system, positions, headings):
    """The misalignment bins from the oracle's neighbourhoods (the agent and its k nearest):
    the angle of the summed heading vectors relative to one's own, in bins of 10°."""
    idx, _ = _oracle_neighbours(system.box, positions, system.num_neighbours)
    c, s = np.cos(headings), np.sin(headings)
    sx, sy = c + c[idx].sum(1), s + s[idx].sum(1)
    delta = np.arctan2(sy, sx) - headings
    delta = np.arctan2(np.sin(delta), np.cos(delta))
    return np.round(delta / np.deg2rad(10.0)).astype(int) % 36


def test_observations_are_the_misalignment_with_the_k_nearest():
    system = sw.topological_system(70, num_neighbours=5, box=2.0)
    rng = np.random.default_rng(2)
    pos = rng.uniform(0, 2.0, (70, 2))
    head = rng.uniform(-np.pi, np.pi, 70)
    obs, overflow = system.observe(sw.VicsekState(jnp.asarray(pos), jnp.asarray(head)))
    expected = _observations_by_hand(system, pos, head)
    assert not bool(overflow)
    np.testing.assert_array_equal(np.asarray(obs), expected)
    # far neighbours count as much as near ones: two agents alone in a large box
    pair = sw.topological_system(2, num_neighbours=1, box=10.0)
    far = sw.VicsekState(jnp.array([[1.0, 1.0], [6.0, 6.0]]), jnp.deg2rad(jnp.array([0.0, 40.0])))
    np.testing.assert_array_equal(np.asarray(pair.observe(far)[0]), [2, 34])  # ±20°


def test_expert_aligns_at_low_noise_and_not_at_high_noise():
    """From uniform random starts (ω₀ ≈ √π / (2√N) = 0.089 at N = 100) the aligning expert
    orders the flock at 5° noise: ω over steps 251–300 above 0.9 in every run (16 runs at
    N = 100 and 200 measured 0.986–0.991).  At 120° noise it stays disordered, below 0.3 in
    every run (measured 0.06–0.10; ω of 100 independent uniform headings has mean 0.089 and
    sd 0.046, so a 50-step average above 0.3 is far out of reach)."""
    ends = {}
    for noise in (5.0, 120.0):
        system = sw.topological_system(100, noise_deg=noise)
        traj = sw.simulate_runs(jax.random.key(4), system, system.expert_policy(), 300, 4)
        m = np.asarray(traj.metric_t)
        assert m[:, 0].max() < 0.3
        ends[noise] = m[:, -50:].mean(1)
    assert ends[5.0].min() > 0.9
    assert ends[120.0].max() < 0.3


def test_the_expert_is_the_metric_systems_and_the_generic_path_runs_it():
    """The same aligning table as the metric system; no rollout of its own.  (Q-learning, the
    IRL loop and the posterior run on it end to end in ``test_swarm_experiments.py``.)"""
    system = sw.topological_system(30, num_neighbours=4)
    np.testing.assert_array_equal(system.expert_policy(), sw.vicsek_expert(sw.vicsek_system(30)))
    assert not hasattr(system, "rollout")
    sw.check_system(system, described=True)
    assert system.mean_neighbours == 4.0 and system.handcrafted_reward()[0] == 1.0


def test_a_deterministic_rollout_steps_by_observe_and_transition():
    system = sw.topological_system(40, num_neighbours=3)
    table = system.expert_policy()
    traj = sw.simulate(jax.random.key(8), system, table, 15)
    obs = np.asarray(traj.observations)
    np.testing.assert_array_equal(np.asarray(traj.actions), table[obs[:-1]])
    for t in (0, 7, 15):
        state = jax.tree.map(lambda x, t=t: x[t], traj.states)
        np.testing.assert_array_equal(np.asarray(system.observe(state)[0]), obs[t])
        assert math.isclose(float(traj.metric_t[t]), float(sw.order_parameter(state.headings)))
    assert traj.metric_t[-1] > traj.metric_t[0]  # aligning


def test_bad_inputs():
    with pytest.raises(ValueError, match="num_neighbours: expected an integer <= 9"):
        sw.topological_system(10, num_neighbours=10)
    with pytest.raises(ValueError, match="num_neighbours: expected an integer >= 1"):
        sw.topological_system(10, num_neighbours=0)
    with pytest.raises(ValueError, match="num_agents"):
        sw.topological_system(1)
    with pytest.raises(ValueError, match="noise_deg: expected a finite number"):
        sw.topological_system(10, noise_deg=float("nan"))
    system = sw.topological_system(10)
    bad = sw.VicsekState(jnp.zeros((9, 2)), jnp.zeros(9))
    with pytest.raises(ValueError, match=r"initial.positions: expected shape \(10, 2\)"):
        sw.simulate(jax.random.key(0), system, system.expert_policy(), 2, initial=bad)
