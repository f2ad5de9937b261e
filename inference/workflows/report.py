"""Self-contained HTML reports: the one page writer that the CLI, the experiments and the
notebooks share, and the posterior report of a fit.

* :func:`html_page` is the only place that writes the frame of a page (one style sheet,
  :data:`CSS`): a title, the settings the run actually used, then blocks made by
  :func:`table_html`, :func:`figure_html` and :func:`animation_html`; :func:`write_page`
  writes it atomically.  Figures are PNG and animations GIF data URIs, so a report is one
  file.
* :func:`render_report` is the report of a fitted posterior; every figure in it is drawn by
  the functions of :mod:`behaviorzoo.plots` (a notebook and a report show the same pictures),
  with the ground truth of a bundled synthetic dataset overlaid (:func:`dataset_truth`).

matplotlib is imported only when a figure is made.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from behaviorzoo.datasets.io import atomic_path
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference.numpyro.predict import (
    coclustering,
    has_draws,
    predictive_policy,
)
from behaviorzoo.inference.numpyro.predict import draws as variable_draws

from . import plots
from .plots import pyplot

__all__ = [
    "CSS",
    "animation_html",
    "dataset_truth",
    "figure_html",
    "figure_png",
    "html_page",
    "human_header",
    "partition_figure",
    "policy_figure",
    "pyplot",
    "render_report",
    "reward_figure",
    "run_settings",
    "subgoal_figure",
    "table_html",
    "visits",
    "write_page",
    "write_report",
]

#: The one style sheet of every report (CLI, experiments, notebooks).  Wide tables scroll
#: inside their box instead of running off the page.
CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 1200px; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; margin-bottom: 0.3em; } h2 { margin-top: 1.6em; border-bottom:
     1px solid #ddd; padding-bottom: 0.2em; } h3 { margin-top: 1.2em; }
.scroll { overflow-x: auto; max-width: 100%; margin: 1em 0; }
table { border-collapse: collapse; font-size: 0.92em; }
td, th { border: 1px solid #bbb; padding: 4px 10px; text-align: right; white-space: nowrap; }
th { background: #eef1f5; } td:first-child, th:first-child { text-align: left; }
tr.flag td { background: #fde2e2; }
table.meta td { text-align: left; white-space: normal; } table.meta th { text-align: left; }
figure { margin: 1em 0; } figcaption { color: #555; font-size: 0.9em; }
img { max-width: 100%; height: auto; } p.note { color: #555; font-size: 0.9em; }
"""


# --------------------------------------------------------------------------- the page writer


def figure_png(fig, dpi: int = 100) -> bytes:
    """A matplotlib figure (or the figure of axes) as PNG bytes; the figure is closed."""
    if isinstance(fig, np.ndarray):  # an array of axes (one figure)
        fig = fig.flat[0]
    if not hasattr(fig, "savefig"):  # axes: their figure
        fig = fig.figure
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return buf.getvalue()


def figure_html(fig, caption: str = "", *, alt: str | None = None) -> str:
    """A figure (matplotlib figure, axes, or PNG bytes) as an embedded image with a caption."""
    png = fig if isinstance(fig, bytes) else figure_png(fig)
    uri = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return (
        f"<figure><img alt='{html.escape(alt or caption or 'figure')}' src='{uri}'>{cap}</figure>"
    )


def animation_html(gif, caption: str = "") -> str:
    """An animation (GIF bytes or a GIF file) embedded in the page, with a caption."""
    data = gif if isinstance(gif, bytes) else Path(gif).read_bytes()
    uri = "data:image/gif;base64," + base64.b64encode(data).decode("ascii")
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return f"<figure><img alt='{html.escape(caption or 'animation')}' src='{uri}'>{cap}</figure>"


#: Words of column names spelled out in table headers.
_WORDS = {
    "num": "number of",
    "se": "s.e.",
    "sd": "sd",
    "emd": "EMD",
    "ess": "ESS",
    "ari": "ARI",
    "irl": "IRL",
    "ci": "CI",
    "pvalue": "p-value",
    "r": "r",
}


def human_header(key: str) -> str:
    """A column name as a table header: ``num_trajectories`` → ``number of trajectories``,
    ``coverage_ci_low`` → ``coverage CI low``, ``r_hat`` → ``R-hat``."""
    key = str(key)
    special = {"r_hat": "R-hat", "ess_bulk": "ESS bulk", "ess_tail": "ESS tail"}
    if key in special:
        return special[key]
    words = key.replace("-", " ").split("_")
    return " ".join(_WORDS.get(w, w) for w in words if w).replace("r hat", "R-hat")


def _cell(v) -> str:
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, float | np.floating):
        v = float(v)
        if math.isnan(v):
            return "–"
        return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"
    return html.escape(str(v))


def _mean_se_pairs(fields):
    """``{base: (mean key, se key)}`` for columns spelled ``<base>_mean`` and ``<base>_se``."""
    return {
        k[: -len("_mean")]: (k, k[: -len("_mean")] + "_se")
        for k in fields
        if k.endswith("_mean") and k[: -len("_mean")] + "_se" in fields
    }


def table_html(rows: list[dict], *, headers: dict | None = None, flag_key=None) -> str:
    """``rows`` (dicts; a key a row lacks is an empty cell) as a table that scrolls inside its
    box.  Columns ``x_mean`` and ``x_se`` become one column ``x (mean ± s.e.)``; headers are
    :func:`human_header` unless ``headers`` names them; a row whose ``flag_key`` is true is
    highlighted."""
    fields = list(dict.fromkeys(k for r in rows for k in r if k != flag_key))
    pairs = _mean_se_pairs(fields)
    merged = {se for _, se in pairs.values()}
    columns = []
    for k in fields:
        if k in merged:
            continue
        base = k[: -len("_mean")] if k.endswith("_mean") else None
        columns.append(("pair", base) if base in pairs else ("one", k))
    headers = headers or {}

    def head(col):
        kind, k = col
        if kind == "pair":
            return headers.get(k, human_header(k)) + " (mean ± s.e.)"
        return headers.get(k, human_header(k))

    def value(r, col):
        kind, k = col
        if kind == "one":
            return _cell(r.get(k, ""))
        m, s = pairs[k]
        if r.get(m, "") == "":
            return ""
        return f"{_cell(r[m])} ± {_cell(r.get(s, float('nan')))}"

    out = ["<div class='scroll'><table>"]
    out.append("<tr>" + "".join(f"<th>{html.escape(head(c))}</th>" for c in columns) + "</tr>")
    for r in rows:
        cls = " class='flag'" if flag_key and r.get(flag_key) else ""
        out.append(f"<tr{cls}>" + "".join(f"<td>{value(r, c)}</td>" for c in columns) + "</tr>")
    out.append("</table></div>")
    return "".join(out)


def _settings_html(settings: dict) -> str:
    body = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
        for k, v in settings.items()
    )
    return f"<div class='scroll'><table class='meta'>{body}</table></div>"


def html_page(title: str, blocks, *, settings: dict | None = None, intro: str = "") -> str:
    """One report page: ``title``, the ``settings`` table (what the run used), ``intro`` (HTML)
    and the HTML ``blocks`` in order, with the one style sheet :data:`CSS`."""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if settings:
        parts.append(_settings_html(settings))
    if intro:
        parts.append(f"<p>{intro}</p>")
    parts.extend(blocks)
    parts.append("</body></html>")
    return "\n".join(parts)


def write_page(path: str | os.PathLike, text: str) -> None:
    """Write an HTML page atomically (whole or not at all)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


# --------------------------------------------------------------------------- ground truth


def _observed_shape(idata):
    states = idata.observed_data["states"]
    return tuple(states.shape), "actions" in idata.observed_data


def dataset_truth(idata, source: str | None = None) -> dict[str, Any]:
    """What a bundled synthetic dataset knows about the fit's demonstrations: ``name``,
    ``expert_policy [S, A]``, ``true_subgoals [K]`` and ``true_partition [S]`` (those known).

    ``source`` names the dataset (the CLI's ``--data``); without it the bundled dataset whose
    demonstrations equal the fit's observed data is found.  Nothing is returned (``{}``) when
    the data are not a bundled dataset or the fit's MDP is not the dataset's.
    """
    from behaviorzoo.datasets import registry, subgoal_tasks

    names = registry.dataset_names()
    if source is None:
        shape, has_actions = _observed_shape(idata)
        names = [
            n
            for n in names
            if (registry.DATASETS[n].num_trajectories, registry.DATASETS[n].length) == shape[:2]
            and registry.DATASETS[n].keep_actions == has_actions
        ]
    elif source not in names:
        return {}
    for name in names if source is None else [source]:
        ds = registry.load_dataset(name)
        observed = np.asarray(idata.observed_data["states"].values)
        if source is None and not np.array_equal(np.asarray(ds.demos.states), observed):
            continue
        out: dict[str, Any] = {"name": name}
        coords = idata.constant_data.get("coords")
        same_mdp = (
            coords is not None
            and getattr(ds.mdp, "coords", None) is not None
            and np.allclose(np.asarray(coords.values), np.asarray(ds.mdp.coords))
        )
        if not same_mdp:
            return out
        expert = ds.expert_policy
        if expert is not None and not callable(expert):
            out["expert_policy"] = np.asarray(expert, dtype=float)
        task = {
            "subgoal-grid": subgoal_tasks.subgoal_gridworld,
            "subgoal-loop": subgoal_tasks.loop_task,
        }
        if name in task:
            t = task[name]()
            out["true_subgoals"] = np.asarray(t.goals)
            if t.assignment is not None:
                out["true_partition"] = np.asarray(t.assignment)
        return out
    return {}


# --------------------------------------------------------------------------- settings


def _prior_text(spec: dict) -> str:
    spec = dict(spec)
    name = spec.pop("prior", "?")
    for k in ("class", "num_customers", "num_slots"):
        spec.pop(k, None)
    args = ", ".join(f"{k}={'sampled' if v is None else v}" for k, v in spec.items())
    return f"{name}({args})"


def run_settings(idata, source: str | None = None) -> dict[str, str]:
    """The settings a fit actually used, from its attributes: model, every model argument
    (``model_arguments``, else ``model_kwargs``), the prior with its parameters
    (``sampled``: given a hyperprior among the model arguments), the kernel and its blocks,
    chains, draws, warm-up, thinning, seed and the data source."""
    post = idata.posterior
    attrs = dict(post.attrs)
    out = {"model": attrs.get("model", "?")}
    if "model_arguments" in attrs:
        try:
            args = json.loads(attrs["model_arguments"])
            out["model arguments"] = ", ".join(f"{k}={v}" for k, v in args.items()) or "none"
        except (TypeError, ValueError):
            out["model arguments"] = str(attrs["model_arguments"])
    else:
        out["model arguments"] = attrs.get("model_kwargs", "") or "none"
    if attrs.get("prior_spec"):
        try:
            out["prior"] = _prior_text(json.loads(attrs["prior_spec"]))
        except (TypeError, ValueError):
            out["prior"] = str(attrs["prior_spec"])
    if attrs.get("dirichlet_scale") not in (None, ""):
        out["Dirichlet scale"] = attrs["dirichlet_scale"]
    out["kernel"] = attrs.get("kernel", "?")
    if attrs.get("blocks"):
        out["kernel blocks"] = attrs["blocks"]
    out["chains × draws"] = f"{post.sizes['chain']} × {post.sizes['draw']}"
    out["warm-up"] = str(attrs.get("num_warmup", "?"))
    out["thinning"] = str(attrs.get("thinning", 1))
    out["seed"] = str(attrs.get("seed", "?"))
    out["data"] = source or attrs.get("data", "") or "not recorded"
    obs, cd = idata.observed_data, idata.constant_data
    out["trajectories × steps"] = " × ".join(map(str, obs["states"].shape[:2]))
    if "num_states" in cd:
        sizes = [int(np.asarray(cd[k].values).ravel()[0]) for k in ("num_states", "num_actions")]
        out["states × actions"] = f"{sizes[0]} × {sizes[1]}"
    if "latent_mask" in cd:
        out["latent actions"] = str(int(np.asarray(cd["latent_mask"].values).sum()))
    return out


# --------------------------------------------------------------------------- figures


def visits(idata, num_states: int) -> np.ndarray:
    """Visits of every state in the fit's observed trajectories ``[S]`` (zeros if continuous)."""
    obs = idata.observed_data
    states = np.asarray(obs["states"].values)
    mask = np.asarray(obs["mask"].values).astype(bool)
    if states.ndim != 2:
        return np.zeros(num_states)
    return np.bincount(states[mask].astype(int), minlength=num_states).astype(float)


def _panels(n, width=5.6, height=4.8):
    fig, axes = pyplot().subplots(1, n, figsize=(width * n, height), layout="constrained")
    return fig, np.atleast_1d(axes)


def policy_figure(policy, sd, coords, displacement, visits, expert=None):
    """Three panels (:mod:`behaviorzoo.plots`): the policy (arrows over its entropy on a 2-D
    grid, else bars; the ``expert`` overlaid), its posterior sd averaged over actions, and the
    visits of every state in the data."""
    fig, axes = _panels(3)
    plots.plot_policy(policy, coords=coords, displacement=displacement, expert=expert, ax=axes[0])
    plots.plot_state_map(
        sd.mean(-1),
        coords,
        label="posterior sd of π(a|s), mean over a",
        cmap="magma",
        ax=axes[1],
        title="uncertainty",
    )
    plots.plot_state_map(
        visits, coords, label="visits in the data (count)", cmap="Greys", ax=axes[2], title="data"
    )
    return fig


def _neighbour_boundary(co, coords):
    """``P(a 4-neighbour sits at another table)`` per grid state ``[S]``."""
    spacing = plots.base.grid_spacing(coords)
    d = np.sqrt(((coords[:, None] - coords[None]) ** 2).sum(-1))
    adj = (d <= spacing * 1.01) & ~np.eye(len(coords), dtype=bool)
    return np.where(adj, 1 - co, 0).sum(1) / np.maximum(adj.sum(1), 1)


def partition_figure(idata, coords=None, truth=None):
    """The best draw's partition (with the ``truth`` overlaid), the probability that a grid
    neighbour sits at another table, the co-clustering matrix and the number of tables."""
    co = coclustering(idata)
    grid = coords is not None and coords.shape == (co.shape[0], 2)
    fig, axes = _panels(4 if grid else 3, width=5.0)
    plots.plot_partition(idata, truth=truth, ax=axes[0])
    k = 1
    if grid:
        plots.plot_state_map(
            _neighbour_boundary(co, coords),
            coords,
            cmap="magma",
            ax=axes[1],
            label="P(a neighbour sits at another table)",
            title="boundaries",
        )
        k = 2
    plots.plot_coclustering(idata, ax=axes[k])
    plots.plot_num_tables(idata, ax=axes[k + 1])
    return fig


def subgoal_figure(idata, coords=None, true_subgoals=None, true_partition=None):
    """The subgoal posterior (true subgoals as stars), the best draw's partition of the
    customers (states, or the trajectories' steps: the segmentation into intentions; the true
    partition overlaid) and the number of tables."""
    fig, axes = _panels(3, width=5.4)
    plots.plot_subgoals(idata, true_subgoals=true_subgoals, ax=axes[0])
    z_len = variable_draws(idata, "partition").shape[-1]
    truth = true_partition if true_partition is not None and len(true_partition) == z_len else None
    plots.plot_partition(idata, truth=truth, ax=axes[1])
    plots.plot_num_tables(idata, ax=axes[2])
    return fig


def reward_figure(idata, coords=None):
    """Posterior mean and sd of the reward per state (a state-action reward by its mean over
    actions), :func:`behaviorzoo.plots.plot_state_map`."""
    pred = idata.predictive
    mean, sd = np.asarray(pred["reward_mean"].values), np.asarray(pred["reward_sd"].values)
    note = ""
    if mean.ndim == 2:
        mean, sd, note = mean.mean(-1), sd.mean(-1), ", mean over actions"
    draws = idata.posterior.attrs.get("predictive_draws", "?")
    fig, axes = _panels(2)
    plots.plot_state_map(
        mean,
        coords,
        label=f"posterior mean of R(s){note} (reward units)",
        cmap="RdBu_r",
        symmetric=True,
        ax=axes[0],
        title=f"{draws} draws",
    )
    plots.plot_state_map(
        sd,
        coords,
        label=f"posterior sd of R(s){note} (reward units)",
        cmap="magma",
        ax=axes[1],
        title=f"{draws} draws",
    )
    return fig


def _convergence_rows(idata) -> list[dict]:
    rows, seen = [], set()
    for r in diagnostics.summary_table(idata):
        if r["name"] in seen:  # a quantity listed twice by the summary is shown once
            continue
        seen.add(r["name"])
        ess = r["ess_bulk"]
        mcse = r["sd"] / math.sqrt(ess) if ess and ess > 0 and not math.isnan(ess) else math.nan
        rows.append(
            {
                "quantity": r["name"],
                "posterior_mean": r["mean"],
                "posterior_se": mcse,
                "sd": r["sd"],
                "r_hat": r["r_hat"],
                "ess_bulk": r["ess_bulk"],
                "ess_tail": r["ess_tail"],
                "flags": "; ".join(r["flags"]) or r.get("note", "ok"),
                "_flag": bool(r["flags"]),
            }
        )
    return rows


_CONVERGENCE_HEADERS = {"posterior": "posterior", "sd": "posterior sd"}


def render_report(idata, *, title: str = "behaviorzoo posterior report", source=None) -> str:
    """The report of a fitted posterior as one HTML string (figures embedded as PNG).

    ``source`` names the data (a bundled dataset's name, or a file): it is shown in the
    settings, and a bundled synthetic dataset's ground truth (expert policy, true subgoals,
    true partition) is overlaid on the figures; without it the bundled dataset whose
    demonstrations the fit saw is recognised when there is one.
    """
    posterior, cd = idata.posterior, idata.constant_data
    truth = dataset_truth(idata, source)
    settings = run_settings(idata, source or truth.get("name"))
    policy, sd = predictive_policy(idata, return_sd=True)
    S = policy.shape[0]
    coords = np.asarray(cd["coords"].values) if "coords" in cd else None
    disp = np.asarray(cd["action_displacement"].values) if "action_displacement" in cd else None
    counts = visits(idata, S)
    expert = truth.get("expert_policy")
    if expert is not None and expert.shape != policy.shape:
        expert = None
    known = [
        k.replace("_", " ")
        for k in ("expert_policy", "true_subgoals", "true_partition")
        if k in truth
    ]
    blocks = [
        "<h2>Convergence (label-invariant quantities and continuous parameters)</h2>",
        table_html(_convergence_rows(idata), headers=_CONVERGENCE_HEADERS, flag_key="_flag"),
        f"<p class='note'>Posterior mean ± its Monte Carlo standard error (sd / √ESS bulk). "
        f"Flags: R-hat &gt; {diagnostics.RHAT_THRESHOLD}, or bulk/tail ESS below "
        f"{diagnostics.MIN_ESS_PER_CHAIN} per chain.</p>",
    ]
    if known:
        blocks.append(
            f"<p class='note'>Ground truth of the dataset {html.escape(truth['name'])}"
            f" overlaid: {html.escape(', '.join(known))}.</p>"
        )
    blocks += [
        "<h2>Posterior predictive policy</h2>",
        figure_html(
            policy_figure(policy, sd, coords, disp, counts, expert=expert),
            "predictive policy (black arrows: its mean move; red: the expert's, where known)"
            if disp is not None
            else "predictive policy",
        ),
    ]
    pred = idata.predictive if "predictive" in idata.groups() else None
    if pred is not None and "reward_mean" in pred:
        blocks += [
            "<h2>Reward (posterior mean and sd per state)</h2>",
            figure_html(reward_figure(idata, coords), "reward"),
        ]
    if pred is not None and "subgoal_posterior" in pred:
        blocks += [
            "<h2>Subgoals</h2>",
            figure_html(
                subgoal_figure(
                    idata, coords, truth.get("true_subgoals"), truth.get("true_partition")
                ),
                "subgoals",
            ),
        ]
        if "current_policy" in pred and coords is not None:
            R = pred["current_policy"].shape[0]
            cur = np.asarray(pred["current_policy"].values[R - 1])
            blocks += [
                "<h3>Current intention of the last trajectory: its policy field over all "
                "states</h3>",
                figure_html(
                    policy_figure(cur, np.zeros_like(cur), coords, disp, counts),
                    "current intention",
                ),
            ]
    if has_draws(idata, "partition") and "subgoal_posterior" not in (
        pred if pred is not None else {}
    ):
        blocks += [
            "<h2>Partition (the learned state representation)</h2>",
            figure_html(partition_figure(idata, coords, truth.get("true_partition")), "partition"),
        ]
    blocks.append("<h2>Traces and ranks</h2>")
    for group, name in diagnostics.label_invariant_variables(idata):
        blocks.append(f"<h3>{html.escape(name)}</h3>")
        blocks.append(figure_html(diagnostics.plot_trace(idata, name, group), alt=f"trace {name}"))
        if posterior.sizes["chain"] > 1:
            blocks.append(
                figure_html(diagnostics.plot_rank(idata, name, group), alt=f"rank {name}")
            )
    return html_page(title, blocks, settings=settings)


def write_report(idata, path: str | os.PathLike, **kwargs) -> None:
    """Render the report of ``idata`` (:func:`render_report`'s keywords) and write it
    atomically."""
    write_page(path, render_report(idata, **kwargs))
