"""Behavioural inference on the continuum: the snapshot likelihood, and recovery of a planted
gain from agent simulations with NUTS through the solver."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import MCMC, NUTS, Predictive
from stats_helpers import chi_square_pvalue

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.inference import continuum as ic
from behaviorzoo.models import continuum as mc


def _interval_masses(p, sub):
    """Exact masses of the periodic linear interpolant over ``sub`` equal pieces of each
    interval between centres: ∫ of a + (b − a)s/h over [s0, s1]."""
    m = p.shape[0]
    h = 2 * np.pi / m
    a, b = p, np.roll(p, -1)
    edges = np.linspace(0, h, sub + 1)
    s0, s1 = edges[:-1], edges[1:]
    return (a[:, None] * (s1 - s0) + (b - a)[:, None] * (s1**2 - s0**2) / (2 * h)).reshape(-1)


def test_grid_density_samples_follow_its_log_prob(rng):
    m, sub, n = 12, 3, 60000
    p = rng.gamma(2.0, size=(2, m))
    p = p / (p.sum(1, keepdims=True) * 2 * np.pi / m)
    d = mc.PeriodicGridDensity(jnp.asarray(p), n)
    x = np.asarray(d.sample(jax.random.key(2)))
    assert x.shape == (2, n)
    bins = np.floor(x / (2 * np.pi / (m * sub))).astype(int) % (m * sub)
    for k in range(2):
        probs = _interval_masses(p[k], sub)
        assert abs(probs.sum() - 1) < 1e-12
        assert chi_square_pvalue(np.bincount(bins[k], minlength=m * sub), probs) > 1e-3
    # log_prob is the log of the interpolant: at a centre it is the cell value
    one = mc.PeriodicGridDensity(jnp.asarray(p[:1]), 1)
    xj = 5 * 2 * np.pi / m
    assert float(one.log_prob(jnp.array([[xj]]))) == pytest.approx(math.log(p[0, 5]))
    mid = float(one.log_prob(jnp.array([[xj + np.pi / m]])))
    assert mid == pytest.approx(math.log(0.5 * (p[0, 5] + p[0, 6])))


def test_prior_predictive_and_bad_input():
    system = dc.circle_system(num_cells=32, diffusion=0.3)
    p0 = ic.von_mises_density(32, 0.0, 1.0)
    dt = mc.model_dt(system, max_speed=5.0)
    kw = {"system": system, "density0": p0, "snapshot_steps": (5, 10), "dt": dt}
    draws = Predictive(mc.continuum_model, num_samples=3)(jax.random.key(0), num_points=7, **kw)
    assert draws["snapshots"].shape == (3, 2, 7) and draws["gain"].shape == (3,)
    with pytest.raises(ValueError, match="largest stable dt"):
        Predictive(mc.continuum_model, num_samples=1)(
            jax.random.key(0), num_points=7, **{**kw, "dt": 2 * dt}
        )
    with pytest.raises(ValueError, match="snapshot_steps"):
        Predictive(mc.continuum_model, num_samples=1)(
            jax.random.key(0), num_points=7, **{**kw, "snapshot_steps": (10, 5)}
        )
    with pytest.raises(ValueError, match="snapshots"):
        mc.continuum_model(jnp.zeros((3, 4)), **kw)
    rbf = {"policy": "rbf", "centers": jnp.zeros(3)}
    for bad, name in (
        ({"num_points": 0}, "num_points"),
        ({"gain_max": 0.0}, "gain_max"),
        ({"diffusion_scale": -1.0}, "diffusion_scale"),
        ({"dt": "0.1"}, "dt"),
        ({**rbf, "u_max": 0.0}, "u_max"),
    ):
        with pytest.raises(ValueError, match=name):
            mc.continuum_model(**{**kw, "num_points": 7, **bad})
    with pytest.raises(ValueError, match="max_speed"):
        mc.model_dt(system, max_speed=0.0)


@pytest.fixture(scope="module")
def planted_fit():
    """2000 agents with K = 1.5, D = 0.3, observed at t = 0.5, 1, 2."""
    m, gain, diffusion = 32, 1.5, 0.3
    system = dc.circle_system(num_cells=m, diffusion=diffusion)
    p0 = ic.von_mises_density(m, 0.0, 1.0)
    dt = mc.model_dt(system, max_speed=3.0)
    steps = (round(0.5 / dt), round(1.0 / dt), round(2.0 / dt))
    traj = dc.simulate_agents(jax.random.key(0), system, dc.linear_policy(gain), 2000, steps[-1],
                              dt, initial_density=p0)  # fmt: skip
    x = traj.positions_t[jnp.array(steps)]
    kw = {"system": system, "density0": p0, "snapshot_steps": steps, "dt": dt, "gain_max": 3.0}
    mcmc = MCMC(NUTS(mc.continuum_model), num_warmup=100, num_samples=150, progress_bar=False)
    mcmc.run(jax.random.key(1), x, **kw)
    return mcmc.get_samples(), {"gain": gain, "diffusion": diffusion}


@pytest.mark.slow
def test_recovers_a_planted_gain(planted_fit):
    samples, truth = planted_fit
    for name in ("gain", "diffusion"):
        s = np.asarray(samples[name])
        assert abs(s.mean() - truth[name]) < 3 * s.std(), (name, s.mean(), s.std())
    assert np.std(samples["gain"]) < 0.3  # informative: the prior's sd is 0.87
