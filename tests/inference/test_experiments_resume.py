"""Resumable Part I experiments: a run stopped part-way and rerun with the same ``out`` keeps
the cells it has, fits only the others and writes the same tables as a straight run."""

import csv

import pytest

from behaviorzoo.datasets import circular_task_grid
from behaviorzoo.inference.workflows.experiments import policy_recognition

SAMPLING = {"num_samples": 20, "num_warmup": 5, "num_chains": 1}


class Stop(Exception):
    """Stands for a kill: raised from the log line of a cell before its cell is stored."""


def _run(out, log, **kw):
    settings = {
        "methods": ("static", "max_margin_irl"),
        "sizes": (2,),
        "repetitions": 3,
        "sampling": SAMPLING,
        **kw,
    }
    return policy_recognition.reproduce_circular_grid(out, log=log, **settings)


def _fitted(lines):
    return [line for line in lines if " EMD " in line]


def test_circular_grid_resumes_to_the_straight_run(tmp_path, monkeypatch):
    """6 cells (a sampled and a deterministic method × 3 repetitions of 2 trajectories) on
    the 5 × 5 circular task.  The run is stopped while its fourth cell is being logged (three
    cells stored); the rerun must report those three as kept, fit the other three, and write
    a ``results.csv`` equal byte for byte to the straight run's, because every cell's data
    and fit keys come from its own (size, repetition) and not from the cells fitted before
    it."""
    small = circular_task_grid(radius=2)
    monkeypatch.setattr(policy_recognition, "circular_task_grid", lambda: small)
    straight = []
    _run(tmp_path / "straight", straight.append)
    assert len(_fitted(straight)) == 6

    first = []

    def stop_at_fourth(line):
        first.append(line)
        if len(_fitted(first)) == 4:
            raise Stop

    with pytest.raises(Stop):
        _run(tmp_path / "resumed", stop_at_fourth)
    with open(tmp_path / "resumed" / "cells.csv") as f:
        assert len(list(csv.DictReader(f))) == 3
    assert not (tmp_path / "resumed" / "results.csv").exists()

    second = []
    _run(tmp_path / "resumed", second.append)
    kept = [line for line in second if "kept from cells.csv" in line]
    assert len(kept) == 3 and len(_fitted(second)) == 3
    assert [line.split()[:3] for line in _fitted(second)] == [
        line.split()[:3] for line in _fitted(straight)[3:]
    ]
    for name in ("results.csv", "emd.png"):
        assert (tmp_path / "resumed" / name).read_bytes() == (
            tmp_path / "straight" / name
        ).read_bytes(), name
