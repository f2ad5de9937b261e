"""Every ArviZ call of behaviorzoo lives in this module (so the ArviZ version changes here only).

Partitions and latent actions are not identifiable quantities to judge convergence on; the
diagnostics use label-invariant scalars only (the log joint, the mean policy entropy, and in
later models the number of tables).
"""

from __future__ import annotations

import os
import warnings
from typing import Any

with warnings.catch_warnings():
    # ArviZ 0.23 announces its 1.0 refactor on import; the API used here is stable in 0.23.x.
    warnings.simplefilter("ignore", FutureWarning)
    import arviz as az
import numpy as np

from behaviorzoo.datasets.io import atomic_path
from behaviorzoo.inference.numpyro.predict import ASSIGNMENT_VARIABLES, ASSIGNMENTS_GROUP

#: R-hat above this is flagged (Vehtari et al. 2021).
RHAT_THRESHOLD = 1.01
#: Bulk/tail ESS below this many draws per chain is flagged.
MIN_ESS_PER_CHAIN = 100

_DIMS = {
    "actions": ["step"],
    "states": ["trajectory", "time"],
    "mask": ["trajectory", "time"],
    "customer_index": ["step"],
    "partition": ["customer"],
    "links": ["customer"],
    "customer_coords": ["customer", "coord"],
    "latent_mask": ["step"],
    "counted_mask": ["step"],
    "observed_actions": ["step"],
    "dirichlet_concentration": ["policy_row", "action"],
    "coords": ["state", "coord"],
    "subgoal": ["customer"],
    "candidates": ["candidate"],
    "step_state": ["step"],
    "step_trajectory": ["step"],
    "step_time": ["step"],
    "action_displacement": ["state", "action", "coord"],
}


_PREDICTIVE_DIMS = {
    "policy": ["state", "action"],
    "policy_sd": ["state", "action"],
    "expected_entropy": ["state"],
    "subgoal_posterior": ["customer", "candidate"],
    "next_step_policy": ["trajectory", "state", "action"],
    "current_policy": ["trajectory", "state", "action"],
}


def to_inference_data(
    *,
    posterior: dict[str, np.ndarray],
    sample_stats: dict[str, np.ndarray],
    observed_data: dict[str, np.ndarray],
    constant_data: dict[str, np.ndarray],
    attrs: dict[str, Any],
    predictive: dict[str, np.ndarray] | None = None,
    log_likelihood: dict[str, np.ndarray] | None = None,
    assignments: dict[str, np.ndarray] | None = None,
):
    """Assemble an ``arviz.InferenceData`` (``[chain, draw, ...]`` arrays in the first two, in
    ``log_likelihood`` -- one term per trajectory at each observed site, dimension
    ``"trajectory"`` -- and in the group :data:`ASSIGNMENTS_GROUP`, which holds the discrete
    assignments ``assignments``)."""
    dims = dict(_DIMS)
    if observed_data["states"].ndim == 3:
        dims["states"] = ["trajectory", "time", "coord"]
    if "actions" in observed_data:
        observed_data = dict(observed_data)
        observed_data["observed_actions_grid"] = observed_data.pop("actions")
        dims["observed_actions_grid"] = ["trajectory", "time"]
    idata = az.from_dict(
        posterior=posterior,
        sample_stats=sample_stats,
        observed_data=observed_data,
        constant_data=constant_data,
        log_likelihood=log_likelihood or None,
        dims={**dims, **{k: ["trajectory"] for k in (log_likelihood or {})}},
        attrs=attrs,
    )
    if assignments:
        idata.add_groups(
            {
                ASSIGNMENTS_GROUP: az.dict_to_dataset(
                    assignments, dims={k: dims[k] for k in assignments if k in dims}
                )
            }
        )
    if predictive:
        # Summaries over all draws (not per draw): a group of their own, "predictive".
        import xarray as xr

        idata.add_groups(
            {
                "predictive": xr.Dataset(
                    {k: (_PREDICTIVE_DIMS[k], np.asarray(v)) for k, v in predictive.items()}
                )
            }
        )
    # Group attributes survive a netCDF round trip in every ArviZ 0.23 release.
    idata.posterior.attrs.update(attrs)
    return idata


def from_numpyro(mcmc, **kwargs):
    """``arviz.from_numpyro(mcmc, **kwargs)`` of a plain ``MCMC`` run, in the layout of
    :func:`~behaviorzoo.inference.numpyro.fit.fit`: the discrete assignments (partition,
    links, latent actions, per-customer subgoals) and, in a partition model, the per-table
    draws (each table's policy or subgoal, indexed by table label) move from ``posterior`` to
    the group :data:`ASSIGNMENTS_GROUP`; ``log_joint`` (and, in a partition model,
    ``num_tables``) join the posterior from ``sample_stats``.
    So ``az.summary(idata)`` and ``az.plot_trace(idata)`` show label-invariant quantities only,
    while ``log_likelihood`` (computed before the move) is ArviZ's own.

    ``az.from_numpyro(mcmc)`` itself keeps every site in ``posterior``; its ``az.summary``
    then includes partition labels and latent actions, whose entries may be constant over
    the run (R-hat undefined: NumPy warns of a division by zero).
    """
    idata = az.from_numpyro(mcmc, **kwargs)
    post = idata.posterior
    moved = [name for name in ASSIGNMENT_VARIABLES if name in post]
    spec = getattr(mcmc.sampler, "spec", None)
    table_site = getattr(getattr(spec, "component", None), "table_site", None)
    partitioned = "partition" in post
    if partitioned and table_site in post:
        moved.append(table_site)
    stats = idata.sample_stats if "sample_stats" in idata.groups() else {}
    # The number of tables is a summary of the partition (one table per state without one).
    summaries = ("log_joint", "num_tables") if partitioned else ("log_joint",)
    extra = {name: stats[name] for name in summaries if name in stats and name not in post}
    if moved:
        idata.add_groups({ASSIGNMENTS_GROUP: post[moved]})
    idata.posterior = post.drop_vars(moved).assign(extra)
    return idata


def save_posterior(idata, path: str | os.PathLike) -> None:
    """Write ``idata`` to netCDF atomically (no half-written file on interruption)."""
    with atomic_path(path) as tmp:
        idata.to_netcdf(str(tmp))


def load_posterior(path: str | os.PathLike):
    """Read an ``InferenceData`` written by :func:`save_posterior`."""
    if not os.path.exists(path):
        raise ValueError(f"posterior: no such file {str(path)!r}")
    try:
        idata = az.from_netcdf(str(path))
    except Exception as err:
        raise ValueError(
            f"posterior: {str(path)!r} is not a readable netCDF posterior ({err})"
        ) from err
    if "posterior" not in idata.groups():
        raise ValueError(f"posterior: {str(path)!r} has no 'posterior' group")
    return idata


def label_invariant_variables(idata) -> list[tuple[str, str]]:
    """``(group, name)`` of the scalar-per-draw variables on which convergence is judged (log
    joint, mean policy entropy, number of tables), each once: from ``posterior`` where it is
    there, else from ``sample_stats``."""
    out = []
    for name in ("log_joint", "policy_entropy", "num_tables"):
        for group in ("posterior", "sample_stats"):
            ds = getattr(idata, group, None)
            if ds is not None and name in ds and ds[name].ndim == 2:
                out.append((group, name))
                break
    return out


#: A vector parameter with more elements than this gets one row (its worst element) in
#: :func:`summary_table`, not one row per element.
MAX_ELEMENT_ROWS = 12

#: Per-draw float variables that are summaries, not parameters (listed by the label-invariant
#: rows already, or derived).
_NOT_PARAMETERS = ("policy_entropy", "log_joint")


def _continuous_parameters(idata) -> list[str]:
    """The posterior's float-valued variables (β, α, reward weights ``w`` ...): identifiable
    parameters whose R-hat and ESS are reported alongside the label-invariant scalars.  Integer
    variables (partitions, links, latent actions, subgoal indices) are never among them."""
    post = idata.posterior
    return [
        name
        for name in post.data_vars
        if name not in _NOT_PARAMETERS and np.issubdtype(post[name].dtype, np.floating)
    ]


def _diagnostic_row(name, values, num_chains, min_ess) -> dict[str, Any]:
    """One row of :func:`summary_table` for draws ``[chain, draw]``."""
    finite = np.all(np.isfinite(values))
    if finite and np.ptp(values) == 0:
        return {
            "name": name,
            "mean": float(values.flat[0]),
            "sd": 0.0,
            "r_hat": float("nan"),
            "ess_bulk": float("nan"),
            "ess_tail": float("nan"),
            "flags": [],
            "note": "constant",
        }
    r_hat = float(az.rhat(values)) if num_chains > 1 and finite else float("nan")
    ess_bulk = float(az.ess(values, method="bulk")) if finite else float("nan")
    ess_tail = float(az.ess(values, method="tail")) if finite else float("nan")
    flags = []
    if not finite:
        flags.append("non-finite draws")
    if num_chains < 2:
        flags.append("R-hat needs >= 2 chains")
    elif not r_hat <= RHAT_THRESHOLD:
        flags.append(f"R-hat > {RHAT_THRESHOLD}")
    if not min(ess_bulk, ess_tail) >= min_ess:
        flags.append(f"ESS < {min_ess}")
    return {
        "name": name,
        "mean": float(np.mean(values)),
        "sd": float(np.std(values)),
        "r_hat": r_hat,
        "ess_bulk": ess_bulk,
        "ess_tail": ess_tail,
        "flags": flags,
    }


def summary_table(idata) -> list[dict[str, Any]]:
    """R-hat and ESS of the label-invariant quantities and of the continuous parameters, with
    flags.

    The label-invariant scalars (log joint, mean policy entropy, number of tables) come first,
    then every float-valued posterior variable (β, α, η, reward weights ``w``): a scalar gets
    one row; a vector one row per element (``w[3]``) up to :data:`MAX_ELEMENT_ROWS` elements,
    and beyond that one row for its worst element (largest R-hat, its own smallest ESS; ``mean``
    and ``sd`` then NaN, ``note`` says how many elements).

    Returns:
      One dict per row: ``name, mean, sd, r_hat, ess_bulk, ess_tail, flags`` (and ``note``).
    """
    num_chains = idata.posterior.sizes["chain"]
    min_ess = MIN_ESS_PER_CHAIN * num_chains
    rows = [
        _diagnostic_row(name, getattr(idata, group)[name].values, num_chains, min_ess)
        for group, name in label_invariant_variables(idata)
    ]
    for name in _continuous_parameters(idata):
        values = idata.posterior[name].values
        flat = values.reshape(values.shape[:2] + (-1,))
        element_shape = values.shape[2:]
        labels = [
            name + ("" if not element_shape else f"[{', '.join(map(str, ix))}]")
            for ix in np.ndindex(*element_shape)
        ]
        element_rows = [
            _diagnostic_row(label, flat[..., i], num_chains, min_ess)
            for i, label in enumerate(labels)
        ]
        if len(element_rows) <= MAX_ELEMENT_ROWS:
            rows += element_rows
            continue

        def badness(row):
            r = row["r_hat"]
            return (np.isnan(r) and not row.get("note"), -np.inf if np.isnan(r) else r)

        worst = dict(max(element_rows, key=badness))
        worst.update(
            name=f"{name} (worst of {len(element_rows)})",
            mean=float("nan"),
            sd=float("nan"),
            ess_bulk=min(r["ess_bulk"] for r in element_rows),
            ess_tail=min(r["ess_tail"] for r in element_rows),
            note=f"worst element {worst['name']}; smallest ESS over all elements",
        )
        worst["flags"] = sorted({f for r in element_rows for f in r["flags"]})
        rows.append(worst)
    return rows


def _quiet():
    # ArviZ 0.23's matplotlib backend triggers a deprecation warning of matplotlib 3.11.
    ctx = warnings.catch_warnings()
    ctx.__enter__()
    warnings.filterwarnings("ignore", message="Passing a dict or None as alias_mapping")
    return ctx


def plot_trace(idata, var_name: str, group: str = "sample_stats"):
    """Trace and density plot (an ``arviz.plot_trace`` figure)."""
    data = getattr(idata, group)[var_name].to_dataset()
    ctx = _quiet()
    try:
        axes = az.plot_trace(data, var_names=[var_name], compact=True, show=False)
    finally:
        ctx.__exit__(None, None, None)
    return axes.ravel()[0].figure


def plot_rank(idata, var_name: str, group: str = "sample_stats"):
    """Rank plot across chains (an ``arviz.plot_rank`` figure)."""
    data = getattr(idata, group)[var_name].to_dataset()
    ctx = _quiet()
    try:
        ax = az.plot_rank(data, var_names=[var_name], show=False)
    finally:
        ctx.__exit__(None, None, None)
    ax = np.atleast_1d(ax).ravel()[0]
    return ax.figure


def effective_sample_size(values: np.ndarray) -> float:
    """Bulk ESS of a ``[chain, draw]`` array (ArviZ's rank-normalised estimator)."""
    return float(az.ess(np.asarray(values), method="bulk"))


def draw_diagnostics(values) -> dict[str, np.ndarray]:
    """Rank-normalised split R-hat and bulk / tail ESS of every element of draws
    ``[chain, draw, *shape]`` (Vehtari et al. 2021), e.g. one parameter of many independent fits
    ``[chain, draw, num_fits]``.

    With a single chain, R-hat compares the chain's two halves (ArviZ splits each half again,
    so four quarter-chains enter it); ESS is that of the whole chain.  Constant draws (a stuck
    chain) give NaN for all three, not ArviZ's ESS of the full draw count.

    Returns:
      ``{"r_hat", "ess_bulk", "ess_tail"}``, each an array of ``shape``.

    Example:
      >>> d = draw_diagnostics(np.random.default_rng(0).normal(size=(1, 400, 3)))
      >>> d["r_hat"].shape
      (3,)
    """
    values = np.asarray(values, dtype=float)
    if values.ndim < 2 or values.shape[1] < 8:
        raise ValueError(f"values: expected draws [chain, draw ≥ 8, ...], got shape {values.shape}")
    halves = values
    if values.shape[0] == 1:
        half = values.shape[1] // 2
        halves = values[0, : 2 * half].reshape(2, half, *values.shape[2:])
    with warnings.catch_warnings():
        # constant draws: ArviZ warns of a zero variance; they are set to NaN below
        warnings.simplefilter("ignore", RuntimeWarning)
        r_hat = az.rhat(az.convert_to_dataset({"x": halves}), method="rank")["x"].values
        ds = az.convert_to_dataset({"x": values})
        ess_bulk = az.ess(ds, method="bulk")["x"].values
        ess_tail = az.ess(ds, method="tail")["x"].values
    constant = np.ptp(values, axis=(0, 1)) == 0
    return {
        name: np.where(constant, np.nan, np.asarray(v, dtype=float))
        for name, v in (("r_hat", r_hat), ("ess_bulk", ess_bulk), ("ess_tail", ess_tail))
    }


def _pareto_quiet():
    ctx = warnings.catch_warnings()
    ctx.__enter__()
    # ArviZ warns once per call when some Pareto k is large; the table's "warning" column and
    # the returned k values say the same per model.
    warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto", UserWarning)
    # ArviZ 0.23's compare sorts with pandas' deprecated inplace keyword (its own code).
    warnings.filterwarnings("ignore", "The inplace keyword in DataFrame.sort_values")
    return ctx


def loo(idata, *, pointwise: bool = False):
    """PSIS-LOO of a posterior with a ``log_likelihood`` group (``arviz.loo``): the expected
    log predictive density of a left-out *trajectory* (the pointwise term is ``log p(
    trajectory i | draw)``), its standard error and the Pareto ``k`` of every trajectory."""
    if "log_likelihood" not in idata.groups():
        raise ValueError(
            "idata: expected an InferenceData with a log_likelihood group (fit, or "
            "arviz.from_numpyro on an MCMC run of a behaviorzoo model), got groups "
            f"{list(idata.groups())}"
        )
    ctx = _pareto_quiet()
    try:
        return az.loo(idata, pointwise=pointwise)
    finally:
        ctx.__exit__(None, None, None)


def compare(posteriors: dict[str, Any], *, ic: str = "loo"):
    """``arviz.compare`` of named posteriors fitted to the same trajectories: a table ranked by
    ``elpd_loo`` (or ``elpd_waic`` with ``ic="waic"``), with the difference to the best model
    and its standard error (``dse``), the stacking weights and a warning flag.

    Args:
      posteriors: ``{name: InferenceData}``, each with a ``log_likelihood`` group over the same
        ``trajectory`` dimension (the same data).
      ic: ``"loo"`` or ``"waic"``.

    Returns:
      a ``pandas.DataFrame`` indexed by model name.
    """
    if ic not in ("loo", "waic"):
        raise ValueError(f"ic: expected 'loo' or 'waic', got {ic!r}")
    if not isinstance(posteriors, dict) or len(posteriors) < 2:
        raise ValueError(
            f"posteriors: expected a dict of at least two named posteriors, got {posteriors!r}"
        )
    sizes = {}
    for name, idata in posteriors.items():
        if "log_likelihood" not in idata.groups():
            raise ValueError(f"posteriors[{name!r}]: has no log_likelihood group")
        (var,) = list(idata.log_likelihood.data_vars)[:1] or [None]
        sizes[name] = idata.log_likelihood[var].shape[2:]
    if len(set(sizes.values())) > 1:
        raise ValueError(
            f"posteriors: the models were fitted to different data (pointwise shapes {sizes})"
        )
    ctx = _pareto_quiet()
    try:
        return az.compare(posteriors, ic=ic)
    finally:
        ctx.__exit__(None, None, None)
