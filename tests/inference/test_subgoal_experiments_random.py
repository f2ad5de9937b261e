"""Part II random-MDP experiment end to end at toy size: the smoke run, a stopped and
resumed run, and the Bayesian IRL (NUTS) row.

(The Part II experiments are split over ``test_subgoal_experiments*.py``, one file per
experiment family, so that ``make test``'s ``--dist loadfile`` can spread them over its
workers: together they are the suite's longest file.)
"""

import jax
import numpy as np
import pytest
from subgoal_experiment_helpers import COLUMNS, TOY, read_table

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.keys import seed_key, seed_of
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.workflows.experiments import subgoal_random_mdp as srm

#: NUTS (the ``bayesian_irl`` rows): two chains, so that R-hat compares chains.
NUTS_TOY = {"num_samples": 40, "num_warmup": 40, "num_chains": 2}
NUTS_COLUMNS = {"seed", "w_rhat_max", "w_ess_bulk_min", "log_joint_rhat", "num_divergences"}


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
    assert list(read_table(tmp_path / "results.csv")[0]) == COLUMNS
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
    (nuts,) = read_table(tmp_path / "nuts_diagnostics.csv")
    assert NUTS_COLUMNS <= set(nuts) and int(nuts["num_weights"]) == 20
    assert int(nuts["num_chains"]) == 2 and int(nuts["num_draws"]) == 40
    # Converged enough at this size (measured max R-hat 1.09-1.16 over the 20 weights).
    assert 0.9 < float(nuts["w_rhat_max"]) < 1.5 and float(nuts["w_ess_bulk_min"]) > 5
    # The fit key is the one the full method list gives bayesian_irl (its place in
    # RANDOM_METHODS), so rows of separate runs share data and seeds.
    _, k_fit = jax.random.split(jax.random.fold_in(jax.random.fold_in(root, 10), 0))
    index = srm.RANDOM_METHODS.index("bayesian_irl")
    assert int(nuts["seed"]) == seed_of(jax.random.fold_in(k_fit, index))
