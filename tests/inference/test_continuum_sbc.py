"""Simulation-based calibration of the continuum behavioural-inference model: the rank and
interval statistics against SciPy, the ArviZ draw diagnostics, and a small SBC run that passes
with the model's own prior and fails when the data come from a prior twice as wide."""

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from behaviorzoo.inference.diagnostics import draw_diagnostics
from behaviorzoo.inference.workflows import continuum_experiments as cx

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


def test_chi_square_and_clopper_pearson_match_scipy():
    for x, dof in ((0.3, 1), (3.2, 4), (12.0, 9), (40.0, 9), (7.5, 20)):
        assert cx._chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-10, abs=1e-300)
    for k, n in ((0, 20), (7, 20), (18, 20), (20, 20), (90, 100)):
        lo, hi = cx.clopper_pearson(k, n)
        assert lo == pytest.approx(stats.beta.ppf(0.025, k, n - k + 1) if k else 0.0, abs=1e-10)
        assert hi == pytest.approx(stats.beta.ppf(0.975, k + 1, n - k) if k < n else 1.0, abs=1e-10)


def test_rank_histogram_and_uniformity():
    # 101 rank values in 10 bins: one bin holds 11 values, its probability is exact
    counts, probs = cx.rank_histogram(np.arange(101), 101, 10)
    assert counts.sum() == 101 and probs.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(probs * 101, counts)
    assert cx.rank_uniformity_pvalue(np.repeat(np.arange(101), 3), 101, 10) == pytest.approx(1.0)
    assert cx.rank_uniformity_pvalue(np.full(50, 100), 101, 10) < 1e-20  # all at the top
    with pytest.raises(ValueError, match="ranks"):
        cx.rank_histogram(np.array([101]), 101, 10)
    with pytest.raises(ValueError, match="prior_width"):
        cx.sbc_settings(prior_width=0.0)
    with pytest.raises(ValueError, match="unknown settings"):
        cx.sbc_settings(num_chains=2)


def test_sampler_chart_is_a_bijection_with_its_log_jacobian():
    w = jnp.linspace(-2.0, 5.0, 141)
    k, log_jac = cx._soft_interval(w, 0.0, 3.0, 0.1)
    assert jnp.all((k > 0) & (k < 3)) and jnp.all(jnp.diff(k) > 0)
    inside = (w > 1.0) & (w < 2.0)
    np.testing.assert_allclose(k[inside], w[inside], atol=1e-4)  # the identity away from bounds
    slope = jax.vmap(jax.grad(lambda v: cx._soft_interval(v, 0.0, 3.0, 0.1)[0]))(w)
    # (far outside, autodiff of the value loses digits to cancellation; the closed form does not)
    np.testing.assert_allclose(log_jac, jnp.log(slope), rtol=1e-6, atol=1e-12)
    d, log_jac_d = cx._soft_positive(w, 0.1)
    slope_d = jax.vmap(jax.grad(lambda v: cx._soft_positive(v, 0.1)[0]))(w)
    assert jnp.all(d > 0)
    np.testing.assert_allclose(log_jac_d, jnp.log(slope_d), rtol=1e-6, atol=1e-12)


def test_draw_diagnostics(rng):
    iid = draw_diagnostics(rng.normal(size=(1, 400, 3)))
    assert np.all(np.abs(iid["r_hat"] - 1) < 0.05) and np.all(iid["ess_bulk"] > 200)
    shifted = rng.normal(size=(1, 400, 1))
    shifted[0, 200:] += 3.0  # the two halves disagree
    assert draw_diagnostics(shifted)["r_hat"][0] > 1.5
    walk = np.cumsum(rng.normal(size=(2, 400)), axis=1)
    assert draw_diagnostics(walk)["ess_bulk"] < 40
    stuck = draw_diagnostics(np.ones((1, 100, 2)))
    assert all(np.isnan(v).all() for v in stuck.values())


@pytest.fixture(scope="module")
def wide_prior_run(tmp_path_factory):
    """The experiment end to end on data from the twice-as-wide prior, and its per-data-set
    table."""
    out = tmp_path_factory.mktemp("sbc")
    (summary,) = cx.reproduce_continuum_sbc(out, log=lambda s: None, **TINY)
    with open(out / "datasets.csv") as f:
        rows = list(csv.DictReader(f))
    return out, summary, rows


def _coverage_consistent(num_covered, num, level=0.9):
    lo, hi = cx.clopper_pearson(num_covered, num, level=1 - ALPHA)
    return lo <= level <= hi


@pytest.mark.slow
def test_sbc_passes_with_the_model_prior_and_fails_with_a_wider_one(wide_prior_run):
    _, wide, rows = wide_prior_run
    num_ranks = TINY["num_samples"] // TINY["thinning"] + 1
    correct = [r for r in rows if float(r["truth"]) <= TINY["gain_max"]]
    assert 25 <= len(correct) <= 55  # about half of the 80
    ranks = np.array([int(r["rank"]) for r in correct])
    covered = sum(r["covered_90"] == "True" for r in correct)
    p_correct = cx.rank_uniformity_pvalue(ranks, num_ranks, TINY["num_bins"])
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
