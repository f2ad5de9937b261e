"""The Bayesian swarm reward posterior: calibrated recovery of planted rewards (NUTS)."""

import jax
import numpy as np
import pytest
from numpyro.infer import MCMC, NUTS, Predictive

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import swarm as irl
from behaviorzoo.models import swarm as sm

BETA = 3.0
NUM_DATASETS = 8
NUM_STEPS = 120  # observed expert actions per data set


@pytest.fixture(scope="module")
def ising_psi():
    """Successor features of the majority-vote expert on an 8 x 8 Ising swarm."""
    system = sw.ising_system(8)
    expert = sw.ising_expert(system)
    psi, counts = irl.successor_features(
        jax.random.key(0), system, expert, num_steps=60, num_runs=4, explore_fraction=0.2
    )
    obs = np.asarray(sw.simulate(jax.random.key(1), system, expert, 30).observations).ravel()
    return psi, counts, obs


def _planted(psi, obs_pool, key):
    """Weights from the prior and Boltzmann actions at observations from an expert run."""
    k_obs, k_draw = jax.random.split(key)
    idx = jax.random.randint(k_obs, (NUM_DATASETS, NUM_STEPS), 0, len(obs_pool))
    observations = obs_pool[np.asarray(idx)]
    draw = Predictive(sm.swarm_reward_model, num_samples=1)(k_draw, psi, observations, beta=BETA)
    return observations, np.asarray(draw["w"][0, :, 0]), np.asarray(draw["actions"][0])


def _posterior(psi, observations, actions, beta, key):
    mcmc = MCMC(NUTS(sm.swarm_reward_model), num_warmup=200, num_samples=300, progress_bar=False)
    mcmc.run(key, psi, observations, actions, beta=beta)
    return np.asarray(mcmc.get_samples()["w"][:, :, 0])  # [S, B, K]


def _coverage(samples, truth, level=0.9):
    lo, hi = np.quantile(samples, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return float(np.mean((lo <= truth) & (truth <= hi)))


@pytest.mark.slow
def test_posterior_intervals_are_calibrated(ising_psi):
    psi, counts, obs_pool = ising_psi
    observations, w_true, actions = _planted(psi, obs_pool, jax.random.key(2))
    samples = _posterior(psi, observations, actions, BETA, jax.random.key(3))

    # binomial Monte Carlo error of a coverage over n intervals; 4 sd (intervals of one data
    # set are dependent, which widens the true spread a little; 4 sd leaves room for it)
    def tolerance(n):
        return 4 * np.sqrt(0.9 * 0.1 / n)

    assert abs(_coverage(samples, w_true) - 0.9) <= tolerance(w_true.size)  # 200 weights
    # The action contrasts (ψ(o, flip) − ψ(o, keep))ᵀw at the observations seen are what the
    # data inform: calibrated too, and with a posterior sd well below the prior's ‖d_o‖.
    d = (psi[:, 1] - psi[:, 0])[np.unique(observations)]  # [O_seen, K]
    c_true, c_post = w_true @ d.T, np.einsum("ok,sbk->sbo", d, samples)
    assert abs(_coverage(c_post, c_true) - 0.9) <= tolerance(c_true.size)
    assert c_post.std(0).mean() < 0.7 * np.linalg.norm(d, axis=1).mean()
    # A mis-specified fit (β twice too large) is not calibrated: the check has power.
    wrong = np.einsum(
        "ok,sbk->sbo", d, _posterior(psi, observations, actions, 2 * BETA, jax.random.key(4))
    )
    assert abs(_coverage(wrong, c_true) - 0.9) > tolerance(c_true.size)


def test_reward_policy_and_bad_inputs(ising_psi):
    psi, counts, _ = ising_psi
    w = np.zeros(psi.shape[-1])
    np.testing.assert_allclose(np.asarray(sm.reward_policy(psi, w)), 0.5)
    w[0] = 5.0  # a reward for zero local energy: flipping a fully disagreeing spin is good
    pol = np.asarray(sm.reward_policy(psi, w))
    if counts[24].sum(-1).min() > 0:
        assert pol[24, 1] > 0.5
    with pytest.raises(ValueError, match="psi"):
        sm.swarm_reward_model(psi[0], np.array([0]))
    with pytest.raises(ValueError, match="observations: expected values"):
        sm.swarm_reward_model(psi, np.array([25]))
    with pytest.raises(ValueError, match="actions: expected the shape"):
        sm.swarm_reward_model(psi, np.array([0, 1]), np.array([0]))
    with pytest.raises(ValueError, match="beta"):
        sm.swarm_reward_model(psi, np.array([0]), beta=-1.0)
