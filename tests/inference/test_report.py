"""The one HTML writer of every report, the settings header and the ground truth of bundled
datasets (on hand-made InferenceData-like objects: no fit needed)."""

import json
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from behaviorzoo.datasets import load_dataset  # noqa: E402
from behaviorzoo.datasets import subgoal_tasks as tasks  # noqa: E402
from behaviorzoo.inference.workflows import plots, report  # noqa: E402
from behaviorzoo.inference.workflows.results import write_results  # noqa: E402


def fake_idata(name, *, attrs=None, coords=True):
    ds = load_dataset(name)
    states = np.asarray(ds.demos.states)
    observed = {"states": (("trajectory", "time"), states),
                "mask": (("trajectory", "time"), np.asarray(ds.demos.mask))}  # fmt: skip
    if ds.demos.actions is not None:
        observed["actions"] = (("trajectory", "time"), np.asarray(ds.demos.actions))
    constant = {"num_states": ((), ds.mdp.num_states), "num_actions": ((), ds.mdp.num_actions)}
    if coords:
        constant["coords"] = (("state", "coord"), np.asarray(ds.mdp.coords))
    posterior = xr.Dataset({"log_joint": (("chain", "draw"), np.zeros((2, 3)))}, attrs=attrs or {})
    return SimpleNamespace(
        posterior=posterior,
        observed_data=xr.Dataset(observed),
        constant_data=xr.Dataset(constant),
        groups=lambda: ["posterior", "observed_data", "constant_data"],
    )


def test_ground_truth_of_a_bundled_dataset_is_recognised():
    truth = report.dataset_truth(fake_idata("subgoal-grid"))
    task = tasks.subgoal_gridworld()
    assert truth["name"] == "subgoal-grid"
    np.testing.assert_array_equal(truth["true_subgoals"], task.goals)
    np.testing.assert_array_equal(truth["true_partition"], task.assignment)
    np.testing.assert_allclose(truth["expert_policy"], task.expert)
    loop = report.dataset_truth(fake_idata("subgoal-loop"), "subgoal-loop")
    assert "expert_policy" not in loop and len(loop["true_subgoals"]) == 2
    # other data, or another MDP: nothing is overlaid
    other = fake_idata("subgoal-grid")
    changed = other.observed_data["states"].values.copy()
    changed[0, 0] += 1
    other.observed_data["states"] = (("trajectory", "time"), changed)
    assert report.dataset_truth(other) == {}
    assert set(report.dataset_truth(fake_idata("subgoal-grid", coords=False))) == {"name"}
    assert report.dataset_truth(fake_idata("subgoal-grid"), "my_file.csv") == {}


def test_settings_header_shows_every_model_argument_and_the_prior():
    attrs = {
        "model": "ddcrp_model", "kernel": "CollapsedGibbs", "blocks": "links (ddCRP), actions",
        "seed": 7, "num_warmup": 20, "thinning": 1, "model_kwargs": "{}",
        "model_arguments": json.dumps({"decay": "WindowDecay(width=1)", "alpha": "Gamma(2, 1)"}),
        "prior_spec": json.dumps({"prior": "DistanceDependentCRP", "class": "x",
                                  "num_customers": 3, "num_slots": 3, "self_weight": None}),
    }  # fmt: skip
    settings = report.run_settings(fake_idata("circular-grid", attrs=attrs), "circular-grid")
    assert settings["model arguments"] == "decay=WindowDecay(width=1), alpha=Gamma(2, 1)"
    assert settings["prior"] == "DistanceDependentCRP(self_weight=sampled)"
    assert settings["seed"] == "7" and settings["data"] == "circular-grid"
    assert settings["chains × draws"] == "2 × 3" and settings["states × actions"] == "441 × 8"
    attrs.pop("model_arguments")
    attrs["model_kwargs"] = "{'alpha': 0.5}"
    assert report.run_settings(fake_idata("circular-grid", attrs=attrs))["model arguments"] == (
        "{'alpha': 0.5}"
    )


def test_tables_have_human_headers_mean_se_and_scroll():
    rows = [{"method": "ddcrp", "num_trajectories": 10, "emd_mean": 0.25, "emd_se": 0.0125,
             "uniformity_pvalue": 0.5}]  # fmt: skip
    text = report.table_html(rows)
    assert text.startswith("<div class='scroll'><table>")
    assert "<th>number of trajectories</th>" in text and "<th>EMD (mean ± s.e.)</th>" in text
    assert "<td>0.25 ± 0.0125</td>" in text and "emd_se" not in text
    assert "<th>uniformity p-value</th>" in text
    assert ".scroll { overflow-x: auto" in report.CSS


def test_experiment_reports_use_the_one_page_writer(tmp_path):
    ax = plots.plot_density(np.full(16, 1 / (2 * np.pi)))
    gif = plots.animate_density(np.full((2, 16), 1 / (2 * np.pi)), tmp_path / "a.gif")
    write_results(
        tmp_path / "out", title="toy", full=False, table=[{"x_mean": 1.0, "x_se": 0.1}],
        csvs={"results.csv": [{"x_mean": 1.0, "x_se": 0.1}]}, sections=[("density", ax)],
        settings={"seed": 3}, animations=[("moving", gif)],
    )  # fmt: skip
    page = (tmp_path / "out" / "report.html").read_text()
    cli_page = report.html_page("cli", ["<p>x</p>"], settings={"seed": 1})
    style = page[page.index("<style>") : page.index("</style>")]
    assert style == cli_page[cli_page.index("<style>") : cli_page.index("</style>")]
    assert "<th>setting</th><td>quick</td>" in page and "<th>seed</th><td>3</td>" in page
    assert "data:image/gif;base64," in page and "data:image/png;base64," in page
    assert (tmp_path / "out" / "figure.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "out" / "results.csv").read_text().startswith("x_mean,x_se")
