"""The ``behaviorzoo`` command line: ``list``, ``fit``, ``report``, ``reproduce``, ``demo``.

Errors in the user's input print one line (no traceback) and exit with status 2, and no
output file is written: the posterior and the report are rendered in memory first and then
written atomically.
"""

from __future__ import annotations

import argparse
import difflib
import inspect
import os
import sys
from pathlib import Path

import numpy as np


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
    **{k: _parse_number_or_prior(k) for k in ("beta", "alpha", "concentration")},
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


#: Seeds are honoured in full up to 64 bits (see ``behaviorzoo.inference.keys``).
MAX_SEED = 2**64 - 1


def _check_seed(seed: int) -> int:
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"--seed: expected an integer in [0, 2**64 - 1], got {seed}")
    return seed


def _load_data(data: str, mdp_arg: str | None):
    from behaviorzoo.datasets import dataset_names, load_dataset, load_mdp, load_trajectories

    if data in dataset_names():
        ds = load_dataset(data)
        mdp = ds.mdp
        demos = ds.demos
    elif Path(data).exists():
        demos = load_trajectories(data)
        mdp = None
    else:
        raise ValueError(
            f"--data: {data!r} is neither a bundled dataset {dataset_names()} nor an existing file"
        )
    if mdp_arg is not None:
        if mdp_arg in dataset_names():
            mdp = load_dataset(mdp_arg).mdp
        elif Path(mdp_arg).exists():
            mdp = load_mdp(mdp_arg)
        else:
            raise ValueError(
                f"--mdp: {mdp_arg!r} is neither a bundled dataset nor an existing file"
            )
    if mdp is None:
        raise ValueError(
            "--mdp: a data file needs its MDP (an .npz file or a bundled dataset name)"
        )
    return demos, mdp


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


def _did_you_mean(name: str, choices) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def cmd_list(args) -> None:
    from behaviorzoo.datasets import describe_datasets
    from behaviorzoo.inference.workflows.registry import model_entries

    print("models (behaviorzoo fit NAME):")
    for name, entry in model_entries().items():
        about = "; ".join(x for x in (entry.source, entry.cost and f"fit: {entry.cost}") if x)
        print(f"  {name:<24} {entry.summary}" + (f" [{about}]" if about else ""))
    print("datasets:")
    for name, doc in describe_datasets().items():
        print(f"  {name:<24} {doc}")
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS

    print("experiments (behaviorzoo reproduce NAME [--full]):")
    for name, exp in EXPERIMENTS.items():
        full = f", --full {exp.full_hours:g} h" if exp.full_hours is not None else ""
        print(f"  {name:<32} {exp.source}: {exp.summary} (quick {exp.quick_minutes:g} min{full})")


def cmd_fit(args) -> None:
    from behaviorzoo.inference.numpyro.fit import fit
    from behaviorzoo.inference.workflows.outputs import RunFolder
    from behaviorzoo.inference.workflows.registry import get_model

    seed = _check_seed(args.seed)
    model = get_model(args.model)
    kwargs = _model_kwargs(args.set or [])
    _check_required(model, args.model, kwargs)
    folder = RunFolder(args.out, model=args.model, overwrite=args.overwrite)
    demos, mdp = _load_data(args.data, args.mdp)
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
    manifest = {"data": args.data, "mdp": args.mdp, "set": args.set or [], "seed": seed}
    _write_outputs(idata, folder, f"behaviorzoo: {args.model} on {args.data}", manifest)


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


def cmd_reproduce(args) -> None:
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS
    from behaviorzoo.inference.workflows.outputs import check_writable_folder

    if args.experiment not in EXPERIMENTS:
        raise ValueError(
            f"experiment: unknown experiment {args.experiment!r}"
            f"{_did_you_mean(args.experiment, EXPERIMENTS)}; expected one of {sorted(EXPERIMENTS)}"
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
        description="Fit the models of Šošić's thesis (policy recognition, subgoal inverse RL, "
        "swarm and continuum models) to demonstrations, write posterior reports and reproduce "
        "the thesis' experiments. Bad input prints one line and exits with status 2.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", help="what to do")
    sub.add_parser(
        "list",
        help="list models and bundled datasets",
        description="List the models `fit` accepts and the bundled datasets `--data` accepts, "
        "each with a one-line description.",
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
        "input is bad.",
    )
    f.add_argument("model", help="model short name (see `behaviorzoo list`)")
    f.add_argument(
        "--data",
        required=True,
        help="bundled dataset name (see `behaviorzoo list`), or a .npz/.csv file of "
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
        "beta/alpha/concentration=Gamma(2, 1) (a prior), decay=exponential:SCALE | "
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
