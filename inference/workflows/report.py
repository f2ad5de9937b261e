"""Self-contained HTML diagnostics reports (images embedded) and the pictures in them.

matplotlib is imported only when a report or figure is made.
"""

from __future__ import annotations

import base64
import html
import io
import os
from typing import Any

import numpy as np

from behaviorzoo.datasets.io import atomic_path
from behaviorzoo.inference import diagnostics
from behaviorzoo.inference.numpyro.predict import (
    coclustering,
    predictive_policy,
    representative_partition,
)


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    pyplot().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(alt: str, fig) -> str:
    return f"<img alt='{html.escape(alt)}' src='data:image/png;base64,{_png(fig)}'>"


def visits(idata, num_states: int) -> np.ndarray:
    obs = idata.observed_data
    states = np.asarray(obs["states"].values)
    mask = np.asarray(obs["mask"].values).astype(bool)
    if states.ndim != 2:
        return np.zeros(num_states)
    return np.bincount(states[mask].astype(int), minlength=num_states).astype(float)


def policy_figure(policy: np.ndarray, sd: np.ndarray, coords, displacement, visits):
    """Arrow field of the expected move under ``policy`` over an entropy map; uncertainty map.

    The arrow at state ``s`` is ``Σ_a (π(a|s) − 1/A) E[x(s') − x(s) | s, a]``: the mean
    displacement the policy produces through the known dynamics, less the drift that every
    action shares (e.g. walls pushing inwards), so a uniform policy draws no arrow.  It works
    for any action set.
    """
    plt = pyplot()
    S, A = policy.shape
    entropy = -np.sum(policy * np.log(np.clip(policy, 1e-300, None)), -1) / np.log(A)
    uncertainty = sd.mean(-1)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    if coords is None or coords.shape[1] != 2:
        im = axes[0].imshow(policy.T, aspect="auto", cmap="viridis", interpolation="nearest")
        axes[0].set(xlabel="state", ylabel="action", title="predictive policy π̂(a|s)")
        fig.colorbar(im, ax=axes[0])
        im = axes[1].imshow(sd.T, aspect="auto", cmap="magma", interpolation="nearest")
        axes[1].set(xlabel="state", ylabel="action", title="posterior sd of π(a|s)")
        fig.colorbar(im, ax=axes[1])
        axes[2].bar(np.arange(S), visits)
        axes[2].set(xlabel="state", ylabel="visits", title="visits in the data")
        return fig
    x, y = coords[:, 0], coords[:, 1]
    spacing = np.min(np.diff(np.unique(x))) if len(np.unique(x)) > 1 else 1.0
    size = (300.0 / max(np.ptp(x) / spacing + 1, 1)) ** 2
    panels = [
        (entropy, "viridis", "π̂ (mean move) over normalised entropy", None),
        (uncertainty, "magma", "posterior sd of π(a|s), mean over a", None),
        (visits, "Greys", "visits in the data", None),
    ]
    for ax, (values, cmap, title, lim) in zip(axes, panels, strict=True):
        sc = ax.scatter(
            x,
            y,
            c=values,
            cmap=cmap,
            marker="s",
            s=size,
            linewidths=0,
            vmin=None if lim is None else lim[0],
            vmax=None if lim is None else lim[1],
        )
        fig.colorbar(sc, ax=ax, shrink=0.85)
        ax.set_aspect("equal")
        ax.set_title(title)
    if displacement is not None:
        move = np.einsum("sa,sad->sd", policy - 1.0 / A, displacement)
        longest = max(float(np.linalg.norm(move, axis=1).max()), 1e-12)
        axes[0].quiver(
            x,
            y,
            move[:, 0],
            move[:, 1],
            color="black",
            angles="xy",
            scale_units="xy",
            scale=longest / (0.9 * spacing),
            width=0.005,
            pivot="middle",
        )
    visited = visits > 0
    axes[1].scatter(x[visited], y[visited], s=4, c="cyan", label="visited")
    axes[1].legend(loc="upper right", fontsize=7)
    return fig


def partition_figure(idata, coords):
    """Partition map (best draw), boundary probability, co-clustering, number of tables."""
    plt = pyplot()
    z = representative_partition(idata)
    co = coclustering(idata)
    M = len(z)
    fig, axes = plt.subplots(1, 4, figsize=(21, 5))
    grid = coords is not None and coords.shape[0] == M and coords.shape[1] == 2
    if grid:
        x, y = coords[:, 0], coords[:, 1]
        spacing = np.min(np.diff(np.unique(x))) if len(np.unique(x)) > 1 else 1.0
        size = (260.0 / max(np.ptp(x) / spacing + 1, 1)) ** 2
        # Shuffle colours so that neighbouring tables differ.
        colours = np.random.default_rng(0).permutation(max(z.max() + 1, 1))[z]
        axes[0].scatter(x, y, c=colours, cmap="tab20", marker="s", s=size, linewidths=0)
        axes[0].set_aspect("equal")
        d = np.sqrt(((coords[:, None] - coords[None]) ** 2).sum(-1))
        adj = (d <= spacing * 1.01) & ~np.eye(M, dtype=bool)
        boundary = np.where(adj, 1 - co, 0).sum(1) / np.maximum(adj.sum(1), 1)
        sc = axes[1].scatter(
            x, y, c=boundary, cmap="magma", marker="s", s=size, linewidths=0, vmin=0, vmax=1
        )
        fig.colorbar(sc, ax=axes[1], shrink=0.85)
        axes[1].set_aspect("equal")
    else:
        axes[0].plot(z, ".")
        axes[0].set(xlabel="customer", ylabel="table")
        axes[1].axis("off")
    axes[0].set_title(f"partition of the best draw ({z.max() + 1} tables)")
    axes[1].set_title("P(a neighbour sits at another table)")
    order = np.argsort(z, kind="stable")
    im = axes[2].imshow(
        co[np.ix_(order, order)], cmap="Blues", vmin=0, vmax=1, interpolation="nearest"
    )
    fig.colorbar(im, ax=axes[2], shrink=0.85)
    axes[2].set_title("co-clustering P(z_i = z_j), sorted by the best draw")
    nt = idata.posterior["num_tables"].values.ravel()
    axes[3].hist(nt, bins=np.arange(nt.min(), nt.max() + 2) - 0.5, color="0.4")
    axes[3].set(title="posterior of the number of tables", xlabel="tables")
    return fig


def _customers_are_states(idata) -> bool:
    cd = idata.constant_data
    if "step_state" not in cd:
        return False
    cust = np.asarray(cd["customer_index"].values)
    return bool(np.array_equal(cust, np.asarray(cd["step_state"].values)))


def grid_scatter(ax, coords, values, cmap, **kw):
    x, y = coords[:, 0], coords[:, 1]
    spacing = np.min(np.diff(np.unique(x))) if len(np.unique(x)) > 1 else 1.0
    size = (260.0 / max(np.ptp(x) / spacing + 1, 1)) ** 2
    sc = ax.scatter(x, y, c=values, cmap=cmap, marker="s", s=size, linewidths=0, **kw)
    ax.set_aspect("equal")
    return sc


def subgoal_figure(idata, coords):
    """Subgoal posterior heat map, the best draw's table subgoals, and the segmentation.

    * left: ``P(g)`` averaged over customers of ``p(g | D_{table})`` -- where the
      demonstrations' subgoals are, with its uncertainty;
    * middle: every table of the best draw (highest log joint) and its sampled subgoal (star);
    * right (customers are time steps): each trajectory's steps coloured by the table
      (intention) of the best draw -- the segmentation into intentions.
    """
    plt = pyplot()
    pred, cd = idata.predictive, idata.constant_data
    post = np.asarray(pred["subgoal_posterior"].values)
    cand = np.asarray(cd["candidates"].values)
    S = pred["policy"].shape[0]
    marginal = np.zeros(S)
    marginal[cand] = post.mean(0)
    lj = idata.sample_stats["log_joint"].values.reshape(-1)
    best = int(np.argmax(lj))
    z = idata.posterior["partition"].values.reshape((lj.shape[0], -1))[best]
    goals = idata.posterior["subgoal"].values.reshape((lj.shape[0], -1))[best]
    on_grid = coords is not None and coords.shape[1] == 2
    by_state = _customers_are_states(idata)
    fig, axes = plt.subplots(1, 3, figsize=(18, 5))
    colours = np.random.default_rng(0).permutation(max(int(z.max()) + 1, 1))
    if on_grid:
        sc = grid_scatter(axes[0], coords, marginal, "inferno", vmin=0)
        fig.colorbar(sc, ax=axes[0], shrink=0.85)
        if by_state:
            grid_scatter(axes[1], coords, colours[z], "tab20")
        else:
            axes[1].scatter(coords[:, 0], coords[:, 1], c="0.9", marker="s")
            axes[1].set_aspect("equal")
        for k in np.unique(z):
            g = int(goals[np.flatnonzero(z == k)[0]])
            axes[1].scatter(
                coords[g, 0],
                coords[g, 1],
                marker="*",
                s=260,
                edgecolors="black",
                c=[plt.get_cmap("tab20")(colours[k] % 20 / 19)],
            )
    else:
        axes[0].bar(np.arange(S), marginal)
        axes[0].set(xlabel="state", ylabel="posterior")
        axes[1].plot(goals, ".")
        axes[1].set(xlabel="customer", ylabel="subgoal")
    axes[0].set_title("subgoal posterior (mean over customers)")
    axes[1].set_title(f"best draw: {len(np.unique(z))} tables and their subgoals (stars)")
    mask = np.asarray(idata.observed_data["mask"].values).astype(bool)
    if by_state:
        axes[2].hist(idata.posterior["num_tables"].values.ravel(), color="0.4")
        axes[2].set(title="posterior of the number of tables", xlabel="tables")
    else:
        seg = np.full(mask.shape, np.nan)
        seg[mask] = colours[z] % 20
        axes[2].imshow(seg, aspect="auto", cmap="tab20", vmin=0, vmax=19, interpolation="nearest")
        axes[2].set(
            xlabel="time step",
            ylabel="trajectory",
            title="segmentation into intentions (best draw)",
        )
    return fig


def reward_figure(idata, coords):
    """Posterior mean and sd of the reward per state (maps on a 2-D grid, else bars).

    A state-action reward ``R(s, a)`` is shown by its mean over actions.
    """
    plt = pyplot()
    pred = idata.predictive
    mean = np.asarray(pred["reward_mean"].values)
    sd = np.asarray(pred["reward_sd"].values)
    note = ""
    if mean.ndim == 2:
        mean, sd, note = mean.mean(-1), sd.mean(-1), " (mean over actions)"
    draws = idata.posterior.attrs.get("predictive_draws", "?")
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    titles = (f"posterior mean of R(s){note}", f"posterior sd of R(s){note}")
    for ax, values, cmap, title in zip(axes, (mean, sd), ("RdBu_r", "magma"), titles, strict=True):
        if coords is not None and coords.shape[1] == 2:
            lim = float(np.abs(values).max()) or 1.0
            kw = {"vmin": -lim, "vmax": lim} if cmap == "RdBu_r" else {"vmin": 0}
            sc = grid_scatter(ax, coords, values, cmap, **kw)
            fig.colorbar(sc, ax=ax, shrink=0.85)
        else:
            ax.bar(np.arange(len(values)), values, color="0.4")
            ax.set(xlabel="state")
        ax.set_title(f"{title}, {draws} draws")
    return fig


def _split_rhat(x: np.ndarray) -> float:
    """Split R-hat (Gelman et al. 2013, BDA3 §11.4) of ``[chain, draw]`` draws."""
    half = x.shape[1] // 2
    if x.shape[0] * 2 < 2 or half < 2:
        return float("nan")
    chains = np.concatenate([x[:, :half], x[:, half : 2 * half]], 0)
    n = chains.shape[1]
    within = chains.var(axis=1, ddof=1).mean()
    between = n * chains.mean(axis=1).var(ddof=1)
    if within == 0:
        return float("nan")
    return float(np.sqrt(((n - 1) / n * within + between / n) / within))


def _weights_table_html(idata, max_rows: int = 30) -> str:
    """Mean, sd, split R-hat and bulk ESS of every sampled scalar (the reward weights, β),
    at most ``max_rows`` of them (the rest are summarised by the reward maps)."""
    rows = []
    num_chains = idata.posterior.sizes["chain"]
    for name, var in idata.posterior.data_vars.items():
        values = np.asarray(var.values)
        flat = values.reshape(values.shape[:2] + (-1,))
        for i in range(flat.shape[-1]):
            x = flat[..., i]
            label = name if flat.shape[-1] == 1 and values.ndim == 2 else f"{name}[{i}]"
            ess = diagnostics.effective_sample_size(x) if np.ptp(x) > 0 else float("nan")
            r_hat = _split_rhat(x) if num_chains > 1 else float("nan")
            flags = []
            if num_chains > 1 and not r_hat <= diagnostics.RHAT_THRESHOLD:
                flags.append(f"R-hat > {diagnostics.RHAT_THRESHOLD}")
            if not ess >= diagnostics.MIN_ESS_PER_CHAIN * num_chains:
                flags.append("low ESS")
            rows.append((label, x.mean(), x.std(), r_hat, ess, flags))
    shown = rows[:max_rows]
    cells = []
    for n, m, s, r, e, f in shown:
        cls = ' class="flag"' if f else ""
        cells.append(
            f"<tr{cls}><td>{html.escape(n)}</td><td>{m:.4g}</td><td>{s:.3g}</td>"
            f"<td>{r:.4f}</td><td>{e:.0f}</td><td>{html.escape('; '.join(f) or 'ok')}</td></tr>"
        )
    body = "".join(cells)
    head = "<tr><th>weight</th><th>mean</th><th>sd</th><th>split R-hat</th><th>ESS bulk</th>"
    head += "<th>flags</th></tr>"
    more = f"<p>{len(rows) - len(shown)} more not shown.</p>" if len(rows) > len(shown) else ""
    diverging = idata.sample_stats.get("diverging")
    div = (
        f"<p>Divergent transitions: {int(diverging.values.sum())}.</p>"
        if diverging is not None
        else ""
    )
    return f"<table>{head}{body}</table>{more}{div}"


def _table_html(rows: list[dict[str, Any]]) -> str:
    head = (
        "<tr><th>quantity</th><th>mean</th><th>sd</th><th>R-hat</th><th>ESS bulk</th>"
        "<th>ESS tail</th><th>flags</th></tr>"
    )
    body = []
    for r in rows:
        cls = ' class="flag"' if r["flags"] else ""
        body.append(
            f"<tr{cls}><td>{html.escape(r['name'])}</td><td>{r['mean']:.4g}</td>"
            f"<td>{r['sd']:.3g}</td><td>{r['r_hat']:.4f}</td><td>{r['ess_bulk']:.0f}</td>"
            f"<td>{r['ess_tail']:.0f}</td>"
            f"<td>{html.escape('; '.join(r['flags']) or r.get('note', 'ok'))}</td></tr>"
        )
    return f"<table>{head}{''.join(body)}</table>"


CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
td, th { border: 1px solid #bbb; padding: 4px 10px; text-align: right; }
th { background: #eee; } tr.flag td { background: #fde2e2; }
img { max-width: 100%; } .meta td { text-align: left; }
"""


def render_report(idata, *, title: str = "behaviorzoo posterior report") -> str:
    """The report as one HTML string (all figures embedded as PNG data URIs)."""
    posterior = idata.posterior
    cd = idata.constant_data
    attrs = dict(posterior.attrs)
    policy, sd = predictive_policy(idata, return_sd=True)
    S = policy.shape[0]
    coords = np.asarray(cd["coords"].values) if "coords" in cd else None
    disp = np.asarray(cd["action_displacement"].values) if "action_displacement" in cd else None
    counts = visits(idata, S)
    rows = diagnostics.summary_table(idata)
    meta = {
        "model": attrs.get("model", "?"),
        "kernel": attrs.get("kernel", "?"),
        "chains": posterior.sizes["chain"],
        "draws per chain": posterior.sizes["draw"],
        "warm-up": attrs.get("num_warmup", "?"),
        "seed": attrs.get("seed", "?"),
        "states x actions": f"{S} x {policy.shape[1]}",
        "trajectories": idata.observed_data["states"].shape[0],
        "latent actions": int(np.asarray(cd["latent_mask"].values).sum())
        if "latent_mask" in cd
        else 0,
        "model arguments": attrs.get("model_kwargs", ""),
    }
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>",
        "<table class='meta'>",
        *(
            f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
            for k, v in meta.items()
        ),
        "</table><h2>Convergence (label-invariant quantities and continuous parameters)</h2>",
        _table_html(rows),
        f"<p>Flags: R-hat &gt; {diagnostics.RHAT_THRESHOLD}, or bulk/tail ESS below "
        f"{diagnostics.MIN_ESS_PER_CHAIN} per chain.</p>",
        "<h2>Posterior predictive policy</h2>",
        _img("policy", policy_figure(policy, sd, coords, disp, counts)),
    ]
    if "predictive" in idata.groups() and "reward_mean" in idata.predictive:
        parts += [
            "<h2>Reward (posterior mean and sd per state)</h2>",
            _img("reward", reward_figure(idata, coords)),
            "<h3>Reward weights</h3>",
            _weights_table_html(idata),
        ]
    if "predictive" in idata.groups() and "subgoal_posterior" in idata.predictive:
        parts += [
            "<h2>Subgoals</h2>",
            _img("subgoals", subgoal_figure(idata, coords)),
        ]
        pred = idata.predictive
        if "current_policy" in pred and coords is not None:
            R = pred["current_policy"].shape[0]
            parts.append(
                "<h3>Current intention of the last trajectory: its policy field over all "
                "states (left), and the next-step predictive</h3>"
            )
            cur = np.asarray(pred["current_policy"].values[R - 1])
            parts.append(
                _img("current", policy_figure(cur, np.zeros_like(cur), coords, disp, counts))
            )
    if "partition" in posterior:
        parts += [
            "<h2>Partition (the learned state representation)</h2>",
            _img("partition", partition_figure(idata, coords)),
        ]
    parts.append("<h2>Traces and ranks</h2>")
    for group, name in diagnostics.label_invariant_variables(idata):
        parts.append(f"<h3>{html.escape(name)}</h3>")
        parts.append(_img(f"trace {name}", diagnostics.plot_trace(idata, name, group)))
        if posterior.sizes["chain"] > 1:
            parts.append(_img(f"rank {name}", diagnostics.plot_rank(idata, name, group)))
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(idata, path: str | os.PathLike, **kwargs) -> None:
    """Render and write the report atomically."""
    text = render_report(idata, **kwargs)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
