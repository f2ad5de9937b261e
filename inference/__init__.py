"""Planning, samplers, the ``fit`` runner, diagnostics; reports, the CLI and experiments.

Three layers (``tests/test_layers.py`` checks them):

* algorithms -- :mod:`.planning`, :mod:`.decay`, :mod:`.baselines`, :mod:`.metrics`,
  ``samplers/``: jax/numpy only, arrays and functions in, arrays out;
* the numpyro glue -- the other modules here (trace reading, kernels, ``fit``, predictions,
  diagnostics); it never imports :mod:`behaviorzoo.models` (models are found through the
  protocols their objects implement, and by short name through the ``behaviorzoo.models``
  entry-point group);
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
    "partition": ".samplers.partition",
    "gibbs": ".samplers.actions",
    # numpyro glue
    "CollapsedActionGibbs": ".mcmc:CollapsedActionGibbs",
    "kernel_for": ".mcmc:kernel_for",
    "nuts_within_gibbs": ".hmc_gibbs:nuts_within_gibbs",
    "SubgoalGibbs": ".mcmc:SubgoalGibbs",
    "fit": ".runner:fit",
    "predictive_policy": ".runner:predictive_policy",
    "coclustering": ".runner:coclustering",
    "representative_partition": ".runner:representative_partition",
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
        # Any other submodule (``behaviorzoo.inference.runner`` ...) on attribute access.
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
