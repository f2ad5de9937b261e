"""behaviorzoo.plots on toy inputs: each function returns labelled axes, draws what it claims,
and rejects bad input with an error that names the argument."""

import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.quiver import Quiver  # noqa: E402

from behaviorzoo import plots  # noqa: E402
from behaviorzoo.datasets import gridworld  # noqa: E402
from behaviorzoo.datasets.swarm import VicsekState  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def labelled(ax):
    return bool(ax.get_xlabel()) and bool(ax.get_ylabel())


def colorbar_labels(ax):
    """Labels of the colour bars drawn for ``ax`` (the extra axes of its figure)."""
    return [a.get_ylabel() for a in ax.figure.axes if a is not ax and a.get_label() == "<colorbar>"]


def quivers(ax):
    return [c for c in ax.collections if isinstance(c, Quiver)]


@pytest.fixture(scope="module")
def grid():
    mdp = gridworld(4, 3, actions=4, slip=0.1)
    rng = np.random.default_rng(0)
    policy = rng.dirichlet(np.ones(4), size=mdp.num_states)
    return mdp, policy


def test_public_names_are_exported():
    assert set(plots.__all__) >= {
        "plot_policy", "plot_partition", "plot_coclustering", "plot_subgoals", "plot_swarm",
        "animate_swarm", "plot_density", "animate_density", "plot_order_parameter", "plot_sbc",
    }  # fmt: skip
    assert all(callable(getattr(plots, n)) for n in plots.__all__)


def test_plot_policy_draws_one_arrow_per_state_and_the_expert(grid):
    mdp, policy = grid
    expert = np.eye(4)[np.arange(mdp.num_states) % 4]
    disp = np.asarray(mdp.action_displacement())
    ax = plots.plot_policy(policy, coords=np.asarray(mdp.coords), displacement=disp, expert=expert)
    arrows = quivers(ax)
    assert len(arrows) == 2 and all(q.N == mdp.num_states for q in arrows)
    assert labelled(ax) and any("entropy" in lab for lab in colorbar_labels(ax))
    # arrows: Σ_a (π − 1/A) E[Δx | a]; a uniform policy draws none
    np.testing.assert_allclose(arrows[1].U, plots.mean_move(expert, disp)[:, 0])
    uniform = np.full_like(policy, 0.25)
    assert np.allclose(plots.mean_move(uniform, disp), 0.0)


def test_plot_policy_on_a_one_dimensional_mdp_draws_bars():
    policy = np.tile([0.7, 0.3], (6, 1))
    ax = plots.plot_policy(
        policy, coords=np.arange(6.0)[:, None], expert=np.tile([1.0, 0.0], (6, 1))
    )
    bars = [p for p in ax.patches]
    assert len(bars) == 12 and min(b.get_width() for b in bars) > 0.1  # not 1-pixel strips
    assert labelled(ax) and not quivers(ax)
    assert "expert" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_plot_policy_rejects_bad_input(grid):
    mdp, policy = grid
    with pytest.raises(ValueError, match="policy: expected rows of probabilities"):
        plots.plot_policy(policy * 2)
    with pytest.raises(ValueError, match=r"expert: expected a policy of the fit's shape"):
        plots.plot_policy(policy, expert=np.full((3, 4), 0.25))
    with pytest.raises(ValueError, match="coords: expected one row per state"):
        plots.plot_policy(policy, coords=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="ax: expected matplotlib axes"):
        plots.plot_policy(policy, ax="left")


def test_plot_partition_overlays_the_true_boundaries(grid):
    mdp, _ = grid
    coords = np.asarray(mdp.coords)
    z = (coords[:, 0] >= 2).astype(int)  # two halves
    truth = (coords[:, 1] >= 1).astype(int)
    ax = plots.plot_partition(z, coords=coords, truth=truth)
    edges = [c for c in ax.collections if c.get_label() == "true partition boundary"]
    # 4 columns: one horizontal boundary edge per column between rows 0 and 1
    assert len(edges) == 1 and len(edges[0].get_segments()) == 4
    assert labelled(ax) and "2 tables" in ax.get_title()
    with pytest.raises(ValueError, match="truth: expected 12 labels"):
        plots.plot_partition(z, coords=coords, truth=truth[:5])


def test_plot_partition_of_data_points_and_of_bare_customers():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(30, 2))
    ax = plots.plot_partition(rng.integers(0, 3, 30), coords=points, truth=np.zeros(30, int))
    assert labelled(ax) and len(ax.collections) == 2
    ax = plots.plot_partition(np.array([0, 0, 1, 2]))
    assert ax.get_xlabel() == "customer" and ax.get_ylabel() == "table"


def test_plot_coclustering_has_a_probability_colour_bar():
    co = np.array([[1.0, 0.8, 0.0], [0.8, 1.0, 0.1], [0.0, 0.1, 1.0]])
    ax = plots.plot_coclustering(co, order=[2, 0, 1])
    assert colorbar_labels(ax) == ["posterior probability of sharing a table"]
    assert labelled(ax)
    np.testing.assert_allclose(ax.images[0].get_array()[0], [1.0, 0.0, 0.1])
    with pytest.raises(ValueError, match="matrix: expected a square matrix"):
        plots.plot_coclustering(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"matrix: expected probabilities in \[0, 1\]"):
        plots.plot_coclustering(co * 2)
    with pytest.raises(ValueError, match="order: expected a permutation"):
        plots.plot_coclustering(co, order=[0, 0, 1])


def test_plot_subgoals_marks_the_true_subgoals(grid):
    mdp, _ = grid
    mass = np.zeros(mdp.num_states)
    mass[[3, 7]] = [0.6, 0.4]
    ax = plots.plot_subgoals(mass, coords=np.asarray(mdp.coords), true_subgoals=[3, 8])
    stars = [c for c in ax.collections if c.get_label() == "true subgoal"]
    assert len(stars) == 1 and len(stars[0].get_offsets()) == 2
    assert labelled(ax) and any("subgoal mass" in lab for lab in colorbar_labels(ax))
    ax = plots.plot_subgoals(mass, true_subgoals=[3])  # no coordinates: bars
    assert len(ax.patches) == mdp.num_states and labelled(ax)
    with pytest.raises(ValueError, match=r"true_subgoals: expected states in 0\.\.11"):
        plots.plot_subgoals(mass, true_subgoals=[12])
    with pytest.raises(ValueError, match="mass: expected non-negative"):
        plots.plot_subgoals(-mass)


def test_plot_state_map_and_its_colour_bar(grid):
    mdp, _ = grid
    values = np.linspace(-1, 2, mdp.num_states)
    ax = plots.plot_state_map(values, np.asarray(mdp.coords), label="R(s) (reward units)",
                              cmap="RdBu_r", symmetric=True)  # fmt: skip
    assert colorbar_labels(ax) == ["R(s) (reward units)"] and labelled(ax)
    assert ax.collections[0].get_clim() == (-2.0, 2.0)
    with pytest.raises(ValueError, match="values: expected one value per state"):
        plots.plot_state_map(np.zeros((2, 2)), label="x")


def swarm_trajectory(steps=4, agents=12):
    rng = np.random.default_rng(2)
    pos = rng.uniform(0, 5, size=(steps, agents, 2))
    head = rng.uniform(-math.pi, math.pi, size=(steps, agents))
    return VicsekState(pos, head)


def test_plot_swarm_draws_every_agent_with_its_heading():
    traj = swarm_trajectory()
    ax = plots.plot_swarm(traj, t=2, box=5.0)
    (q,) = quivers(ax)
    assert q.N == 12 and labelled(ax) and ax.get_xlim() == (0.0, 5.0)
    np.testing.assert_allclose(q.U, np.cos(traj.headings[2]))
    assert colorbar_labels(ax) == ["heading θ (rad)"]
    spins = np.where(np.random.default_rng(0).random((6, 6)) < 0.5, -1, 1)
    ax = plots.plot_swarm(spins)
    assert labelled(ax) and colorbar_labels(ax) == ["spin (−1 or +1)"]
    with pytest.raises(ValueError, match="t: expected a step"):
        plots.plot_swarm(traj, t=9)
    with pytest.raises(ValueError, match="swarm: expected a swarm trajectory"):
        plots.plot_swarm(np.zeros((3, 3)) + 0.5)


def test_animate_swarm_writes_a_gif(tmp_path):
    path = plots.animate_swarm(swarm_trajectory(), tmp_path / "swarm.gif", box=5.0, fps=4)
    data = path.read_bytes()
    assert data[:6] in (b"GIF87a", b"GIF89a") and len(data) > 1000
    with pytest.raises(ValueError, match="path: expected a .gif or .mp4"):
        plots.animate_swarm(swarm_trajectory(), tmp_path / "swarm.avi")


def von_mises(m=64, mean=0.3, kappa=2.0):
    x = np.arange(m) * 2 * math.pi / m
    p = np.exp(kappa * np.cos(x - mean))
    return p / (p.sum() * 2 * math.pi / m)


def test_plot_density_is_closed_across_the_seam():
    p = von_mises()
    ax = plots.plot_density(p)
    (line,) = ax.lines
    x, y = line.get_data()
    assert x[0] == 0.0 and math.isclose(x[-1], 2 * math.pi) and y[0] == y[-1] == p[0]
    assert labelled(ax) and ax.get_xlim() == (0.0, 2 * math.pi)


def test_polar_density_has_no_negative_radius():
    ax = plots.plot_density(np.stack([von_mises(), von_mises(mean=3.0)]), polar=True,
                            labels=["t = 0", "t = 1"])  # fmt: skip
    assert ax.name == "polar" and ax.get_rmin() == 0.0 and ax.get_ylim()[0] == 0.0
    for line in ax.lines:
        theta, r = line.get_data()
        assert r.min() >= 0.0 and r[0] == r[-1] and math.isclose(theta[-1], 2 * math.pi)
    assert labelled(ax)
    with pytest.raises(ValueError, match="density: expected a non-negative density"):
        plots.plot_density(von_mises() - 1.0, polar=True)
    with pytest.raises(ValueError, match="ax: expected polar axes"):
        plots.plot_density(von_mises(), polar=True, ax=plt.figure().add_subplot())


def test_animate_density_writes_a_gif(tmp_path):
    density_t = np.stack([von_mises(kappa=k) for k in (0.5, 1.0, 2.0)])
    path = plots.animate_density(density_t, tmp_path / "p.gif", times=[0.0, 0.5, 1.0], polar=True)
    assert path.read_bytes()[:3] == b"GIF" and path.stat().st_size > 1000
    with pytest.raises(ValueError, match="times: expected 3 values"):
        plots.animate_density(density_t, tmp_path / "q.gif", times=[0.0])


def test_plot_order_parameter_keeps_the_legend_off_the_bands():
    rng = np.random.default_rng(3)
    curves = {m: rng.uniform(size=(5, 40)).cumsum(1) / 40 for m in ("expert", "irl", "random")}
    ax = plots.plot_order_parameter(curves, ylabel="order parameter ω")
    assert len(ax.collections) == 3 and len(ax.lines) == 3 and labelled(ax)
    fig = ax.figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    legend_box = ax.get_legend().get_window_extent(renderer)
    assert not legend_box.overlaps(ax.get_window_extent(renderer))
    with pytest.raises(ValueError, match="times: expected 40 steps"):
        plots.plot_order_parameter(curves, times=np.arange(3))
    with pytest.raises(ValueError, match="band: expected quantiles"):
        plots.plot_order_parameter(curves, band=(0.9, 0.1))


class _Result:  # the two fields of an SBCResult that the plot reads
    def __init__(self, ranks, num_ranks):
        self.ranks, self.num_ranks = ranks, num_ranks


@pytest.mark.parametrize("kind", ["hist", "ecdf"])
def test_plot_sbc(kind):
    rng = np.random.default_rng(4)
    ranks = rng.integers(0, 50, size=200)
    ax = plots.plot_sbc(ranks, 50, parameter="D", kind=kind, num_bins=10)
    assert labelled(ax) and "D" in ax.get_xlabel()
    if kind == "hist":
        bars = [p for p in ax.patches if isinstance(p, Rectangle)]
        assert len(bars) == 10 and sum(int(round(b.get_height())) for b in bars) == 200
    axes = plots.plot_sbc(_Result({"D": ranks, "K": ranks[::-1]}, 50), kind=kind)
    assert len(axes) == 2 and all(labelled(a) for a in axes)
    with pytest.raises(ValueError, match=r"ranks: expected values in 0\.\.49"):
        plots.plot_sbc(ranks + 10, 50, kind=kind)
    with pytest.raises(ValueError, match="kind: expected 'hist' or 'ecdf'"):
        plots.plot_sbc(ranks, 50, kind="violin")
    with pytest.raises(ValueError, match="parameter: expected one of"):
        plots.plot_sbc(_Result({"D": ranks}, 50), parameter="beta")
