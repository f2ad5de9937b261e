"""The Vicsek rollout path (:meth:`VicsekSystem.rollout`, simulator 2): the noise is
``jax.random.normal`` bit for bit, the inverse-CDF action draw has the table's distribution,
the dense neighbour sums use the oracle's pairs, and a deterministic rollout steps exactly as
``system.transition`` / ``system.observe``."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from scipy import stats

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.datasets.swarm import neighbours as nb
from behaviorzoo.datasets.swarm import random as rnd
from behaviorzoo.datasets.swarm import vicsek as vk


@partial(jax.jit, static_argnums=(1, 2))
def _normals(key, shape, dtype):
    keys = jax.random.split(key, 3)  # batched keys, as in the rollouts
    return (
        (rnd.normal(key, shape, dtype), jax.random.normal(key, shape, dtype)),
        (
            jax.vmap(lambda k: rnd.normal(k, shape, dtype))(keys),
            jax.vmap(lambda k: jax.random.normal(k, shape, dtype))(keys),
        ),
    )


def test_noise_is_jax_normal_bit_for_bit_and_standard_normal():
    for dtype in (jnp.float32, jnp.float64):  # float64 (tests run in x64) by jax itself
        for fast, ref in _normals(jax.random.key(0), (5000,), dtype):
            assert fast.dtype == dtype
            np.testing.assert_array_equal(np.asarray(fast), np.asarray(ref))
    z = np.asarray(_normals(jax.random.key(1), (40_000,), jnp.float32)[0][0], dtype=float)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.02


def _table(rng, O=36, A=13):
    """Probability rows of every kind a rollout meets: Boltzmann-like, sparse with exact
    zeros, one-hot, uniform and one with a tiny probability."""
    p = rng.dirichlet(np.full(A, 0.7), size=O)
    p[1] = np.eye(A)[0]
    p[2] = np.eye(A)[A - 1]
    p[3] = np.full(A, 1.0 / A)
    p[4, :] = 0.0
    p[4, [2, 5, 11]] = [0.2, 0.5, 0.3]
    p[5] = np.r_[1e-4, np.full(A - 1, (1 - 1e-4) / (A - 1))]
    return p / p.sum(1, keepdims=True)


@jax.jit
def _draws(key, log_table, obs):
    return rnd.draw_actions(rnd.action_thresholds(log_table), obs, rnd.random_words(key, obs.shape))


def _chi2_pvalue(p, actions, obs):
    """One chi-square test of the action counts of every observation against its row (cells
    of probability 0 must be empty and are left out)."""
    O, A = p.shape
    counts = np.zeros((O, A))
    np.add.at(counts, (obs, actions), 1)
    n = counts.sum(1, keepdims=True)
    assert np.all(counts[p == 0] == 0)
    expected = n * p
    keep = expected > 0
    chi2 = np.sum((counts[keep] - expected[keep]) ** 2 / expected[keep])
    dof = keep.sum() - O
    return stats.chi2.sf(chi2, dof)


def test_inverse_cdf_draw_has_the_table_distribution():
    p = _table(np.random.default_rng(0))
    per_obs = 4000
    obs = jnp.repeat(jnp.arange(36, dtype=jnp.int32), per_obs)
    log_table = sw.policy_log_table(sw.vicsek_system(10), p)
    actions = np.asarray(_draws(jax.random.key(2), log_table, obs))
    assert actions.dtype == np.int32 and actions.min() >= 0 and actions.max() <= 12
    np.testing.assert_array_equal(actions[per_obs : 2 * per_obs], 0)  # one-hot rows
    np.testing.assert_array_equal(actions[2 * per_obs : 3 * per_obs], 12)
    assert set(np.unique(actions[4 * per_obs : 5 * per_obs])) == {2, 5, 11}  # zeros never
    assert _chi2_pvalue(p, actions, np.asarray(obs)) > 1e-3
    # the thresholds: non-decreasing, 2^31 F rounded down
    t = np.asarray(rnd.action_thresholds(log_table), dtype=np.int64)
    assert np.all(np.diff(t, axis=1) >= 0) and t.max() <= 2**31
    np.testing.assert_allclose(t / 2**31, np.cumsum(p, 1)[:, :-1], atol=1e-6)


def test_stochastic_rollout_draws_each_observation_from_its_row():
    # a table whose rows differ (each observation favours its own turn): the actions of a
    # rollout, grouped by the observation they were drawn at, follow its row
    system = sw.vicsek_system(100)  # the program of the systems tests' stochastic rollout
    p = _table(np.random.default_rng(3))
    traj = sw.simulate(jax.random.key(4), system, p, 60, keep="observations")
    obs, actions = np.asarray(traj.observations[:-1]).ravel(), np.asarray(traj.actions).ravel()
    assert _chi2_pvalue(p, actions, obs) > 1e-3


@pytest.mark.parametrize("box", [1.0, 0.7, 2.0])
def test_dense_sums_use_the_oracle_pairs(box):
    rng = np.random.default_rng(int(box * 10))
    N, radius = 120, 0.3 * box
    pos = rng.uniform(0, box, (N, 2))
    pos[:4] = [[0.0, 0.0], [box, 0.5 * box], [box - 1e-9, box - 1e-9], [0.5 * box, 0.0]]
    pos[4] = pos[5] + [radius, 0.0]  # exactly at the radius
    pos[6] = pos[7] + [0.0, radius - box]  # at the radius across the seam
    pos = jnp.asarray(pos % box if box != 1.0 else pos)
    mask = jax.jit(nb.dense_sums, static_argnums=(0, 1))(box, radius, pos, jnp.eye(N))
    oracle = np.asarray(nb.dense_within(box, radius, pos))
    np.testing.assert_array_equal(np.asarray(mask) == 1.0, oracle)
    assert np.all(np.isin(np.asarray(mask), (0.0, 1.0))) and oracle.sum() > 3 * N


def test_wraps():
    x = jnp.asarray(np.r_[np.linspace(-4 * np.pi, 4 * np.pi, 1001), -np.pi, np.pi])
    w = np.asarray(vk._wrap_angle(x))
    assert np.all(np.abs(w) <= np.pi + 1e-12)
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(x)), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(np.asarray(x)), atol=1e-12)
    y = jnp.asarray([-0.1, -1e-12, 0.0, 0.5, 1.0, 1.05])
    np.testing.assert_allclose(
        np.asarray(vk._wrap_positions(1.0, 0.1, y)), [0.9, 1 - 1e-12, 0.0, 0.5, 0.0, 0.05]
    )


def _by_the_system(key, system, table, num_steps):
    """A deterministic rollout by ``system.observe`` and ``system.transition`` (the keys of
    :func:`sw.simulate`): observations and order parameters ``[T]``."""
    k0, krun = jax.random.split(key)
    state = system.init(k0)
    obs, _ = system.observe(state)

    def body(carry, key):
        state, obs = carry
        _, kt = jax.random.split(key)
        state = system.transition(kt, state, table[obs])
        obs, _ = system.observe(state)
        return (state, obs), (obs, sw.order_parameter(state.headings))

    _, out = lax.scan(body, (state, obs), jax.random.split(krun, num_steps))
    return out


def test_deterministic_rollout_is_the_systems_step():
    # dense neighbours (the cell lists' sums are tested against them in test_swarm_systems);
    # the rollout program of the systems tests (N = 100, 60 steps, observations kept)
    system = sw.vicsek_system(100)
    table = sw.vicsek_expert(system)
    key = jax.random.key(5)
    obs, metric = jax.jit(_by_the_system, static_argnums=(1, 3))(
        key, system, jnp.asarray(table), 60
    )
    traj = sw.simulate(key, system, table, 60, keep="observations")
    np.testing.assert_array_equal(np.asarray(traj.observations[1:]), np.asarray(obs))
    np.testing.assert_array_equal(np.asarray(traj.metric_t[1:]), np.asarray(metric))
    acted = table[np.asarray(traj.observations[:-1])]
    np.testing.assert_array_equal(np.asarray(traj.actions), acted)
    assert traj.metric_t[-1] > 0.8  # the expert aligns the flock
