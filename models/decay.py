"""ddCRP decay functions ``f(d)`` (thesis ch. 5.2), the distance half of a ddCRP prior.

A :class:`~behaviorzoo.models.ddcrp.DistanceDependentCRP` holds one and evaluates it: in its
link weights, in its log prior and in its rule for a new customer (the predictions reach the
decay through the prior object, never by name).  Model files use the decays through
:mod:`behaviorzoo.models.priors`, which re-exports them.  A decay's positive parameters may be
given as a prior distribution (any object with ``log_prob`` and ``support``); the ddCRP then
samples them like any other scalar parameter (``DistanceDependentCRP.sampler_params`` names
them ``decay_<name>``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from behaviorzoo.datasets.checks import is_distribution, positive_parameter


class Decay:
    """A ddCRP decay function ``f(d) >= 0`` of a distance; ``log_weight(d) = log f(d)``.

    Subclasses list their parameters in ``param_names`` and implement
    ``_log_weight(distances, **params)``; ``log_weight(d, params)`` evaluates the decay at other
    parameter values (pure in ``params``, so a sampler can move them).
    """

    param_names: tuple[str, ...] = ()
    #: Finite support radius (customers farther apart never link), or None.
    support: float | None = None

    def params(self) -> dict:
        return {name: getattr(self, name) for name in self.param_names}

    def with_params(self, params: dict) -> Decay:
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.__dict__.update({k: v for k, v in params.items() if k in self.param_names})
        return new

    def spec(self) -> dict:
        """Plain-data description (stored with a posterior); see :func:`decay_from_spec`."""
        return {"kind": type(self).__name__, **self.params()}

    @classmethod
    def for_prediction(cls, spec: dict) -> Decay:
        """The decay rebuilt from :meth:`spec` (without ``"kind"``) for a saved posterior's
        predictions: a sampled parameter is ``None`` there (its draws come with the
        posterior, in ``log_weight``'s ``params``), which the constructor would refuse."""
        new = object.__new__(cls)
        new.__dict__.update(spec)
        return new

    def restrict(self, distances, *, square: bool):
        """The distances a ddCRP stores for this decay: unchanged here.  A decay that depends
        on a customer's whole row (:class:`NearestNeighbourDecay`) sets the links it forbids to
        ``inf``; ``square``: the customers' own ``[M, M]`` matrix (the diagonal is the self
        link and never a neighbour), else a new customer's rows ``[Q, M]``."""
        return distances

    def allowed(self, distances) -> np.ndarray:
        """Which pairs may link at all (NumPy, at set-up time): finite, within the support."""
        d = np.asarray(distances)
        ok = np.isfinite(d)
        return ok & (d <= self.support) if self.support is not None else ok

    def log_weight(self, distances: jax.Array, params: dict | None = None) -> jax.Array:
        p = self.params() if params is None else {**self.params(), **params}
        if any(is_distribution(v) for v in p.values()):
            raise ValueError(
                f"{type(self).__name__}: a parameter has a prior; sample it first "
                "(DistanceDependentCRP does this through its sampler parameters)"
            )
        return self._log_weight(jnp.asarray(distances), **p)

    def _log_weight(self, distances, **params):
        raise NotImplementedError


class ExponentialDecay(Decay):
    """``f(d) = exp(−d / scale)``."""

    param_names = ("scale",)

    def __init__(self, scale):
        self.scale = positive_parameter("scale", scale)

    def _log_weight(self, distances, scale):
        return -distances / scale

    def __repr__(self):
        return f"ExponentialDecay(scale={self.scale})"


class WindowDecay(Decay):
    """``f(d) = 1[d <= width]``: customers link only within the window (sparse links).

    The width fixes the candidate lists, so it cannot carry a prior.
    """

    param_names = ()

    def __init__(self, width: float):
        if is_distribution(width):
            raise ValueError(
                "width: a WindowDecay's width fixes the candidate lists and cannot have a "
                "prior; use LogisticDecay for a soft window with a sampled scale"
            )
        self.width = positive_parameter("width", width)
        self.support = self.width

    def spec(self) -> dict:
        return {"kind": "WindowDecay", "width": self.width}

    @classmethod
    def for_prediction(cls, spec: dict) -> Decay:
        new = super().for_prediction(spec)
        new.support = new.width
        return new

    def _log_weight(self, distances):
        return jnp.where(distances <= self.width, 0.0, -jnp.inf)

    def __repr__(self):
        return f"WindowDecay(width={self.width})"


class LogisticDecay(Decay):
    """``f(d) = 1 / (1 + exp((d − midpoint) / width))``."""

    param_names = ("width",)

    def __init__(self, midpoint: float, width):
        m = np.asarray(midpoint)
        if m.ndim != 0 or not np.isfinite(m):
            raise ValueError(f"midpoint: expected a finite number, got {midpoint!r}")
        self.midpoint = float(m)
        self.width = positive_parameter("width", width)

    def spec(self) -> dict:
        return {"kind": "LogisticDecay", "midpoint": self.midpoint, "width": self.width}

    def _log_weight(self, distances, width):
        return -jax.nn.softplus((distances - self.midpoint) / width)

    def __repr__(self):
        return f"LogisticDecay(midpoint={self.midpoint}, width={self.width})"


class NearestNeighbourDecay(Decay):
    """``f(d_ij) = 1`` if ``j`` is one of the ``k`` customers nearest to ``i``, else 0.

    A window whose width adapts to each customer: every customer gets (at least) ``k``
    candidates however sparse its region is, where a :class:`WindowDecay` of one width leaves
    customers in sparse regions with none (they can only sit alone) and gives those in dense
    regions many.  A tie at the ``k``-th distance keeps every tied customer, so the rule does
    not depend on the customers' order.  The relation is not symmetric (``j`` may be among
    ``i``'s neighbours but not vice versa).

    Because the weight depends on the whole row of distances, not on one distance, the ddCRP
    applies it once to its distance matrix (:meth:`restrict`): links outside the ``k``
    nearest become ``inf``, the others keep weight 1.  For a new customer (prediction) the
    ``k`` nearest are taken among the existing customers.
    """

    param_names = ()

    def __init__(self, k: int):
        if is_distribution(k):
            raise ValueError(
                "k: a NearestNeighbourDecay's k fixes the candidate lists and cannot have a prior"
            )
        kv = np.asarray(k)
        if (
            isinstance(k, bool)
            or kv.ndim != 0
            or not np.issubdtype(kv.dtype, np.number)
            or not np.isfinite(kv)
            or kv != np.round(kv)
            or kv < 1
        ):
            raise ValueError(f"k: expected an integer >= 1 (neighbours per customer), got {k!r}")
        self.k = int(kv)

    def spec(self) -> dict:
        return {"kind": "NearestNeighbourDecay", "k": self.k}

    def restrict(self, distances, *, square: bool):
        concrete = not isinstance(distances, jax.core.Tracer)
        xp = np if concrete else jnp
        d = np.asarray(distances) if concrete else distances
        n = d.shape[-1]
        off = d
        if square:
            off = xp.where(xp.eye(n, dtype=bool), xp.inf, d)
        k = min(self.k, n - 1 if square else n)
        if k < 1:
            return d
        if concrete:
            kth = np.partition(off, k - 1, axis=-1)[..., k - 1 : k]
        else:
            kth = jnp.sort(off, axis=-1)[..., k - 1 : k]
        keep = (off <= kth) & xp.isfinite(off)
        if square:
            keep = keep | xp.eye(n, dtype=bool)
        return xp.where(keep, d, xp.inf)

    def _log_weight(self, distances):
        return jnp.where(jnp.isfinite(distances), 0.0, -jnp.inf)

    def __repr__(self):
        return f"NearestNeighbourDecay(k={self.k})"


#: Every decay by class name (for :func:`decay_from_spec` and stored posteriors).
DECAY_KINDS = {
    c.__name__: c for c in (ExponentialDecay, WindowDecay, LogisticDecay, NearestNeighbourDecay)
}


def decay_from_spec(spec: dict) -> Decay:
    """Rebuild a decay from :meth:`Decay.spec`."""
    kinds = DECAY_KINDS
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind not in kinds:
        raise ValueError(f"decay: unknown kind {kind!r}; expected one of {sorted(kinds)}")
    spec.pop("support", None)
    return kinds[kind](**spec)


#: ``parse_decay`` syntax: kind -> (class, parameter names in order).
DECAY_SYNTAX = {
    "exponential": (ExponentialDecay, ("scale",)),
    "window": (WindowDecay, ("width",)),
    "logistic": (LogisticDecay, ("midpoint", "width")),
    "knn": (NearestNeighbourDecay, ("k",)),
}


def parse_decay(text: str) -> Decay:
    """A decay from a short text (the command line's ``--set decay=...``).

    ``exponential:SCALE`` (``f(d) = exp(-d / SCALE)``), ``window:WIDTH`` (``f(d) = 1`` for
    ``d <= WIDTH``, else 0), ``logistic:MIDPOINT,WIDTH`` or ``knn:K`` (links only to the ``K``
    nearest customers).

    Example:
      >>> parse_decay("exponential:2.0")
      ExponentialDecay(scale=2.0)
    """
    usage = "expected exponential:SCALE, window:WIDTH, logistic:MIDPOINT,WIDTH or knn:K"
    kind, sep, rest = str(text).partition(":")
    kind = kind.strip().lower()
    if not sep or kind not in DECAY_SYNTAX:
        raise ValueError(f"decay: {usage}, got {text!r}")
    cls, names = DECAY_SYNTAX[kind]
    parts = [p.strip() for p in rest.split(",")]
    if len(parts) != len(names):
        raise ValueError(f"decay: {kind} takes {len(names)} number(s) ({usage}), got {text!r}")
    values = []
    for name, part in zip(names, parts, strict=True):
        try:
            values.append(float(part))
        except ValueError:
            raise ValueError(f"decay: {name} must be a number ({usage}), got {text!r}") from None
    return cls(*values)
