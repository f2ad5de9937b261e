"""Part IV experiments end to end at toy size."""

import csv
import math

from behaviorzoo.inference.workflows import continuum_experiments as cx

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


def test_partial_observability_and_localization_smoke(tmp_path):
    tiny = {**TINY, "horizon": 1.0}
    rows = cx.reproduce_continuum_partial_observability(
        tmp_path / "po", log=lambda s: None, windows=(math.pi / 4,), **tiny
    )
    assert [r["window"] for r in rows] == [math.pi / 4]
    table = _table(tmp_path / "po" / "results.csv")
    assert len(table) == 2 and table[-1]["method"] == "mean over runs"  # a row and its summary
    _check_outputs(tmp_path / "po", 2)
    rows = cx.reproduce_continuum_localization(tmp_path / "loc", log=lambda s: None, **tiny)
    assert {"final_closeness_pde", "final_closeness_agents"} <= set(rows[0])
    _check_outputs(tmp_path / "loc", 2)
