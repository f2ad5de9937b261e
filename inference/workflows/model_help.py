"""What ``behaviorzoo fit MODEL --help`` says about a model's ``--set`` arguments.

The arguments, their defaults and their meaning come from the model function itself (its
signature and the ``Args:`` section of its docstring, read by
:func:`~behaviorzoo.inference.workflows.registry.model_arguments`); this module adds how the
command line spells the values that are not plain numbers or words.
"""

from __future__ import annotations

import re
import textwrap

#: Model arguments that ``--set`` accepts as a number or as a prior by name.
PRIOR_ARGUMENTS = ("beta", "alpha", "concentration", "self_weight")

#: How ``--set`` gives an argument whose value is not a plain number or word.
SET_FORMS = {
    "decay": "exponential:SCALE | window:WIDTH | logistic:MIDPOINT,WIDTH | knn:K",
    "candidates": "all | visited | state indices such as 0,5,9",
    "relative_self_weight": "true | false",
    "distances": "a word the description names; a matrix only in a model file of your own "
    "(--model FILE.py:FUNCTION)",
    **{k: "a number, or a prior such as Gamma(2, 1)" for k in PRIOR_ARGUMENTS},
}
#: Arguments that take a Python object (a prior, a matrix, precomputed tables): set them in a
#: model file of your own (``--model FILE.py:FUNCTION``), not with ``--set``.
PYTHON_ONLY = ("prior", "partition_prior", "weight_prior", "scores")


def plain_text(doc: str) -> str:
    """Docstring markup (``x``, :func:`~a.b`) as terminal text."""
    doc = re.sub(r":\w+:`~?([^`]+)`", lambda m: m.group(1).rpartition(".")[2], doc)
    return doc.replace("``", "")


def model_help(name: str, model) -> str:
    """The ``--set`` arguments of ``model`` with their defaults and meaning (``fit --help``)."""
    from behaviorzoo.inference.workflows.registry import model_arguments, model_entry

    entry = model_entry(name, model)
    about = "; ".join(
        x
        for x in (
            entry.source,
            entry.default_data and f"default --data {entry.default_data}",
            entry.run_time and f"fit {entry.run_time}",
        )
        if x
    )
    lines = [f"model {name!r}: {plain_text(entry.summary)}" + (f" [{about}]" if about else "")]
    arguments = model_arguments(model)
    if not arguments:
        lines.append("It takes no --set arguments.")
    else:
        lines.append("--set NAME=VALUE arguments (default in brackets):")
    wrap = textwrap.TextWrapper(width=96, initial_indent="      ", subsequent_indent="      ")
    for arg in arguments:
        default = "required" if arg.required else f"default {arg.default!r}"
        lines.append(f"  {arg.name} [{default}]")
        doc = plain_text(arg.doc) or "(the model's docstring does not describe it)"
        if arg.name in SET_FORMS:
            doc += f" On the command line: {SET_FORMS[arg.name]}."
        elif arg.name in PYTHON_ONLY:
            doc += (
                " A Python object: not a --set value; set it in a model file of your own "
                "(--model FILE.py:FUNCTION)."
            )
        lines += wrap.wrap(doc)
    return "\n".join(lines)
