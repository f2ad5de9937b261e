"""Workflows: the applications on top of the library -- they may import anything.

* :mod:`~behaviorzoo.inference.workflows.cli` -- the ``behaviorzoo`` command line;
* :mod:`~behaviorzoo.inference.workflows.report` -- self-contained HTML reports and the
  figure helpers they share (matplotlib);
* :mod:`~behaviorzoo.inference.workflows.active` -- active learning of a subgoal policy;
* :mod:`~behaviorzoo.inference.workflows.experiments` -- the thesis experiments and their
  registry (``behaviorzoo reproduce ...``), one module per family;
* :mod:`~behaviorzoo.inference.workflows.results`, :mod:`~behaviorzoo.inference.workflows.stats`,
  :mod:`~behaviorzoo.inference.workflows.sbc` -- the experiments' cell store, paired statistics
  and simulation-based calibration;
* :mod:`~behaviorzoo.inference.workflows.outputs` -- run folders written as one unit;
* :mod:`~behaviorzoo.inference.workflows.registry` -- models by short name (entry points).

Nothing is imported here, so ``import behaviorzoo.inference.workflows.registry`` stays cheap.
"""
