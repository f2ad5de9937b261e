"""The numpyro glue: reading a model's trace, the kernels, ``fit`` and the predictions.

* :mod:`.trace` -- :func:`~.trace.read_model`: what a model states may be integrated out, as
  a :class:`~.trace.CollapsedProblem` (read once per fit, passed along);
* :mod:`.kernels` -- :class:`~.kernels.CollapsedGibbs`, the ``numpyro.infer.MCMCKernel``
  adapter, and :func:`~.kernels.kernel_for`, which kernel a model gets;
* :mod:`.nuts_within_gibbs` -- NUTS on a collapsed model's parameters within its Gibbs sweep;
* :mod:`.fit` -- :func:`~.fit.fit`, the one runner every model plugs into;
* :mod:`.predict` -- posterior predictions of Part I and Part II.

The glue finds what to run from the protocols model objects implement, never from class names,
and imports no ``behaviorzoo.models`` module.  This subpackage is named after the library it
adapts; inside the project every import is absolute or explicitly relative, so ``import
numpyro`` always means the NumPyro library, here as anywhere.  Import the modules (or the
names ``behaviorzoo.inference`` exports); this ``__init__`` imports nothing.
"""
