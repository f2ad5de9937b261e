"""Models by short name, found through the ``behaviorzoo.models`` entry-point group.

The project's own ``pyproject.toml`` registers its models there; another installed package
can add its own the same way, and they appear in ``behaviorzoo list`` and ``behaviorzoo fit``.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import NamedTuple

GROUP = "behaviorzoo.models"


def _entry_points():
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def model_names() -> list[str]:
    return sorted(_entry_points())


def get_model(name: str):
    """The model function registered as ``name`` (e.g. ``"static"``)."""
    eps = _entry_points()
    if name not in eps:
        close = difflib.get_close_matches(name, list(eps), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"model: unknown model {name!r}{hint}; expected one of {sorted(eps)}")
    return eps[name].load()


class ModelEntry(NamedTuple):
    """A registered model as ``behaviorzoo list`` shows it."""

    name: str
    model: Callable
    summary: str  # the first line of its docstring
    source: str  # its thesis section ("" when the model does not say)
    cost: str  # its run-time class (behaviorzoo.models.catalogue.COSTS; "" when unknown)


def model_entries() -> dict[str, ModelEntry]:
    """Every registered model with what its function declares about itself."""
    out = {}
    for name in model_names():
        fn = get_model(name)
        doc = (fn.__doc__ or "").strip().splitlines()
        out[name] = ModelEntry(
            name,
            fn,
            doc[0] if doc else "",
            getattr(fn, "thesis_source", ""),
            getattr(fn, "cost", ""),
        )
    return out


def describe_models() -> dict[str, str]:
    """Short name -> the first line of the model's docstring."""
    return {name: entry.summary for name, entry in model_entries().items()}
