"""The coupling study (``behaviorzoo reproduce swarm-coupling``) end to end at toy size.

End to end on the paper's Vicsek setting only: each distinct system compiles its own programs,
the bulk of the cost (about 10 s for the Vicsek one, about 20 s more for an Ising one on the
loaded development machine), and every run below reuses them.  The Ising rows' own code (the
energy normalisation, the tables, figures and report of a block sweep) is checked without
simulating: the Ising simulator and learners are those of ``test_swarm_experiments.py``.
"""

import csv
import math

import numpy as np
import pytest

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference.workflows.experiments import swarm_coupling as sc

TINY = {
    "num_agents": 20,
    "side": 10,
    "vicsek_steps": 12,
    "vicsek_tail": 5,
    "ising_steps": 12,
    "demo_steps": 8,
    "irl_iterations": 2,
    "q_iterations": 10,
    "learning_runs": 3,
    "rollouts": 2,
    # the paper's Vicsek setting in both sweeps (computed once)
    "radii": (0.1,),
    "noises": (10.0,),
    "blocks": (),
}
COLUMNS = ["system", "parameter", "value", "method", "metric_mean", "metric_q10", "metric_q90"]
#: the paper's Vicsek setting's name, as the committed cells key it
PAPER_SETTING = "vicsek radius=0.1 noise_deg=10.0"


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


class _Stop(Exception):
    pass


def _quiet(line):
    pass


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A straight run's folder and log."""
    out = tmp_path_factory.mktemp("straight")
    lines = []
    sc.reproduce_swarm_coupling(out, seed=4, log=lines.append, **TINY)
    return out, lines


def test_the_study_writes_its_outputs(straight):
    out, lines = straight
    table = _table(out / "results.csv")
    assert set(COLUMNS) <= set(table[0])
    # two sweep rows (radius, noise) x four methods
    assert len(table) == 2 * 4
    assert {(r["system"], r["parameter"]) for r in table} == {
        ("vicsek", "radius"),
        ("vicsek", "noise_deg"),
    }
    for r in table:
        assert all(math.isfinite(float(r[c])) for c in COLUMNS[4:])
        assert float(r["metric_q10"]) <= float(r["metric_mean"]) <= float(r["metric_q90"])
        assert int(r["num_learning_runs"]) == 3 and int(r["num_rollouts"]) == 2
        if r["method"].startswith("irl_"):
            lo, gap, hi = (float(r[c]) for c in ("gap_expert_lo", "gap_expert_mean",
                                                  "gap_expert_hi"))  # fmt: skip
            assert lo < gap < hi
            expert = next(
                e for e in table if e["parameter"] == r["parameter"] and e["method"] == "expert"
            )
            assert gap == pytest.approx(float(expert["metric_mean"]) - float(r["metric_mean"]))
        else:
            assert r["gap_expert_mean"] == ""
    # the shared paper setting is computed once (3 runs), its rows equal in both sweeps
    assert sum("kept" not in line and " run " in line for line in lines) == 3
    radius = [r for r in table if r["parameter"] == "radius"]
    noise = [r for r in table if r["parameter"] == "noise_deg"]
    assert [r["metric_mean"] for r in radius] == [r["metric_mean"] for r in noise]
    assert len(_table(out / "irl_runs.csv")) == 3 * 2  # runs x estimators, logged once
    assert len(_table(out / "summary.csv")) == 2
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and (out / "figure.png").exists()
    assert "Our design" in html and "shortfall" in html
    assert not list(out.glob(".*.tmp*"))


def test_policies_of_a_learning_run_share_their_rollout_keys(straight):
    """Paired evaluation: every method's rollouts start from the same states (same ω_0)."""
    out, _ = straight
    cells = sc._Cells(out, sc._settings(False, TINY), 4)
    for r in range(3):
        v = cells.get(PAPER_SETTING, r)
        starts = [v[f"curve_{m}"][0] for m in sc.METHODS]
        assert np.ptp(starts) == 0.0
        # ... while each learning run has rollout keys of its own
        if r:
            assert v["curve_expert"][0] != cells.get(PAPER_SETTING, 0)["curve_expert"][0]


def test_a_stopped_run_resumes_to_the_straight_runs_results(straight, tmp_path):
    """Stopped after its second cell and resumed, a run keeps the finished cells and writes
    the straight run's results.csv byte for byte; a run with a smaller sweep in the straight
    run's folder keeps all its cells.  Fails if the cells are not kept, or if their keys came
    from a running counter instead of (seed, setting, run) (checked by hand: the resumed
    results.csv then differs)."""
    out, _ = straight

    def stop_after(n):
        seen = []

        def log(line):
            if " run " in line and "kept" not in line:
                seen.append(line)
                if len(seen) == n:
                    raise _Stop(line)

        return log

    with pytest.raises(_Stop):
        sc.reproduce_swarm_coupling(tmp_path, seed=4, log=stop_after(2), **TINY)
    assert not (tmp_path / "results.csv").exists()
    lines = []
    sc.reproduce_swarm_coupling(tmp_path, seed=4, log=lines.append, **TINY)
    assert sum("kept from cells.csv" in line for line in lines) == 2
    assert (tmp_path / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    assert (tmp_path / "summary.csv").read_bytes() == (out / "summary.csv").read_bytes()
    # the cells do not depend on the sweeps: a subset of them is read, not recomputed
    lines = []
    sc.reproduce_swarm_coupling(tmp_path, seed=4, log=lines.append, **{**TINY, "noises": ()})
    assert sum("kept from cells.csv" in line for line in lines) == 3
    radius = [r for r in _table(out / "results.csv") if r["parameter"] == "radius"]
    assert _table(tmp_path / "results.csv") == radius
    # another seed is other cells
    cells = sc._Cells(tmp_path, sc._settings(False, TINY), 5)
    assert cells.get(PAPER_SETTING, 0) is None


def test_ising_energy_is_normalised_at_its_start_and_read_at_the_end():
    system = sw.ising_system(10, block=3)
    metric_t = np.array([[200.0, 150.0, 50.0], [100.0, 100.0, 80.0]])
    cfg = sc._settings(False, {})
    steps, tail = sc._steps_and_tail("ising", cfg)
    assert (steps, tail) == (1000, 1)  # no ising_tail: the last step
    end, curves = sc._end_metric(system, metric_t, tail)
    np.testing.assert_array_equal(end, [0.25, 0.8])  # exactly E_T / E_0
    np.testing.assert_allclose(curves, [[1.0, 0.75, 0.25], [1.0, 1.0, 0.8]])
    vicsek = sw.vicsek_system(10)
    assert sc._steps_and_tail("vicsek", cfg) == (500, 50)
    end, curves = sc._end_metric(vicsek, metric_t / 200, 2)
    np.testing.assert_allclose(end, [0.5, 0.45])  # mean of the last two steps, unnormalised
    assert system.mean_neighbours == 8.0


def test_setting_names_are_the_committed_cells_keys():
    """The grid's setting names, as the committed cells key them (the shared paper setting
    of both Vicsek sweeps is one name)."""
    names = [name for _, _, name in sc._grid(sc._settings(False, {}))]
    assert names == [
        "vicsek radius=0.03 noise_deg=10.0", "vicsek radius=0.05 noise_deg=10.0",
        PAPER_SETTING, "vicsek radius=0.2 noise_deg=10.0", "vicsek radius=0.1 noise_deg=0.0",
        PAPER_SETTING, "vicsek radius=0.1 noise_deg=30.0", "vicsek radius=0.1 noise_deg=60.0",
        "ising block=3", "ising block=5", "ising block=7",
    ]  # fmt: skip


def test_an_ising_block_sweep_is_tabled_and_drawn(tmp_path, monkeypatch):
    """The tables, figures and report of a block sweep, from learning cells built by
    ``_end_metric`` on made-up energies (no simulation: see the module docstring).  Each
    method's energy falls to its own level, so the table's order and gaps are known."""
    level = {"expert": 0.1, "irl_swarm": 0.3, "irl_single": 0.6, "random": 1.0}

    def cell(key, system, cfg, steps, tail):
        u = np.asarray(sc.jax.random.uniform(key, (cfg["rollouts"],)))
        arrays = {}
        for m, v in level.items():
            e0 = 100.0 * (1 + u)[:, None]
            metric_t = e0 * np.linspace(1.0, v, steps + 1)[None, :]
            arrays[f"end_{m}"], curves = sc._end_metric(system, metric_t, tail)
            arrays[f"curve_{m}"] = curves.mean(0)
        for m in sc.IRL_METHODS:
            arrays[f"{m}_iterations"] = np.int64(2)
            arrays[f"{m}_best_index"] = np.int64(1)
            arrays[f"{m}_distances"] = np.array([0.5, 0.25])
        return arrays

    monkeypatch.setattr(sc, "_learning_cell", cell)
    settings = {**TINY, "radii": (), "noises": (), "blocks": (3, 5, 7)}
    sc.reproduce_swarm_coupling(tmp_path, log=_quiet, **settings)
    table = _table(tmp_path / "results.csv")
    assert [(r["value"], r["method"]) for r in table] == [
        (str(b), m) for b in (3, 5, 7) for m in sc.METHODS
    ]
    for r in table:
        assert float(r["metric_mean"]) == pytest.approx(level[r["method"]])
        assert r["paper_setting"] == str(r["value"] == "5")
        assert float(r["neighbours"]) == int(r["value"]) ** 2 - 1
    summary = _table(tmp_path / "summary.csv")
    for s in summary:
        assert float(s["irl_swarm_gap"]) == pytest.approx(-0.2)
        assert float(s["irl_swarm_shortfall"]) == pytest.approx(0.2 / 0.9)
    assert (tmp_path / "report.html").read_text().count("data:image/png;base64,") == 3


def test_paired_gap_by_hand():
    a = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 9.0]])
    b = np.zeros_like(a)
    gap, lo, hi = sc.paired_gap(a, b)
    d = np.array([1.5, 3.5, 7.0])  # per-run mean differences
    half = 4.302652729911275 * d.std(ddof=1) / math.sqrt(3)  # t_{0.975, 2}
    assert (gap, lo, hi) == pytest.approx((4.0, 4.0 - half, 4.0 + half))
    gap, lo, hi = sc.paired_gap(a[:1], b[:1])
    assert gap == 1.5 and math.isnan(lo) and math.isnan(hi)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"radius": (0.1,)}, "unknown setting"),
        ({"blocks": (4,)}, "blocks: the value 4"),
        ({"radii": (0.7,)}, "radii: the value 0.7"),
        ({"noises": (float("nan"),)}, "noises: the value nan"),
        ({"radii": (0.1, 0.1)}, "radii: expected distinct"),
        ({"radii": 0.1}, "radii: expected a sequence"),
        ({"radii": (), "noises": (), "blocks": ()}, "at least one value"),
        ({"learning_runs": 0}, "learning_runs"),
        ({"vicsek_tail": 600}, "vicsek_tail"),
    ],
)
def test_bad_settings_fail_before_any_cell(tmp_path, override, message):
    with pytest.raises(ValueError, match=message):
        sc.reproduce_swarm_coupling(tmp_path, log=_quiet, **override)
    assert not (tmp_path / "cells.csv").exists()
