"""ddCRP decay functions ``f(d)`` (MODELS.md ch. 5.2).

They live in ``inference`` because samplers and predictions evaluate them; model files use
them through :mod:`behaviorzoo.models.priors`, which re-exports them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _positive(name: str, value):
    if isinstance(value, jax.core.Tracer):  # a sampled hyperparameter inside a trace
        return value
    v = np.asarray(value)
    if v.ndim != 0 or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(v)


class Decay:
    """A ddCRP decay function ``f(d) >= 0`` of a distance; ``log_weight(d) = log f(d)``."""

    def spec(self) -> dict:
        """Plain-data description (stored with a posterior); see :func:`decay_from_spec`."""
        return {"kind": type(self).__name__, **vars(self)}

    #: Finite support radius (customers farther apart never link), or None.
    support: float | None = None

    def log_weight(self, distances: jax.Array) -> jax.Array:
        raise NotImplementedError


class ExponentialDecay(Decay):
    """``f(d) = exp(−d / scale)``."""

    def __init__(self, scale: float):
        self.scale = _positive("scale", scale)

    def log_weight(self, distances):
        return -jnp.asarray(distances) / self.scale

    def __repr__(self):
        return f"ExponentialDecay(scale={self.scale})"


class WindowDecay(Decay):
    """``f(d) = 1[d <= width]``: customers link only within the window (sparse links)."""

    def __init__(self, width: float):
        self.width = _positive("width", width)
        self.support = self.width

    def log_weight(self, distances):
        return jnp.where(jnp.asarray(distances) <= self.width, 0.0, -jnp.inf)

    def __repr__(self):
        return f"WindowDecay(width={self.width})"


class LogisticDecay(Decay):
    """``f(d) = 1 / (1 + exp((d − midpoint) / width))``."""

    def __init__(self, midpoint: float, width: float):
        m = np.asarray(midpoint)
        if m.ndim != 0 or not np.isfinite(m):
            raise ValueError(f"midpoint: expected a finite number, got {midpoint!r}")
        self.midpoint = float(m)
        self.width = _positive("width", width)

    def log_weight(self, distances):
        return -jax.nn.softplus((jnp.asarray(distances) - self.midpoint) / self.width)

    def __repr__(self):
        return f"LogisticDecay(midpoint={self.midpoint}, width={self.width})"


def decay_from_spec(spec: dict) -> Decay:
    """Rebuild a decay from :meth:`Decay.spec`."""
    kinds = {c.__name__: c for c in (ExponentialDecay, WindowDecay, LogisticDecay)}
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind not in kinds:
        raise ValueError(f"decay: unknown kind {kind!r}; expected one of {sorted(kinds)}")
    spec.pop("support", None)
    return kinds[kind](**spec)
