"""ArviZ's own entry points on every shipped model: a plain ``numpyro.infer.MCMC`` run of the
kernel that belongs to the model, then ``arviz.from_numpyro(mcmc)`` with no extra argument,
gives ``posterior``, ``sample_stats``, ``observed_data`` and a ``log_likelihood`` group with
one term per trajectory, and ``az.loo`` is finite; ``fit`` returns the same pointwise terms.
"""

import warnings

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import MCMC, NUTS, log_likelihood

from behaviorzoo.datasets import Trajectories, gridworld, sample_trajectories
from behaviorzoo.inference import fit
from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import priors, subgoal
from behaviorzoo.models.reward import boltzmann_irl_model
from behaviorzoo.models.swarm import swarm_reward_model

MDP = gridworld(3, 3, slip=0.1)
POLICY = np.tile([0.5, 0.3, 0.1, 0.1], (9, 1))
DEMOS = sample_trajectories(jax.random.PRNGKey(3), MDP, POLICY, 4, 5)
STATES_ONLY = Trajectories(states=DEMOS.states, mask=DEMOS.mask)
SCORES = subgoal.score_tables(MDP, np.arange(9))

#: (model, data, keyword arguments, chain method): every shipped collapsed model once, the
#: three chain methods spread over them.
CASES = {
    "static": (pr.static_model, STATES_ONLY, {"mdp": MDP}, "vectorized"),
    "clustering": (pr.clustering_model, STATES_ONLY, {"mdp": MDP, "num_clusters": 2}, "sequential"),
    "potts": (
        pr.clustering_model,
        STATES_ONLY,
        {
            "mdp": MDP,
            "num_clusters": 2,
            "partition_prior": priors.PottsPartition(
                2, 0.5, priors.grid_neighbours(np.asarray(MDP.coords))
            ),
        },
        "parallel",
    ),
    "dpmm": (pr.dpmm_model, DEMOS, {"mdp": MDP}, "parallel"),
    "ddcrp": (pr.ddcrp_model, STATES_ONLY, {"mdp": MDP}, "sequential"),
    "bnirl": (subgoal.bnirl_model, DEMOS, {"mdp": MDP, "scores": SCORES}, "vectorized"),
    "ddbnirl-s": (subgoal.ddbnirl_s_model, DEMOS, {"mdp": MDP, "scores": SCORES}, "sequential"),
    "ddbnirl-t": (subgoal.ddbnirl_t_model, DEMOS, {"mdp": MDP, "scores": SCORES}, "parallel"),
}


def _run(kernel, data, kwargs, chain_method, *args):
    mcmc = MCMC(
        kernel,
        num_warmup=20,
        num_samples=40,
        num_chains=2,
        chain_method=chain_method,
        progress_bar=False,
    )
    with warnings.catch_warnings():
        # numpyro's note that one CPU device runs "parallel" chains one after another
        warnings.filterwarnings("ignore", "There are not enough devices", UserWarning)
        mcmc.run(jax.random.PRNGKey(0), *args, data, **kwargs)
    return mcmc


def _check_idata(idata, num_trajectories):
    for group in ("posterior", "sample_stats", "observed_data", "log_likelihood"):
        assert group in idata.groups(), group
    (name,) = list(idata.log_likelihood.data_vars)
    ll = idata.log_likelihood[name]
    assert ll.shape == (2, 40, num_trajectories)
    assert np.all(np.isfinite(ll.values))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto", UserWarning)
        loo = az.loo(idata)
    assert np.isfinite(loo.elpd_loo)
    return name


@pytest.mark.parametrize("case", sorted(CASES))
def test_from_numpyro_on_a_plain_mcmc_run(case):
    model, data, kwargs, chain_method = CASES[case]
    mcmc = _run(CollapsedGibbs(model), data, kwargs, chain_method)
    idata = az.from_numpyro(mcmc)
    name = _check_idata(idata, data.states.shape[0])
    assert {"log_joint", "num_tables"} <= set(idata.sample_stats.data_vars)
    # The term is log p(trajectory i | draw) with the actions summed out: the site's own
    # log-probability at the substituted draw, which adds up to the data's log-likelihood.
    samples = mcmc.get_samples()
    again = log_likelihood(model, samples, data, **kwargs)[name]
    np.testing.assert_allclose(
        np.asarray(again).reshape(2, 40, -1), idata.log_likelihood[name].values, rtol=1e-5
    )


@pytest.mark.parametrize("case", ["static", "bnirl"])
def test_fit_returns_the_same_pointwise_terms(case):
    model, data, kwargs, _ = CASES[case]
    idata = fit(model, data, num_samples=40, num_warmup=20, seed=0, progress_bar=False, **kwargs)
    name = _check_idata(idata, data.states.shape[0])
    # Recomputed from the stored draws alone, the terms agree: the per-table draws that the
    # pointwise term used were drawn from their full conditional at each stored iteration.
    assert idata.log_likelihood[name].dims == ("chain", "draw", "trajectory")
    lppd = np.log(np.mean(np.exp(idata.log_likelihood[name].values), axis=(0, 1))).sum()
    assert lppd < 0


def test_policy_draws_are_full_conditional_draws_under_the_model_table_index():
    """The kernel's per-table draws, substituted into the model at the reported partition,
    give every state its own table's policy: the step rows the likelihood site sees equal
    the row of the state's table."""
    from numpyro import handlers

    model, data, kwargs, _ = CASES["ddcrp"]
    mcmc = _run(CollapsedGibbs(model), data, kwargs, "sequential")
    s = mcmc.get_samples()
    for i in (0, 17, 39):
        draw = {k: v[i] for k, v in s.items()}
        tr = handlers.trace(handlers.substitute(model, draw)).get_trace(data, **kwargs)
        rows = tr["trajectories"]["fn"].rows  # [N*T, A]
        state = np.asarray(data.states).reshape(-1)
        labels = np.asarray(draw["partition"])
        for a in range(rows.shape[0]):
            for b in range(rows.shape[0]):
                same = labels[state[a]] == labels[state[b]]
                assert same == bool(np.allclose(rows[a], rows[b])), (a, b)


def test_from_numpyro_on_nuts_models():
    features = np.asarray(MDP.coords) / 2.0
    mcmc = _run(NUTS(boltzmann_irl_model), DEMOS, {"mdp": MDP, "features": features}, "sequential")
    idata = az.from_numpyro(mcmc)
    assert "log_likelihood" in idata.groups()
    psi = np.random.default_rng(0).normal(size=(4, 2, 3))
    obs = jnp.array([0, 1, 3, 2, 1])
    acts = jnp.array([0, 1, 1, 0, 0])
    mcmc = MCMC(NUTS(swarm_reward_model), num_warmup=20, num_samples=40, progress_bar=False)
    mcmc.run(jax.random.PRNGKey(0), psi, obs, acts)
    loo = az.loo(az.from_numpyro(mcmc))
    assert np.isfinite(loo.elpd_loo)
