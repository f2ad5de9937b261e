"""Part III experiments end to end at toy size (seconds; the quick setting takes minutes)."""

import csv

import pytest

from behaviorzoo.inference.workflows import swarm_experiments as se

TINY = {
    "num_steps": 12,
    "demo_steps": 8,
    "irl_iterations": 2,
    "q_iterations": 10,
    "learning_runs": 2,
    "rollouts": 2,
}
COLUMNS = ["method", "t", "metric_mean", "metric_q10", "metric_q90"]


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    ("name", "size"), [("swarm-vicsek", {"num_agents": 20}), ("swarm-ising", {"side": 6})]
)
def test_swarm_experiment_writes_its_outputs(tmp_path, name, size):
    rows = se.EXPERIMENTS[name](tmp_path, seed=1, log=lambda s: None, **TINY, **size)
    table = _table(tmp_path / "results.csv")
    assert list(table[0]) == COLUMNS and len(table) == len(rows) == 5 * (TINY["num_steps"] + 1)
    assert {r["method"] for r in table} == set(se.METHODS)
    for r in table:
        assert float(r["metric_q10"]) <= float(r["metric_mean"]) + 1e-9
        assert float(r["metric_mean"]) <= float(r["metric_q90"]) + 1e-9
    if name == "swarm-ising":  # energy normalised to 1 at the start
        assert all(float(r["metric_mean"]) == 1.0 for r in table if r["t"] == "0")
    summary = _table(tmp_path / "summary.csv")
    assert sorted(int(r["rank"]) for r in summary) == [1, 2, 3, 4, 5]
    runs = _table(tmp_path / "irl_runs.csv")
    assert len(runs) == 2 * TINY["learning_runs"]
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 4 and (tmp_path / "figure.png").exists()
    assert "paper" in html and "Measured ranking" in html
    assert not list(tmp_path.glob(".*.tmp*"))  # atomic writes leave no temporaries


def test_unknown_setting_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="unknown setting"):
        se.reproduce_swarm_vicsek(tmp_path, num_agent=10)
