"""behaviorzoo: Bayesian models of behavior from demonstration (Šošić 2018) in NumPyro.

The package has three parts, installed from the repository's top-level folders:

* :mod:`behaviorzoo.datasets`  -- environments, simulators, loaders and bundled data;
* :mod:`behaviorzoo.inference` -- planning, samplers, the ``fit`` runner, diagnostics, CLI;
* :mod:`behaviorzoo.models`    -- the declarative NumPyro programs.
"""

__version__ = "0.1.0"
