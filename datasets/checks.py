"""Argument checks shared by every layer: one spelling of each rule and of its error message.

Each check names the argument, says what was expected and what was given, and returns the
value in its canonical Python type::

    >>> integer("num_steps", 3, minimum=1)
    3
    >>> real("noise", "abc")
    Traceback (most recent call last):
    ValueError: noise: expected a real number, got 'abc'

Values traced by JAX (inside ``jit`` or a NumPyro trace) cannot be inspected; the checks
that meet one either pass it through (``allow_traced=True``, where the caller vouches for it)
or say so.  This module imports only NumPy and JAX, so datasets, algorithms and models may
all use it.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x: Any) -> bool:
    """Whether ``x`` is a value (not a JAX tracer), so it can be inspected and checked."""
    return not isinstance(x, jax.core.Tracer)


def float_dtype():
    """The floating dtype JAX computes in: float64 with ``jax_enable_x64``, else float32."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def as_array(name: str, value: Any) -> np.ndarray:
    """``np.asarray(value)``, with an error naming ``name`` for what NumPy cannot convert
    (ragged nested lists, unconvertible objects)."""
    try:
        return np.asarray(value)
    except Exception as err:  # ragged nested lists end up here
        raise ValueError(f"{name}: expected an array, got {type(value).__name__} ({err})") from err


def integer(name: str, value: Any, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as a Python ``int`` in ``[minimum, maximum]``; booleans, floats and strings
    are refused (``3.0`` is not an integer argument)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        bound = f" >= {minimum}" if minimum is not None else ""
        raise ValueError(f"{name}: expected an integer{bound}, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name}: expected an integer <= {maximum}, got {value!r}")
    return value


def real(
    name: str,
    value: Any,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    allow_traced: bool = False,
):
    """``value`` as a finite Python ``float`` (``> 0`` with ``positive``, ``>= 0`` with
    ``nonnegative``); a 0-d array counts as a number, a boolean or a string does not.  With
    ``allow_traced`` a JAX tracer is returned unchecked."""
    if allow_traced and not is_concrete(value):
        return value
    try:
        if isinstance(value, bool | str | bytes) or np.ndim(value) != 0:
            raise TypeError
        v = float(value)
    except (TypeError, ValueError, jax.errors.ConcretizationTypeError) as err:
        raise ValueError(f"{name}: expected a real number, got {value!r}") from err
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if positive and v <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if nonnegative and v < 0:
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
    return v


def in_interval(
    name: str,
    value: Any,
    low: float,
    high: float,
    *,
    closed_low: bool = True,
    closed_high: bool = True,
) -> float:
    """``value`` as a finite Python ``float`` in the interval from ``low`` to ``high`` (each end
    closed or open), e.g. a discount in ``[0, 1)`` or a probability in ``[0, 1]``."""
    v = real(name, value)
    above = v >= low if closed_low else v > low
    below = v <= high if closed_high else v < high
    if not (above and below):
        interval = f"{'[' if closed_low else '('}{low}, {high}{']' if closed_high else ')'}"
        raise ValueError(f"{name}: expected a number in {interval}, got {value!r}")
    return v


def is_distribution(value: Any) -> bool:
    """Duck test for a NumPyro distribution (code below the glue never imports numpyro)."""
    return hasattr(value, "log_prob") and hasattr(value, "support")


def positive_parameter(name: str, value: Any):
    """A model parameter that must be ``> 0``: a finite positive number (returned as
    ``float``), or a prior on it (a NumPyro distribution, returned as it is; the model samples
    it), or a traced value inside a model's trace (returned unchecked)."""
    if not is_concrete(value) or is_distribution(value):
        return value
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        v = np.asarray(np.nan)
    if isinstance(value, bool) or v.ndim != 0 or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a finite number > 0 (or a prior on it), got {value!r}")
    return float(v)


def policy_log_table(system, policy) -> jax.Array:
    """Validate a swarm's policy table (``[O]`` actions or ``[O, A]`` probabilities, for a
    ``system`` with ``num_observations`` O and ``num_actions`` A) and return log-probabilities
    ``[O, A]``."""
    O, A = system.num_observations, system.num_actions
    p = np.asarray(policy)
    if p.ndim == 1:
        if p.shape != (O,):
            raise ValueError(
                f"policy: expected a table of {O} actions (one per observation) or "
                f"[{O}, {A}] probabilities, got shape {p.shape}"
            )
        if not np.issubdtype(p.dtype, np.integer) or p.min() < 0 or p.max() >= A:
            raise ValueError(f"policy: expected integer actions in 0..{A - 1}, got {p}")
        p = np.eye(A)[p]
    elif p.shape == (O, A):
        p = p.astype(float)
        if not np.all(np.isfinite(p)) or p.min() < 0 or np.abs(p.sum(1) - 1).max() > 1e-5:
            raise ValueError("policy: expected non-negative rows summing to one")
    else:
        raise ValueError(
            f"policy: expected shape ({O},) or ({O}, {A}) for this system, got {p.shape}"
        )
    with np.errstate(divide="ignore"):
        return jnp.asarray(np.log(p), jnp.float32)


def policy_table(system, policy) -> jax.Array:
    """Validate a policy table and return what a rollout draws actions from: ``[O]`` int32
    actions for a deterministic policy (a table of actions, or 0/1 probability rows), else
    ``[O, A]`` log-probabilities (:func:`policy_log_table`).

    The two give the same actions for a deterministic policy (the draw of a one-hot row is its
    one action, whatever the key; see
    :func:`~behaviorzoo.datasets.swarm.random.action_thresholds`); the table skips the draw.

    Example:
      >>> from behaviorzoo.datasets.swarm import ising_system, random_policy
      >>> s = ising_system(10)
      >>> policy_table(s, np.eye(2)[[0] * 13 + [1] * 12]).shape, policy_table(s, random_policy(s)).shape
      ((25,), (25, 2))
    """  # noqa: E501
    log_p = policy_log_table(system, policy)
    p = np.asarray(policy)
    if p.ndim == 2 and np.all((p == 0) | (p == 1)):
        p = np.argmax(p, 1)
    if p.ndim == 1:
        return jnp.asarray(p, jnp.int32)
    return log_p
