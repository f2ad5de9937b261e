"""The experiments' shared statistics (workflows/stats.py) and fitting helpers
(workflows/experiments/common.py), against hand-derived values and SciPy."""

import doctest
import json

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import Trajectories
from behaviorzoo.inference.keys import seed_of
from behaviorzoo.inference.workflows import results, stats
from behaviorzoo.inference.workflows.experiments import common


@pytest.mark.parametrize("module", [stats, common], ids=lambda m: m.__name__)
def test_docstring_examples_run(module):
    failed, attempted = doctest.testmod(module, globs={"jax": jax, **vars(module)})
    assert attempted > 0 and failed == 0


def test_mean_se_by_hand():
    # mean 2, sample variance ((1-2)² + 0 + (3-2)²) / 2 = 1, s.e. = 1 / √3
    assert stats.mean_se([1.0, 2.0, 3.0, np.nan]) == pytest.approx((2.0, 1 / np.sqrt(3)))
    m, se = stats.mean_se([0.5])
    assert m == 0.5 and np.isnan(se)
    assert all(np.isnan(stats.mean_se([np.nan, np.inf])))
    assert results.mean_se is stats.mean_se  # the cell store's name for it still works


def test_paired_interval_matches_the_t_distribution():
    st = pytest.importorskip("scipy.stats")
    for df in (1, 2, 9, 29):
        assert stats.t_quantile(0.975, df) == pytest.approx(st.t.ppf(0.975, df), rel=1e-6)
    d = np.array([0.03, -0.01, 0.05, 0.02, 0.00, np.nan])
    m, lo, hi = stats.paired_interval(d)
    ref = st.t.interval(0.95, 4, loc=np.nanmean(d), scale=st.sem(d[:-1]))
    assert m == pytest.approx(np.nanmean(d)) and (lo, hi) == pytest.approx(ref, rel=1e-6)
    m, lo, hi = stats.paired_interval([0.1])
    assert m == 0.1 and np.isnan(lo) and np.isnan(hi)
    assert all(np.isnan(stats.paired_interval([])))


def test_seed_of_is_the_keys_randint_draw():
    key = jax.random.PRNGKey(7)
    assert seed_of(key) == int(jax.random.randint(key, (), 0, 2**30))
    assert seed_of(jax.random.key(7)) == seed_of(key)  # typed keys: same stream
    seeds = {seed_of(jax.random.fold_in(key, i)) for i in range(20)}
    assert len(seeds) == 20 and all(0 <= s < 2**30 for s in seeds)


def test_sampler_settings_and_their_text():
    quick = common.collapsed_sampling(False, None)
    assert quick == {"num_samples": 150, "num_warmup": 50, "num_chains": 1}
    full = common.collapsed_sampling(True, None, vectorized=True)
    assert full["num_chains"] == 2 and full["chain_method"] == "vectorized"
    given = {"num_samples": 3}
    assert common.collapsed_sampling(True, given) is given
    nuts = common.bayesian_irl_sampling(False, None)
    nuts["num_samples"] = -1  # a copy: the module's defaults stay as they are
    assert common.BAYESIAN_IRL_SAMPLING["quick"]["num_samples"] == 150
    text = common.sampling_text({"num_warmup": 5, "num_chains": 2, "chain_method": "vectorized"})
    assert text == "chain_method=vectorized num_chains=2 num_warmup=5"
    assert common.sampling_text({"a": 1}, "nuts_") == "nuts_a=1"


def test_visited_states_ignores_masked_steps():
    demos = Trajectories(
        states=np.array([[0, 2, 2, 4], [1, 3, 3, 3]]),
        mask=np.array([[True, True, True, False], [True, False, False, False]]),
    )
    np.testing.assert_array_equal(
        common.visited_states(demos, 6), [True, True, True, False, False, False]
    )


def test_nuts_rows_read_back_what_the_cell_stored():
    conv = {"num_chains": 2, "w_rhat_max": 1.01, "num_divergences": 0}
    stored = json.dumps({"seed": 123, **conv})
    key = {"method": "bayesian_irl", "num_demonstrations": 5, "repetition": 1}
    row = common.nuts_row(key, stored, 0.25, 3.5)
    assert list(row) == [*key, "seed", "error_all", *conv, "seconds"]
    assert row == {**key, "seed": 123, "error_all": 0.25, **conv, "seconds": 3.5}
    line = common.nuts_log_text(
        {
            **conv,
            "num_draws": 40,
            "w_ess_bulk_min": 10.2,
            "w_ess_bulk_median": 30.7,
            "log_joint_rhat": 1.002,
            "leapfrog_steps_mean": 6.6,
        }
    )
    assert line.startswith("[NUTS 2x40: R-hat(w) max 1.010, ESS(w) min 10 / median 31")


def test_summarised_errors_are_means_and_standard_errors():
    scores = {("a", 2): [(0.1, 0.3), (0.3, np.nan)], ("a", 5): [(0.2, 0.2)]}
    rows = common.summarise_errors(scores, ["a"], [2, 5], 2)
    assert [r["num_demonstrations"] for r in rows] == [2, 5]
    assert rows[0]["error_all"] == pytest.approx(0.2)
    assert rows[0]["error_all_se"] == pytest.approx(0.1)  # s = 0.1·√2, / √2
    assert rows[0]["error_unvisited"] == pytest.approx(0.3) and np.isnan(
        rows[0]["error_unvisited_se"]
    )
    assert np.isnan(rows[1]["error_all_se"]) and rows[1]["num_repetitions"] == 2


def test_fit_method_names_an_unknown_method():
    with pytest.raises(ValueError, match="method: expected one of .*got 'nope'"):
        common.fit_method("nope", jax.random.PRNGKey(0), None, None, {})


def test_part_one_design_and_settings_text():
    from behaviorzoo.inference.workflows.experiments import policy_recognition as pr

    sizes, reps, sampling = pr.sweep_design(False, None, None, None)
    assert (sizes, reps) == ((2, 20), 2) and sampling["num_chains"] == 1
    sizes, reps, sampling = pr.sweep_design(True, (3,), 0, {"num_samples": 4})
    assert (sizes, reps, sampling) == ((3,), 0, {"num_samples": 4})  # overrides kept as given
    text = pr.cell_settings_text(5, sampling={"b": 1, "a": 2.5}, features="coords")
    x64 = bool(jax.config.jax_enable_x64)
    assert text == f"seed=5 x64={x64} sampling={{a:2.5,b:1}} features='coords'"
