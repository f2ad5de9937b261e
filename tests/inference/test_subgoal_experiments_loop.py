"""Part II time-varying experiments (loop and robot) end to end at toy size, and the
segmentation score.

(The Part II experiments are split over ``test_subgoal_experiments*.py``, one file per
experiment family, so that ``make test``'s ``--dist loadfile`` can spread them over its
workers: together they are the suite's longest file.)
"""

import jax
import numpy as np
import pytest
from subgoal_experiment_helpers import COLUMNS, TOY, read_table

from behaviorzoo.datasets import subgoal_tasks as tasks
from behaviorzoo.inference.workflows.experiments import subgoal_time_varying as stv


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
    table = read_table(tmp_path / "loop" / "results.csv")
    assert list(table[0]) == COLUMNS
    assert {r["method"] for r in table} == set(methods)
    assert all(0.0 <= r["error_all"] <= 1.0 for r in rows)
    seg = read_table(tmp_path / "loop" / "segmentation.csv")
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
        import arviz as az

        return az.from_dict(
            constant_data={"step_time": np.zeros(1)},
            sample_stats={"log_joint": np.zeros(z.shape[:2])},
            posterior={"partition": z},
        )

    good = stv._segmentation(fake(perfect), demos, intent, task.mdp)
    assert good["ari_within_mean"] == pytest.approx(1.0) and good["ari_mean"] < 0.5
    bad = stv._segmentation(fake(noise), demos, intent, task.mdp)
    assert abs(bad["ari_within_mean"]) < 0.1 and abs(bad["ari_mean"]) < 0.1
