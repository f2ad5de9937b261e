"""The command line, end to end (subprocess, default precision) and its error handling."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import (
    Trajectories,
    gridworld,
    sample_trajectories,
    save_mdp,
    save_trajectories,
)
from behaviorzoo.inference import load_posterior
from behaviorzoo.inference.workflows import cli

BIN = Path(sys.executable).with_name("behaviorzoo")


def run_cli(*args, cwd=None):
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)
    # numpyro hides its progress bar whenever CI or PYTEST_XDIST_WORKER is set; the end-to-end
    # test checks that the CLI asks for it, so run the command as a user's shell would.
    env.pop("CI", None)
    env.pop("PYTEST_XDIST_WORKER", None)
    return subprocess.run(
        [str(BIN), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )


def test_fit_and_report_end_to_end(tmp_path):
    out = tmp_path / "fit"
    res = run_cli(
        "fit",
        "static",
        "--data",
        "circular-grid",
        "--chains",
        "2",
        "--samples",
        "60",
        "--warmup",
        "20",
        "--seed",
        "0",
        "--out",
        str(out),
        "--set",
        "alpha=0.5",
    )
    assert res.returncode == 0, res.stderr
    assert (out / "posterior.nc").stat().st_size > 0
    html = (out / "report.html").read_text()
    assert "<table>" in html and "data:image/png;base64," in html
    assert "Running chain" in res.stderr or "sample:" in res.stderr  # the progress bar
    res = run_cli("report", str(out / "posterior.nc"), "--out", str(tmp_path / "rep"))
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "rep" / "report.html").exists()


def test_fit_user_files_in_process(tmp_path, capsys):
    mdp = gridworld(3, 3, actions=4, slip=0.1)
    demos = sample_trajectories(jax.random.PRNGKey(0), mdp, np.full((9, 4), 0.25), 4, 5)
    save_trajectories(tmp_path / "d.csv", demos.replace(actions=None))
    save_mdp(tmp_path / "m.npz", mdp)
    code = cli.main(
        [
            "fit",
            "static",
            "--data",
            str(tmp_path / "d.csv"),
            "--mdp",
            str(tmp_path / "m.npz"),
            "--chains",
            "1",
            "--samples",
            "30",
            "--warmup",
            "5",
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
        ]
    )
    assert code == 0
    names = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert names == ["posterior.nc", "report.html", "run.json"]
    code = cli.main(["list"])
    listing = capsys.readouterr().out
    assert code == 0 and "static" in listing and "circular-grid" in listing


def _bad_inputs(tmp_path):
    mdp = gridworld(2, 2)
    save_mdp(tmp_path / "m.npz", mdp)
    (tmp_path / "misspelled.csv").write_text("trajectory,time,state\n0,0,1\n0,1,2\n")
    save_trajectories(tmp_path / "range.npz", Trajectories(states=[[0, 7]]))
    save_trajectories(tmp_path / "cont.npz", Trajectories(states=np.zeros((1, 2, 2))))
    T = np.full((2, 1, 2), 0.4)
    np.savez(tmp_path / "badmdp.npz", transitions=T)
    save_trajectories(tmp_path / "ok.npz", Trajectories(states=[[0, 1]]))
    return [
        (
            ["--data", str(tmp_path / "misspelled.csv"), "--mdp", str(tmp_path / "m.npz")],
            "missing column(s) ['t']",
        ),
        (
            ["--data", str(tmp_path / "range.npz"), "--mdp", str(tmp_path / "m.npz")],
            "demos.states: expected indices in [0, 4), found 7",
        ),
        (
            ["--data", str(tmp_path / "cont.npz"), "--mdp", str(tmp_path / "m.npz")],
            "continuous-state",
        ),
        (["--data", str(tmp_path / "ok.npz"), "--mdp", str(tmp_path / "badmdp.npz")], "sum to 1"),
        (["--data", str(tmp_path / "ok.npz")], "--mdp"),
        (["--data", "no-such-dataset"], "neither a bundled dataset"),
        (["--data", "circular-grid", "--samples", "0"], "num_samples"),
        (["--data", "circular-grid", "--set", "beta=1"], "beta: not an argument"),
    ]


def test_bad_input_exits_nonzero_without_output(tmp_path, capsys):
    for extra, message in _bad_inputs(tmp_path):
        out = tmp_path / "out"
        code = cli.main(["fit", "static", *extra, "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2, extra
        assert message in err and "Traceback" not in err, err
        assert not out.exists()
    assert cli.main(["fit", "nosuchmodel", "--data", "circular-grid", "--out", str(out)]) == 2
    assert "unknown model" in capsys.readouterr().err
    assert cli.main(["report", str(tmp_path / "none.nc"), "--out", str(out)]) == 2
    assert not out.exists()


def test_cli_error_in_subprocess_prints_no_traceback(tmp_path):
    (tmp_path / "bad.csv").write_text("trajectroy,t,state\n0,0,1\n")
    res = run_cli(
        "fit",
        "static",
        "--data",
        str(tmp_path / "bad.csv"),
        "--mdp",
        "circular-grid",
        "--out",
        str(tmp_path / "o"),
    )
    assert res.returncode == 2
    assert "missing column(s) ['trajectory']" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv", [["fit"], ["nonsense"]])
def test_usage_errors(argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2


def test_fit_subgoal_model_from_the_cli_and_report(tmp_path, capsys):
    out = tmp_path / "t"
    argv = ["fit", "ddbnirl-t", "--data", "subgoal-loop", "--chains", "1", "--samples", "30"]
    argv += ["--warmup", "5", "--out", str(out), "--no-progress", "--set", "beta=Gamma(6, 2)"]
    assert cli.main([*argv, "--parameter-sampler", "nuts"]) == 0, capsys.readouterr().err
    html = (out / "report.html").read_text()
    assert "Subgoals" in html and "Current intention" in html
    assert "NUTS within collapsed Gibbs" in html and "<td>beta</td>" in html
    assert cli.main(["report", str(out / "posterior.nc"), "--out", str(tmp_path / "r")]) == 0
    assert cli.main(["list"]) == 0
    listing = capsys.readouterr().out
    assert all(name in listing for name in ("bnirl", "ddbnirl-s", "ddbnirl-t", "subgoal-grid"))


def test_fit_boltzmann_irl_from_the_cli(tmp_path, capsys):
    """Bayesian IRL by NUTS from the command line: the reward maps and the predictive policy
    in the report, NUTS's statistics in the posterior; a bad setting exits 2 and writes nothing."""
    out = tmp_path / "b"
    argv = ["fit", "boltzmann-irl", "--data", "subgoal-grid", "--chains", "1", "--samples", "20"]
    argv += ["--warmup", "10", "--no-progress", "--set", "features=coords"]
    assert cli.main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    html = (out / "report.html").read_text()
    assert "Reward (posterior mean and sd per state)" in html
    assert "Posterior predictive policy" in html
    idata = load_posterior(out / "posterior.nc")
    assert idata.posterior["w"].shape == (1, 20, 2) and "diverging" in idata.sample_stats
    bad = tmp_path / "bad"
    assert cli.main([*argv, "--set", "temperature=0", "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "temperature" in err and "Traceback" not in err and not bad.exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["ddbnirl-s", "--data", "circular-grid"], "demos: subgoal models need state-action"),
        (["bnirl", "--data", "subgoal-grid", "--set", "beta=-1"], "beta: expected a finite"),
        (["bnirl", "--data", "subgoal-grid", "--set", "likelihood=x"], "likelihood: expected"),
        (["bnirl", "--data", "subgoal-grid", "--set", "beta=Gamma(2)"], "Gamma takes 2 numbers"),
        (["bnirl", "--data", "subgoal-grid", "--set", "beta=Gama(2, 1)"], "expected a number or"),
        (["ddbnirl-s", "--data", "subgoal-grid", "--set", "decay=knn:0"], "k: expected an integer"),
        (
            ["ddbnirl-s", "--data", "subgoal-grid", "--set", "relative_self_weight=maybe"],
            "relative_self_weight: expected true or false",
        ),
        (
            ["bnirl", "--data", "subgoal-grid", "--parameter-sampler", "nuts"],
            "parameter_sampler: 'nuts' needs a parameter with a prior",
        ),
    ],
)
def test_subgoal_bad_input_exits_2_without_output(tmp_path, capsys, extra, message):
    out = tmp_path / "o"
    assert cli.main(["fit", *extra, "--samples", "5", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def _parsers(parser, path=("behaviorzoo",)):
    """``(command path, parser)`` for the parser and every subparser below it."""
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


#: Texts shown to users must not point at files outside the project (cite thesis sections).
OUTSIDE_FILES = ("../", "shared/", "MODELS.md", "DESIGN.md", "STYLE.md", ".pdf")


def test_every_option_has_a_help_text_citing_no_outside_file():
    import argparse

    texts, checked = [], 0
    for path, parser in _parsers(cli.build_parser()):
        texts.append(parser.description or "")
        assert parser.description, f"{' '.join(path)}: no description"
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            name = "/".join(action.option_strings) or action.dest
            assert action.help and action.help != argparse.SUPPRESS, (
                f"{' '.join(path)} {name}: no help text"
            )
            texts.append(action.help)
            checked += 1
            if isinstance(action, argparse._SubParsersAction):
                for choice in action._choices_actions:
                    assert choice.help, f"{' '.join(path)} {choice.dest}: no help text"
                    texts.append(choice.help)
        parser.format_help()  # every %(default)s in a help text expands
    assert checked >= 25  # root, list, fit, report, reproduce and demo, all walked
    from behaviorzoo.datasets import describe_datasets
    from behaviorzoo.inference.workflows.registry import describe_models

    texts += [*describe_datasets().values(), *describe_models().values()]
    for text in texts:
        bad = [word for word in OUTSIDE_FILES if word in text]
        assert not bad, f"{bad} in {text!r}"


def _docstrings(module):
    """``(where, text)`` for a module's docstring and those of the functions and classes (and
    their methods) it defines: what ``help()`` shows."""
    import inspect

    yield module.__name__, module.__doc__ or ""
    for name, obj in vars(module).items():
        if getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isclass(obj):
            yield f"{module.__name__}.{name}", obj.__doc__ or ""
            for attr, member in vars(obj).items():
                member = getattr(member, "__func__", member)
                if inspect.isfunction(member) or isinstance(member, property):
                    yield f"{module.__name__}.{name}.{attr}", member.__doc__ or ""
        elif inspect.isfunction(obj):
            yield f"{module.__name__}.{name}", obj.__doc__ or ""


def test_docstrings_and_notebooks_cite_no_outside_file():
    """``help()`` texts of every module of the package and the notebooks' text cite thesis
    sections, never the project's planning files (which do not ship)."""
    import importlib
    import pkgutil

    names = ["behaviorzoo"]
    for sub in ("datasets", "inference", "models"):  # the package's subpackages (pyproject)
        package = importlib.import_module(f"behaviorzoo.{sub}")
        names.append(package.__name__)
        names += [m.name for m in pkgutil.walk_packages(package.__path__, f"{package.__name__}.")]
    assert len(names) > 30 and "behaviorzoo.datasets.swarm" in names
    texts = []
    for name in names:
        texts += list(_docstrings(importlib.import_module(name)))
    notebooks = sorted((Path(__file__).parents[2] / "notebooks").glob("*.py"))
    assert notebooks
    texts += [(str(p.name), p.read_text()) for p in notebooks]
    bad = [(where, w) for where, text in texts for w in OUTSIDE_FILES if w in text]
    assert not bad, bad


def test_list_shows_every_experiment_with_its_source(capsys):
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS

    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    listed = out.split("experiments")[1]
    for name, exp in EXPERIMENTS.items():
        assert "Part" in exp.source and exp.quick_minutes > 0, name
        assert name in listed and exp.source in listed, name


def test_misspelled_experiment_gets_a_suggestion(tmp_path, capsys):
    assert cli.main(["reproduce", "swarm-vicsk", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "unknown experiment 'swarm-vicsk' (did you mean 'swarm-vicsek'?)" in err, err
    assert not (tmp_path / "o").exists()


def test_misspelled_csv_column_exits_2_naming_the_closest_name(tmp_path, capsys):
    (tmp_path / "d.csv").write_text("trajectory,t,stat\n0,0,1\n0,1,2\n")
    out = tmp_path / "o"
    argv = ["fit", "static", "--data", str(tmp_path / "d.csv"), "--mdp", "circular-grid"]
    assert cli.main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "d.csv: unexpected column 'stat' (did you mean 'state'?)" in err, err
    assert "Traceback" not in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["d.csv"]


# -- exploring the command line (list, fit MODEL --help, did you mean, model files) -----------


def test_list_shows_thesis_source_and_run_time_of_every_model_and_dataset(capsys):
    from behaviorzoo.datasets.registry import DATASETS
    from behaviorzoo.inference.workflows.registry import MODEL_INFO, model_entries, model_names

    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    models = out.split("models")[1].split("datasets (")[0]
    datasets = out.split("datasets (")[1].split("experiments")[0]
    assert set(MODEL_INFO) == set(model_names())  # every shipped model has its catalogue entry
    for name, entry in model_entries().items():
        assert entry.source.startswith("Part ") and entry.run_time.startswith("~"), name
        assert entry.default_data in DATASETS, name
        line = next(x for x in models.splitlines() if x.split()[0] == name)
        assert entry.source in line and f"fit {entry.run_time} on {entry.default_data}" in line
    for name, spec in DATASETS.items():
        line = next(x for x in datasets.splitlines() if x.split()[0] == name)
        assert spec.source in line, name
        assert ("ONLY for `reproduce" in line) == bool(spec.only_for), name
    assert DATASETS["noisy-grid"].only_for == "em-noisy-observations"
    assert "ONLY for `reproduce em-noisy-observations`, not `fit`" in datasets


def _fit_help(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(["fit", *argv, "--help"])
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


def test_fit_model_help_lists_its_set_arguments_from_signature_and_docstring(capsys):
    code, out, _ = _fit_help(capsys, "ddcrp")
    assert code == 0 and "usage: behaviorzoo fit" in out
    section = out.split("model 'ddcrp':")[1]
    assert "Part I, ch. 5.2" in section and "default --data circular-grid" in section
    # every keyword argument but mdp, in signature order, with its default and its Args entry
    names = ["alpha", "self_weight", "decay", "distances", "relative_self_weight"]
    positions = [section.index(f"  {n} [default ") for n in names]
    assert positions == sorted(positions) and "  mdp [" not in section
    assert "alpha [default 1.0]" in section and "relative_self_weight [default False]" in section
    assert "Dirichlet concentration of the local policies" in section  # from the docstring
    assert "exponential:SCALE | window:WIDTH" in section  # how --set spells a decay
    assert "``" not in section and ":func:" not in section  # markup rendered as text
    # a wrapper's "Others as :func:`bnirl_model`" and a required argument
    _, out, _ = _fit_help(capsys, "ddbnirl-t")
    assert "γ of the subgoal MDPs" in out and "Others as" not in out
    assert "set it in a model file of your own" in out.split("  scores [")[1]
    _, out, _ = _fit_help(capsys, "clustering")
    assert "num_clusters [required]" in out
    # without a model: the general help points at the per-model one
    code, out, _ = _fit_help(capsys)
    assert code == 0 and "`behaviorzoo fit MODEL --help` lists MODEL's --set" in out
    code, _, err = _fit_help(capsys, "ddcpr")
    assert code == 2 and "unknown model 'ddcpr' (did you mean 'ddcrp'?)" in err


def test_docstring_arguments_reads_google_style_args():
    from behaviorzoo.inference.workflows.registry import docstring_arguments

    def model(demos, *, mdp, a=1, b=2, c=3):
        """Summary.

        Args:
          a, b: two numbers
            on two lines.
          c: the third (see :func:`model`).
          Others as usual.

        Returns:
          d: not an argument.
        """

    docs = docstring_arguments(model)
    assert docs == {"a": "two numbers on two lines.", "b": docs["a"], "c": docs["c"]}
    assert docs["c"] == "the third (see :func:`model`)."


def test_top_level_help_claims_only_what_fit_can_do(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    # swarm and continuum models are reached through `reproduce`, which the help says
    assert "(Part III: `reproduce swarm-...`)" in text
    assert "(Part IV: `reproduce continuum-...`)" in text
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS
    from behaviorzoo.inference.workflows.registry import model_names

    assert any(n.startswith("swarm-") for n in EXPERIMENTS)
    assert any(n.startswith("continuum-") for n in EXPERIMENTS)
    assert not [n for n in model_names() if "swarm" in n or "continuum" in n]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["fit", "statc", "--data", "circular-grid"], "unknown model 'statc' (did you mean"),
        (["fit", "static", "--data", "circular-grd"], "(did you mean 'circular-grid'?)"),
        (["fit", "static", "--data", "x.npz", "--mdp", "circular-grd"], "did you mean 'circular"),
        (
            ["fit", "static", "--data", "noisy-grid"],
            "--data: the bundled dataset 'noisy-grid' is only for the experiment "
            "`behaviorzoo reproduce em-noisy-observations`",
        ),
        (["fit", "--data", "circular-grid"], "model: expected a model name"),
        (["fit", "static", "--model", "m.py:f"], "got both a model name and --model"),
    ],
)
def test_misspelled_or_unusable_names_exit_2_with_a_hint(
    tmp_path, capsys, monkeypatch, argv, message
):
    save_trajectories(tmp_path / "x.npz", Trajectories(states=[[0, 1]]))
    monkeypatch.chdir(tmp_path)  # the data file x.npz is found by its relative name
    out = tmp_path / "o"
    assert cli.main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not out.exists()


def test_unknown_dataset_name_in_python_gets_a_suggestion():
    from behaviorzoo.datasets import load_dataset

    with pytest.raises(
        ValueError, match=r"unknown name 'subgoal-lop' \(did you mean 'subgoal-loop'"
    ):
        load_dataset("subgoal-lop")


#: A user's model file: the ddCRP model of Part I with a Pitman-Yor prior swapped in, and
#: functions that are not models, for the error messages.
MODEL_FILE = '''
from behaviorzoo.models import policy_recognition, priors

SIZE = 3


def pitman_yor(demos, *, mdp, discount=0.3):
    """Policy recognition with a Pitman-Yor partition prior."""
    prior = priors.PitmanYorProcess(mdp.num_states, 1.0, discount)
    policy_recognition.partition_model(demos, mdp=mdp, prior=prior)


def no_latent(demos, *, mdp):
    """Nothing to sample."""
    import numpyro
    import numpyro.distributions as dist

    numpyro.sample("x", dist.Normal(0.0, 1.0), obs=0.0)


def no_mdp(demos):
    return None
'''


@pytest.fixture(scope="module")
def user_files(tmp_path_factory):
    """A model file, a 3 x 3 grid MDP and four state-only walks on it (each move to a
    neighbouring cell, so possible under the MDP), in one folder shared by the tests."""
    folder = tmp_path_factory.mktemp("user")
    walks = [[0, 1, 2, 5, 8], [0, 3, 6, 7, 8], [4, 5, 4, 3, 4], [8, 7, 6, 3, 0]]
    save_trajectories(folder / "d.npz", Trajectories(states=walks))
    save_mdp(folder / "m.npz", gridworld(3, 3, actions=4, slip=0.1))
    (folder / "my_models.py").write_text(MODEL_FILE)
    (folder / "broken.py").write_text("def f(:\n")
    (folder / "my_models.txt").write_text("")
    return folder, ["--data", str(folder / "d.npz"), "--mdp", str(folder / "m.npz")]


def test_fit_a_model_of_your_own_file(tmp_path, capsys, user_files):
    """`fit --model FILE.py:FUNCTION` fits the file's model with the kernel read from its
    trace (here the collapsed Gibbs sweep of a label prior), like a shipped model; `report`
    on its posterior prints where it wrote."""
    folder, data = user_files
    spec = f"{folder / 'my_models.py'}:pitman_yor"
    out = tmp_path / "o"
    argv = ["fit", "--model", spec, *data, "--chains", "1", "--samples", "20", "--warmup", "5"]
    assert cli.main([*argv, "--set", "discount=0.5", "--out", str(out), "--no-progress"]) == 0, (
        capsys.readouterr().err
    )
    idata = load_posterior(out / "posterior.nc")
    assert idata.assignments["partition"].shape[:2] == (1, 20)
    assert "log_joint" in idata.sample_stats
    import json

    assert json.loads((out / "run.json").read_text())["model"] == spec
    # `report` says where it wrote, in one line
    capsys.readouterr()
    assert cli.main(["report", str(out / "posterior.nc"), "--out", str(tmp_path / "r")]) == 0
    assert capsys.readouterr().out.splitlines() == [f"wrote {tmp_path / 'r' / 'report.html'}"]
    assert (tmp_path / "r" / "report.html").stat().st_size > 0
    # its --help lists the file's own arguments
    code, text, _ = _fit_help(capsys, "--model", spec)
    assert code == 0 and "discount [default 0.3]" in text


@pytest.mark.parametrize(
    "spec, message",
    [
        ("{d}/missing.py:f", "--model: no such file"),
        ("{d}/my_models.py", "--model: expected FILE.py:FUNCTION"),
        ("{d}/my_models.txt:f", "expected a Python file FILE.py"),
        ("{d}/my_models.py:pitman_yr", "defines no 'pitman_yr' (did you mean 'pitman_yor'?)"),
        ("{d}/my_models.py:SIZE", "'SIZE' in"),
        ("{d}/my_models.py:no_mdp", "cannot be called as model(demos, mdp=..."),
        ("{d}/my_models.py:no_latent", "declares no site that a behaviorzoo kernel can sample"),
        ("{d}/broken.py:f", "raised SyntaxError (line 1)"),
    ],
)
def test_bad_model_file_exits_2_naming_the_problem(tmp_path, capsys, user_files, spec, message):
    folder, data = user_files
    out = tmp_path / "o"
    argv = ["fit", "--model", spec.format(d=folder), *data, "--samples", "5"]
    assert cli.main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not out.exists()


def test_readme_catalogue_is_the_registries_table():
    """The README's catalogue table is what the registries produce (regenerate it with
    ``registry.catalogue_markdown()`` when a model, dataset or experiment changes)."""
    from behaviorzoo.inference.workflows.registry import catalogue_markdown

    lines = (Path(__file__).parents[2] / "README.md").read_text(encoding="utf-8").splitlines()
    start = lines.index("## Catalogue")
    table = []
    for line in lines[start + 1 :]:
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    assert "\n".join(table) + "\n" == catalogue_markdown()
    assert len(lines) <= 250


def test_catalogue_has_every_model_dataset_and_experiment():
    from behaviorzoo.datasets.registry import DATASETS
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS
    from behaviorzoo.inference.workflows.registry import catalogue_markdown, model_names

    text = catalogue_markdown()
    for name in [*model_names(), *DATASETS, *EXPERIMENTS]:
        assert f"`{name}`" in text, name
    rows = text.splitlines()[2:]
    assert [r.split(" | ")[1] for r in rows if r.startswith("| models")] == ["Part I", "Part II"]
    assert "`noisy-grid` (ch. 3.3): only for `reproduce em-noisy-observations`" in text
