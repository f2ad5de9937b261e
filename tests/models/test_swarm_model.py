"""The Bayesian swarm reward posterior: calibrated recovery of planted rewards (NUTS)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import MCMC, NUTS, Predictive
from numpyro.infer.util import log_density
from scipy.special import gammaln

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference import swarm as irl
from behaviorzoo.models import swarm as sm

BETA = 3.0
NUM_DATASETS = 30
NUM_WEIGHTS = 9  # 3 x 3 blocks: 0..8 disagreeing neighbours
NUM_STEPS = 60  # observed expert actions per data set


@pytest.fixture(scope="module")
def ising_psi():
    """Successor features of the majority-vote expert on an 8 x 8 Ising swarm, 3 x 3 blocks."""
    system = sw.ising_system(8, block=3)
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
    mcmc = MCMC(NUTS(sm.swarm_reward_model), num_warmup=250, num_samples=250, progress_bar=False)
    mcmc.run(key, psi, observations, actions, beta=beta)
    return np.asarray(mcmc.get_samples()["w"][:, :, 0])  # [S, B, K]


def _coverage_by_dataset(samples, truth, level=0.9):
    """Fraction of the 90 % central intervals that cover the truth, per data set ``[B]``."""
    lo, hi = np.quantile(samples, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return np.mean((lo <= truth) & (truth <= hi), axis=-1)


def _calibrated(cov_b, level=0.9):
    """Mean coverage within 4 standard errors of ``level``.  The data sets are independent,
    so the standard error is that of a mean over them (intervals within one data set are
    dependent); floored at the binomial error of independent intervals."""
    B, J = len(cov_b), NUM_WEIGHTS
    se = max(cov_b.std(ddof=1) / np.sqrt(B), np.sqrt(level * (1 - level) / (B * J)))
    return abs(cov_b.mean() - level) <= 4 * se


@pytest.mark.slow
def test_posterior_intervals_are_calibrated(ising_psi):
    psi, counts, obs_pool = ising_psi
    observations, w_true, actions = _planted(psi, obs_pool, jax.random.key(2))
    samples = _posterior(psi, observations, actions, BETA, jax.random.key(3))
    assert _calibrated(_coverage_by_dataset(samples, w_true))
    # The action contrasts (ψ(o, flip) − ψ(o, keep))ᵀw are what the data inform: calibrated
    # too, and with a posterior sd well below the prior's ‖ψ(o, flip) − ψ(o, keep)‖.
    d = psi[:, 1] - psi[:, 0]  # [O, K]
    c_true, c_post = w_true @ d.T, np.einsum("ok,sbk->sbo", d, samples)
    assert _calibrated(_coverage_by_dataset(c_post, c_true))
    assert c_post.std(0).mean() < 0.7 * np.linalg.norm(d, axis=1).mean()
    # (The check has power: fitted with β twice too large, the contrasts' coverage drops to
    # about 0.5 ± 0.05 and this test fails -- run by hand, see the pull request note.)


def test_reward_policy_and_bad_inputs(ising_psi):
    psi, counts, _ = ising_psi
    w = np.zeros(psi.shape[-1])
    np.testing.assert_allclose(np.asarray(sm.reward_policy(psi, w)), 0.5)
    w[0] = 5.0  # a reward for zero local energy: flipping a fully disagreeing spin is good
    pol = np.asarray(sm.reward_policy(psi, w))
    if counts[8].sum(-1).min() > 0:
        assert pol[8, 1] > 0.5
    with pytest.raises(ValueError, match="psi"):
        sm.swarm_reward_model(psi[0], np.array([0]))
    with pytest.raises(ValueError, match="observations: expected values"):
        sm.swarm_reward_model(psi, np.array([9]))
    with pytest.raises(ValueError, match="actions: expected the shape"):
        sm.swarm_reward_model(psi, np.array([0, 1]), np.array([0]))
    with pytest.raises(ValueError, match="beta"):
        sm.swarm_reward_model(psi, np.array([0]), beta=-1.0)


def test_count_model_is_the_per_step_model_grouped_by_observation(ising_psi):
    """Same posterior: the two log joints differ by a constant in w (the log multinomial
    coefficients), for one data set and for a batch of them."""
    psi, _, obs_pool = ising_psi
    rng = np.random.default_rng(4)
    obs = obs_pool[rng.integers(0, len(obs_pool), (3, 50))]
    act = rng.integers(0, 2, obs.shape)
    counts = np.stack([irl.action_counts(o, a, 9, 2) for o, a in zip(obs, act, strict=True)])
    assert counts.sum() == obs.size and counts[0, obs[0, 0], act[0, 0]] >= 1

    @jax.jit
    def gaps(w):
        """``[one data set each (3), the batch]`` of grouped minus per-step log joints."""

        def gap(o, a, n, ww):
            kw = {"beta": BETA}
            step = log_density(sm.swarm_reward_model, (psi, o, a), kw, {"w": ww})[0]
            return log_density(sm.swarm_reward_count_model, (psi, n), kw, {"w": ww})[0] - step

        single = [gap(obs[b], act[b], counts[b], w[b]) for b in range(3)]
        return jnp.stack([*single, gap(obs, act, counts, w[:, None])])

    w1, w2 = rng.normal(size=(2, 3, NUM_WEIGHTS))
    g1, g2 = np.asarray(gaps(w1)), np.asarray(gaps(w2))
    np.testing.assert_allclose(g1, g2, rtol=0, atol=1e-9)
    # the constant is the sum of the log multinomial coefficients
    coef = gammaln(counts.sum(-1) + 1).sum(-1) - gammaln(counts + 1).sum((-2, -1))
    np.testing.assert_allclose(g1, [*coef, coef.sum()], rtol=1e-10)


def test_count_model_bad_inputs(ising_psi):
    psi = ising_psi[0]
    with pytest.raises(ValueError, match="action_counts: expected integers of shape"):
        sm.swarm_reward_count_model(psi, np.zeros((9, 3), int))
    with pytest.raises(ValueError, match="action_counts: expected integers"):
        sm.swarm_reward_count_model(psi, np.zeros((9, 2)))
    with pytest.raises(ValueError, match="non-negative"):
        sm.swarm_reward_count_model(psi, -np.ones((9, 2), int))
    with pytest.raises(ValueError, match="psi"):
        sm.swarm_reward_count_model(psi[0], np.zeros((9, 2), int))
    with pytest.raises(ValueError, match="prior_scale"):
        sm.swarm_reward_count_model(psi, np.zeros((9, 2), int), prior_scale=0.0)
    with pytest.raises(ValueError, match="actions: expected the shape"):
        irl.action_counts(np.zeros((2, 3), int), np.zeros((3, 2), int), 9, 2)
    with pytest.raises(ValueError, match="observations: expected integers in 0..8"):
        irl.action_counts(np.full(4, 9), np.zeros(4, int), 9, 2)
