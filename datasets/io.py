"""Reading and writing demonstrations and MDPs (``.npz`` and ``.csv``), atomically."""

from __future__ import annotations

import contextlib
import csv
import difflib
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .core import MAX_ID, MDP, MISSING_ACTION, Trajectories

_ID_COLUMNS = ("trajectory", "t")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; move it into place only if the block succeeds.

    An interrupted or failing writer leaves no partial file at ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent
    )
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual mode
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_trajectories(path: str | os.PathLike, demos: Trajectories) -> None:
    """Write ``demos`` to ``.npz`` (arrays ``states``, ``actions``, ``mask``) or ``.csv``.

    The CSV has one row per valid step: ``trajectory,t,state[,action]`` for finite states, or
    ``trajectory,t,x,y,...[,action]`` (coordinate columns ``x0, x1, ...`` beyond 2-D) for
    continuous ones.  Missing actions are written as ``-1``.
    """
    path = Path(path)
    states = np.asarray(demos.states)
    mask = np.asarray(demos.mask)
    actions = None if demos.actions is None else np.asarray(demos.actions)
    if path.suffix == ".npz":
        arrays = {"states": states, "mask": mask}
        if actions is not None:
            arrays["actions"] = actions
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **arrays)
        return
    if path.suffix != ".csv":
        raise ValueError(f"path: expected a .npz or .csv file name, got {path.name!r}")
    if demos.is_continuous:
        d = states.shape[2]
        coord_cols = ["x", "y"] if d == 2 else [f"x{i}" for i in range(d)]
    else:
        coord_cols = ["state"]
    header = list(_ID_COLUMNS) + coord_cols + ([] if actions is None else ["action"])
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for n, t in zip(*np.nonzero(mask), strict=True):
            row = [int(n), int(t)]
            row += (
                [repr(float(v)) for v in states[n, t]]
                if demos.is_continuous
                else [int(states[n, t])]
            )
            if actions is not None:
                row.append(int(actions[n, t]))
            w.writerow(row)


def load_trajectories(path: str | os.PathLike) -> Trajectories:
    """Read demonstrations from ``.npz`` or ``.csv`` (see :func:`save_trajectories`).

    CSV columns: ``trajectory`` and ``t`` (required), then either ``state`` (finite) or
    coordinate columns named ``x, y, z`` or ``x0, x1, ...`` (continuous), and optionally
    ``action``; any other column is an error (it names the column and the closest expected
    name, so a misspelled ``stat`` is refused, never read as a coordinate).  Every row has one
    cell per column (empty cells after a trailing separator are allowed); trajectory ids are
    read as text, without surrounding spaces.  A UTF-8 byte-order mark is allowed.  The whole
    file is checked before a dataset is built.  Rows may come in any order (also interleaved
    between trajectories): they are grouped by ``trajectory`` (in order of first appearance)
    and sorted by ``t``, whose values must be consecutive integers within a trajectory (a
    repeated or skipped time index is an error); ragged lengths are padded with a mask.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"path: no such file {str(path)!r}")
    if path.suffix == ".npz":
        arrays = _read_npz(path)
        if "states" not in arrays:
            raise ValueError(
                f"{path.name}: expected an array named 'states' (and optional 'actions', "
                f"'mask'), found {sorted(arrays)}"
            )
        unknown = set(arrays) - {"states", "actions", "mask"}
        if unknown:
            raise ValueError(
                f"{path.name}: unexpected arrays {sorted(unknown)}; expected 'states', "
                "'actions', 'mask'"
            )
        try:
            return Trajectories(
                states=arrays["states"], actions=arrays.get("actions"), mask=arrays.get("mask")
            )
        except ValueError as err:
            raise ValueError(f"{path.name}: {err}") from None
    if path.suffix != ".csv":
        raise ValueError(f"path: expected a .npz or .csv file, got {path.name!r}")
    return _load_csv(path)


def _is_value_column(name: str) -> bool:
    """``state``, or a coordinate named ``x``, ``y``, ``z`` or ``x0``, ``x1``, ..."""
    return name in ("state", "x", "y", "z") or (
        name.startswith("x") and name[1:].isdigit() and str(int(name[1:])) == name[1:]
    )


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` archive; never unpickles (object arrays are an error)."""
    if not zipfile.is_zipfile(path):
        raise ValueError(
            f"{path.name}: not an NPZ archive (expected a zip of .npy arrays as numpy.savez "
            "writes it)"
        )
    out = {}
    try:
        with np.load(path, allow_pickle=False) as z:
            for name in z.files:
                try:
                    out[name] = z[name]
                except ValueError:
                    raise ValueError(
                        f"{path.name}: array {name!r} holds Python objects; behaviorzoo reads "
                        "numeric arrays only and never loads pickled data"
                    ) from None
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path.name}: not a readable NPZ archive ({err})") from None
    return out


#: Column names other tools use for ours, suggested when difflib finds nothing close.
_ALIASES = {"time": "t", "step": "t", "traj": "trajectory", "episode": "trajectory"}


def _closest(name: str, accepted: list[str]) -> str | None:
    """The accepted column name closest to ``name`` (case-insensitively), or ``None``."""
    lower = {a.lower(): a for a in accepted}
    if name.lower() in lower:
        return lower[name.lower()]
    if name.lower() in _ALIASES:
        return _ALIASES[name.lower()]
    close = difflib.get_close_matches(name.lower(), list(lower), n=1)
    return lower[close[0]] if close else None


#: What a CSV header may hold, in words (for error messages).
_EXPECTED_HEADER = (
    "'trajectory', 't', then 'state' (finite states) or coordinates named x, y, z or "
    "x0, x1, ... (continuous), and optionally 'action'"
)


def _check_header(name: str, header: list[str]) -> tuple[list[str], bool]:
    """The value columns of a CSV header and whether they are continuous coordinates.

    Every column must be one of ``trajectory``, ``t``, ``state``, ``action`` or a coordinate
    ``x, y, z`` / ``x0, x1, ...``; anything else is an error naming the column and the closest
    accepted name (a misspelled ``stat`` must not become a coordinate).
    """
    unnamed = [i + 1 for i, h in enumerate(header) if not h]
    if unnamed:
        raise ValueError(
            f"{name}: column {unnamed[0]} of the header has no name; expected {_EXPECTED_HEADER}, "
            f"found {header}"
        )
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        raise ValueError(
            f"{name}: column(s) {repeated} appear more than once; expected each column once, "
            f"found {header}"
        )
    num_values = sum(1 for h in header if h not in (*_ID_COLUMNS, "action"))
    accepted = [*_ID_COLUMNS, "state", "action", "x", "y", "z"]
    accepted += [f"x{i}" for i in range(max(3, num_values))]
    unknown = [h for h in header if h not in (*_ID_COLUMNS, "action") and not _is_value_column(h)]
    missing = [c for c in _ID_COLUMNS if c not in header]
    if unknown:

        def named(c):
            close = _closest(c, accepted)
            return f"{c!r} (did you mean {close!r}?)" if close else repr(c)

        lacks = f"; missing column(s) {missing}" if missing else ""
        raise ValueError(
            f"{name}: unexpected column {', '.join(map(named, unknown))}{lacks}; expected "
            f"{_EXPECTED_HEADER}, found {header}"
        )
    if missing:
        raise ValueError(
            f"{name}: missing column(s) {missing}; expected columns "
            f"'trajectory,t,state[,action]' or 'trajectory,t,x,y,...[,action]', found {header}"
        )
    value_cols = [c for c in header if c not in _ID_COLUMNS and c != "action"]
    if not value_cols:
        raise ValueError(
            f"{name}: no state column; expected 'state' or coordinate columns such as "
            f"'x,y', found {header}"
        )
    continuous = "state" not in value_cols
    if not continuous and len(value_cols) > 1:
        extra = [c for c in value_cols if c != "state"]
        raise ValueError(
            f"{name}: unexpected column(s) {extra} beside 'state'; a file holds either finite "
            "states ('state') or continuous coordinates (x, y, ...), not both"
        )
    if continuous:
        xyz, indexed = ["x", "y", "z"][: len(value_cols)], [f"x{i}" for i in range(len(value_cols))]
        if value_cols not in (xyz, indexed):
            raise ValueError(
                f"{name}: coordinate columns {value_cols}; expected {xyz} or {indexed} "
                "(in this order)"
            )
    return value_cols, continuous


def _load_csv(path: Path) -> Trajectories:
    # utf-8-sig: spreadsheet programs often start a CSV with a byte-order mark.
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            try:
                header = [h.strip() for h in next(reader)]
            except StopIteration:
                raise ValueError(
                    f"{path.name}: the file is empty (expected a header row)"
                ) from None
            # Keep each row's line number (blank lines are skipped, not counted as rows).
            rows = [(reader.line_num, r) for r in reader if r]
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path.name}: not a UTF-8 text file (byte {err.start}: {err.reason}); expected a "
            "CSV file"
        ) from None
    except csv.Error as err:
        raise ValueError(f"{path.name}: not a readable CSV file ({err})") from None
    # Spreadsheets often end every line with a separator: trailing empty header cells are no
    # column (their data cells must then be empty too, checked below).
    while header and header[-1] == "" and len(header) > 1:
        header.pop()
    value_cols, continuous = _check_header(path.name, header)
    if not rows:
        raise ValueError(f"{path.name}: the dataset is empty (no data rows)")
    width = len(header)
    for line, r in rows:
        if len(r) < width:
            raise ValueError(
                f"{path.name}, line {line}: {len(r)} cell(s), expected {width} (one per column "
                f"of the header {header})"
            )
        if any(cell.strip() for cell in r[width:]):
            raise ValueError(
                f"{path.name}, line {line}: {len(r)} cells, expected {width} (one per column "
                f"of the header {header}); the extra cells have no column"
            )
    lines = [line for line, _ in rows]
    idx = {c: header.index(c) for c in header}

    def column(name, kind, bounds=None):
        out = []
        for line, (_, r) in zip(lines, rows, strict=True):
            cell = r[idx[name]]
            try:
                value = kind(cell)
            except (ValueError, OverflowError):
                expected = {float: "a number", identifier: "a trajectory id (not empty)"}.get(
                    kind, "an integer"
                )
                raise ValueError(
                    f"{path.name}, line {line}, column {name!r}: expected {expected}, found "
                    f"{cell!r}"
                ) from None
            if bounds is not None and not bounds[0] <= value <= bounds[1]:
                raise ValueError(
                    f"{path.name}, line {line}, column {name!r}: expected an integer in "
                    f"[{bounds[0]}, {bounds[1]}], found {cell!r}"
                )
            out.append(value)
        return np.array(out)

    def integer(cell):
        """An integer written as ``12``, ``12.0`` or ``1.2e1``; exact for long integers."""
        try:
            return int(cell)
        except ValueError:
            v = float(cell)
            if not np.isfinite(v) or v != round(v):
                raise ValueError(cell) from None
            return int(v)

    def identifier(cell):
        cell = cell.strip()
        if not cell:
            raise ValueError(cell)
        return cell

    traj = column("trajectory", identifier)
    t = column("t", integer, (-(2**62), 2**62))
    # Trajectories in order of first appearance (not in lexicographic order of their ids).
    ids, first, traj_index = np.unique(traj, return_index=True, return_inverse=True)
    rank = np.empty(len(ids), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(ids))
    traj_index = rank[traj_index.reshape(-1)]
    names = ids[np.argsort(first, kind="stable")]
    if continuous:
        values = np.stack([column(c, float) for c in value_cols], axis=-1)
        bad = ~np.isfinite(values)
        if np.any(bad):
            row, col = np.argwhere(bad)[0]
            raise ValueError(
                f"{path.name}, line {lines[row]}, column {value_cols[col]!r}: expected a finite "
                f"coordinate, found {rows[row][1][idx[value_cols[col]]]!r}"
            )
    else:
        values = column("state", integer, (0, MAX_ID)).astype(np.int64)
    actions = (
        column("action", integer, (MISSING_ACTION, MAX_ID)).astype(np.int64)
        if "action" in header
        else None
    )
    order = np.lexsort((t, traj_index))
    starts = np.searchsorted(traj_index[order], np.arange(len(ids) + 1))
    seqs, acts = [], []
    for n, name in enumerate(names):
        sel = order[starts[n] : starts[n + 1]]
        tn = t[sel]
        repeats = np.flatnonzero(np.diff(tn) == 0)
        if repeats.size:
            raise ValueError(
                f"{path.name}, column 't': trajectory {name!r} repeats a time index "
                f"(t = {tn[repeats[0]]} on lines {lines[sel[repeats[0]]]} and "
                f"{lines[sel[repeats[0] + 1]]})"
            )
        gaps = np.flatnonzero(np.diff(tn) != 1)
        if gaps.size:
            raise ValueError(
                f"{path.name}, column 't': trajectory {name!r} skips from t = {tn[gaps[0]]} to "
                f"t = {tn[gaps[0] + 1]}; expected consecutive time indices"
            )
        seqs.append(values[sel])
        if actions is not None:
            acts.append(actions[sel])
    return Trajectories.from_sequences(seqs, None if actions is None else acts)


def save_mdp(path: str | os.PathLike, mdp: MDP) -> None:
    """Write ``mdp`` to ``.npz`` (dense or sparse transitions, ``initial``, ``coords``)."""
    arrays = {"initial": np.asarray(mdp.initial)}
    if mdp.is_sparse:
        arrays.update(successors=np.asarray(mdp.successors), probs=np.asarray(mdp.probs))
    else:
        arrays["transitions"] = np.asarray(mdp.transitions)
    if mdp.coords is not None:
        arrays["coords"] = np.asarray(mdp.coords)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def load_mdp(path: str | os.PathLike) -> MDP:
    """Read a finite MDP from ``.npz`` (see :func:`save_mdp`)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"path: no such file {str(path)!r}")
    if path.suffix != ".npz":
        raise ValueError(f"path: expected an .npz file for an MDP, got {path.name!r}")
    arrays = _read_npz(path)
    files = set(arrays)
    known = {"transitions", "successors", "probs", "initial", "coords"}
    if files - known:
        raise ValueError(
            f"{path.name}: unexpected arrays {sorted(files - known)}; expected {sorted(known)}"
        )
    if "transitions" not in files and not {"successors", "probs"} <= files:
        raise ValueError(
            f"{path.name}: expected 'transitions' [S, A, S] or 'successors' and 'probs' "
            f"[S, A, K], found {sorted(files)}"
        )
    try:
        return MDP(**arrays)
    except ValueError as err:
        raise ValueError(f"{path.name}: {err}") from None


__all__ = [
    "MISSING_ACTION",
    "atomic_path",
    "load_mdp",
    "load_trajectories",
    "save_mdp",
    "save_trajectories",
]
