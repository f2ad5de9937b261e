"""fit on a model without a collapsed site (Bayesian IRL): NUTS is chosen, the InferenceData
carries NUTS's statistics and the model's constants, predictive_policy is the posterior-mean
Boltzmann policy, and the report shows the reward maps."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from numpyro.infer import NUTS

from behaviorzoo.datasets import Trajectories, gridworld, sample_trajectories
from behaviorzoo.inference import fit, load_posterior, planning, predictive_policy, save_posterior
from behaviorzoo.inference.numpyro.kernels import NUTS_FIELDS, CollapsedGibbs, kernel_for
from behaviorzoo.inference.workflows.report import render_report
from behaviorzoo.models.reward import boltzmann_irl_model


@pytest.fixture(scope="module")
def problem():
    mdp = gridworld(3, 2, actions=4, slip=0.1)
    policy = np.tile([0.55, 0.25, 0.1, 0.1], (6, 1))
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, policy, 5, 6)
    features = np.asarray(mdp.coords) / 2.0  # [S, 2]
    return mdp, demos, features


@pytest.fixture(scope="module")
def irl_fit(problem):
    """State-only demonstrations, and a prior on β: both summed/sampled in one fit."""
    mdp, demos, features = problem
    return fit(
        boltzmann_irl_model,
        Trajectories(states=demos.states, mask=demos.mask),
        mdp=mdp,
        features=features,
        beta=dist.Gamma(4.0, 4.0),
        num_samples=100,
        num_warmup=100,
        num_chains=2,
        chain_method="vectorized",
        seed=1,
        progress_bar=False,
    )


def test_kernel_for_picks_nuts_without_a_collapsed_site(problem):
    mdp, demos, features = problem
    kernel, fields = kernel_for(boltzmann_irl_model, (demos,), {"mdp": mdp, "features": features})
    assert isinstance(kernel, NUTS) and not isinstance(kernel, CollapsedGibbs)
    assert fields == NUTS_FIELDS


def test_kernel_for_refuses_discrete_latent_sites_without_a_collapsed_site(problem):
    def model(demos):
        numpyro.sample("k", dist.Categorical(probs=jnp.ones(3) / 3))

    with pytest.raises(ValueError, match=r"continuous latent sites for NUTS.*\['k'\]"):
        kernel_for(model, (problem[1],), {})


def test_fit_returns_inference_data_with_nuts_statistics(irl_fit, problem):
    mdp, demos, features = problem
    idata = irl_fit
    for group in ("posterior", "sample_stats", "observed_data", "constant_data", "predictive"):
        assert group in idata.groups()
    assert idata.posterior["w"].shape == (2, 100, 2)
    assert idata.posterior["beta"].shape == (2, 100)
    assert np.all(idata.posterior["beta"].values > 0)
    for name in ("diverging", "num_steps", "accept_prob", "log_joint"):
        assert idata.sample_stats[name].shape == (2, 100)
    np.testing.assert_allclose(
        idata.sample_stats["log_joint"].values, -idata.sample_stats["potential_energy"].values
    )
    cd = idata.constant_data
    assert cd["num_states"].values.item() == 6 and cd["num_actions"].values.item() == 4
    np.testing.assert_allclose(cd["features"].values, features)
    assert cd["coords"].shape == (6, 2)
    assert idata.posterior.attrs["kernel"] == "NUTS"
    assert idata.posterior.attrs["model"] == "boltzmann_irl_model"


def test_predictive_policy_is_the_posterior_mean_boltzmann_policy(irl_fit, problem):
    mdp, _, features = problem
    w = irl_fit.posterior["w"].values.reshape(-1, 2)
    beta = irl_fit.posterior["beta"].values.reshape(-1)
    used = irl_fit.posterior.attrs["predictive_draws"]
    assert used == w.shape[0]  # 200 draws: all of them
    policies = np.stack(
        [
            np.asarray(
                jax.nn.softmax(b * planning.soft_value_iteration(mdp, features @ wi, 0.9)[1])
            )
            for wi, b in zip(w[::4], beta[::4], strict=True)
        ]
    )
    mean, sd = predictive_policy(irl_fit, return_sd=True)
    assert mean.shape == sd.shape == (6, 4)
    np.testing.assert_allclose(mean.sum(-1), 1.0, rtol=1e-10)
    # The stored mean over all draws against every 4th draw recomputed: within their MC error.
    se = policies.std(0) / np.sqrt(len(policies)) + 1e-12
    assert np.all(np.abs(mean - policies.mean(0)) < 6 * se)
    # The reward statistics are exact functions of the same draws (R = features @ w).
    reward = w @ features.T
    np.testing.assert_allclose(irl_fit.predictive["reward_mean"].values, reward.mean(0), rtol=1e-8)
    np.testing.assert_allclose(irl_fit.predictive["reward_sd"].values, reward.std(0), rtol=1e-8)


def test_saved_posterior_predicts_and_reports(irl_fit, tmp_path):
    path = tmp_path / "irl.nc"
    save_posterior(irl_fit, path)
    back = load_posterior(path)
    np.testing.assert_allclose(predictive_policy(back), predictive_policy(irl_fit))
    page = render_report(back)
    assert "Reward (posterior mean and sd per state)" in page
    assert "<td>w[0]</td>" in page and "<td>w[1]</td>" in page
    assert "Subgoals" not in page and "Partition" not in page
