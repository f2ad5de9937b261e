"""The ``behaviorzoo`` command line: ``list``, ``fit``, ``report``, ``demo``.

Errors in the user's input print one line (no traceback) and exit with status 2, and no
output file is written: the posterior and the report are rendered in memory first and then
written atomically.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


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


def _model_kwargs(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set: expected NAME=VALUE, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = _parse_value(value.strip())
    return out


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


def _write_outputs(idata, out: str, title: str) -> None:
    from behaviorzoo.datasets.io import atomic_path
    from behaviorzoo.inference.diagnostics import save_posterior
    from behaviorzoo.inference.workflows.report import render_report

    text = render_report(idata, title=title)
    out_dir = Path(out)
    save_posterior(idata, out_dir / "posterior.nc")
    with atomic_path(out_dir / "report.html") as tmp:
        tmp.write_text(text, encoding="utf-8")
    print(f"wrote {out_dir / 'posterior.nc'} and {out_dir / 'report.html'}")


def cmd_list(args) -> None:
    from behaviorzoo.datasets import describe_datasets
    from behaviorzoo.inference.workflows.registry import describe_models

    print("models:")
    for name, doc in describe_models().items():
        print(f"  {name:<24} {doc}")
    print("datasets:")
    for name, doc in describe_datasets().items():
        print(f"  {name:<24} {doc}")


def cmd_fit(args) -> None:
    from behaviorzoo.inference.runner import fit
    from behaviorzoo.inference.workflows.registry import get_model

    model = get_model(args.model)
    demos, mdp = _load_data(args.data, args.mdp)
    kwargs = _model_kwargs(args.set or [])
    idata = fit(
        model,
        demos,
        mdp=mdp,
        num_samples=args.samples,
        num_warmup=args.warmup,
        num_chains=args.chains,
        seed=args.seed,
        thinning=args.thinning,
        progress_bar=not args.no_progress,
        **kwargs,
    )
    _write_outputs(idata, args.out, f"behaviorzoo: {args.model} on {args.data}")


def cmd_report(args) -> None:
    from behaviorzoo.inference.diagnostics import load_posterior
    from behaviorzoo.inference.workflows.report import write_report

    idata = load_posterior(args.posterior)
    path = Path(args.out) / "report.html"
    write_report(idata, path, title=f"behaviorzoo report: {Path(args.posterior).name}")
    print(f"wrote {path}")


def cmd_reproduce(args) -> None:
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS

    if args.experiment not in EXPERIMENTS:
        raise ValueError(
            f"experiment: unknown experiment {args.experiment!r}; expected one of "
            f"{sorted(EXPERIMENTS)}"
        )
    EXPERIMENTS[args.experiment](args.out, full=args.full, seed=args.seed)
    print(f"wrote {Path(args.out) / 'results.csv'} and report.html (with figures) in {args.out}")


def cmd_demo(args) -> None:
    args.model, args.data, args.mdp, args.set = "ddcrp", "circular-grid", None, []
    cmd_fit(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="behaviorzoo", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list models and bundled datasets").set_defaults(fn=cmd_list)

    def sampling(q, out_default=None):
        q.add_argument("--chains", type=int, default=2)
        q.add_argument("--samples", type=int, default=1000)
        q.add_argument("--warmup", type=int, default=200)
        q.add_argument("--thinning", type=int, default=1)
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--out", required=out_default is None, default=out_default)
        q.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    f = sub.add_parser("fit", help="fit a model and write posterior.nc and report.html")
    f.add_argument("model", help="model short name (see `behaviorzoo list`)")
    f.add_argument("--data", required=True, help="bundled dataset name, or a .npz/.csv file")
    f.add_argument("--mdp", help="MDP .npz file or bundled dataset name (for a data file)")
    f.add_argument("--set", action="append", metavar="NAME=VALUE", help="model argument")
    sampling(f)
    f.set_defaults(fn=cmd_fit)
    r = sub.add_parser("report", help="write report.html for a saved posterior")
    r.add_argument("posterior")
    r.add_argument("--out", required=True)
    r.set_defaults(fn=cmd_report)
    e = sub.add_parser("reproduce", help="reproduce a thesis experiment (CSV, figure, report)")
    e.add_argument(
        "experiment",
        help="circular-grid, circular-continuous, subgoal-gridworld, subgoal-loop, "
        "subgoal-random-mdp, subgoal-active or subgoal-robot",
    )
    e.add_argument("--out", required=True)
    e.add_argument("--full", action="store_true", help="the thesis' full sizes (slow)")
    e.add_argument("--seed", type=int, default=0)
    e.set_defaults(fn=cmd_reproduce)
    d = sub.add_parser("demo", help="fit the ddCRP model on the bundled circular-grid data")
    sampling(d, out_default="out/demo")
    d.set_defaults(fn=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _set_host_devices(getattr(args, "chains", 1))
    try:
        args.fn(args)
    except ValueError as err:
        print(f"behaviorzoo: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
