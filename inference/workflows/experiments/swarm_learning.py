"""The learning loop of the Part III experiments (:mod:`.swarm_paper`), seen from inside: the
tables and figures of the IRL iterations of every learning run.

A learning run's record (``learned[r]``, built by :mod:`.swarm_paper` from its cell) holds, per
estimator of :data:`ESTIMATORS`, the :class:`~behaviorzoo.inference.swarm_irl.IRLResult` of
its IRL run and, under ``"iterations"``, the held-out end metric of every iteration's policy
(``"end" [J, rollouts]``, all rolled out with the same keys) and of the returned policies
(``"ends"``: ``it0``, ``best``, ``last``, ``mixture``).  From these:

* ``irl_iterations.csv`` -- every iteration (:func:`iteration_rows`);
* ``irl_policy_step.csv`` -- how many policy updates were near-optimal for their own reward
  (:func:`policy_step_rows`);
* ``irl_paired.csv`` -- the returned policies (:data:`RETURNED`) against iteration 0's, paired
  over learning runs (:func:`paired_rows`);
* the report's learned-reward and feature-distance figures (:func:`reward_figure`,
  :func:`margin_figure`) and its sentence on the loop (:func:`learning_text`).
"""

from __future__ import annotations

import math

import numpy as np

from behaviorzoo.inference.swarm_irl import policy_step_margins

from .. import report

__all__ = [
    "ESTIMATORS",
    "RETURNED",
    "iteration_rows",
    "learning_text",
    "margin_figure",
    "paired_rows",
    "policy_step_rows",
    "reward_figure",
]

#: the IRL estimators, and which policy of a run the paired comparison scores
ESTIMATORS = ("irl_swarm", "irl_single")
RETURNED = ("mixture", "best", "last")


def iteration_rows(learned, system):
    """irl_iterations.csv: per estimator, learning run and iteration j, the reward ``w_j``,
    the margin after j, ``w_jᵀμ_j`` and ``w_jᵀμ_k`` (k < j), the policy step's gap to the
    best earlier policy on ``w_j`` and its noise floor
    (:func:`~behaviorzoo.inference.swarm_irl.policy_step_margins`, z = 2), the mixture weight
    λ_j and the held-out end metric of π_j."""
    rows = []
    for r, res in enumerate(learned):
        for est in ESTIMATORS:
            ir = res[est]
            gap, floor = policy_step_margins(ir)
            end = res["iterations"][est]["end"]
            for j in range(len(ir.margins)):
                rows.append(
                    {
                        "method": est,
                        "run": r,
                        "iteration": j,
                        "margin": float(ir.margins[j]),
                        "distance": float(ir.distances[j]),
                        "score_own": float(ir.scores[j, j]),
                        "score_best_earlier": float(ir.scores[j, :j].max()) if j else math.nan,
                        "gap": float(gap[j - 1]) if j else math.nan,
                        "noise_floor": float(floor[j - 1]) if j else math.nan,
                        "near_optimal": bool(gap[j - 1] >= -floor[j - 1]) if j else "",
                        "mixture_weight": float(ir.mixture_weights[j]),
                        "metric_end_heldout": float(end[j].mean()),
                        "scores_earlier": " ".join(f"{x:.5g}" for x in ir.scores[j, :j]),
                        "weights": " ".join(f"{x:.5g}" for x in ir.weights_t[j]),
                    }
                )
    return rows


def policy_step_rows(iterations):
    """irl_policy_step.csv: per estimator, how many policy updates (j ≥ 1) were near-optimal
    for their own reward (gap ≥ −noise floor), and the median gap and floor."""
    out = []
    for est in ESTIMATORS:
        sel = [r for r in iterations if r["method"] == est and r["iteration"] > 0]
        gaps = np.array([r["gap"] for r in sel])
        floors = np.array([r["noise_floor"] for r in sel])
        ok = np.array([r["near_optimal"] for r in sel], dtype=bool)
        out.append(
            {
                "method": est,
                "updates": len(sel),
                "near_optimal": int(ok.sum()),
                "near_optimal_fraction": float(ok.mean()) if len(sel) else math.nan,
                "gap_median": float(np.median(gaps)) if len(sel) else math.nan,
                "noise_floor_median": float(np.median(floors)) if len(sel) else math.nan,
            }
        )
    return out


def paired_rows(learned, higher_is_better):
    """irl_paired.csv: per estimator and returned policy (mixture, best, last), the held-out
    end metric against iteration 0's policy, paired over learning runs (every policy of a run
    rolled out with the same keys): the mean improvement (returned − it0 when a larger metric
    is better, else it0 − returned) with its 95 % t interval over runs, and how many runs
    improved."""
    from scipy import stats

    sign = 1.0 if higher_is_better else -1.0
    rows = []
    for est in ESTIMATORS:
        it0 = np.array([res["iterations"][est]["ends"]["it0"].mean() for res in learned])
        for kind in RETURNED:
            got = np.array([res["iterations"][est]["ends"][kind].mean() for res in learned])
            d = sign * (got - it0)
            n = len(d)
            half = (
                float(stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / np.sqrt(n)) if n > 1 else math.nan
            )
            rows.append(
                {
                    "method": est,
                    "returned": kind,
                    "runs": n,
                    "metric_it0": float(it0.mean()),
                    "metric_returned": float(got.mean()),
                    "improvement_mean": float(d.mean()),
                    "improvement_lo": float(d.mean() - half),
                    "improvement_hi": float(d.mean() + half),
                    "runs_improved": int(np.sum(d > 0)),
                    "runs_worse": int(np.sum(d < 0)),
                }
            )
    return rows


def reward_figure(learned, system):
    """The learned rewards per estimator, against the observations' values on a linear axis:
    the start ``w₀ = μ_E/‖μ_E‖``, the reward of the best policy and the final max-margin
    weights (the QP's solution after the last policy), each the mean over learning runs with
    its 10–90 % band over runs."""
    plt = report.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), squeeze=False)
    x = np.asarray(system.observation_values(), dtype=float)
    order = np.argsort(x)
    for ax, est in zip(axes[0], ESTIMATORS, strict=True):
        kinds = {
            "start w₀": np.stack([res[est].weights_t[0] for res in learned]),
            "best policy's reward": np.stack([res[est].best_weights for res in learned]),
            "final weights": np.stack([res[est].weights for res in learned]),
        }
        for (label, w), color in zip(kinds.items(), ("0.5", "C0", "C3"), strict=True):
            lo, hi = np.quantile(w, [0.1, 0.9], axis=0)
            ax.fill_between(x[order], lo[order], hi[order], color=color, alpha=0.2, lw=0)
            ax.plot(x[order], w.mean(0)[order], color=color, lw=2, label=f"{label} (mean)")
        ax.axhline(0, color="k", lw=0.5)
        ax.set(xlabel=system.observation_label, ylabel="R(o) = wᵀφ(o)", title=est)
        ax.legend(fontsize=7)
    fig.suptitle(f"learned rewards over {len(learned)} learning runs (10–90 % bands)")
    return fig


def margin_figure(learned):
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for est, color in (("irl_swarm", "C0"), ("irl_single", "C1")):
        for i, res in enumerate(learned):
            r = res[est]
            ax.plot(
                np.arange(len(r.distances)),
                r.distances / np.linalg.norm(r.expert_mu),
                color=color,
                alpha=0.5,
                label=est if i == 0 else None,
            )
    ax.set(xlabel="IRL iteration j", ylabel="‖μ_E − μ_j‖ / ‖μ_E‖", title="feature distance")
    ax.legend(fontsize=8)
    return fig


def learning_text(step_rows, paired, system):
    """The policy-step check and the paired comparison, in words."""
    parts = []
    for r in step_rows:
        parts.append(
            f"{r['method']}: {r['near_optimal']} of {r['updates']} policy updates near-optimal "
            "for their own reward (w_jᵀμ_j ≥ max_k<j w_jᵀμ_k − 2 s.e.)"
        )
    better = "higher" if system.higher_is_better else "lower"
    for r in paired:
        parts.append(
            f"{r['method']} {r['returned']} − iteration 0 (held-out end metric, {better} is "
            f"better, sign so that > 0 is an improvement): {r['improvement_mean']:+.4f} "
            f"[{r['improvement_lo']:+.4f}, {r['improvement_hi']:+.4f}] over {r['runs']} runs"
        )
    return "; ".join(parts) + "."
