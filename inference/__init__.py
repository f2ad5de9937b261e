"""Planning, samplers, the ``fit`` runner, diagnostics; reports, the CLI and experiments.

Three layers (``tests/test_layers.py`` checks them):

* algorithms -- :mod:`.planning`, :mod:`.baselines`, :mod:`.metrics`, :mod:`.swarm`,
  :mod:`.swarm_irl`, :mod:`.continuum`, ``samplers/``: jax/numpy only, arrays and functions
  in, arrays out;
* the numpyro glue -- ``numpyro/`` (trace reading, kernels, ``fit``, predictions) and the
  other modules here (diagnostics, the compilation cache, seeds); it never imports
  :mod:`behaviorzoo.models` (models are found through the protocols their objects implement,
  and by short name through the ``behaviorzoo.models`` entry-point group);
* :mod:`.workflows` -- the CLI, reports, active learning and the thesis experiments, which
  may import anything, ``models`` included.

Importing this package imports none of them: every name below is loaded on first use
(PEP 562), so ``import behaviorzoo.inference`` (and ``behaviorzoo.models``, which uses the
planning algorithms) loads neither matplotlib nor ArviZ.
"""

from __future__ import annotations

import importlib
import importlib.util

#: Exported name -> ``"module"`` (a submodule) or ``"module:attribute"``, relative to this
#: package.  Edit here when a module is renamed.
_LAZY = {
    # algorithms
    "planning": ".planning",
    "continuum": ".continuum",
    "swarm": ".swarm",
    "swarm_irl": ".swarm_irl",
    "partition": ".samplers.partition",
    # numpyro glue
    "CollapsedGibbs": ".numpyro.kernels:CollapsedGibbs",
    "kernel_for": ".numpyro.kernels:kernel_for",
    "read_model": ".numpyro.trace:read_model",
    "nuts_within_gibbs": ".numpyro.nuts_within_gibbs:nuts_within_gibbs",
    "fit": ".numpyro.fit:fit",
    "predictive_policy": ".numpyro.predict:predictive_policy",
    "coclustering": ".numpyro.predict:coclustering",
    "representative_partition": ".numpyro.predict:representative_partition",
    "draws": ".numpyro.predict:draws",
    "from_numpyro": ".diagnostics:from_numpyro",
    "load_posterior": ".diagnostics:load_posterior",
    "save_posterior": ".diagnostics:save_posterior",
    "summary_table": ".diagnostics:summary_table",
    # workflows
    "active_learning": ".workflows.active:active_learning",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    target = _LAZY.get(name)
    if target is None:
        # Any other submodule on attribute access: ``behaviorzoo.inference.keys.seed_key``
        # works after ``import behaviorzoo.inference`` alone, as the docs write it, whether or
        # not something imported ``keys`` before.  Kept rather than listed because no arrow it
        # makes is hidden: tests/test_layers.py reads ``inference.<submodule>`` reached
        # through the package as an import of that submodule.
        if not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}"):
            return importlib.import_module(f".{name}", __name__)
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, _, attr = target.partition(":")
    value = importlib.import_module(module, __name__)
    if attr:
        value = getattr(value, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
