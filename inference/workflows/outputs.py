"""Output folders of the command line: checked before any work, written whole or not at all.

A run folder holds ``posterior.nc``, ``report.html`` and ``run.json`` (which model made it).
:class:`RunFolder` checks the destination *before* sampling (so an unwritable ``--out`` fails
in a second, not after a long fit), writes the new run into a fresh hidden sibling folder and
swaps it in with renames, so the folder never pairs a new posterior with an old report.  A
folder holding another model's run is replaced only with ``overwrite=True``; a folder holding
anything else is never touched.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

#: The files a run folder may hold (anything else means it is not ours to replace).
RUN_FILES = frozenset({"posterior.nc", "report.html", "run.json"})
MANIFEST = "run.json"


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def check_writable_folder(out: str | os.PathLike, argument: str = "--out") -> Path:
    """``out`` as a path, after checking it is (or can become) a folder we may write in."""
    path = Path(out).expanduser()
    if path.exists() and not path.is_dir():
        raise ValueError(f"{argument}: {str(path)!r} exists and is not a folder; expected a folder")
    base = _nearest_existing(path.absolute())
    if not base.is_dir():
        raise ValueError(
            f"{argument}: cannot create the folder {str(path)!r}: {str(base)!r} is not a folder"
        )
    try:  # a real probe: permission bits do not tell (root, read-only mounts, /proc)
        os.rmdir(tempfile.mkdtemp(prefix=".behaviorzoo-probe-", dir=base))
    except OSError as err:
        raise ValueError(
            f"{argument}: cannot write to {str(path)!r}: {str(base)!r} refuses new files "
            f"({err.strerror or err})"
        ) from None
    return path


def read_manifest(folder: Path) -> dict | None:
    try:
        return json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


class RunFolder:
    """The destination of one ``fit``: ``RunFolder(out, model=name)`` checks it now,
    :meth:`write` fills it later.

    Args:
      out: the folder (created if missing).
      model: short name of the model being fitted (recorded in ``run.json``).
      overwrite: replace a folder that holds a run of another model.
    """

    def __init__(self, out: str | os.PathLike, *, model: str, overwrite: bool = False):
        self.path = check_writable_folder(out)
        self.model = model
        if self.path.exists():
            contents = sorted(p.name for p in self.path.iterdir())
            foreign = [c for c in contents if c not in RUN_FILES]
            if foreign:
                shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
                raise ValueError(
                    f"--out: the folder {str(self.path)!r} holds files that are not a behaviorzoo "
                    f"run ({shown}); choose a new or empty folder"
                )
            if contents:
                check_writable_folder(self.path.absolute().parent)
                previous = (read_manifest(self.path) or {}).get("model")
                if previous != model and not overwrite:
                    what = f"a run of model {previous!r}" if previous else "an earlier run"
                    raise ValueError(
                        f"--out: the folder {str(self.path)!r} holds {what}; pass --overwrite to "
                        "replace it, or choose another folder"
                    )

    def write(self, writers: dict[str, Callable[[Path], None]], manifest: dict) -> None:
        """Write every file (``name -> writer(path)``) and ``run.json`` into a fresh sibling
        folder, then put that folder in place of the destination."""
        parent = self.path.absolute().parent
        parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.new-", dir=parent))
        retired = None
        try:
            for name, writer in writers.items():
                writer(staging / name)
            (staging / MANIFEST).write_text(
                json.dumps({"model": self.model, **manifest}, indent=1, default=str),
                encoding="utf-8",
            )
            os.chmod(staging, 0o777 & ~_umask())
            if self.path.exists():
                retired = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old-", dir=parent))
                os.replace(self.path, retired / "run")
            try:
                os.replace(staging, self.path)
            except OSError:
                if retired is not None:  # put the earlier run back
                    os.replace(retired / "run", self.path)
                raise
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
            if retired is not None:
                shutil.rmtree(retired, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
