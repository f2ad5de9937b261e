"""Experiments run end to end at toy size and write their files."""

import csv

import pytest

from behaviorzoo.inference.workflows import cli
from behaviorzoo.inference.workflows.experiments import (
    reproduce_circular_continuous,
    reproduce_circular_grid,
)


def test_reproduce_circular_grid_smoke(tmp_path):
    rows = reproduce_circular_grid(
        tmp_path,
        methods=("static", "ddcrp", "map_em", "max_margin_irl"),
        sizes=(3,),
        repetitions=2,
        sampling={"num_samples": 20, "num_warmup": 5, "num_chains": 1},
        log=lambda s: None,
    )
    with open(tmp_path / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == ["method", "num_trajectories", "emd_mean", "emd_se", "num_repetitions"]
    assert {r["method"] for r in table} == {"static", "ddcrp", "map_em", "max_margin_irl"}
    for r in rows:
        assert 0.0 <= r["emd_mean"] <= 3.1416
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and (tmp_path / "emd.png").exists()


def test_reproduce_circular_continuous_smoke(tmp_path):
    rows = reproduce_circular_continuous(
        tmp_path,
        sizes=(2,),
        repetitions=2,
        sampling={"num_samples": 20, "num_warmup": 5, "num_chains": 1},
        log=lambda s: None,
    )
    assert {r["method"] for r in rows} == {"static", "clustering", "dpmm", "ddcrp"}
    assert all(0.0 <= r["emd_mean"] <= 3.1416 for r in rows)
    assert (tmp_path / "results.csv").exists() and (tmp_path / "report.html").exists()


def test_reproduce_bad_arguments(tmp_path, capsys):
    with pytest.raises(ValueError, match="methods"):
        reproduce_circular_grid(tmp_path, methods=("nope",))
    assert cli.main(["reproduce", "nope", "--out", str(tmp_path / "o")]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
