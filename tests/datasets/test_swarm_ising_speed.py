"""The fast Ising rollout path (:meth:`IsingSystem.rollout`): exact box sums and table
reads, the random words, and the distribution of the threshold draw."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.datasets.swarm import base
from behaviorzoo.datasets.swarm import ising as isg
from behaviorzoo.datasets.swarm import neighbours as nb
from behaviorzoo.datasets.swarm import random as rnd
from behaviorzoo.datasets.swarm import simulation as ss


def _disagreements_by_roll(spins, block):
    """NumPy oracle: compare every cell with each of its ``block² − 1`` periodic neighbours."""
    h = block // 2
    d = np.zeros(spins.shape, np.int64)
    for a in range(-h, h + 1):
        for b in range(-h, h + 1):
            if (a, b) != (0, 0):
                d += spins != np.roll(spins, (a, b), axis=(-2, -1))
    return d


def _random_spins(rng, shape):
    return np.where(rng.uniform(size=shape) < 0.5, 1, -1)


_DISAGREEMENTS = jax.jit(isg._ising_disagreements, static_argnums=1)


@jax.jit
def _cumsum_disagreements(spins):
    """The formulation before the shifted slices (block 5)."""
    total = nb.box_sum(nb.box_sum(spins, 5, 1), 5, 2) - spins
    return (24 - spins * total) // 2


@pytest.mark.parametrize(("side", "block"), [(5, 5), (11, 7), (9, 9), (20, 17)])
def test_disagreements_match_a_numpy_oracle_across_the_seam(side, block):
    # side == block: every box wraps; block 9 is summed in int16, 17 by cumulative sums
    rng = np.random.default_rng(side * 100 + block)
    spins = _random_spins(rng, (3, side, side))
    spins[0] = 1  # a uniform grid: no disagreements
    spins[1, :, : block // 2] = -1  # a stripe across the seam
    expected = _disagreements_by_roll(spins, block)
    fast = _DISAGREEMENTS(jnp.asarray(spins, jnp.int32), block)
    assert fast.dtype == isg._ising_int(block)
    np.testing.assert_array_equal(np.asarray(fast), expected)
    if block == 5:  # the public method: one grid, int32
        d = jax.jit(sw.ising_system(side, block=block).disagreements)(jnp.asarray(spins[2]))
        assert d.dtype == jnp.int32
        np.testing.assert_array_equal(np.asarray(d), expected[2])


def test_shifted_box_sums_agree_with_the_cumulative_sums():
    spins = _random_spins(np.random.default_rng(1), (4, 13, 10))  # not square
    old = np.asarray(_cumsum_disagreements(jnp.asarray(spins, jnp.int32)))
    np.testing.assert_array_equal(np.asarray(_DISAGREEMENTS(jnp.asarray(spins), 5)), old)
    np.testing.assert_array_equal(old, _disagreements_by_roll(spins, 5))


def test_narrow_types():
    assert [isg._ising_int(b) for b in (3, 5, 7, 9, 11, 127, 129)] == [
        jnp.int8, jnp.int8, jnp.int8, jnp.int16, jnp.int16, jnp.int16, jnp.int32
    ]  # fmt: skip


@jax.jit
def _words_and_bits(key, legacy, rbg):
    bits = partial(jax.random.bits, dtype=jnp.uint32)  # uint64 by default under x64
    keys = jax.random.split(key, 5)  # batched, as in the rollouts
    return [
        (rnd.random_words(key, (1,)), bits(key, (1,))),
        (rnd.random_words(key, (7, 13)), bits(key, (7, 13))),
        (
            jax.vmap(lambda k: rnd.random_words(k, (6, 6)))(keys),
            jax.vmap(partial(bits, shape=(6, 6)))(keys),
        ),
        (rnd.random_words(legacy, (4, 5)), bits(legacy, (4, 5))),  # a raw uint32 key
        (rnd.random_words(rbg, (4, 5)), bits(rbg, (4, 5))),  # other PRNGs: jax.random.bits
    ]


def test_random_words_are_jax_random_bits():
    pairs = _words_and_bits(
        jax.random.key(11), jax.random.PRNGKey(3), jax.random.key(3, impl="rbg")
    )
    for words, bits in pairs:
        assert words.dtype == jnp.uint32
        np.testing.assert_array_equal(words, bits)


_LOOKUP = jax.jit(base.lookup)


@pytest.mark.parametrize("size", [2, 25, 65])
def test_lookup_is_indexing(size):
    rng = np.random.default_rng(size)
    values = jnp.asarray(rng.integers(0, 2**32, size, dtype=np.uint64).astype(np.uint32))
    index = jnp.asarray(rng.integers(0, size, (9, 9)), jnp.int8)
    index = index.at[0, :2].set(jnp.asarray([0, size - 1], jnp.int8))
    np.testing.assert_array_equal(_LOOKUP(values, index), np.asarray(values)[index])
    flags = values > 2**31
    np.testing.assert_array_equal(_LOOKUP(flags, index), np.asarray(flags)[index])


def test_flip_thresholds():
    p = np.array([0.0, 1.0, 0.5, 0.75, 2.0**-20, 1 - 2.0**-20, 0.3])
    with np.errstate(divide="ignore"):
        log_p = jnp.asarray(np.log(np.stack([1 - p, p], 1)), jnp.float32)
    t = np.asarray(rnd.flip_thresholds(log_p))
    assert t.dtype == np.uint32
    assert t[0] == 0 and t[1] == rnd.ALWAYS and t[2] == 2**31  # never, always, a fair coin
    assert np.all(t[3:] < rnd.ALWAYS)  # p < 1 never reads as "always"
    np.testing.assert_allclose(t[3:] / 2.0**32, p[3:], rtol=1e-6)


def _flip_table(system):
    """A stochastic table with a different p(flip | o) at every observation, not dyadic."""
    O = system.num_observations
    p = 0.06 + 0.88 * ((7 * np.arange(O)) % O) / (O - 1) + 1e-3 * np.sqrt(np.arange(O) + 2)
    return np.stack([1 - p, p], 1), p


def _action_statistics(traj, p):
    """Three tests of the flips against the table ``p`` (p-values):

    * per observation, the flips of all agent-steps that saw it (chi-square, df: the
      observations seen) -- a wrong p(flip | o);
    * per (step, observation) cell, the squared standardised flip counts summed (normal, with
      the binomial mean and variance of that sum) -- dependence between the agents of one
      step, which over- or underdisperses the cells;
    * ``Σ a_t (a_{t+1} − p(o_{t+1}))`` over agents and steps, a martingale with conditional
      variance ``Σ a_t p q`` (normal) -- dependence of a draw on the agent's previous one.
    """
    obs, act = traj.observations, traj.actions.astype(float)
    T, O = act.shape[0], len(p)
    q = 1 - p
    n = np.stack([np.bincount(o, minlength=O) for o in obs[:-1]]).astype(float)  # [T, O]
    k = np.stack([np.bincount(o, a, minlength=O) for o, a in zip(obs[:-1], act, strict=True)])
    seen = n.sum(0) > 0
    N, K = n.sum(0)[seen], k.sum(0)[seen]
    chi2 = ((K - N * p[seen]) ** 2 / (N * p[seen] * q[seen])).sum()
    c = n > 0
    nc, pc = n[c], np.broadcast_to(p, n.shape)[c]
    npq = nc * pc * (1 - pc)
    terms = (k[c] - nc * pc) ** 2 / npq
    var = (1 + 3 * (nc - 2) * pc * (1 - pc)) / npq - 1  # of each term (binomial moments)
    z_cells = (terms.sum() - c.sum()) / np.sqrt(var.sum())
    p_next = p[obs[1:T]]
    z_lag = (act[:-1] * (act[1:] - p_next)).sum() / np.sqrt(
        (act[:-1] * p_next * (1 - p_next)).sum()
    )
    return (
        stats.chi2.sf(chi2, seen.sum()),
        2 * stats.norm.sf(abs(z_cells)),
        2 * stats.norm.sf(abs(z_lag)),
        n.sum(0),
    )


@pytest.fixture(scope="module")
def stochastic_rollout():
    system = sw.ising_system(40)
    table, p = _flip_table(system)
    traj = sw.simulate(jax.random.key(20), system, table, 150)
    return system, p, jax.tree.map(np.asarray, traj)


def test_threshold_draw_has_the_policy_distribution(stochastic_rollout):
    _, p, traj = stochastic_rollout
    p_obs, p_cells, p_lag, n = _action_statistics(traj, p)
    assert (n > 1000).sum() >= 10  # most of the table is exercised
    assert min(p_obs, p_cells, p_lag) > 1e-3, (p_obs, p_cells, p_lag)


def test_stochastic_rollout_is_consistent(stochastic_rollout):
    system, _, traj = stochastic_rollout
    side = system.side
    spins = traj.states.astype(np.int64)
    obs = traj.observations.reshape(-1, side, side)
    act = traj.actions.reshape(-1, side, side)
    assert traj.observations.dtype == traj.actions.dtype == np.int32
    # the observations are the disagreements of the states the actions produce
    np.testing.assert_array_equal(obs[[0, 75, 150]], _disagreements_by_roll(spins[[0, 75, 150]], 5))
    np.testing.assert_array_equal(spins[1:], spins[:-1] * (1 - 2 * act))
    np.testing.assert_array_equal(traj.metric_t, obs.sum((1, 2)))


def test_deterministic_rows_stay_deterministic(stochastic_rollout):
    # one-hot probability rows (a mixed stack runs them as log tables) draw their one action;
    # the fixture's program (same static arguments) runs the log table
    system, _, traj = stochastic_rollout
    expert = sw.ising_expert(system, ties="keep")
    key = jax.random.key(5)
    T = traj.actions.shape[0]
    looked_up = sw.simulate(key, system, expert, T)
    drawn = ss._simulate_one(key, system, sw.policy_log_table(system, expert), T, None, "all")
    looked_up, drawn = jax.tree.map(np.asarray, (looked_up, drawn))
    for a, b in zip(looked_up[:4], drawn[:4], strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    # the majority vote by hand, from the same start
    spins = looked_up.states[0].astype(np.int64)
    for t in range(T):
        d = _disagreements_by_roll(spins, 5)
        np.testing.assert_array_equal(looked_up.observations[t], d.reshape(-1))
        assert looked_up.metric_t[t] == d.sum()
        spins = np.where(d > 12, -spins, spins)
        np.testing.assert_array_equal(looked_up.states[t + 1], spins)
