"""Workflows: the applications on top of the library -- they may import anything.

* :mod:`~behaviorzoo.inference.workflows.cli` -- the ``behaviorzoo`` command line;
* :mod:`~behaviorzoo.inference.workflows.report` -- self-contained HTML reports (matplotlib);
* :mod:`~behaviorzoo.inference.workflows.active` -- active learning of a subgoal policy;
* :mod:`~behaviorzoo.inference.workflows.experiments` and
  :mod:`~behaviorzoo.inference.workflows.subgoal_experiments` -- the thesis experiments
  (``behaviorzoo reproduce ...``);
* :mod:`~behaviorzoo.inference.workflows.registry` -- models by short name (entry points).

Nothing is imported here, so ``import behaviorzoo.inference.workflows.registry`` stays cheap.
"""
