"""The ``behaviorzoo`` command line: ``list``, ``fit``, ``report``, ``reproduce``, ``demo``.

Errors in the user's input print one line (no traceback) and exit with status 2, and no
output file is written: the posterior and the report are rendered in memory first and then
written atomically.  ``fit`` takes a registered model's short name or a model function in a
file of the user's (``--model FILE.py:FUNCTION``); either way :func:`behaviorzoo.inference.fit`
chooses the kernel from the model's trace.  ``fit MODEL --help`` lists the model's keyword
arguments (its ``--set`` names) with their defaults, read from its signature and docstring.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import os
import re
import sys
from pathlib import Path

import numpy as np

from .model_help import PRIOR_ARGUMENTS


def _set_host_devices(num_chains: int) -> None:
    # Chains run in parallel on CPU only if XLA exposes several host devices; XLA reads this
    # flag when its backend starts (the first computation), which has not happened yet here.
    ncpu = os.cpu_count() or 1
    count = max(1, min(num_chains, ncpu))
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and count > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def _parse_value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _parse_candidates(text: str):
    """``all``, ``visited`` or comma-separated state indices such as ``0,5,9``."""
    if text in ("all", "visited"):
        return text
    try:
        return np.array([int(p) for p in text.split(",")], dtype=np.int64)
    except ValueError:
        raise ValueError(
            f"--set candidates: expected all, visited or state indices such as 0,5,9, got {text!r}"
        ) from None


def _parse_flag(key: str):
    """A yes/no model argument (``relative_self_weight=true``)."""

    def parse(text: str):
        word = text.strip().lower()
        if word in ("true", "yes", "1"):
            return True
        if word in ("false", "no", "0"):
            return False
        raise ValueError(f"--set {key}: expected true or false, got {text!r}")

    return parse


def _parse_decay(text: str):
    from behaviorzoo.models.decay import parse_decay

    return parse_decay(text)


#: Priors a ``--set`` parameter may be given by name, with their numbers of arguments.
PRIORS = {"Gamma": 2, "LogNormal": 2, "Exponential": 1, "HalfNormal": 1, "Uniform": 2}


def _parse_number_or_prior(key: str):
    """A parameter given a number (``beta=2``) or a prior (``beta=Gamma(2, 1)``)."""

    def parse(text: str):
        import re

        import numpyro.distributions as dist

        value = _parse_value(text)
        if not isinstance(value, str):
            return value
        m = re.fullmatch(r"\s*([A-Za-z]+)\s*\((.*)\)\s*", text)
        expected = ", ".join(f"{n}({', '.join('x' * k)})" for n, k in PRIORS.items())
        if m is None or m.group(1) not in PRIORS:
            raise ValueError(
                f"--set {key}: expected a number or a prior ({expected}), got {text!r}"
            )
        name, body = m.group(1), m.group(2)
        try:
            numbers = [float(x) for x in body.split(",")] if body.strip() else []
        except ValueError:
            numbers = None
        if numbers is None or len(numbers) != PRIORS[name]:
            raise ValueError(
                f"--set {key}: {name} takes {PRIORS[name]} numbers, got {body.strip()!r}"
            )
        if not all(np.isfinite(numbers)):
            raise ValueError(f"--set {key}: {name}'s arguments must be finite, got {numbers}")
        if name == "Uniform" and not numbers[0] < numbers[1]:
            raise ValueError(f"--set {key}: Uniform(low, high) needs low < high, got {numbers}")
        try:
            return getattr(dist, name)(*numbers, validate_args=True)
        except ValueError as err:
            raise ValueError(f"--set {key}: {text.strip()} is not a valid prior ({err})") from None

    return parse


#: ``--set`` arguments whose value is not a plain number or word, and how to read them.
SPECIAL_VALUES = {
    "decay": _parse_decay,
    "candidates": _parse_candidates,
    "relative_self_weight": _parse_flag("relative_self_weight"),
    **{k: _parse_number_or_prior(k) for k in PRIOR_ARGUMENTS},
}


def _model_kwargs(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key.isidentifier():
            raise ValueError(f"--set: expected NAME=VALUE, got {pair!r}")
        if key in out:
            raise ValueError(f"--set: {key} is given twice")
        out[key] = SPECIAL_VALUES[key](value) if key in SPECIAL_VALUES else _parse_value(value)
    return out


def _check_required(model, name: str, kwargs: dict) -> None:
    """Keyword arguments the model needs and the command line has not given."""
    params = inspect.signature(model).parameters.values()
    missing = [
        p.name
        for p in params
        if p.kind is inspect.Parameter.KEYWORD_ONLY
        and p.default is inspect.Parameter.empty
        and p.name not in kwargs
        and p.name != "mdp"
    ]
    if missing:
        hint = " ".join(f"--set {m}=VALUE" for m in missing)
        raise ValueError(f"{', '.join(missing)}: model {name!r} needs this argument; give {hint}")


def _check_seed(seed: int) -> int:
    # Imported here: ``keys`` loads jax, which ``behaviorzoo --help`` and ``list`` never need.
    from behaviorzoo.inference.keys import MAX_SEED

    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"--seed: expected an integer in [0, 2**64 - 1], got {seed}")
    return seed


def _looks_like_a_path(text: str) -> bool:
    return bool(Path(text).suffix) or os.sep in text or "/" in text


def _bundled(name: str, option: str):
    """The bundled dataset ``name`` for ``option``, refused when only an experiment can use it."""
    from behaviorzoo.datasets import load_dataset
    from behaviorzoo.datasets.registry import DATASETS

    only = DATASETS[name].only_for
    if only:
        raise ValueError(
            f"{option}: the bundled dataset {name!r} is only for the experiment "
            f"`behaviorzoo reproduce {only}` ({DATASETS[name].used_by}); no `fit` model can use it"
        )
    return load_dataset(name)


def _load_data(data: str, mdp_arg: str | None):
    from behaviorzoo.datasets import dataset_names, load_mdp, load_trajectories
    from behaviorzoo.inference.workflows.registry import did_you_mean

    if data in dataset_names():
        ds = _bundled(data, "--data")
        mdp = ds.mdp
        demos = ds.demos
    elif Path(data).exists():
        demos = load_trajectories(data)
        mdp = None
    else:
        hint = "" if _looks_like_a_path(data) else did_you_mean(data, dataset_names())
        raise ValueError(
            f"--data: {data!r} is neither a bundled dataset {dataset_names()} nor an existing "
            f"file{hint}"
        )
    if mdp_arg is not None:
        if mdp_arg in dataset_names():
            mdp = _bundled(mdp_arg, "--mdp").mdp
        elif Path(mdp_arg).exists():
            mdp = load_mdp(mdp_arg)
        else:
            hint = "" if _looks_like_a_path(mdp_arg) else did_you_mean(mdp_arg, dataset_names())
            raise ValueError(
                f"--mdp: {mdp_arg!r} is neither a bundled dataset nor an existing file{hint}"
            )
    if mdp is None:
        raise ValueError(
            "--mdp: a data file needs its MDP (an .npz file or a bundled dataset name)"
        )
    return demos, mdp


def load_model_file(text: str):
    """The function ``FUNCTION`` of the Python file ``FILE.py`` named by ``FILE.py:FUNCTION``.

    The file runs as a fresh module (``importlib.util.spec_from_file_location``) registered in
    ``sys.modules`` under ``behaviorzoo_model_file_<stem>``, so that the classes it defines (a
    prior of your own, say) can be found by name in this process.  Errors name ``--model``:
    a malformed argument, a missing file, a file that fails to run, a missing name, and a
    name that is not a function.
    """
    path_text, sep, name = text.rpartition(":")
    if not sep or not path_text or not name.isidentifier():
        raise ValueError(f"--model: expected FILE.py:FUNCTION, got {text!r}")
    path = Path(path_text)
    if path.suffix != ".py":
        raise ValueError(
            f"--model: expected a Python file FILE.py before the ':', got {path_text!r}"
        )
    if not path.is_file():
        raise ValueError(f"--model: no such file {str(path)!r}")
    stem = re.sub(r"\W", "_", path.stem)
    module_name = f"behaviorzoo_model_file_{stem}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ValueError(f"--model: {str(path)!r} cannot be loaded as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # the user's file: report its failure in one line
        sys.modules.pop(module_name, None)
        where = f" (line {err.lineno})" if isinstance(err, SyntaxError) else ""
        raise ValueError(
            f"--model: running {str(path)!r} raised {type(err).__name__}{where}: {err}"
        ) from None
    if not hasattr(module, name):
        from behaviorzoo.inference.workflows.registry import did_you_mean

        functions = sorted(
            k
            for k, v in vars(module).items()
            if inspect.isfunction(v) and v.__module__ == module_name and not k.startswith("_")
        )
        raise ValueError(
            f"--model: {str(path)!r} defines no {name!r}{did_you_mean(name, functions)}; its "
            f"functions are {functions}"
        )
    fn = getattr(module, name)
    if not callable(fn) or inspect.isclass(fn):
        raise ValueError(
            f"--model: {name!r} in {str(path)!r} is a {type(fn).__name__}, not a model function "
            "model(demos, *, mdp, ...)"
        )
    return fn


def _resolve_model(args):
    """``(name, function)`` of the model that ``fit`` is asked for (a short name or a file)."""
    from behaviorzoo.inference.workflows.registry import get_model

    given = [x for x in (args.model, getattr(args, "model_file", None)) if x is not None]
    if len(given) != 1:
        what = "both a model name and --model" if given else "no model"
        raise ValueError(
            f"model: expected a model name (see `behaviorzoo list`) or --model FILE.py:FUNCTION, "
            f"got {what}"
        )
    spec = given[0]
    if args.model is None or ".py:" in spec or spec.endswith(".py"):
        return spec, load_model_file(spec)
    return spec, get_model(spec)


def _check_callable_as_model(model, name: str, kwargs: dict) -> None:
    """A model file's function must take ``(demos, *, mdp, ...)`` as ``fit`` calls it."""
    try:
        inspect.signature(model).bind(None, mdp=None, **kwargs)
    except TypeError as err:
        raise ValueError(
            f"--model: {name} cannot be called as model(demos, mdp=..., "
            f"{''.join(f'{k}=..., ' for k in kwargs)}...) ({err}); a model takes the "
            "demonstrations first and the MDP as the keyword mdp"
        ) from None
    except ValueError:  # no signature (a builtin): fit will say what is wrong
        pass


def _write_outputs(idata, folder, title: str, manifest: dict) -> None:
    from behaviorzoo.inference.diagnostics import save_posterior
    from behaviorzoo.inference.workflows.report import render_report

    text = render_report(idata, title=title)
    folder.write(
        {
            "posterior.nc": lambda path: save_posterior(idata, path),
            "report.html": lambda path: path.write_text(text, encoding="utf-8"),
        },
        manifest,
    )
    print(f"wrote {folder.path / 'posterior.nc'} and {folder.path / 'report.html'}")


class _FitHelp(argparse.Action):
    """``-h/--help`` of ``fit``: the usual help, then the named model's ``--set`` arguments."""

    def __init__(
        self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None
    ):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        parser.print_help()
        if namespace.model is not None or getattr(namespace, "model_file", None) is not None:
            try:
                name, model = _resolve_model(namespace)
            except (ValueError, OSError) as err:
                parser.exit(2, f"behaviorzoo: error: {' '.join(str(err).split())}\n")
            from .model_help import model_help

            print()
            print(model_help(name, model))
        else:
            print("\n`behaviorzoo fit MODEL --help` lists MODEL's --set arguments.")
        parser.exit()


def cmd_list(args) -> None:
    from behaviorzoo.datasets.registry import DATASETS, dataset_names
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS
    from behaviorzoo.inference.workflows.registry import model_entries

    print("models (behaviorzoo fit NAME; NAME --help lists its --set arguments):")
    for name, entry in model_entries().items():
        fit_time = entry.run_time and f"fit {entry.run_time}" + (
            f" on {entry.default_data}" if entry.default_data else ""
        ) + "".join(f" --set {x}" for x in entry.fit_settings)
        about = "; ".join(x for x in (entry.source, fit_time) if x)
        print(f"  {name:<24} {entry.summary}" + (f" [{about}]" if about else ""))
    print("datasets (--data NAME):")
    for name in dataset_names():
        spec = DATASETS[name]
        only = f"ONLY for `reproduce {spec.only_for}`, not `fit`" if spec.only_for else ""
        about = "; ".join(x for x in (spec.source, only or f"for {spec.used_by}") if x)
        print(f"  {name:<24} {spec.description} [{about}]")
    print("experiments (behaviorzoo reproduce NAME [--full]):")
    for name, exp in EXPERIMENTS.items():
        full = f", --full {exp.full_hours:g} h" if exp.full_hours is not None else ""
        print(f"  {name:<32} {exp.source}: {exp.summary} (quick {exp.quick_minutes:g} min{full})")


def cmd_fit(args) -> None:
    from behaviorzoo.inference.numpyro.fit import fit
    from behaviorzoo.inference.workflows.outputs import RunFolder
    from behaviorzoo.inference.workflows.registry import model_entry

    seed = _check_seed(args.seed)
    name, model = _resolve_model(args)
    kwargs = _model_kwargs(args.set or [])
    _check_required(model, name, kwargs)
    if getattr(args, "model_file", None) is not None:
        _check_callable_as_model(model, name, kwargs)
    data = args.data or model_entry(name, model).default_data
    if not data:
        raise ValueError(f"--data: model {name!r} has no default dataset; give --data")
    folder = RunFolder(args.out, model=name, overwrite=args.overwrite)
    demos, mdp = _load_data(data, args.mdp)
    idata = fit(
        model,
        demos,
        mdp=mdp,
        num_samples=args.samples,
        num_warmup=args.warmup,
        num_chains=args.chains,
        seed=seed,
        thinning=args.thinning,
        progress_bar=not args.no_progress,
        parameter_sampler=getattr(args, "parameter_sampler", "slice"),
        **kwargs,
    )
    manifest = {"data": data, "mdp": args.mdp, "set": args.set or [], "seed": seed}
    _write_outputs(idata, folder, f"behaviorzoo: {name} on {data}", manifest)


def cmd_report(args) -> None:
    from behaviorzoo.datasets.io import atomic_path
    from behaviorzoo.inference.diagnostics import load_posterior
    from behaviorzoo.inference.workflows.outputs import check_writable_folder
    from behaviorzoo.inference.workflows.report import render_report

    out = check_writable_folder(args.out)
    idata = load_posterior(args.posterior)
    text = render_report(idata, title=f"behaviorzoo report: {Path(args.posterior).name}")
    path = out / "report.html"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    print(f"wrote {path}")


def cmd_compare(args) -> None:
    from behaviorzoo.inference.workflows.compare import compare_runs, format_table

    print(format_table(compare_runs(args.runs, ic=args.ic)))


def cmd_reproduce(args) -> None:
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS
    from behaviorzoo.inference.workflows.outputs import check_writable_folder
    from behaviorzoo.inference.workflows.registry import did_you_mean

    if args.experiment not in EXPERIMENTS:
        raise ValueError(
            f"experiment: unknown experiment {args.experiment!r}"
            f"{did_you_mean(args.experiment, EXPERIMENTS)}; expected one of {sorted(EXPERIMENTS)}"
        )
    seed = _check_seed(args.seed)
    check_writable_folder(args.out)
    EXPERIMENTS[args.experiment].run(args.out, full=args.full, seed=seed)
    print(f"wrote {Path(args.out) / 'results.csv'} and report.html (with figures) in {args.out}")


def cmd_demo(args) -> None:
    args.model, args.data, args.mdp, args.set = "ddcrp", "circular-grid", None, []
    cmd_fit(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="behaviorzoo",
        description="Fit the models of Šošić's thesis to demonstrations with `fit`: policy "
        "recognition (Part I), subgoal inverse RL and Bayesian IRL (Part II), or a model "
        "function of your own (--model FILE.py:FUNCTION); write posterior reports; and "
        "reproduce the thesis' experiments with `reproduce`, which is also where the swarm "
        "(Part III: `reproduce swarm-...`) and continuum (Part IV: `reproduce continuum-...`) "
        "models run. `behaviorzoo list` shows everything by name. Bad input prints one line "
        "and exits with status 2.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", help="what to do")
    sub.add_parser(
        "list",
        help="list models, bundled datasets and experiments",
        description="List the models `fit` accepts, the bundled datasets `--data` accepts and "
        "the experiments `reproduce` runs, each with its thesis section and run time (a "
        "model's: `fit` at its default settings on its default dataset; an experiment's: "
        "quick and --full). Datasets that only one experiment can use say so.",
    ).set_defaults(fn=cmd_list)

    def sampling(q, out_default=None):
        q.add_argument(
            "--chains",
            type=int,
            default=2,
            help="number of independent Markov chains; they run in parallel when the machine "
            "has that many CPU cores, else one after another (default: %(default)s)",
        )
        q.add_argument(
            "--samples",
            type=int,
            default=1000,
            help="posterior draws per chain after the warm-up, before --thinning "
            "(default: %(default)s)",
        )
        q.add_argument(
            "--warmup",
            type=int,
            default=200,
            help="draws discarded per chain before the kept ones (default: %(default)s)",
        )
        q.add_argument(
            "--thinning",
            type=int,
            default=1,
            help="keep every N-th of the --samples draws (default: %(default)s, keep all)",
        )
        q.add_argument(
            "--seed",
            type=int,
            default=0,
            help="random seed, an integer in [0, 2**64 - 1]; the same seed and settings give "
            "the same posterior (default: %(default)s)",
        )
        out_help = "folder for posterior.nc, report.html and run.json"
        q.add_argument(
            "--out",
            required=out_default is None,
            default=out_default,
            help=out_help if out_default is None else f"{out_help} (default: %(default)s)",
        )
        q.add_argument("--no-progress", action="store_true", help="hide the progress bar")
        q.add_argument(
            "--overwrite",
            action="store_true",
            help="replace an --out folder that holds a run of another model",
        )

    f = sub.add_parser(
        "fit",
        help="fit a model and write posterior.nc and report.html",
        description="Sample a model's posterior given demonstrations and write the draws "
        "(posterior.nc), an HTML report and run.json into --out; nothing is written if the "
        "input is bad. `behaviorzoo fit MODEL --help` also lists MODEL's --set arguments.",
        add_help=False,
    )
    f.add_argument(
        "-h", "--help", action=_FitHelp, help="show this help (and MODEL's --set arguments)"
    )
    f.add_argument(
        "model",
        nargs="?",
        help="model short name (see `behaviorzoo list`), or FILE.py:FUNCTION (as --model)",
    )
    f.add_argument(
        "--model",
        dest="model_file",
        metavar="FILE.py:FUNCTION",
        help="fit the model function FUNCTION(demos, *, mdp, ...) of your own Python file "
        "(e.g. a shipped model with another prior); the kernel is chosen from its trace as "
        "for the shipped models",
    )
    f.add_argument(
        "--data",
        help="bundled dataset name (see `behaviorzoo list`; default: the model's own), or a "
        ".npz/.csv file of "
        "demonstrations (CSV columns trajectory,t,state[,action] or "
        "trajectory,t,x,y,...[,action])",
    )
    f.add_argument(
        "--mdp",
        help="the MDP of a data file: an .npz file (transitions, or successors and probs) or "
        "a bundled dataset name whose MDP to use (default: the bundled dataset's own MDP)",
    )
    f.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="a keyword argument of the model (repeatable): a number or word, or "
        "beta/alpha/concentration/self_weight=Gamma(2, 1) (a prior), decay=exponential:SCALE | "
        "window:WIDTH | logistic:MIDPOINT,WIDTH | knn:K, candidates=all | visited | 0,5,9, "
        "relative_self_weight=true | false",
    )
    f.add_argument(
        "--parameter-sampler",
        choices=("slice", "nuts"),
        default="slice",
        help="how a collapsed model's parameters with a prior (e.g. --set 'beta=Gamma(2, 1)') "
        "move: the slice block (default) or NUTS within the collapsed Gibbs sweep",
    )
    sampling(f)
    f.set_defaults(fn=cmd_fit)
    r = sub.add_parser(
        "report",
        help="write report.html for a saved posterior",
        description="Render the HTML report (run settings, convergence table, predictive "
        "policy, traces and ranks) of a posterior.nc written by `fit`.",
    )
    r.add_argument("posterior", help="a posterior.nc file written by `behaviorzoo fit`")
    r.add_argument("--out", required=True, help="folder for report.html (created if missing)")
    r.set_defaults(fn=cmd_report)
    c = sub.add_parser(
        "compare",
        help="rank fitted runs by PSIS-LOO (az.compare's table)",
        description="Compare runs of `fit` on the same demonstrations by the expected log "
        "predictive density of a left-out trajectory (PSIS-LOO, arviz.compare), best first.",
    )
    c.add_argument("runs", nargs="+", help="run folders of `behaviorzoo fit` (or posterior.nc)")
    c.add_argument(
        "--ic",
        choices=("loo", "waic"),
        default="loo",
        help="information criterion (default: %(default)s)",
    )
    c.set_defaults(fn=cmd_compare)
    e = sub.add_parser(
        "reproduce",
        help="reproduce a thesis experiment (CSV, figure, report)",
        description="Run one of the thesis' experiments and write results.csv, figures and "
        "report.html into --out.",
    )
    e.add_argument(
        "experiment",
        help="experiment name; `behaviorzoo list` shows each with its thesis source and run time",
    )
    e.add_argument("--out", required=True, help="folder for results.csv, figures and report.html")
    e.add_argument(
        "--full",
        action="store_true",
        help="the thesis' full sizes (slow; default: quick settings)",
    )
    e.add_argument(
        "--seed",
        type=int,
        default=0,
        help="random seed of the whole experiment, an integer in [0, 2**64 - 1] "
        "(default: %(default)s)",
    )
    e.set_defaults(fn=cmd_reproduce)
    d = sub.add_parser(
        "demo",
        help="fit the ddCRP model on the bundled circular-grid data",
        description="Fit the ddCRP policy-recognition model (thesis ch. 5.2) to the bundled "
        "circular-grid demonstrations (ch. 6.2): the fit `make demo` runs.",
    )
    sampling(d, out_default="out/demo")
    d.set_defaults(fn=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _set_host_devices(getattr(args, "chains", 1))
    try:
        args.fn(args)
    except (ValueError, OSError) as err:
        # Input errors (ours are ValueErrors naming the argument) and file-system refusals
        # are the user's to fix: one line, no traceback.
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"behaviorzoo: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
