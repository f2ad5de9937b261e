"""PSIS-LOO on the zoo's pointwise term against exact leave-one-trajectory-out refits.

The pointwise term of every model is ``log p(trajectory i | draw)`` with Part I's latent
actions summed out.  On a small static-model problem, the PSIS estimate of each
``elpd_i = log p(y_i | y_-i)`` (``az.loo`` on ``arviz.from_numpyro``) must agree with the
exact value from refitting without trajectory ``i`` (``log`` of the mean of ``p(y_i | θ)``
over the refit's draws).  The same check must fail for a wrong term: the complete-data term
``log p(y_i, a_i | θ)`` at the augmented actions, which a sampler that forgot to sum the
actions out would report.
"""

import warnings

import arviz as az
import jax
import numpy as np
import pytest
from numpyro.infer import MCMC, log_likelihood
from scipy.special import logsumexp

from behaviorzoo.datasets import Trajectories, gridworld, sample_trajectories
from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs
from behaviorzoo.models import policy_recognition as pr

pytestmark = pytest.mark.slow

# Much slip: a move leaves its action uncertain, so summing the actions out matters.
MDP = gridworld(2, 2, slip=0.4)
EXPERT = np.tile([0.6, 0.2, 0.1, 0.1], (4, 1))
FULL = sample_trajectories(jax.random.PRNGKey(11), MDP, EXPERT, 6, 4)
DEMOS = Trajectories(states=FULL.states, mask=FULL.mask)
N = DEMOS.states.shape[0]
DRAWS = 1000


def _samples(demos, seed):
    mcmc = MCMC(
        CollapsedGibbs(pr.static_model),
        num_warmup=200,
        num_samples=DRAWS // 2,
        num_chains=2,
        chain_method="vectorized",
        progress_bar=False,
    )
    mcmc.run(jax.random.PRNGKey(seed), demos, mdp=MDP)
    return mcmc


@pytest.fixture(scope="module")
def full_fit():
    return _samples(DEMOS, 0)


@pytest.fixture(scope="module")
def exact_elpd():
    """``log p(y_i | y_-i)`` from a refit on the other trajectories, for every ``i``."""
    out = []
    for i in range(N):
        keep = np.asarray([j for j in range(N) if j != i])
        rest = Trajectories(states=DEMOS.states[keep], mask=DEMOS.mask[keep])
        samples = _samples(rest, 1 + i).get_samples()
        ll = log_likelihood(pr.static_model, samples, DEMOS, mdp=MDP)["trajectories"]
        out.append(logsumexp(np.asarray(ll[:, i])) - np.log(ll.shape[0]))
    return np.asarray(out)


def _psis(idata) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto", UserWarning)
        return np.asarray(az.loo(idata, pointwise=True).loo_i)


def _complete_data_term(samples) -> np.ndarray:
    """``log π(a_t|s_t) + log T(s_{t+1}|s_t, a_t)`` at the augmented actions, per trajectory:
    the term with the actions conditioned on instead of summed out."""
    policy = np.asarray(samples["policy"])  # [D, S, A]
    actions = np.asarray(samples["actions"]).reshape(policy.shape[0], N, -1)  # [D, N, T]
    s = np.asarray(DEMOS.states)
    has_next = np.asarray(DEMOS.mask)[:, 1:] & np.asarray(DEMOS.mask)[:, :-1]
    a = actions[:, :, :-1]
    st, nxt = s[:, :-1], s[:, 1:]
    move = np.log(np.asarray(MDP.transition_prob(st, a, nxt)))
    lp = np.take_along_axis(np.log(policy)[:, st], a[..., None], axis=-1)[..., 0] + move
    return np.sum(np.where(has_next, lp, 0.0), axis=-1)  # [D, N]


def test_psis_loo_matches_exact_leave_one_trajectory_out(full_fit, exact_elpd):
    psis = _psis(az.from_numpyro(full_fit))
    # Both sides are Monte Carlo estimates from 1000 draws; they differ by at most 0.03 nats
    # per trajectory here (elpd_i between -3.8 and -1.5), the tolerance is 0.15.
    assert np.max(np.abs(psis - exact_elpd)) < 0.15, (psis, exact_elpd)


def test_the_check_fails_for_a_wrong_pointwise_term(full_fit, exact_elpd):
    samples = full_fit.get_samples()
    wrong = _complete_data_term(samples).reshape(2, DRAWS // 2, N)
    idata = az.from_dict(log_likelihood={"trajectories": wrong}, posterior={"x": wrong[..., 0]})
    psis = _psis(idata)
    # The complete-data term is about 4 nats per trajectory below the exact elpd_i here.
    assert np.max(np.abs(psis - exact_elpd)) > 0.5, (psis, exact_elpd)
