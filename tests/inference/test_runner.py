"""fit -> InferenceData -> predictive_policy, reports, and their contracts."""

import re

import jax
import numpy as np
import pytest
from numpyro.infer import MCMC

from behaviorzoo.datasets import MISSING_ACTION, Trajectories, gridworld, sample_trajectories
from behaviorzoo.inference import (
    CollapsedGibbs,
    fit,
    from_numpyro,
    load_posterior,
    predictive_policy,
    save_posterior,
    summary_table,
)
from behaviorzoo.inference.workflows.report import render_report, write_report
from behaviorzoo.models import policy_recognition


@pytest.fixture(scope="module")
def small_problem():
    mdp = gridworld(4, 4, actions=4, slip=0.1)
    policy = np.tile([0.55, 0.25, 0.1, 0.1], (16, 1))
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, policy, 6, 6)
    return mdp, demos, policy


@pytest.fixture(scope="module")
def small_fit(small_problem):
    mdp, demos, _ = small_problem
    return fit(
        policy_recognition.static_model,
        demos.replace(actions=None),
        mdp=mdp,
        num_samples=300,
        num_warmup=50,
        num_chains=2,
        seed=3,
        progress_bar=False,
    )


def test_fit_returns_inference_data_with_groups(small_fit, small_problem):
    mdp, demos, _ = small_problem
    idata = small_fit
    for group in ("posterior", "sample_stats", "observed_data", "constant_data"):
        assert group in idata.groups()
    assert idata.assignments["actions"].shape == (2, 300, demos.states.size)
    assert idata.sample_stats["log_joint"].shape == (2, 300)
    assert idata.constant_data["num_states"].values.item() == 16
    assert idata.constant_data["coords"].shape == (16, 2)
    assert np.all(np.isfinite(idata.sample_stats["log_joint"].values))
    assert idata.posterior.attrs["model"] == "static_model"


def test_same_seed_same_result(small_problem, small_fit):
    mdp, demos, _ = small_problem
    again = fit(
        policy_recognition.static_model,
        demos.replace(actions=None),
        mdp=mdp,
        num_samples=300,
        num_warmup=50,
        num_chains=2,
        seed=3,
        progress_bar=False,
    )
    np.testing.assert_array_equal(again.assignments["actions"], small_fit.assignments["actions"])
    other = fit(
        policy_recognition.static_model,
        demos.replace(actions=None),
        mdp=mdp,
        num_samples=300,
        num_warmup=50,
        num_chains=2,
        seed=4,
        progress_bar=False,
    )
    assert not np.array_equal(other.assignments["actions"], small_fit.assignments["actions"])


def test_predictive_policy_shape_and_unvisited_states(small_fit, small_problem):
    mdp, demos, _ = small_problem
    pi, sd = predictive_policy(small_fit, return_sd=True)
    assert pi.shape == (16, 4) and sd.shape == (16, 4)
    np.testing.assert_allclose(pi.sum(-1), 1.0, rtol=1e-6)
    steps = policy_recognition.demo_steps(demos.replace(actions=None))
    informative = np.zeros(16, bool)
    informative[np.asarray(steps.state)[np.asarray(steps.latent)]] = True
    # With no informative step a state keeps its prior: uniform mean, Dirichlet(1) sd.
    for s in np.flatnonzero(~informative):
        np.testing.assert_allclose(pi[s], 0.25)
        np.testing.assert_allclose(sd[s], np.sqrt(0.25 * 0.75 / 5))


def test_observed_actions_give_the_exact_dirichlet_posterior(small_problem):
    mdp, demos, _ = small_problem
    idata = fit(
        policy_recognition.static_model,
        demos,
        mdp=mdp,
        alpha=0.5,
        num_samples=20,
        num_warmup=0,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    counts = np.zeros((16, 4))
    np.add.at(counts, (np.asarray(demos.states).ravel(), np.asarray(demos.actions).ravel()), 1)
    want = (counts + 0.5) / (counts + 0.5).sum(-1, keepdims=True)
    np.testing.assert_allclose(predictive_policy(idata), want, rtol=1e-6)
    # Nothing latent: the chain never moves.
    assert int(idata.sample_stats["num_changed"].values.sum()) == 0


def test_partly_missing_actions(small_problem):
    mdp, demos, _ = small_problem
    acts = np.asarray(demos.actions).copy()
    acts[:, ::2] = MISSING_ACTION
    partial = Trajectories(states=demos.states, actions=acts)
    idata = fit(
        policy_recognition.static_model,
        partial,
        mdp=mdp,
        num_samples=50,
        num_warmup=10,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    draws = idata.assignments["actions"].values.reshape(50, -1)
    observed = acts.ravel() != MISSING_ACTION
    assert np.all(draws[:, observed] == acts.ravel()[observed])


def test_summary_table_and_report(small_fit, tmp_path):
    rows = summary_table(small_fit)
    names = [r["name"] for r in rows]
    assert names == ["log_joint", "policy_entropy"]
    for r in rows:
        assert np.isfinite(r["r_hat"]) and r["ess_bulk"] > 0
    text = render_report(small_fit)
    assert text.startswith("<!doctype html>") and text.count("data:image/png;base64,") >= 5
    assert "R-hat" in text
    write_report(small_fit, tmp_path / "r" / "report.html")
    assert (tmp_path / "r" / "report.html").read_text() == text


def test_report_flags_unconverged_chains(small_fit):
    idata = small_fit.copy()
    lj = idata.sample_stats["log_joint"].values.copy()
    lj[1] += 50.0  # the second chain sits elsewhere
    idata.sample_stats["log_joint"].values[:] = lj
    row = summary_table(idata)[0]
    assert row["r_hat"] > 1.01 and any("R-hat" in f for f in row["flags"])
    assert re.search(r"<tr class=[\"']flag[\"']>", render_report(idata))  # the row is flagged


def test_summary_table_reports_continuous_parameters():
    """β-like scalars get a row, short vectors one row per element, long vectors one row for
    their worst element; integer variables (partitions) never get one."""
    from behaviorzoo.inference.diagnostics import MAX_ELEMENT_ROWS, to_inference_data

    rng = np.random.default_rng(0)
    n = MAX_ELEMENT_ROWS + 8
    w = rng.normal(size=(2, 400, n))
    w[1, :, 5] += 3.0  # one element's chains disagree
    idata = to_inference_data(
        posterior={
            "beta": rng.gamma(2.0, size=(2, 400)),
            "v": rng.normal(size=(2, 400, 3)),
            "w": w,
            "partition": rng.integers(0, 3, size=(2, 400, 4)),
        },
        sample_stats={"log_joint": rng.normal(size=(2, 400))},
        observed_data={"states": np.zeros((1, 2), np.int64), "mask": np.ones((1, 2), bool)},
        constant_data={},
        attrs={},
    )
    rows = {r["name"]: r for r in summary_table(idata)}
    assert list(rows) == ["log_joint", "beta", "v[0]", "v[1]", "v[2]", f"w (worst of {n})"]
    assert not rows["beta"]["flags"] and rows["v[1]"]["r_hat"] < 1.01
    worst = rows[f"w (worst of {n})"]
    assert worst["r_hat"] > 1.5 and "w[5]" in worst["note"] and "R-hat > 1.01" in worst["flags"]
    assert np.isnan(worst["mean"]) and worst["ess_bulk"] < 50


def test_netcdf_roundtrip_is_atomic(small_fit, tmp_path, monkeypatch):
    path = tmp_path / "posterior.nc"
    save_posterior(small_fit, path)
    back = load_posterior(path)
    np.testing.assert_array_equal(back.assignments["actions"], small_fit.assignments["actions"])
    np.testing.assert_allclose(predictive_policy(back), predictive_policy(small_fit))
    # An interrupted write leaves the previous file intact and no temporary behind.
    import arviz

    def boom(self, filename, *args, **kwargs):
        open(filename, "wb").write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(arviz.InferenceData, "to_netcdf", boom)
    with pytest.raises(KeyboardInterrupt):
        save_posterior(small_fit, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["posterior.nc"]
    np.testing.assert_array_equal(
        load_posterior(path).assignments["actions"], small_fit.assignments["actions"]
    )


def test_kernel_works_with_plain_numpyro_mcmc_and_arviz(small_problem):
    import arviz

    mdp, demos, _ = small_problem
    mcmc = MCMC(
        CollapsedGibbs(policy_recognition.static_model),
        num_warmup=10,
        num_samples=30,
        num_chains=2,
        chain_method="vectorized",
        progress_bar=False,
    )
    mcmc.run(
        jax.random.PRNGKey(0), demos.replace(actions=None), mdp=mdp, extra_fields=("log_joint",)
    )
    assert mcmc.get_samples()["actions"].shape == (60, demos.states.size)
    idata = arviz.from_numpyro(mcmc)
    assert idata.posterior["actions"].shape[:2] == (2, 30)  # ArviZ keeps every site there
    tidy = from_numpyro(mcmc)  # fit's layout
    assert tidy.assignments["actions"].shape[:2] == (2, 30)
    assert "actions" not in tidy.posterior and "log_likelihood" in tidy.groups()


def test_fit_bad_arguments(small_problem):
    mdp, demos, _ = small_problem
    model = policy_recognition.static_model
    with pytest.raises(ValueError, match="num_samples"):
        fit(model, demos, mdp=mdp, num_samples=0)
    with pytest.raises(ValueError, match="num_chains"):
        fit(model, demos, mdp=mdp, num_chains=1.5)
    with pytest.raises(ValueError, match="betta: not an argument"):
        fit(model, demos, mdp=mdp, betta=2.0)
    with pytest.raises(ValueError, match="alpha"):
        fit(model, demos, mdp=mdp, alpha=-1.0)
    with pytest.raises(ValueError, match="data: expected a Trajectories"):
        fit(model, np.zeros((2, 3)), mdp=mdp)
    with pytest.raises(ValueError, match="demos.states"):
        fit(model, Trajectories(states=[[0, 99]]), mdp=mdp)
    with pytest.raises(ValueError, match="mdp: expected a finite MDP"):
        fit(model, demos, mdp="grid")
    with pytest.raises(ValueError, match="continuous-state"):
        fit(model, Trajectories(states=np.zeros((1, 3, 2))), mdp=mdp)


def _counting(model):
    """``model`` and a list that grows by one each time its body runs (traces included)."""
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return model(*args, **kwargs)

    counted.__name__ = model.__name__
    return counted, calls


@pytest.mark.parametrize("name", ["static", "bnirl"])
def test_fit_reads_the_model_once(name):
    """``fit`` runs the model's body exactly as often as one ``read_model`` does: the kernel's
    init and sample, the NUTS-within-Gibbs block and the predictions are handed that read."""
    from behaviorzoo.datasets import gridworld as grid
    from behaviorzoo.inference import read_model
    from behaviorzoo.models import subgoal

    mdp = grid(3, 3, actions=4, slip=0.1)
    demos = sample_trajectories(jax.random.PRNGKey(2), mdp, np.full((9, 4), 0.25), 3, 4)
    model = {"static": policy_recognition.static_model, "bnirl": subgoal.bnirl_model}[name]
    if name == "static":
        demos = demos.replace(actions=None)
    counted, calls = _counting(model)
    read_model(counted, (demos,), {"mdp": mdp})
    one_read = len(calls)
    assert one_read >= 1
    calls.clear()
    fit(
        counted,
        demos,
        mdp=mdp,
        num_samples=5,
        num_warmup=2,
        num_chains=2,
        chain_method="sequential",
        progress_bar=False,
    )
    # kernel_for traces once to choose the kernel and hands that trace to read_model; the
    # pointwise log-likelihood of the stored draws replays the model once more (one vmapped
    # replay per chunk of LOG_LIKELIHOOD_CHUNK draws; the 10 draws here are one chunk).
    assert len(calls) == one_read + 1


def test_collapsed_gibbs_is_exported_and_the_old_names_are_gone():
    import behaviorzoo.inference as inference
    from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs as kernel_class

    assert inference.CollapsedGibbs is kernel_class
    for old in ("CollapsedActionGibbs", "PartitionActionGibbs", "SubgoalGibbs", "gibbs"):
        assert old not in inference.__all__
        with pytest.raises(AttributeError):
            getattr(inference, old)


def test_the_glue_package_named_numpyro_leaves_numpyro_the_library():
    """``behaviorzoo/inference/numpyro/`` is a subpackage; inside the project every import is
    absolute or explicitly relative, so ``import numpyro`` is the library everywhere."""
    import subprocess
    import sys

    code = (
        "import numpyro, numpyro.infer\n"
        "import behaviorzoo.inference.numpyro.fit as f\n"
        "import behaviorzoo.inference.numpyro.kernels as k\n"
        "import behaviorzoo.inference.numpyro as glue\n"
        "assert f.MCMC is numpyro.infer.MCMC, f.MCMC\n"
        "assert k.NUTS is numpyro.infer.NUTS\n"
        "assert 'site-packages' in numpyro.__file__ or 'dist-packages' in numpyro.__file__\n"
        "assert glue.__name__ == 'behaviorzoo.inference.numpyro' and glue is not numpyro\n"
        "print('ok')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-2000:]


def test_a_kernel_given_its_problem_takes_no_reading_options(small_problem):
    from behaviorzoo.inference import read_model

    mdp, demos, _ = small_problem
    problem = read_model(policy_recognition.static_model, (demos,), {"mdp": mdp})
    assert CollapsedGibbs(policy_recognition.static_model, problem=problem).problem is problem
    with pytest.raises(ValueError, match="problem: given together with split_merge_moves"):
        CollapsedGibbs(policy_recognition.static_model, problem=problem, latent_sweeps=2)
    with pytest.raises(ValueError, match="problem: expected a CollapsedProblem"):
        CollapsedGibbs(policy_recognition.static_model, problem={"spec": None})
