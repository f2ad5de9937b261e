"""The simulation-based-calibration machinery on its own: the rank and interval statistics
against SciPy and hand-counted values, the chunked fitting against a deterministic program,
and the batched NUTS program on a conjugate normal model, whose posterior is known in closed
form and whose SBC ranks must be uniform."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from behaviorzoo.inference.diagnostics import draw_diagnostics
from behaviorzoo.inference.workflows import sbc

#: false-alarm rate of every statistical check here
ALPHA = 1e-3


def test_chi_square_and_clopper_pearson_match_scipy():
    for x, dof in ((0.3, 1), (3.2, 4), (12.0, 9), (40.0, 9), (7.5, 20)):
        assert sbc._chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-10, abs=1e-300)
    for k, n in ((0, 20), (7, 20), (18, 20), (20, 20), (90, 100)):
        lo, hi = sbc.clopper_pearson(k, n)
        assert lo == pytest.approx(stats.beta.ppf(0.025, k, n - k + 1) if k else 0.0, abs=1e-10)
        assert hi == pytest.approx(stats.beta.ppf(0.975, k + 1, n - k) if k < n else 1.0, abs=1e-10)


def test_binomial_quantile_matches_scipy():
    for q, n, p in ((0.005, 20, 0.1), (0.995, 20, 0.1), (0.5, 100, 0.37), (0.995, 7, 0.9)):
        assert sbc.binomial_quantile(q, n, p) == int(stats.binom.ppf(q, n, p))


def test_rank_histogram_and_uniformity():
    # 101 rank values in 10 bins: one bin holds 11 values, its probability is exact
    counts, probs = sbc.rank_histogram(np.arange(101), 101, 10)
    assert counts.sum() == 101 and probs.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(probs * 101, counts)
    assert sbc.rank_uniformity_pvalue(np.repeat(np.arange(101), 3), 101, 10) == pytest.approx(1.0)
    assert sbc.rank_uniformity_pvalue(np.full(50, 100), 101, 10) < 1e-20  # all at the top
    with pytest.raises(ValueError, match="ranks"):
        sbc.rank_histogram(np.array([101]), 101, 10)


def test_ranks_count_thinned_draws_below_the_truth():
    draws = np.array([[0.1, 0.9, 0.2, 0.8, 0.3, 0.7], [5.0, 1.0, 4.0, 2.0, 3.0, 0.0]])
    truth = np.array([0.5, 3.5])
    # every draw: 3 and 4 below; every 2nd (0.1, 0.2, 0.3 / 5, 4, 3): 3 and 1 below
    np.testing.assert_array_equal(sbc.sbc_ranks(truth, draws, 1), [3, 4])
    np.testing.assert_array_equal(sbc.sbc_ranks(truth, draws, 2), [3, 1])


def test_result_drops_the_warmup_and_checks_the_thinning(rng):
    num, warmup, samples = 3, 4, 40
    params_t = {"a": rng.normal(size=(num, warmup + samples))}
    diverging_t = np.zeros((num, warmup + samples), bool)
    diverging_t[0, :warmup] = True  # warm-up divergences do not count
    diverging_t[2, -1] = True
    num_steps_t = np.full((num, warmup + samples), 7)
    truth = {"a": np.zeros(num)}
    result = sbc.sbc_result(truth, params_t, diverging_t, num_steps_t, num_warmup=warmup,
                            thinning=4, seconds=1.5)  # fmt: skip
    np.testing.assert_array_equal(result.draws["a"], params_t["a"][:, warmup:])
    assert result.num_ranks == samples // 4 + 1
    np.testing.assert_array_equal(
        result.ranks["a"], np.sum(params_t["a"][:, warmup::4] < 0, axis=1)
    )
    np.testing.assert_array_equal(result.divergences, [0, 0, 1])
    assert result.leapfrogs.shape == (num, warmup + samples) and result.seconds == 1.5
    assert set(result.diagnostics["a"]) == {"r_hat", "ess_bulk", "ess_tail"}
    with pytest.raises(ValueError, match="thinning"):
        sbc.sbc_result(truth, params_t, diverging_t, num_steps_t, num_warmup=warmup,
                       thinning=3, seconds=0.0)  # fmt: skip


def test_summary_names_its_columns_by_the_level(rng):
    num, samples = 30, 100
    draws = rng.normal(size=(num, samples))
    truth = {"a": rng.normal(size=num)}
    result = sbc.sbc_result(truth, {"a": draws}, np.zeros((num, samples), bool),
                            np.ones((num, samples)), num_warmup=0, thinning=2,
                            seconds=0.0)  # fmt: skip
    (row,), per_dataset = sbc.sbc_summary(result, num_bins=5)
    assert {"coverage_90", "coverage_ci_low", "uniformity_pvalue"} <= set(row)
    assert {"q05", "q95", "covered_90", "rank"} <= set(per_dataset[0])
    q_lo, q_hi = np.quantile(draws, [0.05, 0.95], axis=1)
    covered = (q_lo <= truth["a"]) & (truth["a"] <= q_hi)
    assert row["coverage_90"] == covered.mean()
    assert [r["covered_90"] for r in per_dataset] == covered.tolist()
    (row80,), per80 = sbc.sbc_summary(result, num_bins=5, level=0.8)
    assert "coverage_80" in row80 and {"q10", "q90", "covered_80"} <= set(per80[0])


def test_fit_in_chunks_pads_the_last_chunk_and_keeps_the_order():
    shapes = []

    def program(keys, data):
        shapes.append(data.shape)
        return {"x": data * 2.0}, data.sum(-1)

    keys = jax.random.split(jax.random.PRNGKey(0), 7)
    data = np.arange(14.0).reshape(7, 2)
    (params, sums), seconds = sbc.fit_in_chunks(program, keys, data, chunk_size=3, log=len)
    assert shapes == [(3, 2)] * 3  # one shape: the last chunk padded with data set 0
    np.testing.assert_array_equal(params["x"], data * 2.0)
    np.testing.assert_array_equal(sums, data.sum(-1))
    assert seconds >= 0.0
    (params, _), _ = sbc.fit_in_chunks(program, keys, data, chunk_size=50, log=len)
    assert shapes[-1] == (7, 2) and params["x"].shape == (7, 2)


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


#: θ ~ N(0, 1), y_1..n | θ ~ N(θ, σ²): the posterior is N(m, s²) with s² = 1 / (1 + n/σ²) and
#: m = s² Σ y / σ².
NUM_OBS, SIGMA = 5, 1.0


def _potential_fn_gen(y):
    def potential(z):
        theta = z["theta"]
        return 0.5 * theta**2 + 0.5 * jnp.sum((y - theta) ** 2) / SIGMA**2

    return potential


@pytest.mark.slow
def test_batched_nuts_is_calibrated_on_a_conjugate_normal_model(rng):
    num, warmup, samples, thinning = 120, 150, 200, 4
    theta = rng.normal(size=num)
    y = theta[:, None] + SIGMA * rng.normal(size=(num, NUM_OBS))
    program = sbc.batched_nuts(
        _potential_fn_gen, {"theta": jnp.asarray(0.0)}, lambda z: z, num_warmup=warmup,
        num_samples=samples, max_tree_depth=(5, 6), dense_mass=False,
    )  # fmt: skip
    keys = jax.random.split(jax.random.PRNGKey(3), num)
    outputs, _ = sbc.fit_in_chunks(program, keys, jnp.asarray(y), chunk_size=50, log=len)
    params_t, diverging_t, num_steps_t = outputs
    assert params_t["theta"].shape == diverging_t.shape == (num, warmup + samples)
    assert np.all(num_steps_t >= 1)
    result = sbc.sbc_result({"theta": theta}, params_t, diverging_t, num_steps_t,
                            num_warmup=warmup, thinning=thinning, seconds=0.0)  # fmt: skip
    assert result.divergences.sum() == 0

    # the draws against the closed-form posterior: the means' errors, each scaled by its
    # Monte Carlo standard error s / √ESS, are standard normal, so their sum of squares is χ²
    s2 = 1.0 / (1.0 + NUM_OBS / SIGMA**2)
    m = s2 * y.sum(1) / SIGMA**2
    draws = result.draws["theta"]
    ess = result.diagnostics["theta"]["ess_bulk"]
    z = (draws.mean(1) - m) / np.sqrt(s2 / ess)
    assert stats.chi2.sf(np.sum(z**2), num) > ALPHA, np.sort(z)
    # the posterior variance: the mean over fits of the draws' variance, within 5 standard
    # errors (√(2/ESS) relative per fit, with the smaller of bulk and tail ESS)
    low_ess = np.minimum(ess, result.diagnostics["theta"]["ess_tail"])
    rel = draws.var(1).mean() / s2 - 1.0
    assert abs(rel) < 5.0 * np.sqrt(2.0 / low_ess).mean() / np.sqrt(num), rel

    # and the calibration itself: uniform ranks, 90 % intervals covering 90 %
    (row,), _ = sbc.sbc_summary(result, num_bins=5)
    assert row["uniformity_pvalue"] > ALPHA, np.sort(result.ranks["theta"])
    covered = round(row["coverage_90"] * num)
    lo, hi = sbc.clopper_pearson(covered, num, level=1 - ALPHA)
    assert lo <= 0.9 <= hi, covered
