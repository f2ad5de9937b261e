"""Part IV experiments end to end at toy size."""

import csv
import math

import numpy as np
import pytest

from behaviorzoo.inference.workflows.experiments import continuum_budget as cb
from behaviorzoo.inference.workflows.experiments import continuum_common as cc
from behaviorzoo.inference.workflows.experiments import continuum_tasks as cx

TINY = {
    "num_cells": 32,
    "horizon": 2.0,
    "budget": 32,
    "tune_runs": 1,
    "score_runs": 2,
    "restarts": 2,
    "train_runs": 1,
    "train_sizes": (10,),
    "agent_train_runs": 1,
    "eval_agents": 100,
    "eval_runs": 2,
}


@pytest.fixture(autouse=True)
def small_grids(monkeypatch):
    """Small grids and operating points of one step count: the experiments' code paths at toy
    cost.  A grid entry is a lane of one compiled program, and a program is compiled once per
    number of lanes, so the grids are as small as the checks allow: two Adam rates (a choice
    to make), one OpenES entry, and one entry each in the sweep, where a tuning run has as
    many lanes as a scored one."""
    monkeypatch.setattr(cx, "GRADIENT_GRID", ((0.3,), (1.0,)))
    monkeypatch.setattr(cx, "OPENES_GRID", ((4, 1.0, 0.3),))
    monkeypatch.setattr(cx, "SWEEP_GRADIENT_GRID", ((1.0,),))
    monkeypatch.setattr(cx, "SWEEP_OPENES_GRID", ((4, 1.0, 0.3),))
    monkeypatch.setattr(cx, "OPERATING_POINTS", {"standard": (0.1, 1.0), "hard": (0.5, 1.0)})


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _check_outputs(path, num_figures):
    html = (path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == num_figures
    assert (path / "figure.png").stat().st_size > 0
    assert not list(path.glob(".*tmp*"))  # atomic writes leave no temporary files


def test_aggregation_smoke(tmp_path):
    methods = ("pde/gradient", "agents-N10/openes")
    rows = cx.reproduce_continuum_aggregation(tmp_path, log=lambda s: None, methods=methods, **TINY)
    assert tuple(r["method"] for r in rows) == methods
    assert cx._methods(cc.settings(False)) == [
        "pde/gradient", "pde/openes", "agents-N10/gradient", "agents-N10/openes",
        "agents-N100/gradient", "agents-N100/openes", "agents-N1000/gradient",
        "agents-N1000/openes",
    ]  # fmt: skip
    table = _table(tmp_path / "results.csv")
    assert len(table) == 2 and {"return_pde", "return_agents", "final_r_agents"} <= set(table[0])
    for r in table:
        assert 0.0 <= float(r["return_pde"]) <= 1.0 and 0.0 <= float(r["final_r_agents"]) <= 1.0
    # every method is charged the same budget: a gradient counts GRADIENT_COST evaluations
    budget = TINY["budget"]
    pde, agents = table
    assert int(pde["evaluations"]) == int(pde["pde_solves"]) == budget
    assert int(agents["pde_solves"]) == 0
    steps = cc.Task(cc.settings(False, **TINY), math.pi).num_steps
    assert int(agents["agent_steps"]) == budget * 10 * TINY["agent_train_runs"] * steps
    # the budget study: both points, both optimisers, each config chosen on the tuning runs
    study = _table(tmp_path / "budget.csv")
    assert {r["point"] for r in study} == {"standard", "hard"}
    assert [int(r["budget"]) for r in study[:4]] == [budget // 8, budget // 4, budget // 2, budget]
    tuning = _table(tmp_path / "budget_tuning.csv")
    assert len(tuning) == 2 * 3 and sum(r["chosen"] == "True" for r in tuning) == 4
    for point in ("standard", "hard"):  # Adam's choice is the rate with the best tuning mean
        rates = [r for r in tuning if r["point"] == point and r["optimiser"] == "gradient"]
        best = max(rates, key=lambda r: float(r["tune_mean"]))
        assert best["chosen"] == "True" and sum(r["chosen"] == "True" for r in rates) == 1
    runs = _table(tmp_path / "budget_runs.csv")
    assert len(runs) == 2 * 2 * TINY["score_runs"]
    # paired: run i of both optimisers starts from the same weights
    starts = {(r["point"], r["optimiser"], r["run"]): r["start"] for r in runs}
    assert all(starts[(p, "gradient", i)] == starts[(p, "openes", i)]
               for p, _, i in starts)  # fmt: skip
    _check_outputs(tmp_path, 3)


class Stop(Exception):
    pass


def _stop_after(num_cells):
    """A log that stops the run, as a kill would, once ``num_cells`` cells are stored."""
    stored = []

    def log(line):
        if "trained (" in line or "evaluated (" in line:
            stored.append(line)
            if len(stored) == num_cells:
                raise Stop(line)

    return log


def _without_times(rows):
    # wall times are the one column in which two runs of the same cells differ
    return [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in rows]


def test_partial_observability_resumes_and_localization_smoke(tmp_path):
    tiny = {**TINY, "train_runs": 2}
    po = cx.reproduce_continuum_partial_observability
    rows = po(tmp_path / "po", log=lambda s: None, windows=(math.pi / 4,), **tiny)
    assert [r["window"] for r in rows] == [math.pi / 4] * 4
    assert [r["method"] for r in rows] == ["pde/gradient"] * 2 + ["pde/openes"] * 2
    # each run is the best of `restarts` restarts, the pick charged: within the budget
    for r in rows:
        cost = cb.GRADIENT_COST if r["method"] == "pde/gradient" else 4  # the population
        assert tiny["budget"] - tiny["restarts"] * cost < r["evaluations"] <= tiny["budget"]
    table = _table(tmp_path / "po" / "results.csv")
    assert len(table) == 6 and table[-1]["method"] == "pde/openes (mean over runs)"
    assert {r["window"] for r in _table(tmp_path / "po" / "tuning.csv")} == {str(math.pi / 4)}
    paired = _table(tmp_path / "po" / "methods.csv")
    assert {r["column"] for r in paired} == {"return_pde", "final_r_pde", "final_r_agents"}
    _check_outputs(tmp_path / "po", 2)

    # stopped after the tuning, run 0 (weights, evaluation) and run 1's weights, then started
    # again: the remaining cells are computed, the stored ones are kept, the table is the
    # straight run's
    with pytest.raises(Stop):
        po(tmp_path / "again", log=_stop_after(3), windows=(math.pi / 4,), **tiny)
    lines = []
    po(tmp_path / "again", log=lines.append, windows=(math.pi / 4,), **tiny)
    assert sum("kept from cells.csv" in s for s in lines) == 4  # the tuning and 3 cells
    assert sum("evaluated (" in s or "trained (" in s for s in lines) == 5
    again = _table(tmp_path / "again" / "results.csv")
    assert _without_times(again) == _without_times(table)
    # ... and so are the stored cells, learned weights included, bit for bit
    assert _without_times(_table(tmp_path / "again" / "cells.csv")) == _without_times(
        _table(tmp_path / "po" / "cells.csv")
    )

    # the seed is part of a cell's settings: seed 1 finds none of seed 0's cells
    def stored(seed):
        cfg = cc.settings(False, **{"horizon": 20.0, "budget": 480, **tiny})
        store = cx._sweep_store(tmp_path / "po", cfg, seed, (math.pi / 4,))
        return store.get(window=math.pi / 4, method="pde/gradient", run=0, stage="train")

    assert stored(0) is not None and stored(1) is None

    rows = cx.reproduce_continuum_localization(tmp_path / "loc", log=lambda s: None, **TINY)
    assert {"final_closeness_pde", "final_closeness_agents"} <= set(rows[0])
    assert [r["evaluations"] for r in rows] == [TINY["budget"]] * 2
    assert "target" not in rows[0]  # a cell key, not a column of the table
    _check_outputs(tmp_path / "loc", 2)


def test_window_trend_flags_a_rise_and_matches_welch():
    from scipy import stats

    def rows(eps, values):
        return [{"window": eps, "method": "pde/gradient", "final_r_pde": v} for v in values]

    wide, mid, narrow = [0.90, 0.92, 0.91], [0.50, 0.55, 0.45, 0.52], [0.80, 0.82, 0.81]
    table = rows(math.pi / 4, mid) + rows(math.pi, wide) + rows(math.pi / 8, narrow)
    table.append({"window": math.pi, "method": "mean over runs", "final_r_pde": -9.0})
    trend = cx.window_trend(table, cols=("final_r_pde",))
    # ordered wide -> narrow whatever the order of the rows; summary rows ignored
    assert [(t["window_wide"], t["window_narrow"]) for t in trend] == [
        (math.pi, math.pi / 4),
        (math.pi / 4, math.pi / 8),
    ]
    assert [t["change"] for t in trend] == ["falls", "rises"]
    # the interval is Welch's, computed here from scratch for the second pair
    a, b = np.array(mid), np.array(narrow)
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    half = stats.t.ppf(0.975, df) * np.sqrt(va + vb)
    t = trend[1]
    assert t["difference"] == pytest.approx(b.mean() - a.mean())
    assert (t["ci_low"], t["ci_high"]) == pytest.approx(
        (t["difference"] - half, t["difference"] + half)
    )
    assert "RISES" in cx._trend_text(trend)
    # overlapping runs: no clear change; a single run per window: no interval
    flat = rows(math.pi, [0.5, 0.6, 0.4]) + rows(math.pi / 2, [0.55, 0.45, 0.5])
    assert cx.window_trend(flat, cols=("final_r_pde",))[0]["change"] == "no clear change"
    one = cx.window_trend(rows(math.pi, [0.5]) + rows(math.pi / 2, [0.9]), cols=("final_r_pde",))
    assert one[0]["change"] == "no clear change" and math.isnan(one[0]["ci_low"])
    assert "does not rise" in cx._trend_text(one)


def test_budget_accounting_and_restarts():
    # iterations that fit a budget: a gradient costs GRADIENT_COST, an OpenES step its
    # population; several restarts share it, each charged one evaluation for the pick
    assert cb.iterations("gradient", (0.1,), 100) == 100 // cb.GRADIENT_COST
    assert cb.iterations("openes", (8, 0.1, 0.1), 100) == 12
    assert cb.iterations("openes", (8, 0.1, 0.1), 100, restarts=3) == (100 // 3 - 1) // 8
    with pytest.raises(ValueError, match="budget"):
        cb.iterations("openes", (16, 0.1, 0.1), 40, restarts=4)

    # the kept restart is the one whose own end scores best (checked against single runs)
    import jax
    import jax.numpy as jnp

    from behaviorzoo.inference import continuum as ic

    def bumpy(w, key):  # two hills: where a start ends depends on where it starts
        return jnp.exp(-jnp.sum((w - 1.0) ** 2)) + 0.5 * jnp.exp(-jnp.sum((w + 1.0) ** 2))

    fn = jax.tree_util.Partial(bumpy)
    keys, w0s = cb.seeds(jax.random.key(0), 2, 2, restarts=3)
    w0s = w0s * 10  # spread the starts over both hills
    w, v, which = cb.best_of_restarts(fn, "gradient", [(0.1,), (0.1,)], keys, w0s, 61)
    n = cb.iterations("gradient", (0.1,), 61, restarts=3)
    spread = []
    for i in range(2):
        ends = [ic.gradient_ascent(keys[i, r], bumpy, w0s[i, r], num_iterations=n,
                                   learning_rate=0.1).params for r in range(3)]  # fmt: skip
        values = [float(bumpy(e, None)) for e in ends]
        assert which[i] == int(np.argmax(values))
        np.testing.assert_allclose(w[i], ends[which[i]], atol=1e-5)
        assert v[i] == pytest.approx(max(values), abs=1e-6)
        spread.append(max(values) - min(values))
    assert max(spread) > 0.1  # the restarts end on different hills: the pick matters


def test_tuning_and_scoring_starts_are_disjoint_and_paired():
    import jax

    key = jax.random.key(3)
    _, tune = cb.seeds(jax.random.fold_in(key, 0), 4, 7)
    _, score = cb.seeds(jax.random.fold_in(key, 1), 4, 7)
    tune, score = np.asarray(tune).reshape(4, 7), np.asarray(score).reshape(4, 7)
    assert np.min(np.abs(tune[:, None] - score[None]).sum(-1)) > 0  # no start reused
    # a run's starts do not depend on how many runs there are
    _, more = cb.seeds(jax.random.fold_in(key, 1), 6, 7)
    np.testing.assert_array_equal(np.asarray(more).reshape(6, 7)[:4], score)


def test_paired_interval_is_students():
    from scipy import stats

    a = np.array([0.10, 0.40, 0.35, 0.80, 0.55])
    b = a + np.array([0.05, 0.02, 0.09, -0.01, 0.04])
    mean, se, lo, hi = cb.paired(a, b)
    ci = stats.ttest_rel(b, a).confidence_interval(0.95)
    assert mean == pytest.approx(0.038)
    assert (lo, hi) == pytest.approx((ci.low, ci.high))
    assert se == pytest.approx(np.std(b - a, ddof=1) / np.sqrt(5))
