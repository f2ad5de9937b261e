"""The Part III swarms: neighbour search, observations, rollouts, experts and input checks."""

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.datasets.swarm import neighbours as nb
from behaviorzoo.datasets.swarm import simulation as ss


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


def _crowded_positions(rng, N, box, M):
    """A sparse swarm with a dense cluster across the torus corner and agents on cell borders."""
    pos = rng.uniform(0, box, (N, 2))
    pos[: N // 4] = rng.normal(0.0, 0.05, (N // 4, 2)) % box
    pos[N // 4 : N // 4 + 60] = (box / M) * rng.integers(0, M, (60, 2))
    return pos


def test_cell_sums_exact_on_a_crowded_swarm():
    # The blocked cell-list path (agents sorted by their number of candidates, read 16 at a
    # time; heading_sums runs it) against the dense oracle: exact neighbour counts, the
    # overflow bound, and vmap over swarms whose loops run for different numbers of chunks.
    N, box, radius = 1500, 3.0, 0.1
    M = sw.vicsek_system(N, box=box, radius=radius).num_cells
    rng = np.random.default_rng(3)
    pos = _crowded_positions(rng, N, box, M)
    # the candidates (3 x 3 cells) of the crowd span many chunks, the sparse agents one
    ij = np.floor(pos / (box / M)).astype(int) % M
    occ = np.zeros((M, M), int)
    np.add.at(occ, (ij[:, 0], ij[:, 1]), 1)
    need = sum(np.roll(occ, (a, b), (0, 1)) for a in (-1, 0, 1) for b in (-1, 0, 1))
    K = int(need[ij[:, 0], ij[:, 1]].max())
    assert K > 8 * nb._CHUNK and np.median(need[ij[:, 0], ij[:, 1]]) < nb._CHUNK
    system = sw.vicsek_system(N, box=box, radius=radius, neighbours="cells", cell_capacity=K)
    pos = jnp.asarray(pos)
    dense, _ = sw.neighbour_mask(system, pos, method="dense")
    counts = jax.jit(partial(nb.cell_sums, box, radius, M, K))
    ones = jnp.ones((N, 1))
    got, overflow = counts(pos, ones)
    np.testing.assert_array_equal(np.asarray(got[:, 0]), np.asarray(dense).sum(1))
    assert not bool(overflow)
    # overflow: exactly when some agent has more candidates than the capacity
    assert bool(jax.jit(partial(nb.cell_sums, box, radius, M, K - 1))(pos, ones)[1])
    # vmap: the crowded swarm beside a uniform one
    both = jnp.stack([pos, jnp.asarray(rng.uniform(0, box, (N, 2)))])
    batched, _ = jax.vmap(counts, in_axes=(0, None))(both, ones)
    np.testing.assert_array_equal(np.asarray(batched[0]), np.asarray(got))
    dense1, _ = sw.neighbour_mask(system, both[1], method="dense")
    np.testing.assert_array_equal(np.asarray(batched[1, :, 0]), np.asarray(dense1).sum(1))


@pytest.mark.parametrize("num_keys", [5, 2**21, 2**22, 2**40])  # int32, int32, uint32, int64
def test_packed_sort(num_keys):
    key = jnp.asarray(np.random.default_rng(0).integers(0, num_keys, 1000) % 2**31, jnp.int32)
    order = np.asarray(nb.sort_packed(key, num_keys))
    np.testing.assert_array_equal(np.sort(order), np.arange(1000))
    assert np.all(np.diff(np.asarray(key)[order]) >= 0)


def test_cells_per_side():
    # side >= radius; a few fewer cells at N = 10^5 so that cell * N + agent fits 32 bits
    assert nb.num_cells(10_000, math.sqrt(50), 0.1) == 70
    assert nb.num_cells(100_000, math.sqrt(500), 0.1) == 207
    assert 207**2 * 100_000 <= 2**32 < 208**2 * 100_000
    assert nb.num_cells(10**7, math.sqrt(5e4), 0.1) == 2233  # shrinking would cost too much


def test_deterministic_policy_skips_the_draw_with_the_same_actions():
    system = sw.vicsek_system(100)
    expert = sw.vicsek_expert(system)
    table = sw.policy_table(system, expert)
    assert table.shape == (36,) and table.dtype == jnp.int32
    assert sw.policy_table(system, np.eye(13)[expert]).shape == (36,)
    assert sw.policy_table(system, sw.random_policy(system)).shape == (36, 13)
    key = jax.random.key(4)  # the program of the rollout test below (same static arguments)
    looked_up = ss._simulate_one(key, system, table, 60, None, "observations")
    drawn = ss._simulate_one(
        key, system, sw.policy_log_table(system, expert), 60, None, "observations"
    )
    np.testing.assert_array_equal(np.asarray(looked_up.actions), np.asarray(drawn.actions))
    np.testing.assert_array_equal(
        np.asarray(looked_up.observations), np.asarray(drawn.observations)
    )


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
    expert = sw.ising_expert(system, ties="keep")
    np.testing.assert_array_equal(expert, (np.arange(25) > 12).astype(int))  # tie (12) keeps
    paper = sw.ising_expert(system)  # the paper's: a tie flips with probability ½
    np.testing.assert_array_equal(paper[:, 1], np.r_[np.zeros(12), 0.5, np.ones(12)])
    np.testing.assert_array_equal(system.expert_policy(), paper)
    with pytest.raises(ValueError, match="ties"):
        sw.ising_expert(system, ties="flip")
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
    # Keeping the spin on a tie: from fair random starts on the 100 x 100 grid the energy never
    # rose in the first 20 steps (10 runs; 50 runs x 50 steps when checked by hand) ...
    system = sw.ising_system(100)
    keep = sw.ising_expert(system, ties="keep")
    traj = sw.simulate_runs(jax.random.key(5), system, keep, 20, 10)
    energy = np.asarray(traj.metric_t)
    assert np.all(np.diff(energy, axis=1) <= 0)
    assert np.all(energy[:, -1] < 0.3 * energy[:, 0])
    # ... but synchronous updates can raise it: a small periodic grid where they do.
    small = sw.ising_system(6)
    rise = sw.simulate(
        jax.random.key(0), small, sw.ising_expert(small, ties="keep"), 1, initial=ENERGY_RISE
    )
    assert int(rise.metric_t[1]) > int(rise.metric_t[0])


def test_ising_expert_breaks_ties_at_random():
    """One synchronous step of the paper's expert from a fair random 100 × 100 start, drawn
    with 4 keys: every cell off a tie does what the majority says; of the cells on a tie
    (12 of 24 disagree, ≈ 16 % of them) each flips with probability ½, independently across
    keys.  Checked as binomial counts at a two-sided false-alarm rate of 1e-5 each (z = 4.42).
    The expert that keeps on ties flips none of them and fails."""
    system = sw.ising_system(100)
    spins = system.init(jax.random.key(3))
    d = np.asarray(system.disagreements(spins))
    tie = d == 12
    z = 4.42

    def flips(policy):
        out = []
        for k in jax.random.split(jax.random.key(4), 4):
            traj = sw.simulate(k, system, policy, 1, initial=spins)
            out.append(np.asarray(traj.states[1]) != np.asarray(spins))
        return np.stack(out)

    def ties_look_random(f):
        n = 4 * int(tie.sum())
        k = int(f[:, tie].sum())
        agree = int((f[0, tie] == f[1, tie]).sum())  # two keys' draws agree half the time
        m = int(tie.sum())
        return abs(k - n / 2) <= z * np.sqrt(n) / 2 and abs(agree - m / 2) <= z * np.sqrt(m) / 2

    f = flips(system.expert_policy())
    assert tie.sum() > 1000
    np.testing.assert_array_equal(f[:, ~tie], np.broadcast_to(d[~tie] > 12, f[:, ~tie].shape))
    assert ties_look_random(f)
    assert not ties_look_random(flips(sw.ising_expert(system, ties="keep")))


def test_ising_expert_energy_decreases_in_expectation():
    """The paper's expert drives the energy close to zero; keeping on ties freezes it.

    8 runs of 300 steps on a 60 × 60 grid (measured on 3 seeds: the mean E_300 / E_0 is
    0.032–0.043 with random ties, the largest run 0.115; 0.120–0.130 keeping on ties).  The
    expected change of E per step over t = 20…300 is negative (its mean over runs more than 3
    standard errors below 0; measured −14 to −16, 5 to 7 s.e.), and the mean E_300 / E_0 is
    below 0.07, which the tie-keeping rule (≥ 0.12) fails."""
    system = sw.ising_system(60)

    def run(policy):
        traj = sw.simulate_runs(jax.random.key(8), system, policy, 300, 8)
        e = np.asarray(traj.metric_t, float)
        step = np.diff(e, axis=1)[:, 20:].mean(1)
        return (e[:, -1] / e[:, 0]).mean(), step.mean(), step.std(ddof=1) / np.sqrt(len(step))

    end, drift, se = run(system.expert_policy())
    assert drift < -3 * se and end < 0.07
    end_keep, _, _ = run(sw.ising_expert(system, ties="keep"))
    assert end_keep > 0.07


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
    nan_start = sw.VicsekState(jnp.zeros((10, 2)).at[3, 1].set(jnp.nan), jnp.zeros(10))
    with pytest.raises(ValueError, match="initial.positions: expected finite values"):
        sw.simulate(key, system, sw.vicsek_expert(system), 2, initial=nan_start)
    inf_start = sw.VicsekState(jnp.zeros((10, 2)), jnp.zeros(10).at[0].set(jnp.inf))
    with pytest.raises(ValueError, match="initial.headings: expected finite values"):
        sw.simulate(key, system, sw.vicsek_expert(system), 2, initial=inf_start)
    ising = sw.ising_system(10)
    with pytest.raises(ValueError, match=r"initial: expected shape \(10, 10\)"):
        sw.simulate(key, ising, sw.ising_expert(ising), 2, initial=np.ones((9, 10)))
    not_spins = r"initial: expected spins of -1 and \+1 only, got values \[0"
    with pytest.raises(ValueError, match=not_spins):
        sw.simulate(key, ising, sw.ising_expert(ising), 2, initial=np.eye(10))
    with pytest.raises(ValueError, match="system"):
        sw.vicsek_expert(ising)


def test_simulate_policies_is_one_rollout_per_table():
    # row j of the batched rollouts is simulate() with the j-th split key and table (the
    # system, horizon and keep of the rollout test above: its compiled simulate is reused)
    system = sw.vicsek_system(100)
    expert, rand = sw.vicsek_expert(system), sw.random_policy(system)
    turn_left = np.full(36, 12, np.int32)
    key = jax.random.key(6)
    keys = jax.random.split(key, 2)
    run = partial(sw.simulate_policies, key, system, num_steps=60, keep="observations")
    traj = run(policies=np.stack([expert, turn_left]))
    assert traj.observations.shape == (2, 61, 100) and traj.metric_t.shape == (2, 61)
    for j, policy in enumerate((expert, turn_left)):
        one = sw.simulate(keys[j], system, policy, 60, keep="observations")
        np.testing.assert_array_equal(traj.observations[j], one.observations)
        np.testing.assert_array_equal(traj.actions[j], one.actions)
        np.testing.assert_allclose(traj.metric_t[j], one.metric_t, rtol=1e-6)
    assert traj.metric_t[0, -1] > 0.8 > traj.metric_t[1, -1]  # the expert aligns, spinning does not
    # a list mixing the two kinds runs as log-probability tables (one-hot rows: same actions)
    mixed = sw.policy_tables(system, [expert, rand])
    assert mixed.shape == (2, 36, 13)
    np.testing.assert_array_equal(mixed[0], sw.policy_log_table(system, expert))
    assert sw.policy_tables(system, [expert, turn_left]).shape == (2, 36)
    with pytest.raises(ValueError, match=r"policies\[1\]: policy: expected a table of 36"):
        run(policies=[expert, np.zeros(25, int)])
    with pytest.raises(ValueError, match=r"policies: expected a stack \[J, 36\].*\(2, 25\)"):
        run(policies=np.zeros((2, 25), int))
    with pytest.raises(ValueError, match="at least one"):
        run(policies=[])
