"""The mean-field solver against exact physics (wrapped normal, noisy Kuramoto), agents against
the solver, gradients against finite differences, and learning a controller."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize, special

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.inference import continuum as ic


def wrapped_normal_cells(num_cells, mean, variance, terms=200):
    """Exact cell averages of the wrapped normal, from its Fourier series."""
    h = 2 * np.pi / num_cells
    x = np.arange(num_cells) * h
    n = np.arange(1, terms)[:, None]
    s = np.exp(-(n**2) * variance / 2) * (
        np.sin(n * (x + h / 2 - mean)) - np.sin(n * (x - h / 2 - mean))
    )
    return (1 + 2 * (s / n).sum(0) / h) / (2 * np.pi)


def kuramoto_root(coupling_over_d):
    """The non-zero root of r = I₁(ar)/I₀(ar), a = K/D > 2."""
    f = lambda r: r - special.i1(coupling_over_d * r) / special.i0(coupling_over_d * r)  # noqa: E731
    return optimize.brentq(f, 1e-6, 1.0 - 1e-12)


def _rbf(weights, u_max=1.0):
    return dc.rbf_policy(weights, centers=jnp.linspace(-1, 1, 5), width=0.4, u_max=u_max)


def test_mass_and_positivity_on_random_problems(rng):
    for trial in range(4):
        m = int(rng.choice([32, 64, 128]))
        system = dc.circle_system(num_cells=m, diffusion=rng.uniform(1e-3, 0.5),
                                  window=rng.uniform(0.1, np.pi))  # fmt: skip
        pol = _rbf(jnp.asarray(rng.normal(0, 3, 5)), u_max=rng.uniform(0.5, 3))
        p0 = rng.gamma(0.3, size=m) * (rng.uniform(size=m) < 0.5)  # sparse, rough
        p0 = p0 / (p0.sum() * 2 * np.pi / m)
        p = np.asarray(ic.propagate(system, pol, p0, num_steps=60, dt=ic.cfl_max_dt(system, pol)))
        assert p.min() >= 0.0, trial
        np.testing.assert_allclose(p.sum(1) * 2 * np.pi / m, 1.0, atol=1e-12)


def test_decoupled_case_is_the_wrapped_normal():
    """u = c, no interaction: the Fokker–Planck solution is the wrapped normal with mean
    μ + ct and variance σ² + 2Dt.  The sup error falls at second order in the grid size."""
    D, c, T = 0.2, 0.7, 1.0
    errors = {}
    for m in (32, 64, 128, 256):
        system = dc.circle_system(num_cells=m, diffusion=D)
        pol = dc.constant_policy(c)
        n = math.ceil(T / min(ic.cfl_max_dt(system, pol), 0.01))
        p = ic.propagate(system, pol, wrapped_normal_cells(m, 1.0, 0.3), num_steps=n, dt=T / n)
        errors[m] = float(
            np.max(np.abs(p[-1] - wrapped_normal_cells(m, 1.0 + c * T, 0.3 + 2 * D * T)))
        )
    orders = [math.log2(errors[m] / errors[2 * m]) for m in (32, 64, 128)]
    assert min(orders) > 1.7, errors
    assert errors[256] < 1e-4, errors


def test_order_parameter_of_known_densities():
    assert float(ic.order_parameter(ic.uniform_density(64))) < 1e-12
    for kappa in (0.5, 2.0, 8.0):
        r = float(ic.order_parameter(ic.von_mises_density(256, 1.3, kappa)))
        assert abs(r - special.i1(kappa) / special.i0(kappa)) < 1e-10


def test_noisy_kuramoto_linear_stability():
    """ε = π, u = K y: the first Fourier mode of a near-uniform density grows at rate K/2 − D,
    so the uniform state is stable iff K < 2D."""
    D, m = 0.5, 128
    p0 = ic.uniform_density(m) * (1 + 0.002 * np.cos(np.arange(m) * 2 * np.pi / m))
    for K in (0.6, 0.9, 1.1, 1.4):
        system = dc.circle_system(num_cells=m, diffusion=D)
        pol = dc.linear_policy(K)
        dt = 0.01
        z = ic.first_moment_trajectory(system, pol, p0, num_steps=200, dt=dt)
        r = np.hypot(*np.asarray(z).T)
        rate = np.polyfit(np.arange(201) * dt, np.log(r), 1)[0]
        assert abs(rate - (K / 2 - D)) < 2e-3, (K, rate)
        assert (r[-1] < r[0]) == (K < 2 * D)


def test_noisy_kuramoto_stationary_order_parameter():
    D, K, m = 0.5, 2.0, 256
    system = dc.circle_system(num_cells=m, diffusion=D)
    pol = dc.linear_policy(K)
    dt = ic.cfl_max_dt(system, pol)
    z = ic.first_moment_trajectory(system, pol, ic.von_mises_density(m, 0.3, 1.0),
                                   num_steps=int(40 / dt), dt=dt)  # fmt: skip
    r = np.hypot(*np.asarray(z).T)
    assert abs(r[-1] - r[-200]) < 1e-8  # stationary
    assert abs(r[-1] - kuramoto_root(K / D)) < 1e-3


@pytest.mark.slow
def test_agents_converge_to_the_pde_at_rate_one_over_root_n():
    """RMS error of r_G(t) between N-agent runs and the PDE against N: the fitted slope of
    log error on log N is −1/2 (its standard error is ≈ 0.06 with 12 runs per size)."""
    D, K, m, dt, steps = 0.5, 2.0, 128, 0.01, 50
    system = dc.circle_system(num_cells=m, diffusion=D, window=1.5)
    pol = dc.linear_policy(K)
    p0 = ic.von_mises_density(m, 1.0, 2.0)
    z = ic.first_moment_trajectory(system, pol, p0, num_steps=steps, dt=dt)
    r_pde = np.hypot(*np.asarray(z).T)
    sizes, errors = (100, 1000, 10000), []
    for n in sizes:
        traj = dc.simulate_agents(jax.random.key(n), system, pol, n, steps, dt,
                                  initial_density=p0, num_runs=12, record_every=steps)  # fmt: skip
        errors.append(np.sqrt(np.mean((np.asarray(traj.order_t)[:, 5::5] - r_pde[5::5]) ** 2)))
    slope = np.polyfit(np.log(sizes), np.log(errors), 1)[0]
    assert -0.65 < slope < -0.35, (slope, errors)


def test_gradient_matches_central_differences():
    m = 64
    system = dc.circle_system(num_cells=m, diffusion=0.2, window=1.2)
    p0 = ic.von_mises_density(m, 0.5, 0.5)
    w0 = jnp.array([-0.5, -0.2, 0.1, 0.4, 0.3])

    # jitted: the 13 evaluations below share one compiled program (run eagerly, each of the
    # return's small operations outside the solver would compile on its own)
    @jax.jit
    def value(w, log_d):
        s = system.replace(diffusion=jnp.exp(log_d))
        return ic.continuum_return(s, _rbf(w), p0, horizon=2.0, dt=0.04, objective="discounted")

    g_w, g_d = jax.grad(value, argnums=(0, 1))(w0, math.log(0.2))
    e = 1e-5
    fd = [(value(w0 + e * v, math.log(0.2)) - value(w0 - e * v, math.log(0.2))) / (2 * e)
          for v in np.eye(5)]  # fmt: skip
    fd_d = (value(w0, math.log(0.2) + e) - value(w0, math.log(0.2) - e)) / (2 * e)
    np.testing.assert_allclose(g_w, fd, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(g_d, fd_d, rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(g_w)) > 1e-3  # not a trivially zero gradient


def test_vmap_and_jit_agree_with_a_loop():
    m = 32
    system = dc.circle_system(num_cells=m, diffusion=0.3)
    p0 = ic.von_mises_density(m, 0.0, 1.0)
    gains = jnp.array([0.5, 1.0, 2.0])
    run = lambda k: ic.propagate(system, dc.linear_policy(k), p0, num_steps=20, dt=0.02)  # noqa: E731
    batched = jax.vmap(run)(gains)
    jitted = jax.jit(run)(gains[1])
    for i, k in enumerate(gains):
        np.testing.assert_allclose(batched[i], run(k), atol=1e-13)
    np.testing.assert_allclose(jitted, batched[1], atol=1e-13)


def test_bad_input_is_rejected():
    m = 64
    system = dc.circle_system(num_cells=m, diffusion=0.3)
    pol = dc.linear_policy(2.0)
    p0 = ic.uniform_density(m)
    limit = 0.5 * (2 * math.pi / m) / 2.0
    assert ic.cfl_max_dt(system, pol) == pytest.approx(limit)
    with pytest.raises(ValueError, match=f"largest stable dt is {limit:.6g}"):
        ic.propagate(system, pol, p0, num_steps=5, dt=1.01 * limit)
    with pytest.raises(ValueError, match="dt"):
        ic.propagate(system, pol, p0, num_steps=5, dt=0.0)
    with pytest.raises(ValueError, match="non-negative"):
        ic.propagate(system, pol, p0.at[3].set(-0.1).at[4].add(0.1), num_steps=5, dt=0.01)
    with pytest.raises(ValueError, match="Σ_j p_j·h = 1"):
        ic.propagate(system, pol, 2 * p0, num_steps=5, dt=0.01)
    with pytest.raises(ValueError, match="shape"):
        ic.propagate(system, pol, p0[:-1], num_steps=5, dt=0.01)
    with pytest.raises(ValueError, match="diffusion"):
        ic.propagate(system.replace(diffusion=-1.0), pol, p0, num_steps=5, dt=0.01)
    with pytest.raises(ValueError, match="window"):
        ic.propagate(system.replace(window=4.0), pol, p0, num_steps=5, dt=0.01)
    with pytest.raises(ValueError, match="objective"):
        ic.return_of(jnp.ones(5), dt=0.1, objective="best")
    with pytest.raises(ValueError, match="num_steps"):
        ic.propagate(system, pol, p0, num_steps=0, dt=0.01)
    with pytest.raises(ValueError, match="window"):
        ic.propagate(system.replace(window=float("nan")), pol, p0, num_steps=5, dt=0.01)
    for population in (1, 3, 4.0):
        with pytest.raises(ValueError, match="population"):
            ic.openes(jax.random.key(0), lambda w, k: -jnp.sum(w**2), jnp.zeros(2),
                      num_iterations=2, population=population)  # fmt: skip
    with pytest.raises(ValueError, match="num_iterations"):
        ic.gradient_ascent(jax.random.key(0), lambda w, k: -jnp.sum(w**2), jnp.zeros(2),
                           num_iterations=0)  # fmt: skip


def test_returns():
    v = jnp.array([0.0, 1.0, 2.0, 3.0])
    assert float(ic.return_of(v, dt=0.5)) == pytest.approx(1.5)  # trapezoid time average
    assert float(ic.return_of(v, dt=0.5, objective="terminal")) == 3.0
    d = float(ic.return_of(v, dt=0.5, objective="discounted", discount_rate=2.0))
    assert 0.0 < d < 1.5


@pytest.fixture(scope="module")
def aggregation():
    m = 64
    system = dc.circle_system(num_cells=m, diffusion=0.1)
    p0 = ic.von_mises_density(m, 0.0, 0.2)
    dt = ic.cfl_max_dt(system, _rbf(jnp.zeros(5)))

    def value(w, key=None):
        return ic.continuum_return(system, _rbf(w), p0, horizon=5.0, dt=dt)

    return system, value


def test_learned_aggregation_controller_is_odd_increasing_and_aggregates(aggregation):
    system, value = aggregation
    res = ic.gradient_ascent(jax.random.key(0), value, jnp.zeros(5), num_iterations=60,
                             learning_rate=0.1)  # fmt: skip
    pol = _rbf(res.params)
    y = jnp.array([-0.2, -0.1, 0.0, 0.1, 0.2])
    u = np.asarray(pol(y, 0 * y))
    assert np.all(np.diff(u) > 0)  # increasing near y = 0
    assert abs(u[0] + u[-1]) < 0.1 * abs(u[-1])  # odd-ish
    assert res.value_t[-1] > 0.75 and res.value_t[-1] > res.value_t[0] + 0.6
    # the learned controller keeps the swarm aggregated: final r_G of the PDE
    z = ic.first_moment_trajectory(system, pol, ic.von_mises_density(64, 0.0, 0.2),
                                   num_steps=200, dt=0.025)  # fmt: skip
    assert np.hypot(*np.asarray(z[-1])) > 0.85


def test_openes_improves_the_return(aggregation):
    _, value = aggregation
    res = ic.openes(jax.random.key(1), value, jnp.zeros(5), num_iterations=40, population=8,
                    sigma=0.2, learning_rate=0.1)  # fmt: skip
    assert res.value_t[-1] > res.value_t[0] + 0.5


def test_optimisers_compile_once_per_configuration():
    """A second call with the same function and shapes, another step size or σ, or another
    pytree value function of the same structure runs the compiled loop: nothing is traced."""
    traces = []

    def quadratic(w, key, centre):
        traces.append(1)  # runs only while JAX traces
        return -jnp.sum((w - centre) ** 2)

    fn = jax.tree_util.Partial(quadratic, centre=jnp.ones(3))
    kw = {"num_iterations": 30}
    ic.gradient_ascent(jax.random.key(0), fn, jnp.zeros(3), learning_rate=0.1, **kw)
    first = len(traces)
    assert first > 0
    ic.gradient_ascent(jax.random.key(1), fn, jnp.ones(3), learning_rate=0.3, **kw)
    other = jax.tree_util.Partial(quadratic, centre=2 * jnp.ones(3))
    res = ic.gradient_ascent(jax.random.key(1), other, jnp.zeros(3), learning_rate=0.3, **kw)
    assert len(traces) == first
    assert float(res.value_t[-1]) > float(res.value_t[0])  # the leaves are used, not baked in
    np.testing.assert_allclose(res.params, 2.0, atol=0.5)
    ic.gradient_ascent(jax.random.key(0), fn, jnp.zeros(3), num_iterations=31)  # a new size
    assert len(traces) > first
    count = len(traces)
    ic.openes(jax.random.key(0), fn, jnp.zeros(3), num_iterations=5, population=4, sigma=0.1)
    assert len(traces) > count
    count = len(traces)
    ic.openes(jax.random.key(3), fn, jnp.ones(3), num_iterations=5, population=4, sigma=0.3,
              learning_rate=0.2)  # fmt: skip
    ic.openes(jax.random.key(0), other, jnp.zeros(3), num_iterations=5, population=4)
    assert len(traces) == count


def test_optimisers_report_their_budget():
    def value(w, k):
        return -jnp.sum(w**2)

    res = ic.gradient_ascent(jax.random.key(0), value, jnp.ones(2), num_iterations=7)
    assert (res.num_values, res.num_gradients) == (0, 7)
    res = ic.openes(jax.random.key(0), value, jnp.ones(2), num_iterations=5, population=6)
    assert (res.num_values, res.num_gradients) == (5 * 7, 0)  # 6 perturbations + the centre
    assert np.all(np.isfinite(res.value_t))
    quiet = ic.openes(jax.random.key(0), value, jnp.ones(2), num_iterations=5, population=6,
                      monitor=False)  # fmt: skip
    assert quiet.num_values == 5 * 6 and np.all(np.isnan(quiet.value_t))
    np.testing.assert_array_equal(quiet.params, res.params)  # monitoring changes nothing
    # same key, same result
    again = ic.openes(jax.random.key(0), value, jnp.ones(2), num_iterations=5, population=6)
    np.testing.assert_array_equal(again.params, res.params)


def test_optimiser_arguments_are_checked():
    value = lambda w, k: -jnp.sum(w**2)  # noqa: E731
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="learning_rate"):
            ic.gradient_ascent(jax.random.key(0), value, jnp.zeros(2), num_iterations=2,
                               learning_rate=bad)  # fmt: skip
        with pytest.raises(ValueError, match="sigma"):
            ic.openes(jax.random.key(0), value, jnp.zeros(2), num_iterations=2, sigma=bad)
    with pytest.raises(ValueError, match="value_fn"):
        ic.gradient_ascent(jax.random.key(0), 3.0, jnp.zeros(2), num_iterations=2)
