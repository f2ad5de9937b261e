"""Agents on the circle: the O(N log N) window against the dense oracle, the simulator against
exact moments, and input validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from stats_helpers import chi_square_pvalue

from behaviorzoo.datasets import continuum as dc


def _numpy_window(x, eps):
    """Plain NumPy/Python reference: loop over agents, neighbours in [x − ε, x + ε) mod 2π."""
    out = []
    for xn in x:
        d = np.mod(x - xn + eps, 2 * np.pi) - eps  # in [−ε, 2π − ε)
        inside = d < eps if eps < np.pi else np.ones_like(d, bool)
        out.append(np.sin(x[inside] - xn).mean())
    return np.array(out)


@pytest.mark.parametrize("eps", [math.pi, 2.5, 1.0, 0.3, 0.05])
def test_sorted_window_matches_dense_and_numpy(rng, eps):
    for shape in ("uniform", "clustered"):
        if shape == "uniform":
            x = rng.uniform(0, 2 * np.pi, 257)
        else:  # a cluster straddling the wrap-around point 0 = 2π
            x = np.mod(rng.normal(0.0, 0.3, 257), 2 * np.pi)
        fast = np.asarray(dc.window_observation(x, eps))
        dense = np.asarray(dc.window_observation(x, eps, method="dense"))
        np.testing.assert_allclose(fast, dense, atol=1e-12)
        np.testing.assert_allclose(fast, _numpy_window(x, eps), atol=1e-12)


def test_window_by_hand():
    x = np.array([0.1, 0.3, 6.2])  # 6.2 is 0.083 below 2π: a neighbour of 0.1 across the wrap
    y = np.asarray(dc.window_observation(x, 0.25))
    # agent 0 sees {0, 1, 2}; agent 1 sees {0, 1}; agent 2 sees {0, 2}
    want = [
        (np.sin(0.2) + np.sin(6.2 - 0.1)) / 3,
        np.sin(-0.2) / 2,
        np.sin(0.1 - 6.2) / 2,
    ]
    np.testing.assert_allclose(y, want, atol=1e-12)
    # full observability: Y_n = (1/N) Σ_m sin(x_m − x_n), the Kuramoto coupling
    full = np.asarray(dc.window_observation(x, math.pi))
    np.testing.assert_allclose(full, np.sin(x[None] - x[:, None]).mean(1), atol=1e-12)


def test_simulation_shapes_runs_and_methods_agree():
    system = dc.circle_system(num_cells=64, diffusion=0.3, window=1.0)
    pol = dc.linear_policy(1.5)
    key = jax.random.key(3)
    a = dc.simulate_agents(key, system, pol, 40, 30, 0.01, record_every=10)
    b = dc.simulate_agents(key, system, pol, 40, 30, 0.01, record_every=10, method="dense")
    assert a.positions_t.shape == (4, 40) and a.order_t.shape == (31,)
    np.testing.assert_allclose(a.positions_t, b.positions_t, atol=1e-9)
    runs = dc.simulate_agents(key, system, pol, 40, 30, 0.01, num_runs=3)
    assert runs.positions_t.shape == (3, 31, 40) and runs.order_t.shape == (3, 31)
    assert not np.allclose(runs.order_t[0], runs.order_t[1])
    assert np.all((runs.positions_t >= 0) & (runs.positions_t < 2 * np.pi))
    np.testing.assert_allclose(
        runs.order_t, dc.order_parameter_of_angles(runs.positions_t), atol=1e-12
    )


def test_decoupled_agents_have_wrapped_normal_moments():
    """u = c, no interaction: X_T = cT + √(2DT) Z, so E e^{iX_T} = e^{icT − DT} exactly
    (Euler–Maruyama is exact here).  Tolerance: 4 Monte Carlo standard errors."""
    D, c, n, steps, dt = 0.4, 0.8, 20000, 50, 0.02
    system = dc.circle_system(diffusion=D)
    traj = dc.simulate_agents(
        jax.random.key(0), system, dc.constant_policy(c), n, steps, dt, initial=jnp.zeros(n)
    )
    x = np.asarray(traj.positions_t[-1])
    T = steps * dt
    for f, want in ((np.cos, math.cos(c * T)), (np.sin, math.sin(c * T))):
        v = f(x)
        assert abs(v.mean() - want * math.exp(-D * T)) < 4 * v.std() / math.sqrt(n)


def test_sample_from_density_matches_cell_masses(rng):
    m = 16
    p = rng.gamma(2.0, size=m)
    p = p / (p.sum() * 2 * np.pi / m)
    x = np.asarray(dc.sample_from_density(jax.random.key(1), jnp.asarray(p), 20000))
    cells = np.floor(np.mod(x + np.pi / m, 2 * np.pi) / (2 * np.pi / m)).astype(int) % m
    assert chi_square_pvalue(np.bincount(cells, minlength=m), p * 2 * np.pi / m) > 1e-3


def test_rbf_policy_bounds_and_target_features():
    c = jnp.linspace(-1, 1, 5)
    pol = dc.rbf_policy(jnp.array([-9.0, -3, 0, 3, 9]), centers=c, width=0.3, u_max=2.0)
    y = jnp.linspace(-1, 1, 101)
    u = pol(y, 0.0 * y)
    assert float(jnp.max(jnp.abs(u))) <= 2.0 and float(pol.max_speed) == 2.0
    np.testing.assert_allclose(u, -u[::-1], atol=1e-12)  # odd weights, symmetric centres
    c2 = jnp.stack(jnp.meshgrid(jnp.linspace(-1, 1, 3), jnp.linspace(-1, 1, 3)), -1).reshape(9, 2)
    loc = dc.rbf_policy(jnp.arange(9.0), centers=c2, width=0.5, u_max=1.0, target=1.0)
    # the relative angle wraps: x* ± π are the same point
    np.testing.assert_allclose(loc(0.2, 1.0 + np.pi - 1e-9), loc(0.2, 1.0 - np.pi), atol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"diffusion": 0.0}, "diffusion"),
        ({"diffusion": -1.0}, "diffusion"),
        ({"diffusion": 1.0, "window": 0.0}, "window"),
        ({"diffusion": 1.0, "window": 3.5}, "window"),
        ({"diffusion": 1.0, "num_cells": 4}, "num_cells"),
        ({"diffusion": 1.0, "num_cells": 64.0}, "num_cells"),
    ],
)
def test_circle_system_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        dc.circle_system(**kwargs)


def test_simulate_rejects_bad_input():
    system = dc.circle_system(diffusion=1.0)
    pol = dc.linear_policy(1.0)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="dt"):
        dc.simulate_agents(key, system, pol, 10, 5, 0.0)
    with pytest.raises(ValueError, match="num_agents"):
        dc.simulate_agents(key, system, pol, 0, 5, 0.1)
    with pytest.raises(ValueError, match="record_every"):
        dc.simulate_agents(key, system, pol, 10, 5, 0.1, record_every=2)
    with pytest.raises(ValueError, match="initial"):
        dc.simulate_agents(key, system, pol, 10, 5, 0.1, initial=jnp.zeros(3))
    with pytest.raises(ValueError, match="method"):
        dc.simulate_agents(key, system, pol, 10, 5, 0.1, method="fast")
    with pytest.raises(ValueError, match="num_steps"):
        dc.simulate_agents(key, system, pol, 10, 5.0, 0.1)
    with pytest.raises(ValueError, match="num_runs"):
        dc.simulate_agents(key, system, pol, 10, 5, 0.1, num_runs=0)
    with pytest.raises(ValueError, match="record_every"):
        dc.simulate_agents(key, system, pol, 10, 5, 0.1, record_every=0)
    with pytest.raises(ValueError, match="window"):
        dc.window_observation(jnp.zeros(4), 4.0)
    # a traced window (inside jit) is not inspected; the observation still computes
    obs = jax.jit(lambda w: dc.window_observation(jnp.array([0.0, 0.5, 3.0]), w))(1.0)
    np.testing.assert_allclose(obs, dc.window_observation(jnp.array([0.0, 0.5, 3.0]), 1.0))
    with pytest.raises(ValueError, match="centers"):
        dc.rbf_policy(jnp.zeros(3), centers=jnp.zeros(4), width=0.3, u_max=1.0)
    with pytest.raises(ValueError, match="u_max"):
        dc.rbf_policy(jnp.zeros(3), centers=jnp.zeros(3), width=0.3, u_max=0.0)
