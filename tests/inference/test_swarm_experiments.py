"""Part III experiments (``reproduce swarm-<system>``) end to end at toy size (seconds; the
quick setting takes minutes), on every registered swarm system."""

import csv
import math
from html import escape

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import swarm as sw
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.workflows.experiments import EXPERIMENTS
from behaviorzoo.inference.workflows.experiments import swarm_learning as sl
from behaviorzoo.inference.workflows.experiments import swarm_paper as se
from behaviorzoo.inference.workflows.experiments import swarm_posterior as sp

TINY = {
    "num_steps": 12,
    "demo_steps": 8,
    "irl_iterations": 2,
    "q_iterations": 10,
    "mu_rollouts": 2,
    "learning_runs": 2,
    "rollouts": 1,  # the predictive's one rollout per draw: one compiled rollout for all rows
    "psi_steps": 20,
    "posterior_chains": 2,
    "posterior_warmup": 100,
    "posterior_samples": 100,
    "posterior_draws": 2,
}
COLUMNS = ["method", "t", "metric_mean", "metric_q10", "metric_q90"]
ISING_SIDE = 10
#: the full setting's cell format at toy size: a time grid, float32 curves
COMPACT = {"record_times": "every 5", "cell_dtype": "float32"}


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _settings(name, full=False, **overrides):
    return se._settings(sw.SYSTEMS[name], full, overrides)


def test_every_registered_system_has_its_experiment():
    """``reproduce swarm-<name>`` for each system of the registry, with the entry's source and
    run-time class, and each entry's quick system implements the described protocol."""
    for name, entry in sw.SYSTEMS.items():
        exp = EXPERIMENTS[f"swarm-{name}"]
        assert (exp.source, exp.summary, exp.quick_minutes) == (
            entry.source,
            entry.summary,
            entry.quick_minutes,
        )
        assert exp.run.args == (name,) and exp.run.func is se.reproduce_swarm
        system = sw.check_system(entry.build(_settings(name)), described=True)
        assert system.handcrafted_reward().shape == (system.num_observations,)
        assert np.asarray(system.observation_values()).shape == (system.num_observations,)
        sw.policy_table(system, system.expert_policy())  # a valid policy table
    assert {"swarm-vicsek", "swarm-ising", "swarm-topological"} <= set(EXPERIMENTS)
    with pytest.raises(ValueError, match="system: expected one of"):
        se.reproduce_swarm("boids", "out")


@pytest.mark.parametrize(
    ("name", "size"),
    [
        ("swarm-vicsek", {"num_agents": 20}),  # every step, float64 cells (the quick format)
        ("swarm-ising", {"side": ISING_SIDE, "record_times": "log 4", "cell_dtype": "float32"}),
        ("swarm-topological", {"num_agents": 20, "num_neighbours": 3}),
    ],
)
def test_swarm_experiment_writes_its_outputs(tmp_path, name, size):
    rows = EXPERIMENTS[name](tmp_path, seed=1, log=lambda s: None, **TINY, **size)
    table = _table(tmp_path / "results.csv")
    times = se.record_times(size.get("record_times", "all"), TINY["num_steps"])
    assert list(table[0]) == COLUMNS and len(table) == len(rows) == len(se.METHODS) * len(times)
    assert {r["method"] for r in table} == set(se.METHODS)
    for m in se.METHODS:  # a row per recorded step, in order
        assert [int(r["t"]) for r in table if r["method"] == m] == times.tolist()
    for cell in (tmp_path / "cells").glob("*.npz"):
        with np.load(cell) as f:
            curves = [f[k] for k in f.files if k.startswith("curves")]
        assert curves and all(c.dtype == size.get("cell_dtype", "float64") for c in curves)
        assert all(c.shape[1] == len(times) for c in curves)
    assert "bayesian_posterior" in se.METHODS
    for r in table:
        assert all(math.isfinite(float(r[c])) for c in COLUMNS[2:])
        assert float(r["metric_q10"]) <= float(r["metric_mean"]) + 1e-9
        assert float(r["metric_mean"]) <= float(r["metric_q90"]) + 1e-9
    if name == "swarm-ising":  # energy normalised to 1 at the start
        assert all(float(r["metric_mean"]) == 1.0 for r in table if r["t"] == "0")
    summary = _table(tmp_path / "summary.csv")
    assert sorted(int(r["rank"]) for r in summary) == list(range(1, len(se.METHODS) + 1))
    assert {r["method"] for r in summary} == set(se.METHODS)
    runs = _table(tmp_path / "irl_runs.csv")
    assert len(runs) == 2 * TINY["learning_runs"]
    # every IRL iteration of every run, the policy-step check and the paired comparison
    its = _table(tmp_path / "irl_iterations.csv")
    assert len(its) == sum(int(r["iterations"]) for r in runs)
    for r in its:
        assert len(r["weights"].split()) == (25 if name == "swarm-ising" else 36)
        assert len(r["scores_earlier"].split()) == int(r["iteration"])
    steps = _table(tmp_path / "irl_policy_step.csv")
    assert [r["method"] for r in steps] == list(sl.ESTIMATORS)
    paired = _table(tmp_path / "irl_paired.csv")
    assert [(r["method"], r["returned"]) for r in paired] == [
        (m, k) for m in sl.ESTIMATORS for k in sl.RETURNED
    ]
    for r in paired:
        lo, mean, hi = (
            float(r[c]) for c in ("improvement_lo", "improvement_mean", "improvement_hi")
        )
        assert lo <= mean <= hi and int(r["runs"]) == TINY["learning_runs"]
    # the reward posterior: one row per learning run and observation, diagnostics per run
    num_obs = 25 if name == "swarm-ising" else 36
    post = _table(tmp_path / "posterior.csv")
    assert len(post) == TINY["learning_runs"] * num_obs
    for r in post:
        assert float(r["normalised_q05"]) <= float(r["normalised_mean"])
        assert float(r["normalised_mean"]) <= float(r["normalised_q95"])
        assert math.isfinite(float(r["r_hat"])) and float(r["ess_bulk"]) > 0
    post_runs = _table(tmp_path / "posterior_runs.csv")
    assert len(post_runs) == TINY["learning_runs"]
    for r in post_runs:
        assert int(r["num_draws"]) == TINY["posterior_chains"] * TINY["posterior_samples"]
        assert 0 <= float(r["max_margin_inside_90"]) <= 1
        assert math.isfinite(float(r["r_hat_max"])) and int(r["divergences"]) >= 0
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 5 and (tmp_path / "figure.png").exists()
    assert "Measured ranking" in html and "R-hat" in html
    ranking = sw.SYSTEMS[name.removeprefix("swarm-")].ranking
    assert (escape(f"The paper's: {ranking}.") if ranking else "No published ranking") in html
    assert not list(tmp_path.glob(".*.tmp*"))  # atomic writes leave no temporaries


def test_posterior_predictive_of_an_expert_swarm_beats_random():
    """The posterior of a majority-vote swarm's actions predicts a swarm that orders itself.

    Two learning runs' demonstrations on the 10 × 10 Ising grid of the test above (same sizes,
    so its compiled programs are reused), four predictive draws each, one rollout per draw,
    against eight rollouts of the random policy: every predictive E_T / E_0 must lie below
    every random one.  Were the predictive no better than random (exchangeable rollouts), that
    would happen with probability 1 / C(16, 8) = 7.8e-5 (a rank test, U = 0).  Measured over
    12 seeds: predictive maxima 0.12 … 0.64, random minima 0.91 … 0.97.  Fitted to the demo's
    actions shuffled among its observations (checked by hand), the predictive ends at 0.2 … 1.07
    and the test fails (6 of 6 seeds).  (Negating the drawn rewards is *not* a broken model
    here: synchronous anti-majority is majority followed by a global spin flip, which leaves
    the energy unchanged.)"""
    system = sw.ising_system(ISING_SIDE)
    expert = sw.ising_expert(system)
    cfg = _settings("ising", **{**TINY, "side": ISING_SIDE, "posterior_draws": 4})
    times = se.record_times(cfg["record_times"], cfg["num_steps"])
    # raw uint32 keys, as the experiment's (``seed_key``): typed keys (``jax.random.key``) give
    # the same random bits but other argument types, so every program would compile again
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    learned = [
        {"demo": sw.simulate(k, system, expert, cfg["demo_steps"], keep="observations")}
        for k in keys[:2]
    ]
    post = sp.reward_posterior(
        keys[2], system, expert, learned, cfg, lambda s: None, times=times, discount=se.DISCOUNT
    )
    assert post["curves"].shape == (2 * 4, cfg["num_steps"] + 1)
    random_end = [
        se._metric_curves(k, system, sw.random_policy(system), cfg)[0, -1]
        for k in jax.random.split(keys[3], 8)
    ]
    assert post["curves"][:, -1].max() < min(random_end)


def test_record_times_are_the_full_settings_grids():
    vicsek = se.record_times(_settings("vicsek", True)["record_times"], 500)
    np.testing.assert_array_equal(vicsek, np.arange(0, 501, 10))
    ising = se.record_times(_settings("ising", True)["record_times"], 1000)
    assert len(ising) == 61 and ising[0] == 0 and ising[-1] == 1000
    assert np.all(np.diff(ising) > 0) and ising.dtype.kind == "i"
    np.testing.assert_array_equal(ising[:15], np.arange(15))  # the first steps all kept
    ratio = np.diff(np.log(ising[40:]))  # evenly in log t where rounding is negligible
    assert ratio.max() < 1.1 * ratio.min()
    assert se.record_times("every 7", 20).tolist() == [0, 7, 14, 20]  # T always recorded
    np.testing.assert_array_equal(se.record_times("log 50", 30), np.arange(31))
    np.testing.assert_array_equal(se.record_times("all", 12), np.arange(13))
    for quick in sw.SYSTEMS:
        cfg = _settings(quick)
        assert (cfg["record_times"], cfg["cell_dtype"]) == ("all", "float64")
    for bad in ("every 0", "log", "every -5", "sometimes", "log 2.5"):
        with pytest.raises(ValueError, match="record_times"):
            _settings("ising", True, record_times=bad)
    with pytest.raises(ValueError, match="cell_dtype"):
        _settings("vicsek", True, cell_dtype="int8")


def test_settings_text_is_the_committed_cells():
    """The settings of the quick runs, in order, as the committed cells name them (their
    file names hash this text: a change would orphan every committed cell)."""
    vicsek = _settings("vicsek")
    assert list(vicsek) == [
        "num_agents", "num_steps", "demo_steps", "irl_iterations", "q_iterations",
        "q_learning_rate", "q_episode_length", "warm_start", "mu_rollouts", "learning_runs",
        "rollouts", "neighbours", "record_times", "psi_steps", "psi_runs", "posterior_chains",
        "posterior_warmup", "posterior_samples", "posterior_draws", "posterior_policy",
        "cell_dtype", "simulator",
    ]  # fmt: skip
    assert vicsek["simulator"] == sw.VICSEK_SIMULATOR == 2
    assert list(_settings("ising"))[:12] == [
        "side", "num_steps", "demo_steps", "irl_iterations", "q_iterations", "q_learning_rate",
        "q_episode_length", "warm_start", "mu_rollouts", "learning_runs", "rollouts",
        "record_times",
    ]  # fmt: skip
    # a system whose entry names no learning settings runs the paper's one-shot loop
    topo = _settings("topological")
    assert {k: topo[k] for k in se.LEARNING_DEFAULTS} == se.LEARNING_DEFAULTS
    assert "simulator" not in _settings("ising")
    with pytest.raises(ValueError, match="unknown setting"):
        _settings("vicsek", simulator=1)


def test_a_recorded_step_has_the_statistics_of_the_every_step_curves():
    """Statistics at a recorded step are bit for bit those of the same step of the every-step
    curves (the quick outputs stay as committed; fails if the recorded columns are kept
    Fortran-ordered, whose mean over axis 0 rounds differently)."""
    m = np.random.default_rng(0).uniform(size=(40, 501))
    for spec in ("all", "every 5"):
        times = se.record_times(spec, 500)
        rec = se._recorded(m, {"record_times": spec, "num_steps": 500})
        np.testing.assert_array_equal(rec.mean(0), m.mean(0)[times], strict=True)
        np.testing.assert_array_equal(
            np.quantile(rec, [0.1, 0.9], axis=0), np.quantile(m, [0.1, 0.9], axis=0)[:, times]
        )


def test_the_end_of_the_runs_is_the_last_100_steps_on_any_grid():
    """summary.csv's "end" averages the recorded steps with T − 100 < t ≤ T: on curves equal
    to t, (401 + … + 500) / 100 every step recorded and (405 + … + 500) / 20 every 5th (the
    last 100 *columns* of the 5-step grid would give 252.5); Ising's tail of 1 is t = T."""
    for spec, end in (("all", 450.5), ("every 5", 452.5)):
        times = se.record_times(spec, 500)
        curves = {"a": np.tile(times.astype(float), (3, 1)), "b": np.zeros((3, len(times)))}
        (top, _) = se._summary(curves, higher_is_better=True, tail=100, times=times)
        assert top["method"] == "a" and top["metric_end_mean"] == end
    times = se.record_times("log 60", 1000)
    (row,) = se._summary({"a": np.tile(times.astype(float), (2, 1))}, False, 1, times)
    assert row["metric_end_mean"] == 1000.0


def test_learning_keys_are_the_typed_key_stream_and_tell_large_seeds_apart():
    """The keys of learning run r come from ``seed_key(seed)``: below 2**32 the stream of
    ``jax.random.key(seed)`` (that the committed quick runs used) bit for bit, and seeds that
    agree in their low 32 bits get different keys."""
    for seed, run in ((0, 0), (7, 3), (2**32 - 1, 1)):
        key = jax.random.key(seed)
        for _ in range(run + 1):
            key, k_learn, k_eval = jax.random.split(key, 3)
        got = se._learn_keys(seed, run)
        for a, b in zip(got, (k_learn, k_eval), strict=True):
            np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(b))
    low, high = se._learn_keys(5, 0)[0], se._learn_keys(5 + 2**32, 0)[0]
    assert not np.array_equal(jax.random.key_data(low), jax.random.key_data(high))


def test_paired_comparison_by_hand():
    """irl_paired.csv's improvement: the per-run mean of (returned − iteration 0), signed so
    that > 0 is better, with a t interval over runs (by hand: runs improving by 1, 2, 3 give
    2 ± t_{0.975, 2} · 1 / √3)."""
    from scipy import stats

    def record(it0, best, last, mixture):
        ends = {"it0": np.array([it0]), "best": np.array([best]), "last": np.array([last]),
                "mixture": np.array([mixture])}  # fmt: skip
        return {"iterations": {est: {"ends": ends} for est in sl.ESTIMATORS}}

    learned = [
        record(0.0, 1.0, 0.0, -1.0),
        record(0.0, 2.0, 0.0, -2.0),
        record(0.0, 3.0, 0.0, -3.0),
    ]
    rows = {(r["method"], r["returned"]): r for r in sl.paired_rows(learned, True)}
    best = rows["irl_swarm", "best"]
    half = stats.t.ppf(0.975, 2) / np.sqrt(3)
    assert best["improvement_mean"] == pytest.approx(2.0)
    assert best["improvement_hi"] - best["improvement_mean"] == pytest.approx(half)
    assert (best["runs_improved"], best["runs_worse"]) == (3, 0)
    assert rows["irl_single", "last"]["runs_improved"] == 0
    lower = {(r["method"], r["returned"]): r for r in sl.paired_rows(learned, False)}
    assert lower["irl_swarm", "mixture"]["improvement_mean"] == pytest.approx(2.0)


def test_normalised_reward_removes_shift_and_scale():
    w = np.array([[1.0, 2.0, 4.0], [3.0, 3.0, 3.0]])
    n = sp.normalised_reward(w)
    np.testing.assert_allclose(n[0], sp.normalised_reward(5.0 * w[0] - 7.0))
    np.testing.assert_allclose([n[0].sum(), np.linalg.norm(n[0])], [0.0, 1.0], atol=1e-12)
    np.testing.assert_array_equal(n[1], 0.0)  # a constant reward says nothing


def test_unknown_setting_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="unknown setting"):
        se.reproduce_swarm_vicsek(tmp_path, num_agent=10)
    with pytest.raises(ValueError, match="posterior_policy"):
        se.reproduce_swarm_vicsek(tmp_path, posterior_policy="greedy")


class _Stop(Exception):
    pass


def _stop_after(message):
    """A log that raises once ``message`` was logged: the run stops right after that cell."""

    def log(line):
        if line.startswith(message):
            raise _Stop(line)

    return log


@pytest.mark.parametrize("cell_format", [{}, COMPACT], ids=["quick", "compact"])
def test_a_stopped_run_resumes_to_the_straight_runs_results(tmp_path, cell_format):
    """Stopped after its first learning run, then after its first posterior, and resumed, a
    run keeps the finished cells and ends with exactly the results of a straight run, in the
    quick cell format and in the full one (a time grid, float32 curves).

    Toy sizes of the test above (its compiled programs are reused).  Fails if the cells are
    not kept (the resumed run logs no "kept") or if a cell's keys depended on the cells run
    before it in the process (checked by hand: keys from a running counter instead of
    :func:`se._learn_keys` change the resumed curves)."""
    system = sw.ising_system(ISING_SIDE)
    expert = sw.ising_expert(system)
    cfg = _settings("ising", **TINY, side=ISING_SIDE, **cell_format)
    times = se.record_times(cfg["record_times"], cfg["num_steps"])

    def run(out, log):
        cells = se._Cells(out, "swarm-ising", cfg, 3)
        curves, runs, learned = se._run(system, expert, cfg, 3, log, cells)
        key = jax.random.fold_in(seed_key(3), 1)
        post = sp.reward_posterior(
            key, system, expert, learned, cfg, log, times=times, discount=se.DISCOUNT,
            cells=cells,
        )  # fmt: skip
        curves["bayesian_posterior"] = post["curves"]
        rows = [row for m in se.METHODS for row in se._quantile_rows(m, curves[m], times)]
        return rows, runs, sp.posterior_tables(post, learned, cfg)

    straight = run(tmp_path / "straight", lambda s: None)
    out = tmp_path / "resumed"
    for stop in ("learning run 1/", "reward posterior 1/"):
        with pytest.raises(_Stop):
            run(out, _stop_after(stop))
    lines = []
    resumed = run(out, lines.append)
    kept = [line for line in lines if "kept from cells.csv" in line]
    assert kept == ["learning run 1/2: kept from cells.csv", "learning run 2/2: kept from "
                    "cells.csv", "reward posterior 1/2: kept from cells.csv"]  # fmt: skip
    assert repr(resumed) == repr(straight)  # every float bit for bit (NaN included)
    assert sorted({r["t"] for r in resumed[0]}) == times.tolist()
    cells = _table(out / "cells.csv")
    assert [(r["part"], r["run"]) for r in cells] == [
        ("learn", "0"),
        ("learn", "1"),
        ("posterior", "0"),
        ("posterior", "1"),
    ]
    files = sorted((out / "cells").glob("*.npz"))
    assert len(files) == 4
    for path in files:  # the curves in the cell's precision; no posterior draws kept
        with np.load(path) as f:
            assert "draws" not in f.files
            dtypes = {f[k].dtype for k in f.files if k.startswith("curves")}
        assert dtypes == {np.dtype(cfg["cell_dtype"])}
