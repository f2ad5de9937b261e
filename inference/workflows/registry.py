"""Models by short name, found through the ``behaviorzoo.models`` entry-point group.

The project's own ``pyproject.toml`` registers its models there; another installed package
can add its own the same way, and they appear in ``behaviorzoo list`` and ``behaviorzoo fit``.
"""

from __future__ import annotations

from importlib.metadata import entry_points

GROUP = "behaviorzoo.models"


def _entry_points():
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def model_names() -> list[str]:
    return sorted(_entry_points())


def get_model(name: str):
    """The model function registered as ``name`` (e.g. ``"static"``)."""
    eps = _entry_points()
    if name not in eps:
        raise ValueError(f"model: unknown model {name!r}; expected one of {sorted(eps)}")
    return eps[name].load()


def describe_models() -> dict[str, str]:
    out = {}
    for name in model_names():
        doc = (get_model(name).__doc__ or "").strip().splitlines()
        out[name] = doc[0] if doc else ""
    return out
