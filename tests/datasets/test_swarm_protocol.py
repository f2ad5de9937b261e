"""The swarm-system protocol: the runtime check, the generic rollout path and the registry."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.datasets.swarm import simulation as ss


@dataclasses.dataclass(frozen=True)
class RingWalk:
    """N walkers on a ring of L cells; each sees its own cell and steps left, stays or steps
    right; the metric is the fraction in cell 0.  No ``rollout``: the generic path runs it."""

    num_agents: int = 30
    length: int = 6
    num_actions: int = 3
    metric_name = "fraction in cell 0"

    @property
    def num_observations(self):
        return self.length

    def init(self, key):
        return jax.random.randint(key, (self.num_agents,), 0, self.length)

    def observe(self, cells):
        return cells.astype(jnp.int32), jnp.asarray(False)

    def transition(self, key, cells, actions):
        del key
        return (cells + actions - 1) % self.length

    def metric(self, cells):
        return jnp.mean(cells == 0)

    def expert_policy(self):
        return np.full(self.length, 2, np.int32)  # always right


def test_an_object_that_is_not_a_swarm_system_is_refused():
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"SwarmSystem protocol\), got object, which lacks "):
        sw.simulate(key, object(), np.zeros(3, int), 2)

    @dataclasses.dataclass(frozen=True)
    class NoMetric:
        num_agents: int = 3
        num_observations: int = 2
        num_actions: int = 2
        metric_name = "?"

        def init(self, key):
            return jnp.zeros(3, jnp.int32)

        def observe(self, s):
            return s, jnp.asarray(False)

        def transition(self, key, s, a):
            return a

        def expert_policy(self):
            return np.zeros(2, np.int32)

    with pytest.raises(ValueError, match="got NoMetric, which lacks metric$"):
        sw.simulate_runs(key, NoMetric(), np.zeros(2, int), 2, 2)
    # a described system is asked for more by the experiments
    with pytest.raises(ValueError, match="DescribedSwarm protocol.*lacks title, metric_label"):
        sw.check_system(RingWalk(), described=True)
    not_callable = dataclasses.replace(RingWalk())
    object.__setattr__(not_callable, "metric", 3.0)
    with pytest.raises(ValueError, match="expected methods metric"):
        sw.check_system(not_callable)
    with pytest.raises(ValueError, match=r"system.num_actions: expected a positive integer"):
        sw.check_system(RingWalk(num_actions=0))

    class Unhashable(RingWalk):  # as a mutable dataclass is: it cannot be a static argument
        __hash__ = None

    with pytest.raises(ValueError, match="expected a hashable .*Unhashable is not hashable"):
        sw.simulate(key, Unhashable(), np.zeros(6, int), 2)
    assert sw.check_system(RingWalk()) == RingWalk()  # it is returned
    for entry in sw.SYSTEMS.values():  # every registered system, as its factory builds it
        sw.check_system(entry.factory(), described=True)


def test_the_generic_path_steps_by_the_systems_functions():
    system = RingWalk()
    key = jax.random.key(1)
    table = np.array([0, 1, 2, 2, 1, 0], np.int32)
    traj = sw.simulate(key, system, table, 25)
    cells, obs, act = (np.asarray(x) for x in (traj.states, traj.observations, traj.actions))
    assert cells.shape == (26, 30) and obs.shape == (26, 30) and act.shape == (25, 30)
    np.testing.assert_array_equal(cells[0], np.asarray(system.init(jax.random.split(key)[0])))
    np.testing.assert_array_equal(obs, cells)
    np.testing.assert_array_equal(act, table[obs[:-1]])
    np.testing.assert_array_equal(cells[1:], (cells[:-1] + act - 1) % 6)
    np.testing.assert_allclose(np.asarray(traj.metric_t), (cells == 0).mean(1), rtol=1e-6)
    # a stochastic table: the actions are drawn at the observations (a one-hot row never
    # strays, a row with a zero never takes it)
    p = np.full((6, 3), 1 / 3)
    p[0] = [0.0, 0.0, 1.0]
    p[1] = [0.5, 0.0, 0.5]
    traj = sw.simulate(key, system, p, 40, keep="observations")
    obs, act = np.asarray(traj.observations[:-1]), np.asarray(traj.actions)
    assert traj.states is None
    assert np.all(act[obs == 0] == 2) and np.all(act[obs == 1] != 1)
    assert set(np.unique(act[obs >= 2])) == {0, 1, 2}
    runs = sw.simulate_runs(key, system, p, 10, 3, keep="observations")
    one = sw.simulate(jax.random.split(key, 3)[2], system, p, 10, keep="observations")
    np.testing.assert_array_equal(runs.actions[2], one.actions)


@pytest.mark.parametrize("stochastic", [False, True])
def test_the_generic_path_is_the_vicsek_rollout_bit_for_bit(stochastic):
    """The Vicsek system's own rollout and the generic path through its ``observe`` and
    ``transition`` use the same keys and draws: the same trajectory, bit for bit, so a system
    that adds a fast ``rollout`` keeps its results."""
    system = sw.vicsek_system(60)
    policy = sw.random_policy(system) if stochastic else sw.vicsek_expert(system)
    table = sw.policy_table(system, policy)
    key = jax.random.key(2)
    fast = ss._simulate_one(key, system, table, 30, None, "all")
    generic = jax.jit(ss._generic_rollout, static_argnums=(1, 3, 5))(
        key, system, table, 30, None, "all"
    )
    for a, b in zip(jax.tree.leaves(fast), jax.tree.leaves(generic), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_simulate_each_is_one_rollout_per_key_and_table():
    system = sw.ising_system(8)
    expert, rand = sw.ising_expert(system, ties="keep"), sw.random_policy(system)
    keys = jax.random.split(jax.random.key(3), 3)
    traj = sw.simulate_each(list(keys), system, [rand, expert, rand], 6, keep="observations")
    for j, policy in enumerate((rand, expert, rand)):
        one = sw.simulate(keys[j], system, policy, 6, keep="observations")
        np.testing.assert_array_equal(traj.actions[j], one.actions)
        np.testing.assert_array_equal(traj.metric_t[j], one.metric_t)
    with pytest.raises(ValueError, match=r"keys: expected one key per policy table \(2\)"):
        sw.simulate_each(keys, system, [expert, expert], 6)


def test_check_overflow_names_the_system():
    traj = sw.SwarmTrajectory(None, None, None, None, jnp.asarray([False, True]))
    with pytest.raises(ValueError, match="RingWalk: a neighbour search overflowed"):
        sw.check_overflow(traj, RingWalk())
    sw.check_overflow(traj._replace(overflow=jnp.asarray(False)), RingWalk())
