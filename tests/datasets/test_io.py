"""Loaders and writers round-trip; bad files get clear errors; writes are atomic."""

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import (
    MISSING_ACTION,
    Trajectories,
    atomic_path,
    circular_continuous_expert,
    circular_task_continuous,
    dataset_names,
    gridworld,
    load_dataset,
    load_mdp,
    load_trajectories,
    random_mdp,
    registry,
    save_mdp,
    save_trajectories,
)


def _equal(a: Trajectories, b: Trajectories):
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_allclose(a.states, b.states, rtol=1e-6)
    if a.actions is None:
        assert b.actions is None
    else:
        np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_roundtrip_finite_ragged_with_missing_actions(tmp_path, suffix):
    demos = Trajectories.from_sequences([[0, 1, 2, 3], [5, 4]], [[1, MISSING_ACTION, 0, 2], [3, 3]])
    save_trajectories(tmp_path / f"d{suffix}", demos)
    _equal(demos, load_trajectories(tmp_path / f"d{suffix}"))
    no_actions = demos.replace(actions=None)
    save_trajectories(tmp_path / f"e{suffix}", no_actions)
    _equal(no_actions, load_trajectories(tmp_path / f"e{suffix}"))


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_roundtrip_continuous(tmp_path, suffix):
    env = circular_task_continuous()
    demos = sample_trajectories_cont(env)
    save_trajectories(tmp_path / f"c{suffix}", demos)
    _equal(demos, load_trajectories(tmp_path / f"c{suffix}"))


def sample_trajectories_cont(env):
    from behaviorzoo.datasets import sample_trajectories

    return sample_trajectories(jax.random.PRNGKey(0), env, circular_continuous_expert(env), 3, 4)


def test_csv_any_row_order_and_ids(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("t,trajectory,state,action\n1,b,4,0\n0,b,3,1\n0,a,7,2\n2,b,5,1\n")
    demos = load_trajectories(p)
    np.testing.assert_array_equal(demos.states, [[3, 4, 5], [7, 0, 0]])  # order of appearance
    np.testing.assert_array_equal(demos.mask, [[1, 1, 1], [1, 0, 0]])
    np.testing.assert_array_equal(demos.actions[0], [1, 0, 1])
    p.write_text("trajectory,t,x,y\n0,0,0.5,1.5\n0,1,1.0,2.0\n")
    assert load_trajectories(p).states.shape == (1, 2, 2)


@pytest.mark.parametrize(
    "text, match",
    [
        ("trajectroy,t,state\n0,0,1\n", r"missing column\(s\) \['trajectory'\]"),
        ("trajectory,time,state\n0,0,1\n", r"missing column\(s\) \['t'\]"),
        ("trajectory,t,action\n0,0,1\n", "no state column"),
        ("trajectory,t,state,x\n0,0,1,2\n", r"unexpected column\(s\) \['x'\]"),
        ("trajectory,t,state\n0,0,1.5\n", "integer"),
        ("trajectory,t,state\n0,0,abc\n", r"line 2, column 'state'"),
        ("trajectory,t,state\n0,0,1\n0,0,2\n", "repeats a time index"),
        ("trajectory,t,state\n", "empty"),
        ("", "empty"),
    ],
)
def test_csv_errors(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_trajectories(p)


def test_npz_errors(tmp_path):
    np.savez(tmp_path / "a.npz", state=np.zeros((2, 2), int))
    with pytest.raises(ValueError, match="'states'"):
        load_trajectories(tmp_path / "a.npz")
    with pytest.raises(ValueError, match="no such file"):
        load_trajectories(tmp_path / "missing.npz")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(ValueError, match=".npz or .csv"):
        load_trajectories(tmp_path / "x.txt")


def test_mdp_roundtrip(tmp_path):
    for mdp in (gridworld(3, 2, slip=0.1), random_mdp(jax.random.PRNGKey(0), 6, 2, 2)):
        save_mdp(tmp_path / "m.npz", mdp)
        back = load_mdp(tmp_path / "m.npz")
        np.testing.assert_allclose(back.to_dense(), mdp.to_dense())
        assert (back.coords is None) == (mdp.coords is None)
    dense = np.full((2, 1, 2), 0.5)
    np.savez(tmp_path / "d.npz", transitions=dense)
    assert load_mdp(tmp_path / "d.npz").num_states == 2
    np.savez(tmp_path / "bad.npz", transitions=np.full((2, 1, 2), 0.4))
    with pytest.raises(ValueError, match="sum to 1"):
        load_mdp(tmp_path / "bad.npz")
    np.savez(tmp_path / "none.npz", probs=dense)
    with pytest.raises(ValueError, match="'transitions'"):
        load_mdp(tmp_path / "none.npz")


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out" / "file.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("interrupted")
    assert not target.exists()
    assert list((tmp_path / "out").iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_text("done")
    assert target.read_text() == "done"


def test_bundled_datasets_are_deterministic(tmp_path):
    # The shipped files were simulated in JAX's default single precision.
    with jax.enable_x64(False):
        registry.regenerate(tmp_path)
    for name in dataset_names():
        ds = load_dataset(name)
        fresh = load_trajectories(tmp_path / f"{name.replace('-', '_')}.npz")
        _equal(ds.demos, fresh)
    with pytest.raises(ValueError, match="unknown name"):
        load_dataset("nope")


def test_every_bundled_dataset_names_its_source_and_use():
    for name, spec in registry.DATASETS.items():
        assert spec.source.startswith("Part "), name
        assert spec.used_by, name
        ds = load_dataset(name)
        assert (ds.source, ds.used_by) == (spec.source, spec.used_by)
    assert "em-noisy-observations" in registry.DATASETS["noisy-grid"].used_by


def test_csv_time_index_must_be_consecutive_and_rows_may_interleave(tmp_path):
    p = tmp_path / "gap.csv"
    p.write_text("trajectory,t,state,action\na,0,1,0\na,1,2,0\na,3,3,0\n")
    with pytest.raises(ValueError, match="skips from t = 1 to t = 3; expected consecutive"):
        load_trajectories(p)
    p.write_text("trajectory,t,state,action\nb,1,2,1\na,0,0,0\nb,0,1,1\na,1,3,0\n")
    demos = load_trajectories(p)
    np.testing.assert_array_equal(demos.states, [[1, 2], [0, 3]])  # b first: first appearance
    np.testing.assert_array_equal(demos.actions, [[1, 1], [0, 0]])


@pytest.mark.parametrize(
    "header, row, expected",
    [
        ("trajectory,t,stat,action", "0,0,1,0", "unexpected column 'stat' (did you mean 'state'?)"),
        ("trajectory,t,State", "0,0,1", "unexpected column 'State' (did you mean 'state'?)"),
        ("trajectory,t,state,actions", "0,0,1,0", "'actions' (did you mean 'action'?)"),
        ("trajectory,t,X,Y", "0,0,1,2", "'X' (did you mean 'x'?), 'Y' (did you mean 'y'?)"),
        ("trajectory,t,x0,x01", "0,0,1,2", "unexpected column 'x01' (did you mean 'x1'?)"),
        ("trajectory,t,x,y,speed", "0,0,1,2,3", "unexpected column 'speed';"),
        ("episode,t,state", "0,0,1", "'episode' (did you mean 'trajectory'?); missing column(s)"),
        ("trajectory,time,state", "0,0,1", "'time' (did you mean 't'?); missing column(s) ['t']"),
    ],
)
def test_csv_unknown_column_is_named_with_the_closest_name(tmp_path, header, row, expected):
    p = tmp_path / "cols.csv"
    p.write_text(f"{header}\n{row}\n{row.replace('0,0', '0,1', 1)}\n")
    with pytest.raises(ValueError) as err:
        load_trajectories(p)
    text = str(err.value)
    assert text.startswith("cols.csv: ") and expected in text, text
    assert "expected 'trajectory', 't', then 'state'" in text  # what was expected
    assert f"found {header.split(',')}" in text  # and what was given


@pytest.mark.parametrize(
    "text, match",
    [
        ("trajectory,t,state\n0,0,1\n0,1,2,7\n", r"line 3: 4 cells, expected 3 .* no column"),
        ("trajectory,t,state,action\n0,0,1,0\n0,1,2\n", r"line 3: 3 cell\(s\), expected 4"),
        ("trajectory,t,state\n0,0,1\n\n0,1,x\n", r"line 4, column 'state': expected an integer"),
        ("trajectory,,t,state\n0,0,0,1\n", r"column 2 of the header has no name"),
        ("trajectory,t,state,state\n0,0,1,1\n", r"column\(s\) \['state'\] appear more than once"),
        (
            "trajectory,t,state\n 0 ,0,1\n,1,2\n",
            r"line 3, column 'trajectory': expected a traj",
        ),
        ("trajectory,t,state\na,0,1\na,1,2\na,1,3\n", r"repeats a time index \(t = 1 on lines 3"),
    ],
)
def test_csv_row_errors_name_the_line(tmp_path, text, match):
    p = tmp_path / "rows.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=r"^rows\.csv.*" + match):
        load_trajectories(p)


def test_csv_explicit_coordinate_names_and_spreadsheet_habits(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("trajectory,t,x,y,z\n0,0,1,2,3\n0,1,4,5,6\n")
    np.testing.assert_array_equal(load_trajectories(p).states, [[[1, 2, 3], [4, 5, 6]]])
    p.write_text("trajectory,t,x0,x1,x2,x3,action\n0,0,1,2,3,4,-1\n")
    assert load_trajectories(p).states.shape == (1, 1, 4)
    demos = Trajectories(states=np.arange(12.0).reshape(1, 4, 3))
    save_trajectories(p, demos)  # 3-D is written as x0, x1, x2
    assert p.read_text().splitlines()[0] == "trajectory,t,x0,x1,x2"
    _equal(demos, load_trajectories(p))
    # A separator ending every line (with empty cells) and padded ids are read as meant.
    p.write_text("trajectory,t,state,\r\n a ,0,1,\r\na,1,2,\r\n")
    np.testing.assert_array_equal(load_trajectories(p).states, [[1, 2]])


def test_csv_many_shuffled_trajectories_match_the_written_ones(tmp_path):
    rng = np.random.default_rng(0)
    lengths = rng.integers(1, 9, size=300)
    seqs = [rng.integers(0, 40, size=n) for n in lengths]
    acts = [rng.integers(-1, 4, size=n) for n in lengths]
    demos = Trajectories.from_sequences(seqs, acts)
    save_trajectories(tmp_path / "d.csv", demos)
    header, *rows = (tmp_path / "d.csv").read_text().splitlines()
    rows = [rows[i] for i in rng.permutation(len(rows))]
    (tmp_path / "s.csv").write_text("\n".join([header, *rows]) + "\n")
    # The loader orders trajectories by first appearance in the shuffled file.
    order = list(dict.fromkeys(r.split(",")[0] for r in rows))
    perm = np.array([int(n) for n in order])
    back = load_trajectories(tmp_path / "s.csv")
    np.testing.assert_array_equal(back.mask, np.asarray(demos.mask)[perm])
    np.testing.assert_array_equal(back.states, np.asarray(demos.states)[perm])
    np.testing.assert_array_equal(back.actions, np.asarray(demos.actions)[perm])
