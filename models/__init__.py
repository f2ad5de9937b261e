"""Declarative NumPyro programs, one module per thesis model family, and their priors.

The partition priors live in :mod:`.priors` (the label priors and everything a model file
needs), :mod:`.ddcrp` (the distance-dependent CRP), :mod:`.decay` (its decay functions) and
:mod:`.prior_base` (the public bases :class:`PartitionPrior` and
:class:`ExchangeableLabelPrior`); :func:`check_prior` checks a prior of your own against the
contract the samplers, ``fit`` and the predictions rely on.
"""

from . import (
    continuum,
    ddcrp,
    decay,
    distributions,
    policy_recognition,
    prior_base,
    priors,
    reward,
    subgoal,
    swarm,
)
from .prior_base import ExchangeableLabelPrior, PartitionPrior
from .prior_check import PriorContractError, check_prior

__all__ = [
    "ExchangeableLabelPrior",
    "PartitionPrior",
    "PriorContractError",
    "check_prior",
    "continuum",
    "ddcrp",
    "decay",
    "distributions",
    "policy_recognition",
    "prior_base",
    "priors",
    "reward",
    "subgoal",
    "swarm",
]
