"""Part II experiments and active learning, end to end at toy size."""

import csv

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.keys import seed_key, seed_of
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.workflows.experiments import common
from behaviorzoo.inference.workflows.experiments import subgoal_active as sa
from behaviorzoo.inference.workflows.experiments import subgoal_gridworld as sgw
from behaviorzoo.inference.workflows.experiments import subgoal_random_mdp as srm
from behaviorzoo.inference.workflows.experiments import subgoal_time_varying as stv

TOY = {"num_samples": 20, "num_warmup": 5, "num_chains": 1}
#: NUTS (the ``bayesian_irl`` rows): two chains, so that R-hat compares chains.
NUTS_TOY = {"num_samples": 40, "num_warmup": 40, "num_chains": 2}
NUTS_COLUMNS = {"seed", "w_rhat_max", "w_ess_bulk_min", "log_joint_rhat", "num_divergences"}
COLUMNS = [
    "method",
    "num_demonstrations",
    "error_all",
    "error_unvisited",
    "error_all_se",
    "error_unvisited_se",
    "num_repetitions",
]


def _table(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_subgoal_gridworld_smoke(tmp_path):
    rows = sgw.reproduce_subgoal_gridworld(
        tmp_path, sampling=TOY, num_demonstrations=3, log=lambda s: None
    )
    assert {r["method"] for r in rows} == {"bnirl", "ddbnirl_s"}
    assert list(_table(tmp_path / "results.csv")[0]) == COLUMNS
    lik = {r["likelihood"]: float(r["p_true_subgoal"]) for r in _table(tmp_path / "likelihood.csv")}
    # §10.1: BNIRL's likelihood pulls the subgoal onto the wall, the normalised one does not.
    assert lik["normalized"] > 0.5 > lik["bnirl"]
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 6 and (tmp_path / "figure.png").exists()


def test_subgoal_loop_and_robot_smoke(tmp_path):
    methods = ("ddbnirl_t", "maxent_irl")
    rows = stv.reproduce_subgoal_loop(
        tmp_path / "loop",
        methods=methods,
        sizes=(2,),
        repetitions=1,
        sampling=TOY,
        log=lambda s: None,
    )
    table = _table(tmp_path / "loop" / "results.csv")
    assert list(table[0]) == COLUMNS
    assert {r["method"] for r in table} == set(methods)
    assert all(0.0 <= r["error_all"] <= 1.0 for r in rows)
    seg = _table(tmp_path / "loop" / "segmentation.csv")
    assert seg[0]["method"] == "ddbnirl_t" and -1.0 <= float(seg[0]["ari_mean"]) <= 1.0
    assert not (tmp_path / "loop" / "nuts_diagnostics.csv").exists()  # no NUTS fit
    stv.reproduce_subgoal_robot(
        tmp_path / "robot",
        methods=("ddbnirl_t",),
        sizes=(1,),
        sampling=TOY,
        log=lambda s: None,
    )
    assert "SYNTHETIC" in (tmp_path / "robot" / "report.html").read_text()


def test_segmentation_scores_each_demonstration_apart():
    """ddBNIRL-T tables never span demonstrations, so a perfect segmentation of each one
    scores 1 within demonstrations but far less pooled; random labels score about 0 both
    ways.  Fails if ``ari_within_mean`` pools the steps or mixes up the demonstrations."""
    from types import SimpleNamespace

    from behaviorzoo.models import subgoal as sg

    task = tasks.loop_task()
    demos, intent = tasks.sample_intention_trajectories(jax.random.key(3), task, 4, 20)
    steps = sg.observed_steps(demos, task.mdp)
    true = np.asarray(intent)[steps.trajectory, steps.time]
    assert all(len(set(true[steps.trajectory == k])) > 1 for k in range(4))
    rng = np.random.default_rng(0)
    perfect = true + 2 * steps.trajectory  # own tables per demonstration, no sharing
    noise = rng.integers(0, 6, size=(30, true.size))

    def fake(z):
        z = np.asarray(z).reshape((1, -1, true.size))
        return SimpleNamespace(
            constant_data={"step_time": None},
            sample_stats={"log_joint": SimpleNamespace(values=np.zeros(z.shape[:2]))},
            posterior={"partition": SimpleNamespace(values=z)},
        )

    good = stv._segmentation(fake(perfect), demos, intent, task.mdp)
    assert good["ari_within_mean"] == pytest.approx(1.0) and good["ari_mean"] < 0.5
    bad = stv._segmentation(fake(noise), demos, intent, task.mdp)
    assert abs(bad["ari_within_mean"]) < 0.1 and abs(bad["ari_mean"]) < 0.1


def test_subgoal_random_mdp_smoke(tmp_path):
    methods = ("ddbnirl_s_bnirl_likelihood", "maxent_irl")
    rows = srm.reproduce_subgoal_random_mdp(
        tmp_path,
        methods=methods,
        sizes=(2,),
        repetitions=1,
        sampling=TOY,
        num_states=20,
        log=lambda s: None,
    )
    assert {r["method"] for r in rows} == set(methods)
    assert list(_table(tmp_path / "results.csv")[0]) == COLUMNS
    with pytest.raises(ValueError, match="methods: unknown"):
        srm.reproduce_subgoal_random_mdp(tmp_path, methods=("nope",))


class _Stop(Exception):
    """Stands for the run being killed."""


def _stop_after(count, lines):
    """A ``log`` that records its lines and stops the run after ``count`` computed cells
    (``put`` writes a cell before its line is logged, as a kill right after it would)."""

    def log(line):
        lines.append(line)
        if sum("kept" not in x for x in lines) >= count:
            raise _Stop

    return log


def test_random_mdp_resumed_run_equals_a_straight_run(tmp_path):
    """Two methods (ddBNIRL-S with BNIRL's likelihood by MCMC, MaxEnt IRL) × 2 random MDPs
    of 20 states (the smoke test's settings: its compiled sampler is reused).  The run is
    stopped after its second cell and run again: it keeps those two and computes the other
    two (ddBNIRL-S first) with the keys a straight run gives them, so results.csv is
    byte-identical.  Fit seeds drawn from a running counter (instead of the cell's own key)
    fail this, and so does a rerun that ignores cells.csv (the "kept" lines)."""
    kw = dict(
        methods=("ddbnirl_s_bnirl_likelihood", "maxent_irl"),
        sizes=(2,),
        repetitions=2,
        sampling=TOY,
        num_states=20,
    )
    srm.reproduce_subgoal_random_mdp(tmp_path / "straight", log=lambda s: None, **kw)
    lines = []
    with pytest.raises(_Stop):
        srm.reproduce_subgoal_random_mdp(tmp_path / "resumed", log=_stop_after(2, lines), **kw)
    assert not (tmp_path / "resumed" / "results.csv").exists()
    lines.clear()
    srm.reproduce_subgoal_random_mdp(tmp_path / "resumed", log=lines.append, **kw)
    kept = [x for x in lines if "kept from cells.csv" in x]
    assert len(kept) == 2 and len(lines) == 4
    assert kept[-1].startswith("  mdp=0 n=  2 maxent_irl")
    straight = (tmp_path / "straight" / "results.csv").read_bytes()
    assert (tmp_path / "resumed" / "results.csv").read_bytes() == straight
    # A second rerun computes nothing and rewrites the same table.
    lines.clear()
    srm.reproduce_subgoal_random_mdp(tmp_path / "resumed", log=lines.append, **kw)
    assert len(lines) == 4 and all("kept" in x for x in lines)
    assert (tmp_path / "resumed" / "results.csv").read_bytes() == straight
    # Other settings (here the sampler's) never read these cells.
    lines.clear()
    srm.reproduce_subgoal_random_mdp(
        tmp_path / "resumed",
        log=lines.append,
        **{**kw, "methods": ("maxent_irl",), "sampling": {**TOY, "num_samples": 21}},
    )
    assert not any("kept" in x for x in lines)


def test_bayesian_irl_row_beats_the_uniform_policy_on_a_random_mdp(tmp_path):
    """Bayesian IRL by NUTS (one-hot state features) on a 20-state random MDP from 10
    demonstrations of 10 steps: its posterior predictive policy is much closer to the expert
    than the uniform policy, its fit key does not depend on the other methods run, and
    ``nuts_diagnostics.csv`` reports R-hat and ESS of the weights.

    Bound: on seeds 0, 1, 2 the error was 0.36 / 0.44 / 0.34 against the uniform policy's
    0.60 / 0.63 / 0.60 (MaxEnt IRL 0.23 / 0.32 / 0.25).  Broken versions fail the bound: the
    predicted policy's action axis reversed gave 0.69, a fit that sees only the first step
    of the data (the prior's predictive, nearly) 0.59."""
    rows = srm.reproduce_subgoal_random_mdp(
        tmp_path,
        methods=("bayesian_irl",),
        sizes=(10,),
        repetitions=1,
        nuts_sampling=NUTS_TOY,
        num_states=20,
        log=lambda s: None,
    )
    (row,) = rows
    root = seed_key(0)
    task = tasks.random_subgoal_task(jax.random.fold_in(root, 10_000), 20)  # the MDP of rep 0
    uniform = policy_error(np.full((20, 4), 0.25), task.expert)
    assert np.isfinite(row["error_all"]) and row["error_all"] < uniform - 0.1
    (nuts,) = _table(tmp_path / "nuts_diagnostics.csv")
    assert NUTS_COLUMNS <= set(nuts) and int(nuts["num_weights"]) == 20
    assert int(nuts["num_chains"]) == 2 and int(nuts["num_draws"]) == 40
    # Converged enough at this size (measured max R-hat 1.09-1.16 over the 20 weights).
    assert 0.9 < float(nuts["w_rhat_max"]) < 1.5 and float(nuts["w_ess_bulk_min"]) > 5
    # The fit key is the one the full method list gives bayesian_irl (its place in
    # RANDOM_METHODS), so rows of separate runs share data and seeds.
    _, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(root, 10), 0))
    index = srm.RANDOM_METHODS.index("bayesian_irl")
    assert int(nuts["seed"]) == seed_of(jax.random.fold_in(k_fit, index))


def test_subgoal_active_pairs_strategies_and_resumes_from_its_cells(tmp_path):
    """The active-learning experiment: paired strategies (identical curves before any
    query), paired-difference intervals in results.csv, and a rerun that keeps the cells it
    finds and recomputes a missing one to the same numbers."""
    kw = dict(
        environments=("local",),
        num_queries=1,
        repetitions=2,
        answer_lengths=(3,),
        initial_length=3,
        sampling=TOY,
        num_states=15,
        # Data sizes 3 and 6 steps on 15 states, as in tests/inference/test_active.py: with
        # fit's process cache neither compiles again when that module ran first.
    )
    lines = []
    rows = sa.reproduce_subgoal_active(tmp_path / "run", log=lines.append, **kw)
    assert len(lines) == 6 and not any("kept" in line for line in lines)
    table = _table(tmp_path / "run" / "results.csv")
    assert {"diff_vs_random_all_ci_low", "diff_vs_random_unvisited_ci_high"} <= set(table[0])
    for r in rows:
        if r["strategy"] != "random":
            if r["num_queries"] == 0:  # the same MDP, start demonstration and fit seed
                assert r["diff_vs_random_all"] == 0.0 == r["diff_vs_random_unvisited"]
            else:
                lo, m, hi = (r[f"diff_vs_random_all{k}"] for k in ("_ci_low", "", "_ci_high"))
                assert lo <= m <= hi
    paired = _table(tmp_path / "run" / "paired.csv")
    assert {p["comparison"] for p in paired} == {
        "entropy - random",
        "information - random",
        "entropy - information",
    }
    cells = _table(tmp_path / "run" / "cells.csv")
    assert len(cells) == 3 * 2 * 2  # strategies x repetitions x (before + after the query)
    # Resume: drop one cell; the rerun keeps five and recomputes that one identically.
    kept = [c for c in cells if not (c["strategy"] == "entropy" and c["mdp"] == "1")]
    with open(tmp_path / "run" / "cells.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(cells[0]))
        writer.writeheader()
        writer.writerows(kept)
    lines.clear()
    again = sa.reproduce_subgoal_active(tmp_path / "run", log=lines.append, **kw)
    assert sum("kept from cells.csv" in line for line in lines) == 5
    assert [line for line in lines if "kept" not in line][0].startswith("  local L=3 mdp=1 entropy")
    assert str(again) == str(rows)  # the same numbers (str: NaN == NaN)

    def values(rows):  # the cell tables without the wall times
        return sorted(tuple(v for k, v in r.items() if k != "seconds") for r in rows)

    assert values(_table(tmp_path / "run" / "cells.csv")) == values(cells)


def test_the_bnirl_row_is_michini_and_hows_original():
    """The experiments' ``bnirl`` row fits BNIRL's own likelihood ``exp(α Q*)`` with the visited
    states as the only candidate subgoals; ``bnirl_normalized`` (the ablation) uses the
    normalised likelihood over all states."""
    import json

    from behaviorzoo.datasets import sample_trajectories

    task = tasks.subgoal_gridworld()
    demos = sample_trajectories(jax.random.PRNGKey(0), task.mdp, task.expert, 3, 8)
    visited = np.unique(np.asarray(demos.states)[np.asarray(demos.mask)])
    found = {}
    for method in ("bnirl", "bnirl_normalized"):
        idata = common.fit_method(method, jax.random.PRNGKey(1), demos, task.mdp, TOY)
        spec = json.loads(idata.posterior.attrs["prior_spec"])
        found[method] = (spec["likelihood"], np.unique(idata.posterior["subgoal"].values))
    assert found["bnirl"][0] == "bnirl" and np.isin(found["bnirl"][1], visited).all()
    assert found["bnirl_normalized"][0] == "normalized"
    assert not np.isin(found["bnirl_normalized"][1], visited).all()
