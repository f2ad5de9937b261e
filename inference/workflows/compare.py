"""``behaviorzoo compare RUN_DIR...``: rank fitted runs by PSIS-LOO (``az.compare``'s table).

Each run folder (or ``posterior.nc`` file) holds a posterior with a ``log_likelihood`` group,
one term per trajectory; runs compared must be fits to the same demonstrations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from behaviorzoo.inference import diagnostics

#: Columns of the printed table, in order (``az.compare``'s names).
COLUMNS = ("rank", "elpd_loo", "se", "elpd_diff", "dse", "p_loo", "weight", "warning")


def posterior_path(run) -> Path:
    """The ``posterior.nc`` of a run folder, or the file itself."""
    path = Path(run)
    if path.is_dir():
        path = path / "posterior.nc"
    if not path.is_file():
        raise ValueError(
            f"run: no posterior at {str(path)!r} (expected a run folder of "
            "`behaviorzoo fit` or a posterior.nc file)"
        )
    return path


def _name(run, taken) -> str:
    path = Path(run)
    name = path.name if path.is_dir() else path.parent.name or path.stem
    base, i = name, 2
    while name in taken:
        name, i = f"{base}-{i}", i + 1
    return name


def compare_runs(runs, *, ic: str = "loo"):
    """``az.compare`` of the posteriors of ``runs`` (named by their folders).

    Raises ValueError when fewer than two runs are given, a run has no ``log_likelihood``
    group (a posterior written before it existed: refit it), or the runs were fitted to
    different demonstrations (their ``observed_data`` differ)."""
    runs = list(runs)
    if len(runs) < 2:
        raise ValueError(f"runs: expected at least two run folders to compare, got {len(runs)}")
    posteriors, observed = {}, {}
    for run in runs:
        idata = diagnostics.load_posterior(posterior_path(run))
        name = _name(run, posteriors)
        if "log_likelihood" not in idata.groups():
            raise ValueError(
                f"run: {str(run)!r} has no log_likelihood group (written by an older "
                "behaviorzoo); refit it to compare"
            )
        posteriors[name] = idata
        observed[name] = np.asarray(idata.observed_data["states"])
    first = next(iter(observed))
    for name, states in observed.items():
        if states.shape != observed[first].shape or not np.array_equal(states, observed[first]):
            raise ValueError(
                f"runs: {name!r} and {first!r} were fitted to different demonstrations; "
                "compare fits of the same data"
            )
    return diagnostics.compare(posteriors, ic=ic)


def format_table(table) -> str:
    """The comparison as aligned text, best model first."""
    cols = [c for c in COLUMNS if c in table.columns]
    head = ["model", *cols]
    rows = [head]
    for name, r in table.iterrows():
        cells = [str(name)]
        for c in cols:
            v = r[c]
            if isinstance(v, bool | np.bool_):
                cells.append("yes" if v else "")
            elif c == "rank":
                cells.append(str(int(v)))
            elif c == "weight":
                cells.append(f"{float(v):.3f}")
            else:
                cells.append(f"{float(v):.2f}")
        rows.append(cells)
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = [
        "  ".join(
            cell.rjust(w) if i else cell.ljust(w)
            for i, (cell, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in rows
    ]
    note = (
        "elpd_loo: expected log predictive density of a left-out trajectory (PSIS-LOO; higher "
        "is better); elpd_diff, dse: difference to the best run and its standard error; "
        "warning: some Pareto k > 0.7 (the estimate of that run is unreliable)."
    )
    return "\n".join(lines) + "\n\n" + note
