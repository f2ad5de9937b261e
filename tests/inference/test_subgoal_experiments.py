"""Part II proof of concept (subgoal grid world) end to end at toy size, and its ``bnirl``
rows.

(The Part II experiments are split over ``test_subgoal_experiments*.py``, one file per
experiment family, so that ``make test``'s ``--dist loadfile`` can spread them over its
workers: together they are the suite's longest file.)
"""

import jax
import numpy as np
from subgoal_experiment_helpers import COLUMNS, TOY, read_table

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.workflows.experiments import common
from behaviorzoo.inference.workflows.experiments import subgoal_gridworld as sgw


def test_subgoal_gridworld_smoke(tmp_path):
    rows = sgw.reproduce_subgoal_gridworld(
        tmp_path, sampling=TOY, num_demonstrations=3, log=lambda s: None
    )
    assert {r["method"] for r in rows} == {"bnirl", "ddbnirl_s"}
    assert list(read_table(tmp_path / "results.csv")[0]) == COLUMNS
    lik = {
        r["likelihood"]: float(r["p_true_subgoal"]) for r in read_table(tmp_path / "likelihood.csv")
    }
    # §10.1: BNIRL's likelihood pulls the subgoal onto the wall, the normalised one does not.
    assert lik["normalized"] > 0.5 > lik["bnirl"]
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 6 and (tmp_path / "figure.png").exists()


def test_the_bnirl_row_is_michini_and_hows_original():
    """The experiments' ``bnirl`` row fits BNIRL's own likelihood ``exp(α Q*)`` with the visited
    states as the only candidate subgoals; ``bnirl_normalized`` (the ablation) uses the
    normalised likelihood over all states."""
    import json

    from behaviorzoo.datasets import sample_trajectories

    task = tasks.subgoal_gridworld()
    # the data and the bnirl fit of test_subgoal_gridworld_smoke above (seed 0, 3 demonstrations
    # of 12 steps): with fit's process cache its compiled sampler is read back, not compiled
    k_data, k_fit, _ = jax.random.split(seed_key(0), 3)
    demos = sample_trajectories(k_data, task.mdp, task.expert, 3, 12)
    visited = np.unique(np.asarray(demos.states)[np.asarray(demos.mask)])
    found = {}
    for method in ("bnirl", "bnirl_normalized"):
        idata = common.fit_method(method, jax.random.fold_in(k_fit, 0), demos, task.mdp, TOY)
        spec = json.loads(idata.posterior.attrs["prior_spec"])
        found[method] = (spec["likelihood"], np.unique(idata.assignments["subgoal"].values))
    assert found["bnirl"][0] == "bnirl" and np.isin(found["bnirl"][1], visited).all()
    assert found["bnirl_normalized"][0] == "normalized"
    assert not np.isin(found["bnirl_normalized"][1], visited).all()
