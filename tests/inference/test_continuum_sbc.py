"""Simulation-based calibration of the continuum behavioural-inference model: its settings,
the sampler's chart, both charts' NUTS programs, and a small SBC run that passes with the
model's own prior and fails when the data come from a prior twice as wide (the generic
machinery is tested in ``test_sbc.py``)."""

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.inference.workflows import sbc
from behaviorzoo.inference.workflows.experiments import continuum_sbc as cs

#: false-alarm rate of every statistical check here
ALPHA = 1e-3

#: one gain (D known), 16 cells, two snapshots of 50 angles: small enough for a test.  The data
#: come from Uniform(0, 3), a prior twice as wide as the model's Uniform(0, 1.5); the data sets
#: whose planted gain is at most 1.5 are exactly a sample from the model's own prior predictive,
#: so one run gives both the correct and the wrong calibration (one simulation, one NUTS program).
TINY = {
    "num_datasets": 80,
    "num_cells": 16,
    "num_points": 50,
    "snapshot_times": (0.5, 1.0),
    "gain_max": 1.5,
    "prior_width": 2.0,
    "infer_diffusion": False,
    "num_warmup": 100,
    "num_samples": 100,
    "thinning": 2,
    "max_tree_depth": (6, 8),
    "chunk_size": 80,
    "num_bins": 5,
}


def test_settings_are_checked():
    with pytest.raises(ValueError, match="prior_width"):
        cs.sbc_settings(prior_width=0.0)
    with pytest.raises(ValueError, match="unknown settings"):
        cs.sbc_settings(num_chains=2)
    with pytest.raises(ValueError, match="thinning"):
        cs.sbc_settings(num_samples=400, thinning=3)
    with pytest.raises(ValueError, match="chart"):
        cs.sbc_settings(chart="polar")
    with pytest.raises(ValueError, match="simulator"):
        cs.sbc_settings(simulator="ode")


def test_sampler_chart_is_a_bijection_with_its_log_jacobian():
    w = jnp.linspace(-2.0, 5.0, 141)
    k, log_jac = cs._soft_interval(w, 0.0, 3.0, 0.1)
    assert jnp.all((k > 0) & (k < 3)) and jnp.all(jnp.diff(k) > 0)
    inside = (w > 1.0) & (w < 2.0)
    np.testing.assert_allclose(k[inside], w[inside], atol=1e-4)  # the identity away from bounds
    # (jitted: one compiled program each, not one per operation)
    slope = jax.jit(jax.vmap(jax.grad(lambda v: cs._soft_interval(v, 0.0, 3.0, 0.1)[0])))(w)
    # (far outside, autodiff of the value loses digits to cancellation; the closed form does not)
    np.testing.assert_allclose(log_jac, jnp.log(slope), rtol=1e-6, atol=1e-12)
    d, log_jac_d = cs._soft_positive(w, 0.1)
    slope_d = jax.jit(jax.vmap(jax.grad(lambda v: cs._soft_positive(v, 0.1)[0])))(w)
    assert jnp.all(d > 0)
    np.testing.assert_allclose(log_jac_d, jnp.log(slope_d), rtol=1e-6, atol=1e-12)


def test_both_charts_target_the_same_posterior():
    """The log joint density of ``(K, D)`` recovered from either chart's potential (minus its
    log-Jacobian) is the same: the charts differ in geometry only.  Dropping D's Jacobian
    (``chart_jacobian=False``) changes the target by exactly that term."""
    from numpyro.distributions.transforms import biject_to

    cfg = cs.sbc_settings(num_cells=16, num_points=20, snapshot_times=(0.5, 1.0))
    truth, snapshots = cs.simulate_sbc_datasets(jax.random.PRNGKey(1), {**cfg, "num_datasets": 1})
    gen_lin, init_lin, to_params = cs._sampler_target(cfg)
    gen_np, init_np, constrain_np = cs._sampler_target({**cfg, "chart": "numpyro"})
    gen_broken, _, _ = cs._sampler_target({**cfg, "chart_jacobian": False})
    bend = cfg["chart_bend"]
    # the linear chart starts at the prior median; the numpyro one at a median of 101 prior draws
    np.testing.assert_allclose(to_params(init_lin)["gain"], cfg["gain_max"] / 2)
    np.testing.assert_allclose(to_params(init_lin)["diffusion"], cfg["diffusion_loc"])
    assert 0 < constrain_np(init_np)["gain"] < cfg["gain_max"]
    supports = _supports(cfg)

    def both_charts(w):
        params = to_params(w)
        z = {n: biject_to(supports[n]).inv(v) for n, v in params.items()}
        log_jac_np = sum(
            biject_to(supports[n]).log_abs_det_jacobian(z[n], v) for n, v in params.items()
        )
        log_jac_lin = cs._soft_interval(w["gain"], 0.0, cfg["gain_max"], bend)[1]
        log_jac_lin = log_jac_lin + cs._soft_positive(w["diffusion"], bend)[1]
        potential_lin = gen_lin(snapshots[0])(w)
        joint_lin = -potential_lin - log_jac_lin
        joint_np = -gen_np(snapshots[0])(z) - log_jac_np
        dropped = gen_broken(snapshots[0])(w) - potential_lin
        return (
            joint_lin,
            joint_np,
            dropped,
            cs._soft_positive(w["diffusion"], bend)[1],
            potential_lin,
        )

    # the three points in one compiled program (run eagerly, each of the potentials' many
    # small operations would compile on its own)
    points = {"gain": jnp.array([0.05, 1.7, 2.98]), "diffusion": jnp.array([0.3, 0.02, 1.5])}
    joint_lin, joint_np, dropped, log_jac_d, potential_lin = jax.jit(jax.vmap(both_charts))(points)
    np.testing.assert_allclose(joint_lin, joint_np, rtol=1e-10)
    for i in range(3):
        # (a difference of two potentials: round-off of their size, not of the term's)
        np.testing.assert_allclose(dropped[i], log_jac_d[i], atol=1e-12 * abs(potential_lin[i]))
    assert set(truth) == {"gain", "diffusion"}


def _supports(cfg):
    from numpyro.distributions import constraints

    return {"gain": constraints.interval(0.0, cfg["gain_max"]), "diffusion": constraints.positive}


@pytest.fixture(scope="module")
def wide_prior_run(tmp_path_factory):
    """The experiment end to end on data from the twice-as-wide prior, and its per-data-set
    table."""
    out = tmp_path_factory.mktemp("sbc")
    (summary,) = cs.reproduce_continuum_sbc(out, log=lambda s: None, **TINY)
    with open(out / "datasets.csv") as f:
        rows = list(csv.DictReader(f))
    return out, summary, rows


def _coverage_consistent(num_covered, num, level=0.9):
    lo, hi = sbc.clopper_pearson(num_covered, num, level=1 - ALPHA)
    return lo <= level <= hi


@pytest.mark.slow
def test_sbc_passes_with_the_model_prior_and_fails_with_a_wider_one(wide_prior_run):
    _, wide, rows = wide_prior_run
    num_ranks = TINY["num_samples"] // TINY["thinning"] + 1
    correct = [r for r in rows if float(r["truth"]) <= TINY["gain_max"]]
    assert 25 <= len(correct) <= 55  # about half of the 80
    ranks = np.array([int(r["rank"]) for r in correct])
    covered = sum(r["covered_90"] == "True" for r in correct)
    p_correct = sbc.rank_uniformity_pvalue(ranks, num_ranks, TINY["num_bins"])
    assert p_correct > ALPHA, (p_correct, np.sort(ranks))
    assert _coverage_consistent(covered, len(correct)), (covered, len(correct))
    # all 80: half the planted gains lie outside the model's support, their ranks pile up at L
    assert wide["parameter"] == "gain" and wide["num_ranks"] == num_ranks
    assert wide["uniformity_pvalue"] < ALPHA, wide
    covered_wide = round(wide["coverage_90"] * wide["num_datasets"])
    assert not _coverage_consistent(covered_wide, wide["num_datasets"]), wide


@pytest.mark.slow
def test_sbc_experiment_outputs(wide_prior_run):
    out, summary, rows = wide_prior_run
    assert len(rows) == TINY["num_datasets"]
    assert {"truth", "rank", "covered_90", "r_hat", "ess_bulk", "ess_tail", "divergences"} <= set(
        rows[0]
    )
    ranks = np.array([int(r["rank"]) for r in rows])
    assert 0 <= ranks.min() and ranks.max() <= TINY["num_samples"] // TINY["thinning"]
    with open(out / "results.csv") as f:
        (saved,) = list(csv.DictReader(f))
    assert float(saved["uniformity_pvalue"]) == pytest.approx(summary["uniformity_pvalue"])
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and "R-hat" in html
    assert "Deliberately wrong" in html
    assert (out / "figure.png").stat().st_size > 0
