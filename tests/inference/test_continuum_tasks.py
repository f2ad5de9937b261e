"""Part IV experiments end to end at toy size."""

import csv
import math

import numpy as np
import pytest

from behaviorzoo.inference.workflows.experiments import continuum_tasks as cx

TINY = {
    "num_cells": 32,
    "horizon": 2.0,
    "iterations": 3,
    "population": 4,
    "train_runs": 1,
    "train_sizes": (10,),
    "agent_train_runs": 1,
    "eval_agents": 100,
    "eval_runs": 2,
}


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
    assert cx._methods(cx._settings(False)) == [
        "pde/gradient", "pde/openes", "agents-N10/gradient", "agents-N10/openes",
        "agents-N100/gradient", "agents-N100/openes", "agents-N1000/gradient",
        "agents-N1000/openes",
    ]  # fmt: skip
    table = _table(tmp_path / "results.csv")
    assert len(table) == 2 and {"return_pde", "return_agents", "final_r_agents"} <= set(table[0])
    for r in table:
        assert 0.0 <= float(r["return_pde"]) <= 1.0 and 0.0 <= float(r["final_r_agents"]) <= 1.0
    _check_outputs(tmp_path, 2)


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
    tiny = {**TINY, "horizon": 1.0, "train_runs": 2}
    po = cx.reproduce_continuum_partial_observability
    rows = po(tmp_path / "po", log=lambda s: None, windows=(math.pi / 4,), **tiny)
    assert [r["window"] for r in rows] == [math.pi / 4] * 2
    table = _table(tmp_path / "po" / "results.csv")
    assert len(table) == 3 and table[-1]["method"] == "mean over runs"  # 2 runs, their summary
    _check_outputs(tmp_path / "po", 2)

    # stopped after run 0 (weights, evaluation) and run 1's weights, then started again: the
    # remaining cell is computed, the stored ones are kept, the table is the straight run's
    with pytest.raises(Stop):
        po(tmp_path / "again", log=_stop_after(3), windows=(math.pi / 4,), **tiny)
    lines = []
    po(tmp_path / "again", log=lines.append, windows=(math.pi / 4,), **tiny)
    assert sum("kept from cells.csv" in s for s in lines) == 3
    assert sum("evaluated (" in s or "trained (" in s for s in lines) == 1
    again = _table(tmp_path / "again" / "results.csv")
    assert _without_times(again) == _without_times(table)
    # ... and so are the stored cells, learned weights included, bit for bit
    assert _without_times(_table(tmp_path / "again" / "cells.csv")) == _without_times(
        _table(tmp_path / "po" / "cells.csv")
    )

    # the seed is part of a cell's settings: seed 1 finds none of seed 0's cells
    def stored(seed):
        store = cx._cell_store(tmp_path / "po", "continuum-partial-observability",
                               cx._settings(False, **tiny), seed, ("window",),
                               windows=(math.pi / 4,))  # fmt: skip
        return store.get(window=math.pi / 4, method="pde/gradient", run=0, stage="train")

    assert stored(0) is not None and stored(1) is None

    rows = cx.reproduce_continuum_localization(tmp_path / "loc", log=lambda s: None, **TINY)
    assert {"final_closeness_pde", "final_closeness_agents"} <= set(rows[0])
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
