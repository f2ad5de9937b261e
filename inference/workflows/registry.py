"""Models by short name, and the catalogue of models, datasets and experiments.

Models are found through the ``behaviorzoo.models`` entry-point group: the project's own
``pyproject.toml`` registers its models there, and another installed package can add its own
the same way; they appear in ``behaviorzoo list`` and ``behaviorzoo fit``.  What a model is
for -- its thesis source, the bundled dataset it is meant for and the run-time class of
``behaviorzoo fit NAME`` -- comes from :data:`MODEL_INFO` for the shipped models, and from
the function's own attributes ``thesis_source``, ``default_data``, ``run_time`` and
``fit_settings`` for a model of another package.

:func:`catalogue_markdown` writes the catalogue table of the README from these registries
and those of the datasets and the experiments, so the README cannot drift from them.
"""

from __future__ import annotations

import inspect
import re
import sys
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import NamedTuple

from behaviorzoo.datasets.registry import did_you_mean

GROUP = "behaviorzoo.models"


def _entry_points():
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def model_names() -> list[str]:
    return sorted(_entry_points())


def get_model(name: str):
    """The model function registered as ``name`` (e.g. ``"static"``)."""
    eps = _entry_points()
    if name not in eps:
        raise ValueError(
            f"model: unknown model {name!r}{did_you_mean(name, eps)}; expected one of "
            f"{sorted(eps)}, or FILE.py:FUNCTION for a model of your own"
        )
    return eps[name].load()


class ModelInfo(NamedTuple):
    """What the catalogue says about a shipped model.

    Attributes:
      source: its part and chapter of the thesis.
      default_data: the bundled dataset it is fitted to by default.
      run_time: the run-time class of ``behaviorzoo fit NAME`` with the default sampling
        settings (2 chains, 200 warm-up and 1000 kept draws each) on ``default_data``: its
        approximate wall time on the 2-core development machine, shared with other work.
      fit_settings: the ``--set`` arguments that measured run needed (a model argument
        without a default), as ``NAME=VALUE`` words.
    """

    source: str
    default_data: str
    run_time: str
    fit_settings: tuple[str, ...] = ()


#: The shipped models (``pyproject.toml``'s entry points) and what the catalogue says of them.
MODEL_INFO: dict[str, ModelInfo] = {
    "static": ModelInfo("Part I, ch. 4.1", "circular-grid", "~1 min"),
    "clustering": ModelInfo(
        "Part I, ch. 4.2", "circular-grid", "~5 min", fit_settings=("num_clusters=8",)
    ),
    "dpmm": ModelInfo("Part I, ch. 5.1", "circular-grid", "~7 min"),
    "ddcrp": ModelInfo("Part I, ch. 5.2", "circular-grid", "~6 min"),
    "bnirl": ModelInfo("Part II, ch. 9", "subgoal-grid", "~1 min"),
    "ddbnirl-s": ModelInfo("Part II, ch. 10.2", "subgoal-grid", "~3 min"),
    "ddbnirl-t": ModelInfo("Part II, ch. 10.3", "subgoal-loop", "~1 min"),
    "boltzmann-irl": ModelInfo(
        "Part II, ch. 11, the Bayesian IRL baseline (Ramachandran & Amir 2007)",
        "subgoal-grid",
        "~3 min",
    ),
}


class ModelEntry(NamedTuple):
    """A registered model as ``behaviorzoo list`` shows it."""

    name: str
    model: Callable
    summary: str  # the first line of its docstring
    source: str  # its thesis section ("" when nothing says)
    default_data: str  # the bundled dataset it is meant for ("" when nothing says)
    run_time: str  # run-time class of `behaviorzoo fit NAME`, e.g. "~1 min" ("" when unknown)
    fit_settings: tuple[str, ...]  # the --set words that run needs


def model_entry(name: str, fn: Callable) -> ModelEntry:
    """The catalogue entry of model function ``fn`` registered (or given) as ``name``."""
    doc = (fn.__doc__ or "").strip().splitlines()
    info = MODEL_INFO.get(name)
    if info is None:  # a model of another package (or a file) speaks for itself
        info = ModelInfo(
            getattr(fn, "thesis_source", ""),
            getattr(fn, "default_data", ""),
            getattr(fn, "run_time", ""),
            tuple(getattr(fn, "fit_settings", ())),
        )
    return ModelEntry(name, fn, doc[0] if doc else "", *info)


def model_entries() -> dict[str, ModelEntry]:
    """Every registered model with what the catalogue says about it."""
    return {name: model_entry(name, get_model(name)) for name in model_names()}


def describe_models() -> dict[str, str]:
    """Short name -> the first line of the model's docstring."""
    return {name: entry.summary for name, entry in model_entries().items()}


# -- a model's keyword arguments, from its signature and docstring --------------------------


class ModelArgument(NamedTuple):
    """A keyword argument of a model function, as ``behaviorzoo fit MODEL --help`` lists it."""

    name: str
    default: object  # inspect.Parameter.empty when the argument is required
    doc: str  # its entry in the Args section ("" when no docstring describes it)

    @property
    def required(self) -> bool:
        return self.default is inspect.Parameter.empty


_REFERENCE = re.compile(r":func:`~?\.?([\w.]+)`")


def docstring_arguments(fn: Callable) -> dict[str, str]:
    """``name -> description`` from the ``Args:`` section of ``fn``'s (Google-style) docstring.

    An entry may name several arguments (``num_samples, num_warmup: ...``); its continuation
    lines are joined into one line.  A line ``Others as :func:`f`.`` (and every other
    ``:func:`` reference of the docstring, for arguments still undescribed) adds the entries
    of ``f``, looked up in ``fn``'s module, so a wrapper documents only what it adds.
    """
    return _docstring_arguments(fn, set())


def _docstring_arguments(fn: Callable, seen: set) -> dict[str, str]:
    seen.add(fn)
    lines = inspect.cleandoc(fn.__doc__ or "").splitlines()
    out: dict[str, str] = {}
    current: list[str] | None = None
    indent = None
    in_args = False
    for line in lines:
        if line.strip() == "Args:" and not line.startswith(" "):
            in_args = True
            continue
        if not in_args:
            continue
        if line and not line.startswith(" "):  # the next section (Returns:, Example:, ...)
            break
        width = len(line) - len(line.lstrip())
        entry = re.match(r"^(\w+(?:\s*,\s*\w+)*):\s*(.*)$", line.strip())
        if line.strip() and (indent is None or width == indent) and entry:
            indent = width
            current = [entry.group(2)]
            for name in re.split(r"\s*,\s*", entry.group(1)):
                out[name] = current  # shared list: continuation lines reach every name
        elif indent is not None and width <= indent:
            current = None  # a remark at entry level ("Others as ..."), not a continuation
        elif current is not None and line.strip():
            current.append(line.strip())
    found = {name: " ".join(parts).strip() for name, parts in out.items()}
    module = sys.modules.get(getattr(fn, "__module__", ""), None)
    for ref in _REFERENCE.findall(fn.__doc__ or ""):
        other = getattr(module, ref.rpartition(".")[2], None)
        if callable(other) and other not in seen:
            for name, text in _docstring_arguments(other, seen).items():
                found.setdefault(name, text)
    return found


def model_arguments(fn: Callable) -> list[ModelArgument]:
    """The keyword-only arguments of model ``fn`` except ``mdp`` (which ``--data``/``--mdp``
    give), in signature order, each with its default and its docstring description."""
    docs = docstring_arguments(fn)
    return [
        ModelArgument(p.name, p.default, docs.get(p.name, ""))
        for p in inspect.signature(fn).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "mdp"
    ]


# -- the catalogue table -------------------------------------------------------------------

_PART = re.compile(r"^(Part [IVX]+)(?:,\s*)?(.*)$")


def _split_source(source: str) -> tuple[str, str]:
    """``"Part II, ch. 11"`` -> ``("Part II", "ch. 11")``; other texts -> ``("", source)``."""
    m = _PART.match(source)
    return (m.group(1), m.group(2)) if m else ("", source)


def _by_part(items) -> dict[str, list[str]]:
    """``(name, source, what)`` items -> ``{part: ["`name` (section): what", ...]}``."""
    out: dict[str, list[str]] = {}
    for name, source, what in items:
        part, rest = _split_source(source)
        out.setdefault(part or "other", []).append(
            f"`{name}`" + (f" ({rest})" if rest else "") + f": {what}"
        )
    return out


def catalogue_rows() -> list[tuple[str, str, list[str]]]:
    """``(kind, thesis part, entries)``: one row per kind and part of the thesis, each entry
    ``"`name` (section): what it costs or is for"``."""
    from behaviorzoo.datasets.registry import DATASETS, dataset_names
    from behaviorzoo.inference.workflows.experiments import EXPERIMENTS

    def model_what(e: ModelEntry) -> str:
        on = f" on `{e.default_data}`" if e.default_data else ""
        settings = "".join(f" `--set {x}`" for x in e.fit_settings)
        return f"fit {e.run_time or 'time not measured'}{on}{settings}"

    def dataset_what(name: str) -> str:
        spec = DATASETS[name]
        return f"only for `reproduce {spec.only_for}`" if spec.only_for else spec.used_by

    def experiment_what(e) -> str:
        full = "not measured" if e.full_hours is None else f"{e.full_hours:g} h"
        return f"{e.quick_minutes:g} min, --full {full}"

    kinds = {
        "models": _by_part((n, e.source, model_what(e)) for n, e in model_entries().items()),
        "datasets": _by_part((n, DATASETS[n].source, dataset_what(n)) for n in dataset_names()),
        "experiments": _by_part((n, e.source, experiment_what(e)) for n, e in EXPERIMENTS.items()),
    }
    return [
        (kind, part, parts[part])
        for kind, parts in kinds.items()
        for part in sorted(parts, key=_part_order)
    ]


_ROMAN = {"I": 1, "V": 5, "X": 10}


def _part_order(part: str) -> tuple[int, str]:
    """Sort key: Part I < Part II < ... < Part IV < anything else."""
    numeral = part.removeprefix("Part ")
    if numeral == part or not set(numeral) <= set(_ROMAN):
        return (1000, part)
    values = [_ROMAN[c] for c in numeral]
    following = [*values[1:], 0]
    return (sum(-v if v < w else v for v, w in zip(values, following, strict=True)), part)


def catalogue_markdown() -> str:
    """The README's catalogue table (Markdown), generated from the registries.

    One row per kind (models, datasets, experiments) and part of the thesis; a cell lists the
    entries one per line (``<br>``), each with its section and its run time: for a model,
    ``behaviorzoo fit NAME`` at its default settings on its default dataset; for an
    experiment, ``behaviorzoo reproduce NAME`` (quick) and ``--full`` (CPU hours).
    """
    lines = ["| kind | thesis | name (section): run time, or what it is for |", "|---|---|---|"]
    for kind, part, entries in catalogue_rows():
        cell = "<br>".join(e.replace("|", "\\|") for e in entries)
        lines.append(f"| {kind} | {part} | {cell} |")
    return "\n".join(lines) + "\n"
