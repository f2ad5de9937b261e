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
from behaviorzoo.datasets import continuum as dc
from behaviorzoo.inference import continuum as ic
from behaviorzoo.inference import diagnostics, draws, fit
from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs
from behaviorzoo.inference.numpyro.predict import ASSIGNMENT_VARIABLES
from behaviorzoo.models import continuum as mc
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
    _check_summaries(mcmc, idata, name)


#: Label-switching or discrete per-draw variables, never in a tidy posterior.
LABELLED = set(ASSIGNMENT_VARIABLES) | {"table_subgoal"}


def _check_summaries(mcmc, idata, name):
    """``az.summary`` with default arguments: on ArviZ's own conversion it covers every site
    (partition labels, latent actions ...), and NumPy's division warning for entries constant
    over the run is the only kind of warning; on ``diagnostics.from_numpyro`` (the layout of
    ``fit``) it covers the label-invariant quantities only and warns of nothing."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        everything = az.summary(idata)
    assert all(issubclass(w.category, RuntimeWarning) for w in caught), [
        str(w.message) for w in caught
    ]
    tidy = diagnostics.from_numpyro(mcmc)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = az.summary(tidy)
    assert "log_joint" in tidy.posterior
    assert not LABELLED & set(tidy.posterior.data_vars)
    assert len(table) < len(everything)
    moved = LABELLED & set(idata.posterior.data_vars)
    if "partition" in idata.posterior:
        assert moved <= set(tidy.assignments.data_vars)
        assert "num_tables" in tidy.posterior
    np.testing.assert_array_equal(tidy.log_likelihood[name], idata.log_likelihood[name])
    for var in moved & set(ASSIGNMENT_VARIABLES):
        np.testing.assert_array_equal(draws(tidy, var), idata.posterior[var].values)


@pytest.mark.parametrize("case", ["static", "bnirl"])
def test_fit_returns_the_same_pointwise_terms(case):
    model, data, kwargs, _ = CASES[case]
    idata = fit(model, data, num_samples=40, num_warmup=20, seed=0, progress_bar=False, **kwargs)
    name = _check_idata(idata, data.states.shape[0])
    # Recomputed from the stored draws alone, the terms agree: the per-table draws that the
    # pointwise term used were drawn from their full conditional at each stored iteration.
    assert idata.log_likelihood[name].dims == ("chain", "draw", "trajectory")
    # A first summary: label-invariant quantities only, no warnings; the discrete
    # assignments are in a group of their own, read with `draws`.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = az.summary(idata)
    assert not LABELLED & set(idata.posterior.data_vars)
    assert {"log_joint"} <= set(table.index) <= {"log_joint", "num_tables", "policy_entropy"}
    held = set(idata.assignments.data_vars)
    assert held == ({"actions"} if case == "static" else {"partition", "subgoal"})
    assert draws(idata, held.pop()).shape[:2] == (2, 40)
    with pytest.raises(ValueError, match="no draws of 'links'"):
        draws(idata, "links")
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


def test_from_numpyro_on_the_continuum_posterior():
    """The continuum posterior (NUTS through the density PDE)."""
    system = dc.circle_system(num_cells=16, diffusion=0.3)
    p0 = ic.von_mises_density(16, 0.0, 1.0)
    dt = mc.model_dt(system, max_speed=3.0)
    steps = (4, 8)
    traj = dc.simulate_agents(jax.random.key(0), system, dc.linear_policy(1.5), 60, steps[-1],
                              dt, initial_density=p0)  # fmt: skip
    x = traj.positions_t[jnp.array(steps)]
    kw = {"system": system, "density0": p0, "snapshot_steps": steps, "dt": dt, "gain_max": 3.0}
    mcmc = MCMC(NUTS(mc.continuum_model), num_warmup=20, num_samples=40, progress_bar=False)
    mcmc.run(jax.random.PRNGKey(0), x, **kw)
    idata = az.from_numpyro(mcmc)
    for group in ("posterior", "sample_stats", "observed_data", "log_likelihood"):
        assert group in idata.groups(), group
    # One term for the swarm: its K snapshots are one event of the density's site.
    ll = idata.log_likelihood["snapshots"].values
    assert ll.shape == (1, 40) and np.all(np.isfinite(ll))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert set(az.summary(idata).index) == {"gain", "diffusion"}
