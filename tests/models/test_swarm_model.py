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
from behaviorzoo.inference.diagnostics import draw_diagnostics
from behaviorzoo.inference.workflows.experiments.swarm_posterior import _nuts_chains
from behaviorzoo.models import swarm as sm

BETA = 3.0
NUM_DATASETS = 30
NUM_WEIGHTS = 9  # 3 x 3 blocks: 0..8 disagreeing neighbours
NUM_STEPS = 60  # observed expert actions per data set


@pytest.fixture(scope="module")
def ising_psi():
    """Successor features of the majority-vote expert on an 8 x 8 Ising swarm, 3 x 3 blocks."""
    system = sw.ising_system(8, block=3)
    expert = sw.ising_expert(system, ties="keep")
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


def test_count_log_joint_is_the_count_model_up_to_a_constant(ising_psi):
    """The potential NUTS uses is the count model's log joint less its constants: the log
    multinomial coefficients and the prior's normaliser."""
    psi, _, obs_pool = ising_psi
    rng = np.random.default_rng(5)
    obs = obs_pool[rng.integers(0, len(obs_pool), 80)]
    counts = irl.action_counts(obs, rng.integers(0, 2, obs.shape), 9, 2)
    kw = {"beta": BETA, "prior_scale": 0.7}
    coef = gammaln(counts.sum(-1) + 1).sum() - gammaln(counts + 1).sum()
    prior_norm = -0.5 * NUM_WEIGHTS * np.log(2 * np.pi * 0.7**2)

    @jax.jit
    @jax.vmap
    def gap(w):
        full = log_density(sm.swarm_reward_count_model, (psi, counts), kw, {"w": w})[0]
        return full - sm.count_log_joint(psi, counts, w, **kw)

    np.testing.assert_allclose(
        np.asarray(gap(3 * rng.normal(size=(4, NUM_WEIGHTS)))), coef + prior_norm, atol=1e-9
    )


def _log_joint_reference(psi, counts, w):
    """Plain NumPy, float64: Σ n(o, a) log softmax_a(wᵀψ(o, ·)) − ‖w‖²/2 for ``w [..., K]``."""
    q = np.einsum("oak,...k->...oa", np.asarray(psi, dtype=float), w)
    log_pi = q - np.logaddexp.reduce(q, axis=-1, keepdims=True)
    return np.sum(counts * log_pi, axis=(-2, -1)) - np.sum(w**2, axis=-1) / 2


def _mode_reference(psi, counts, num_newton=60):
    """Plain NumPy, float64: the mode of :func:`_log_joint_reference` by Newton's method
    (gradient ``Σ n(o, a)(ψ(o, a) − E_π ψ(o, ·)) − w``, Hessian ``−Σ n(o) Cov_π ψ(o, ·) − I``)."""
    w = np.zeros(psi.shape[-1])
    n_o = counts.sum(-1)
    for _ in range(num_newton):
        q = np.einsum("oak,k->oa", psi, w)
        pi = np.exp(q - np.logaddexp.reduce(q, axis=-1, keepdims=True))
        mean = np.einsum("oa,oak->ok", pi, psi)
        grad = np.einsum("oa,oak->k", counts, psi) - n_o @ mean - w
        centred = psi - mean[:, None]
        cov = np.einsum("o,oa,oak,oal->kl", n_o, pi, centred, centred)
        w = w + np.linalg.solve(cov + np.eye(len(w)), grad)
    assert np.abs(grad).max() < 1e-6
    return w


def test_count_log_joint_keeps_its_precision_in_float32(ising_psi):
    """The command samples in float32.  At the full Ising setting's count scale (5 · 10⁵
    actions of the deterministic majority-vote expert; at the mode its action contrasts are
    5…14) the potential along a line through the mode must be right to float32 precision of
    the logits, not of counts × logits (NumPyro's multinomial log probability there: errors of
    ±1 to ±6, and NUTS's step size adapts to 0)."""
    psi, _, obs_pool = ising_psi
    n_o = np.bincount(obs_pool, minlength=NUM_WEIGHTS)
    counts = np.zeros((NUM_WEIGHTS, 2), np.int64)
    expert = np.asarray(sw.ising_expert(sw.ising_system(8, block=3), ties="keep"))
    counts[np.arange(NUM_WEIGHTS), expert] = np.round(n_o / n_o.sum() * 500_000)
    mode = _mode_reference(psi, counts)
    u = np.random.default_rng(6).normal(size=NUM_WEIGHTS)
    line = mode + np.linspace(-1, 1, 41)[:, None] * u / np.linalg.norm(u)
    line32, psi32 = line.astype(np.float32), psi.astype(np.float32)
    value_fn = jax.vmap(lambda w: sm.count_log_joint(psi32, counts, w))
    f32 = jax.jit(value_fn)(jnp.asarray(line32))
    grad32 = jax.jit(jax.vmap(jax.grad(lambda w: sm.count_log_joint(psi32, counts, w))))
    g32 = np.asarray(grad32(jnp.asarray(line32)), dtype=float)
    assert f32.dtype == jnp.float32
    # the reference from the float32 logits ψ·w (their rounding, ≈ 1e-5 at |logit| ≈ 100, is
    # the input's; its effect here, n(o)·π(loser)·δlogit summed, reaches 5e-3), in float64
    q = np.asarray(jnp.einsum("oak,sk->soa", psi32, line32), dtype=float)
    log_pi = q - np.logaddexp.reduce(q, axis=-1, keepdims=True)
    w = line32.astype(float)
    want = np.sum(counts * log_pi, axis=(-2, -1)) - np.sum(w**2, axis=-1) / 2
    # float32 spacing at the value (≈ 700) is 6e-5: a few of them
    assert np.abs(np.asarray(f32, dtype=float) - want).max() < 5e-4
    # the gradient Σ n(o, a)(ψ(o, a) − E_π ψ(o, ·)) − w to the precision of its terms
    # (n(o)·π(loser)·ψ ≲ 10²), not of n(o) (a gradient through log π = 0 − log_norm's zero
    # logit difference: errors of 0.05 here, 4 at a hundred times the counts)
    mean_psi = np.einsum("soa,oak->sok", np.exp(log_pi), psi32.astype(float))
    want = counts.ravel() @ psi32.reshape(-1, psi.shape[-1]).astype(float)
    want = want - np.einsum("o,sok->sk", counts.sum(-1), mean_psi) - w
    assert np.abs(g32 - want).max() < 5e-4


@pytest.mark.slow
def test_posterior_chains_mix_at_a_large_count_scale():
    """The command's NUTS chains (:func:`_nuts_chains`) on a K = 2 posterior of a deterministic
    expert, at a count scale where the round-off of NumPyro's multinomial log probability,
    ≈ n·|logit|·ε, is several units: 10¹⁵ actions per observation in float64 (the suite's
    precision, ε = 1.1e-16, logits ≈ 40), 5 · 10⁷ in float32 (``BEHAVIORZOO_TEST_FLOAT32=1``;
    the command's precision, in which the 25-weight posterior of the full Ising setting
    already broke at 5 · 10⁵).  The chains must mix and agree with the posterior on a grid.
    (With the model's log density as the potential: R-hat 3.5, bulk ESS 4 in float64, R-hat
    2.8 in float32 -- see the pull request note.)"""
    psi = np.array([[[1.0, 0.0], [0.2, 0.5]], [[0.0, 1.0], [0.3, 2.0]], [[0.5, 0.5], [0.4, 1.0]]])
    n = 10**15 if jax.config.jax_enable_x64 else 5 * 10**7
    counts = np.array([[n, 0], [0, n], [3, 2]])  # always keep, always flip, a mixed one
    C = 4
    keys = jax.random.split(jax.random.key(1), C)
    draws = np.asarray(_nuts_chains(keys, psi, np.stack([counts] * C), 500, 500)[0])
    diag = {k: v[0] for k, v in draw_diagnostics(draws[:, :, None]).items()}
    assert diag["r_hat"].max() <= 1.01
    assert min(diag["ess_bulk"].min(), diag["ess_tail"].min()) >= 100 * C
    # exact: the posterior on a grid (±8 sd of the draws; mass at the edges checked)
    m, s = draws.mean((0, 1)), draws.std((0, 1))
    axes = [np.linspace(m[k] - 8 * s[k], m[k] + 8 * s[k], 401) for k in range(2)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)  # [401, 401, 2]
    log_p = _log_joint_reference(psi, counts, grid)
    p = np.exp(log_p - log_p.max())
    p /= p.sum()
    assert p[[0, -1]].sum() + p[:, [0, -1]].sum() < 1e-6
    mean = np.einsum("ij,ijk->k", p, grid)
    sd = np.sqrt(np.einsum("ij,ijk->k", p, (grid - mean) ** 2))
    kurt = np.einsum("ij,ijk->k", p, (grid - mean) ** 4) / sd**4
    ess = diag["ess_bulk"]
    assert np.all(np.abs(m - mean) <= 5 * sd / np.sqrt(ess))
    assert np.all(np.abs(s - sd) <= 5 * sd * np.sqrt((kurt - 1) / (4 * ess)))
