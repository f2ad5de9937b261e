"""The Part III swarms: neighbour search, observations, rollouts, experts and input checks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import swarm as sw


def test_order_parameter_of_random_headings():
    # ‖Σ_n v_n‖ of N random unit vectors is ≈ Rayleigh with σ² = N/2: E ω = √π / (2√N).
    N, R = 200, 4000
    system = sw.vicsek_system(N)
    states = jax.vmap(system.init)(jax.random.split(jax.random.key(0), R))
    omega0 = np.asarray(sw.order_parameter(states.headings))
    se = omega0.std(ddof=1) / math.sqrt(R)
    expected = math.sqrt(math.pi) / (2 * math.sqrt(N))
    assert abs(expected - 0.0627) < 1e-3
    assert abs(omega0.mean() - expected) < 4 * se  # false alarm < 1e-4 (two-sided normal)


def _seam_positions(rng, N, box):
    pos = rng.uniform(0, box, (N, 2))
    k = N // 5
    # agents on and beside the torus seam, and exactly on cell borders
    pos[:k, 0] = rng.choice([0.0, box - 1e-6, 1e-6, box / 2], k)
    pos[k : 2 * k, 1] = rng.choice([0.0, box - 1e-6, np.nextafter(box, 0)], k)
    return pos.astype(np.float32)


@pytest.mark.parametrize(("N", "box", "radius"), [(300, 1.0, 0.1), (150, 2.0, 0.66)])
def test_cell_lists_match_dense(N, box, radius):
    system = sw.vicsek_system(N, box=box, radius=radius, neighbours="cells", cell_capacity=N)
    rng = np.random.default_rng(N)
    for _ in range(3):
        pos = _seam_positions(rng, N, box)
        dense, _ = sw.neighbour_mask(system, pos, method="dense")
        cells, overflow = sw.neighbour_mask(system, pos, method="cells")
        assert not bool(overflow)
        np.testing.assert_array_equal(np.asarray(cells), np.asarray(dense))
        assert np.all(np.diag(np.asarray(dense)))  # self included
        # the seam is crossed: some pair is neighbours only through the wrap-around
        naive = np.linalg.norm(pos[:, None] - pos[None], axis=-1) <= radius
        assert np.any(np.asarray(dense) & ~naive)
        headings = rng.uniform(-np.pi, np.pi, N).astype(np.float32)
        sums_c, _ = jax.jit(system.heading_sums)(pos, headings)
        dense_system = sw.vicsek_system(N, box=box, radius=radius, neighbours="dense")
        sums_d, _ = jax.jit(dense_system.heading_sums)(pos, headings)
        np.testing.assert_allclose(np.asarray(sums_c), np.asarray(sums_d), atol=1e-4)


def test_cell_overflow_raises():
    # capacity 1: the crowd overflows its cell, and so does a random start of 64 agents in
    # 81 cells (some cell holds two), in one rollout and under vmap
    system = sw.vicsek_system(64, neighbours="cells", cell_capacity=1)
    crowd = sw.VicsekState(
        jnp.full((64, 2), 0.5) + 0.01 * jax.random.uniform(jax.random.key(0), (64, 2)),
        jnp.zeros(64),
    )
    with pytest.raises(ValueError, match="overflow"):
        sw.simulate(jax.random.key(1), system, sw.vicsek_expert(system), 2, initial=crowd)
    with pytest.raises(ValueError, match="cell_capacity=1"):
        sw.simulate_runs(jax.random.key(2), system, sw.vicsek_expert(system), 2, 2)


def test_vicsek_observation_bins_by_hand():
    system = sw.vicsek_system(3, box=1.0, radius=0.2)
    pos = jnp.array([[0.1, 0.1], [0.15, 0.1], [0.9, 0.9]])  # 0,1 near; 2 is 0.28 from 0
    head = jnp.deg2rad(jnp.array([0.0, 44.0, 170.0]))
    obs, _ = system.observe(sw.VicsekState(pos, head))
    # agent 0: mean of 0° and 44° is 22° -> bin 2; agent 1: -22° -> bin 34; agent 2 alone: 0
    np.testing.assert_array_equal(np.asarray(obs), [2, 34, 0])
    expert = sw.vicsek_expert(system)
    assert expert[0] == 6 and expert[2] == 8 and expert[34] == 4  # turn 0°, +20°, −20°
    assert expert[10] == 12 and expert[26] == 0  # clipped at ±60°


def test_rollouts_jit_vmap_and_expert_orders():
    system = sw.vicsek_system(100)
    expert = sw.vicsek_expert(system)
    key = jax.random.key(3)
    runs = sw.simulate_runs(key, system, expert, 60, 4, keep="observations")
    keys = jax.random.split(key, 4)
    one = sw.simulate(keys[1], system, expert, 60, keep="observations")
    np.testing.assert_array_equal(np.asarray(runs.observations[1]), np.asarray(one.observations))
    np.testing.assert_allclose(np.asarray(runs.metric_t[1]), np.asarray(one.metric_t), rtol=1e-6)
    assert one.states is None and one.observations.shape == (61, 100)
    assert runs.metric_t[:, -1].min() > 0.8  # the expert aligns the flock
    rand = sw.simulate_runs(key, system, sw.random_policy(system), 60, 4, keep="observations")
    assert rand.metric_t[:, -1].max() < 0.4
    # an expert's actions are its table at the observations
    np.testing.assert_array_equal(
        np.asarray(one.actions), expert[np.asarray(one.observations[:-1])]
    )


def _ising_disagreements_by_hand(spins):
    side = spins.shape[0]
    d = np.zeros_like(spins)
    for i in range(side):
        for j in range(side):
            for a in range(-2, 3):
                for b in range(-2, 3):
                    if (a, b) != (0, 0):
                        d[i, j] += spins[i, j] != spins[(i + a) % side, (j + b) % side]
    return d


def test_ising_box_sums_and_expert():
    system = sw.ising_system(7)
    spins = np.where(np.random.default_rng(0).uniform(size=(7, 7)) < 0.5, 1, -1)
    d = np.asarray(system.disagreements(jnp.asarray(spins)))
    np.testing.assert_array_equal(d, _ising_disagreements_by_hand(spins))
    obs, _ = system.observe(jnp.asarray(spins))
    assert obs.shape == (49,) and int(obs.max()) <= 24
    expert = sw.ising_expert(system)
    np.testing.assert_array_equal(expert, (np.arange(25) > 12).astype(int))  # tie (12) keeps
    traj = sw.simulate(jax.random.key(0), system, expert, 1, initial=spins)
    flip = d > 12
    np.testing.assert_array_equal(np.asarray(traj.states[1]), np.where(flip, -spins, spins))
    assert int(traj.metric_t[0]) == d.sum()


# A 6 x 6 start (found by a search over random configurations) on which one synchronous
# majority-vote step *raises* the energy: the claim holds empirically, not as a theorem.
ENERGY_RISE = np.array(
    [
        [1, 1, -1, 1, -1, -1],
        [1, -1, -1, -1, 1, -1],
        [-1, 1, 1, -1, 1, 1],
        [1, -1, -1, 1, -1, 1],
        [-1, -1, 1, -1, 1, -1],
        [-1, 1, 1, -1, 1, 1],
    ]
)


def test_ising_majority_vote_energy():
    # From fair random starts on the 100 x 100 grid the energy never rose in the first 20
    # steps (10 runs; 50 runs x 50 steps when checked by hand) ...
    system = sw.ising_system(100)
    traj = sw.simulate_runs(jax.random.key(5), system, sw.ising_expert(system), 20, 10)
    energy = np.asarray(traj.metric_t)
    assert np.all(np.diff(energy, axis=1) <= 0)
    assert np.all(energy[:, -1] < 0.3 * energy[:, 0])
    # ... but synchronous updates can raise it: a small periodic grid where they do.
    small = sw.ising_system(6)
    rise = sw.simulate(jax.random.key(0), small, sw.ising_expert(small), 1, initial=ENERGY_RISE)
    assert int(rise.metric_t[1]) > int(rise.metric_t[0])


def test_bad_inputs():
    with pytest.raises(ValueError, match="num_agents"):
        sw.vicsek_system(1)
    with pytest.raises(ValueError, match="radius.*half the box"):
        sw.vicsek_system(10, radius=0.6)
    with pytest.raises(ValueError, match="noise_deg.*finite"):
        sw.vicsek_system(10, noise_deg=float("nan"))
    with pytest.raises(ValueError, match="speed.*finite"):
        sw.vicsek_system(10, speed=float("inf"))
    with pytest.raises(ValueError, match="box"):
        sw.vicsek_system(10, box=-1.0)
    with pytest.raises(ValueError, match="neighbours.*3 cells"):
        sw.vicsek_system(10, radius=0.4, neighbours="cells")
    with pytest.raises(ValueError, match="block"):
        sw.ising_system(10, block=4)
    with pytest.raises(ValueError, match="side"):
        sw.ising_system(3)
    system = sw.vicsek_system(10)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"policy: expected a table of 36"):
        sw.simulate(key, system, np.zeros(25, int), 5)
    with pytest.raises(ValueError, match=r"policy: expected shape"):
        sw.simulate(key, system, np.full((25, 2), 0.5), 5)
    with pytest.raises(ValueError, match="policy: expected integer actions"):
        sw.simulate(key, system, np.full(36, 13), 5)
    with pytest.raises(ValueError, match="rows summing to one"):
        sw.simulate(key, system, np.full((36, 13), 0.5), 5)
    with pytest.raises(ValueError, match="num_steps"):
        sw.simulate(key, system, sw.vicsek_expert(system), 0)
    bad = sw.VicsekState(jnp.zeros((9, 2)), jnp.zeros(9))
    with pytest.raises(ValueError, match=r"initial.positions: expected shape \(10, 2\)"):
        sw.simulate(key, system, sw.vicsek_expert(system), 2, initial=bad)
    ising = sw.ising_system(10)
    with pytest.raises(ValueError, match=r"initial: expected shape \(10, 10\)"):
        sw.simulate(key, ising, sw.ising_expert(ising), 2, initial=np.ones((9, 10)))
    with pytest.raises(ValueError, match="system"):
        sw.vicsek_expert(ising)
