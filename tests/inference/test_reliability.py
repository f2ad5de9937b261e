"""Bad and edge-case input, API and command line (issue 12): every case is a ``ValueError`` (or
a warning) naming the argument or location and what was expected; on the command line it is
one line on stderr, exit status 2, and no file appears."""

from __future__ import annotations

import json
import warnings

import jax
import numpy as np
import pytest

from behaviorzoo.datasets import (
    MDP,
    ImpossibleTransitionWarning,
    Trajectories,
    UninformativeDataWarning,
    load_dataset,
    load_mdp,
    load_trajectories,
    save_mdp,
)
from behaviorzoo.inference.keys import seed_key
from behaviorzoo.inference.numpyro.trace import trace_model
from behaviorzoo.inference.workflows import cli
from behaviorzoo.inference.workflows.outputs import RUN_FILES as RUN
from behaviorzoo.inference.workflows.outputs import RunFolder
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import subgoal as sg
from behaviorzoo.models.decay import ExponentialDecay, LogisticDecay, WindowDecay, parse_decay


def chain_mdp(num_states=4):
    """Deterministic chain: action 0 steps right, action 1 steps left (walls at the ends)."""
    T = np.zeros((num_states, 2, num_states))
    for s in range(num_states):
        T[s, 0, min(s + 1, num_states - 1)] = 1.0
        T[s, 1, max(s - 1, 0)] = 1.0
    return MDP(transitions=T)


def trace(model, demos, **kwargs):
    return trace_model(model, (demos,), kwargs)


# -- ids never wrap around ------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"states": np.array([[4294967297, 1]], np.uint64)}, "found 4294967297 at step"),
        ({"states": np.array([[2**31, 1]], np.int64)}, "found 2147483648 at step"),
        ({"states": [[1e20, 1.0]]}, "found 1e+20 at step"),
        ({"states": [[0.0, np.nan]]}, "expected integer state indices, found nan"),
        ({"states": [[0, 1]], "actions": [[0.0, np.inf]]}, "actions: expected integer action"),
        ({"states": [[0, 1]], "actions": np.array([[0, 2**40]])}, "found 1099511627776"),
        ({"states": np.array([[True, False]])}, "got dtype bool"),
        ({"states": np.array([["a", "b"]])}, "expected integer state indices"),
    ],
)
def test_large_or_non_integral_ids_are_rejected_as_given(kwargs, message):
    with pytest.raises(ValueError, match="(states|actions): expected") as err:
        Trajectories(**kwargs)
    assert message in str(err.value)


@pytest.mark.parametrize(
    "transitions, message",
    [
        (np.zeros((0, 2, 0)), "transitions: expected at least one state"),
        (np.zeros((3, 0, 3)), "transitions: expected at least one action"),
    ],
)
def test_empty_mdps_are_rejected(transitions, message):
    with pytest.raises(ValueError, match=message):
        MDP(transitions=transitions)


# -- files ------------------------------------------------------------------------------------
def _write(path, text, encoding="utf-8"):
    path.write_text(text, encoding=encoding)
    return path


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("big.csv", "trajectory,t,state\n0,0,4294967297\n0,1,2\n", "line 2, column 'state'"),
        ("inf.csv", "trajectory,t,state,action\n0,0,0,inf\n0,1,1,0\n", "column 'action'"),
        ("nan.csv", "trajectory,t,x,y\n0,0,0.5,nan\n", "expected a finite coordinate"),
        ("empty.npz", b"", "not an NPZ archive"),
        ("text.npz", "hello", "not an NPZ archive"),
        ("latin.csv", "trajectory,t,state\n0,0,\xe9\n".encode("latin-1"), "not a UTF-8"),
    ],
)
def test_bad_files_name_file_and_location(tmp_path, name, content, message):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    with pytest.raises(ValueError, match=name) as err:
        load_trajectories(path)
    assert message in str(err.value)
    assert "allow_pickle" not in str(err.value)


def test_npz_with_objects_is_refused_without_unpickling(tmp_path):
    np.savez(tmp_path / "obj.npz", states=np.array([[0, 1]], dtype=object))
    with pytest.raises(ValueError, match="never loads pickled data"):
        load_trajectories(tmp_path / "obj.npz")
    np.savez(tmp_path / "m.npz", transitions=np.array([[[1.0]]], dtype=object))
    with pytest.raises(ValueError, match="never loads pickled data"):
        load_mdp(tmp_path / "m.npz")


@pytest.mark.parametrize(
    "header, message",
    [
        ("trajectory,t,stat", "unexpected column 'stat' (did you mean 'state'?)"),
        ("trajectory,t,x,yy", "unexpected column 'yy'"),
        ("trajectory,t,y,x", "expected ['x', 'y'] or ['x0', 'x1'] (in this order)"),
    ],
)
def test_csv_columns_are_named_explicitly(tmp_path, header, message):
    path = _write(
        tmp_path / "c.csv",
        f"{header}\n0,0,1,2\n" if header.count(",") == 3 else f"{header}\n0,0,1\n",
    )
    with pytest.raises(ValueError) as err:
        load_trajectories(path)
    assert message in str(err.value)


def test_csv_with_byte_order_mark_reads(tmp_path):
    path = _write(tmp_path / "bom.csv", "trajectory,t,state\n0,0,0\n0,1,1\n", "utf-8-sig")
    demos = load_trajectories(path)
    np.testing.assert_array_equal(np.asarray(demos.states), [[0, 1]])


# -- impossible and uninformative data ----------------------------------------------------------
def test_impossible_move_is_an_error_naming_the_step():
    mdp = chain_mdp()
    demos = Trajectories(states=[[0, 1, 2], [0, 3, 3]])
    with pytest.raises(ValueError) as err:
        trace(pr.static_model, demos, mdp=mdp)
    text = str(err.value)
    assert "trajectory 1 moves from state 0 at t = 0 to state 3 at t = 1" in text
    assert "no action can produce it" in text and "noise/slip model" in text
    np.testing.assert_array_equal(demos.impossible_steps(mdp), [[1, 0]])


def test_observed_action_contradicting_its_move_is_an_error():
    demos = Trajectories(states=[[0, 1, 2]], actions=[[0, 1, -1]])  # 1 -> 2 needs action 0
    with pytest.raises(ValueError, match=r"the observed action 1 cannot produce it"):
        trace(pr.clustering_model, demos, mdp=chain_mdp(), num_clusters=2)


def test_subgoal_models_warn_about_impossible_moves():
    demos = Trajectories(states=[[0, 3, 2]], actions=[[0, 1, 1]])
    with pytest.warns(ImpossibleTransitionWarning, match="does not score such moves"):
        trace(sg.bnirl_model, demos, mdp=chain_mdp())
    with warnings.catch_warnings():  # and the user can silence it
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", ImpossibleTransitionWarning)
        trace(sg.bnirl_model, demos, mdp=chain_mdp())


def test_data_without_information_warn():
    with pytest.warns(UninformativeDataWarning, match="the posterior is the prior"):
        trace(pr.static_model, Trajectories(states=[[2]]), mdp=chain_mdp())
    with warnings.catch_warnings():
        warnings.simplefilter("error", UninformativeDataWarning)
        trace(pr.static_model, Trajectories(states=[[2]], actions=[[0]]), mdp=chain_mdp())


@pytest.mark.parametrize("alpha", ["abc", float("nan"), float("inf"), 0.0, -1.0])
def test_concentration_is_checked_by_name(alpha):
    with pytest.raises(ValueError, match="alpha: expected"):
        trace(pr.static_model, Trajectories(states=[[0, 1]]), mdp=chain_mdp(), alpha=alpha)


# -- seeds and decays -------------------------------------------------------------------------
def test_seeds_are_honoured_to_64_bits():
    assert bool((seed_key(123) == jax.random.PRNGKey(123)).all())  # old seeds unchanged
    keys = [seed_key(s) for s in (0, 2**32, 2**33, 2**64 - 1)]
    assert len({tuple(np.asarray(k).tolist()) for k in keys}) == 4
    for bad in (-1, 2**64, 1.5, True):
        with pytest.raises(ValueError, match="seed: expected an integer"):
            seed_key(bad)


def test_fit_seeds_do_not_repeat_every_2_to_the_32():
    from behaviorzoo.inference import fit

    T = np.zeros((4, 2, 4))
    for s in range(4):  # both actions step right: the latent actions stay uncertain
        T[s, :, min(s + 1, 3)] = 1.0
    demos = Trajectories(states=[[0, 1, 2, 3]])
    kw = {"mdp": MDP(transitions=T), "num_samples": 20, "num_warmup": 0, "num_chains": 1}

    def draws(seed):
        idata = fit(pr.static_model, demos, seed=seed, progress_bar=False, **kw)
        return np.asarray(idata.assignments["actions"])

    np.testing.assert_array_equal(draws(0), draws(0))
    assert not np.array_equal(draws(0), draws(2**32))
    with pytest.raises(ValueError, match=r"seed: expected an integer in \[0, 2\*\*64 - 1\]"):
        fit(pr.static_model, demos, seed=2**64, **kw)


def test_decay_syntax():
    assert isinstance(parse_decay("exponential:2.0"), ExponentialDecay)
    assert parse_decay("window:3").width == 3.0
    d = parse_decay("logistic: 2, 0.5")
    assert isinstance(d, LogisticDecay) and (d.midpoint, d.width) == (2.0, 0.5)
    assert isinstance(parse_decay("WINDOW:1"), WindowDecay)
    for bad in ("exp:2", "window", "window:a", "logistic:1"):
        with pytest.raises(ValueError, match="decay: "):
            parse_decay(bad)


# -- the command line: one line, exit 2, no file ----------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    save_mdp(d / "chain.npz", chain_mdp())
    np.savez(d / "mdp0.npz", transitions=np.zeros((0, 2, 0)))
    np.savez(d / "mdpA0.npz", transitions=np.zeros((3, 0, 3)))
    _write(d / "ok.csv", "trajectory,t,state\n0,0,0\n0,1,1\n0,2,2\n")
    _write(d / "big.csv", "trajectory,t,state\n0,0,4294967297\n0,1,2\n")
    _write(d / "impossible.csv", "trajectory,t,state\n0,0,0\n0,1,3\n")
    _write(d / "infaction.csv", "trajectory,t,state,action\n0,0,0,inf\n0,1,1,0\n")
    (d / "empty.npz").write_bytes(b"")
    _write(d / "text.npz", "hello")
    np.savez(d / "u64.npz", states=np.array([[4294967297, 1]], np.uint64))
    _write(d / "a_file", "x")
    return d


def _cases(d):
    data = ["--data", str(d / "ok.csv"), "--mdp", str(d / "chain.npz")]
    return [
        (["fit", "clustering", *data], "num_clusters: model 'clustering' needs this argument"),
        (["fit", "static", *data, "--set", "alpha=abc"], "alpha: expected"),
        (["fit", "static", *data, "--set", "alpha=nan"], "alpha: expected a finite"),
        (["fit", "static", *data, "--set", "alpha=inf"], "alpha: expected a finite"),
        (["fit", "static", *data, "--set", "alpha"], "--set: expected NAME=VALUE"),
        (["fit", "static", *data, "--set", "alpha=1", "--set", "alpha=2"], "given twice"),
        (["fit", "static", *data, "--seed", str(2**64)], "--seed: expected an integer"),
        (["fit", "static", *data, "--seed", "-1"], "--seed: expected an integer"),
        (["fit", "static", *data, "--out", str(d / "a_file")], "is not a folder"),
        (["fit", "static", *data, "--out", str(d / "a_file" / "sub")], "is not a folder"),
        (["fit", "static", "--data", str(d / "empty.npz"), "--mdp", str(d / "chain.npz")], "NPZ"),
        (["fit", "static", "--data", str(d / "text.npz"), "--mdp", str(d / "chain.npz")], "NPZ"),
        (["fit", "static", "--data", str(d / "ok.csv"), "--mdp", str(d / "mdp0.npz")], "state"),
        (["fit", "static", "--data", str(d / "ok.csv"), "--mdp", str(d / "mdpA0.npz")], "action"),
        (
            ["fit", "static", "--data", str(d / "infaction.csv"), "--mdp", str(d / "chain.npz")],
            "line 2, column 'action': expected an integer, found 'inf'",
        ),
        (
            ["fit", "static", "--data", str(d / "big.csv"), "--mdp", str(d / "chain.npz")],
            "line 2, column 'state': expected an integer in [0, 2147483646]",
        ),
        (
            ["fit", "static", "--data", str(d / "u64.npz"), "--mdp", str(d / "chain.npz")],
            "found 4294967297",
        ),
        (
            ["fit", "static", "--data", str(d / "impossible.csv"), "--mdp", str(d / "chain.npz")],
            "trajectory 0 moves from state 0 at t = 0 to state 3",
        ),
        (["fit", "ddbnirl-s", "--data", "subgoal-grid", "--set", "decay=exp:2"], "decay: expected"),
        (["fit", "bnirl", "--data", "subgoal-grid", "--set", "candidates=0,x"], "candidates"),
        (["fit", "bnirl", "--data", "subgoal-grid", "--set", "beta=abc"], "beta: expected"),
        (["report", str(d / "ok.csv"), "--out", str(d / "a_file")], "is not a folder"),
        (["reproduce", "circular-grid", "--out", str(d / "a_file")], "is not a folder"),
    ]


def _snapshot(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_cli_failures_are_one_line_exit_2_and_write_nothing(files, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for argv in _cases(files):
        argv, message = argv
        before = _snapshot(files), _snapshot(tmp_path)
        extra = [] if "--out" in argv else ["--out", str(tmp_path / "out")]
        samples = ["--samples", "5", "--warmup", "0", "--chains", "1", "--no-progress"]
        code = cli.main(argv + extra + (samples if argv[0] == "fit" else []))
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert message in err, (argv, err)
        assert err.count("\n") == 1 and err.startswith("behaviorzoo: error: "), err
        assert "Traceback" not in err
        assert (_snapshot(files), _snapshot(tmp_path)) == before, argv


def test_run_folders_are_swapped_whole_and_only_when_allowed(tmp_path):
    def files(tag):
        return {name: (lambda path, n=name: path.write_text(f"{n} {tag}")) for name in RUN}

    out = tmp_path / "run"
    RunFolder(out, model="static").write(files("first"), {"seed": 0})
    assert (out / "posterior.nc").read_text() == "posterior.nc first"
    assert json.loads((out / "run.json").read_text()) == {"model": "static", "seed": 0}
    RunFolder(out, model="static").write(files("second"), {"seed": 1})  # same model: replace
    assert (out / "report.html").read_text() == "report.html second"
    with pytest.raises(ValueError, match="holds a run of model 'static'; pass --overwrite"):
        RunFolder(out, model="clustering")

    def failing(path):
        raise RuntimeError("interrupted")

    folder = RunFolder(out, model="clustering", overwrite=True)
    with pytest.raises(RuntimeError):  # a writer that fails midway leaves the old run whole
        folder.write({"posterior.nc": failing, "report.html": failing}, {})
    assert (out / "posterior.nc").read_text() == "posterior.nc second"
    folder.write(files("third"), {})
    assert json.loads((out / "run.json").read_text())["model"] == "clustering"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no staging folders left
    (out / "notes.txt").write_text("mine")  # a folder holding anything else is never replaced
    with pytest.raises(ValueError, match=r"not a behaviorzoo run \(notes.txt\)"):
        RunFolder(out, model="clustering", overwrite=True)
    (tmp_path / "legacy").mkdir()  # an earlier run without run.json needs --overwrite
    (tmp_path / "legacy" / "posterior.nc").write_text("old")
    with pytest.raises(ValueError, match="holds an earlier run"):
        RunFolder(tmp_path / "legacy", model="static")


def test_fit_replaces_another_models_run_with_overwrite(files, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"model": "clustering"}))
    (out / "posterior.nc").write_text("not a posterior")
    argv = ["fit", "static", "--data", str(files / "ok.csv"), "--mdp", str(files / "chain.npz")]
    argv += ["--samples", "5", "--warmup", "0", "--chains", "1", "--no-progress"]
    argv += ["--out", str(out)]
    assert cli.main(argv) == 2
    assert "holds a run of model 'clustering'" in capsys.readouterr().err
    assert cli.main([*argv, "--overwrite"]) == 0, capsys.readouterr().err
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["model"] == "static" and manifest["seed"] == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(RUN)


def test_decay_and_candidates_through_set():
    kwargs = cli._model_kwargs(["decay=window:2", "candidates=0,5,9", "beta=3"])
    assert isinstance(kwargs["decay"], WindowDecay) and kwargs["beta"] == 3
    ds = load_dataset("subgoal-grid")
    tr = trace(sg.ddbnirl_s_model, ds.demos, mdp=ds.mdp, **kwargs)
    site = tr["actions"]["infer"]
    np.testing.assert_array_equal(np.asarray(site["candidates"].value), [0, 5, 9])
    assert isinstance(tr["links"]["fn"].decay, WindowDecay)
    assert cli._model_kwargs(["candidates=visited"])["candidates"] == "visited"


# -- property test: random malformed input gives a ValueError or a valid object ----------------
_CELLS = [
    "0", "1", "2", "3", "-1", "-2", "7", "1.0", "1.5", "1e3", "1e20", "4294967297",
    "9223372036854775808", "inf", "-inf", "nan", "", "abc", " 2 ", "0x10", "2147483647",
]  # fmt: skip
_HEADERS = ["trajectory", "t", "state", "action", "x", "y", "time", "\ufefftrajectory", ""]


def _random_csv(rng) -> str:
    header = list(rng.choice(_HEADERS, size=rng.integers(1, 5), replace=False))
    if rng.random() < 0.6:
        header = ["trajectory", "t", "state"] + (["action"] if rng.random() < 0.5 else [])
    lines = [",".join(header)]
    for i in range(rng.integers(0, 6)):
        width = len(header) + (rng.integers(-1, 2) if rng.random() < 0.2 else 0)
        cells = [
            str(rng.choice(_CELLS if rng.random() < 0.2 else _CELLS[:7])) for _ in range(width)
        ]
        if rng.random() < 0.5 and len(cells) >= 2:
            cells[0], cells[1] = "0", str(i)  # mostly well-formed ids, to reach value checks
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def _expected_ids(text: str) -> list[int] | None:
    """The state ids of a CSV as written (for the no-wrap check), when they are integers."""
    rows = [r.split(",") for r in text.lstrip("\ufeff").splitlines()]
    if not rows or "state" not in rows[0]:
        return None
    col = rows[0].index("state")
    return [int(float(r[col])) for r in rows[1:] if r and r != [""]]


def test_random_malformed_csv_files(tmp_path):
    rng = np.random.default_rng(20261214)
    loaded = 0
    for i in range(300):
        text = _random_csv(rng)
        path = tmp_path / f"r{i}.csv"
        path.write_text(text, encoding="utf-8")
        try:
            demos = load_trajectories(path)
        except ValueError as err:
            assert str(err), text
            continue
        loaded += 1
        assert isinstance(demos, Trajectories)
        if not demos.is_continuous:
            got = sorted(np.asarray(demos.states)[np.asarray(demos.mask)].tolist())
            assert got == sorted(_expected_ids(text)), text  # never a wrapped id
    assert loaded > 10  # the generator reaches valid files too


def _random_array(rng, shape):
    if rng.random() < 0.3:
        shape = tuple(rng.integers(0, 4, size=rng.integers(0, 4)))
    kind = rng.integers(0, 6)
    if kind == 0:
        return rng.random(shape)
    if kind == 1:
        a = rng.random(shape)
        return a / np.maximum(a.sum(axis=-1, keepdims=True), 1e-12) if a.ndim else a
    if kind == 2:
        return rng.choice([np.nan, np.inf, -1.0, 0.0, 1.0, 1e300], size=shape)
    if kind == 3:
        return rng.integers(0, 2**63, size=shape, dtype=np.int64).astype(np.uint64)
    if kind == 4:
        return rng.integers(0, 3, size=shape)
    return np.full(shape, "a")


def test_random_malformed_mdp_arrays():
    rng = np.random.default_rng(7)
    valid = 0
    for _ in range(400):
        S, A, K = (int(v) for v in rng.integers(0, 4, size=3))
        try:
            if rng.random() < 0.5:
                mdp = MDP(transitions=_random_array(rng, (S, A, S)))
            else:
                succ, probs = _random_array(rng, (S, A, K)), _random_array(rng, (S, A, K))
                mdp = MDP(successors=succ, probs=probs)
        except ValueError as err:
            assert str(err)
            continue
        valid += 1
        assert mdp.num_states >= 1 and mdp.num_actions >= 1
        if mdp.is_sparse:
            succ = np.asarray(mdp.successors)
            assert succ.min() >= 0 and succ.max() < mdp.num_states
    assert valid > 5
