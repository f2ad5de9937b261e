"""Part IV, beyond the paper: behavioural inference of a swarm's local rule from density
snapshots.

The story.  A swarm on the circle follows ``dX = π_θ(Y, X) dt + √(2D) dW`` (see
``behaviorzoo.datasets.continuum``) from a known initial density ``p_0``.  Its rule θ and noise
``D`` are unknown:

    K ~ Uniform(0, gain_max)            (``policy="linear"``: u = K·y)
    or  w_c ~ Normal(0, weight_scale²)  (``policy="rbf"``: u = u_max tanh(Σ_c w_c φ_c(y)))
    D ~ LogNormal(log diffusion_loc, diffusion_scale²)
    x_ik ~ p_θ,D(·, t_k)  independently, i = 1..n, k = 1..K,

where ``p_θ,D(·, t)`` is the mean-field density (``behaviorzoo.inference.continuum.propagate``),
linearly interpolated between the cell centres (a periodic piecewise-linear density that
integrates to one exactly).  The log-likelihood is ``Σ_k Σ_i log p_θ(x_ik, t_k)``; the solver
is differentiable, so NUTS runs through it.  Treating the angles within a snapshot as
independent draws from the mean-field density is the N → ∞ approximation (our design).
"""

from __future__ import annotations

import contextlib
import math

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import constraints

from behaviorzoo.datasets import continuum as dc
from behaviorzoo.datasets.checks import integer, real
from behaviorzoo.inference import continuum as ic

__all__ = ["PeriodicGridDensity", "continuum_model", "model_dt"]

TWO_PI = 2.0 * math.pi


class PeriodicGridDensity(dist.Distribution):
    """``n`` independent angles from each of ``K`` grid densities ``[..., K, M]``: the density at
    ``x`` is the periodic linear interpolation of the cell values between the centres
    ``x_j = j·2π/M``.  ``batch_shape = density.shape[:-2]``, ``event_shape = (K, n)``."""

    arg_constraints = {"density": constraints.positive}
    support = constraints.interval(0.0, TWO_PI)
    reparametrized_params = []

    def __init__(self, density, num_points: int, *, validate_args=None):
        self.density = jnp.asarray(density)
        self.num_points = integer("num_points", num_points, minimum=1)
        *batch, k, _ = self.density.shape
        super().__init__(
            batch_shape=tuple(batch), event_shape=(k, self.num_points), validate_args=validate_args
        )

    def _left_right(self, value):
        m = self.density.shape[-1]
        h = TWO_PI / m
        s = jnp.mod(value, TWO_PI) / h
        j = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, m - 1)
        frac = s - j
        p = jnp.broadcast_to(self.density, j.shape[:-1] + self.density.shape[-1:])
        left = jnp.take_along_axis(p, j, -1)
        right = jnp.take_along_axis(p, (j + 1) % m, -1)
        return left, right, frac

    def log_prob(self, value):
        left, right, frac = self._left_right(value)
        p = left + frac * (right - left)
        return jnp.sum(jnp.log(jnp.maximum(p, 1e-300)), (-2, -1))

    def sample(self, key, sample_shape=()):
        m = self.density.shape[-1]
        h = TWO_PI / m
        p = self.density  # [..., K, M]
        mass = 0.5 * (p + jnp.roll(p, -1, -1))  # interval [x_j, x_{j+1}]
        kc, ku = jax.random.split(key)
        shape = sample_shape + self.batch_shape + self.event_shape
        logits = jnp.log(jnp.maximum(mass, 1e-300))[..., None, :]  # [..., K, 1, M]
        j = jax.random.categorical(kc, logits, shape=shape)
        a = jnp.take_along_axis(jnp.broadcast_to(p, sample_shape + p.shape), j, -1)
        b = jnp.take_along_axis(
            jnp.broadcast_to(jnp.roll(p, -1, -1), sample_shape + p.shape), j, -1
        )
        # inverse CDF of the linear density a + (b − a) s/h on [0, h], in its stable form
        u = jax.random.uniform(ku, shape) * 0.5 * (a + b) * h
        disc = jnp.sqrt(jnp.maximum(a * a + 2.0 * (b - a) * u / h, 0.0))
        s = jnp.where(a + disc > 0, 2.0 * u / jnp.maximum(a + disc, 1e-300), 0.0)
        return jnp.mod(j * h + jnp.clip(s, 0.0, h), TWO_PI)


def model_dt(system, *, max_speed, dt_max=0.05) -> float:
    """The step the model's solver uses: ``dt_max`` capped by the CFL limit at the prior's
    largest speed (the traced gain cannot be checked inside NUTS)."""
    max_speed = real("max_speed", max_speed, positive=True)
    return min(float(dt_max), ic.MAX_COURANT * (TWO_PI / system.num_cells) / max_speed)


def continuum_model(
    snapshots=None,
    *,
    system,
    density0,
    snapshot_steps,
    dt,
    num_points: int | None = None,
    policy: str = "linear",
    gain_max: float = 5.0,
    centers=None,
    width: float = 0.4,
    u_max: float = 2.0,
    weight_scale: float = 2.0,
    diffusion_loc: float = 0.3,
    diffusion_scale: float = 0.75,
    infer_diffusion: bool = True,
    num_swarms: int | None = None,
):
    """Angles observed at ``K`` snapshot times under the mean-field density.

    Args:
      snapshots: ``[K, n]`` observed angles (``None``: draw them, for prior predictive / SBC),
        or ``[B, K, n]`` for ``B`` independent swarms, each with its own parameters (a plate
        ``swarms``; the posterior factorises over swarms, which makes calibration checks over
        many data sets one NUTS run).
      num_swarms: ``B`` when ``snapshots`` is None (default: one swarm, no plate).
      system: a ``circle_system`` (its ``diffusion`` is replaced by the sampled ``D``).
      density0: ``[M]`` the known initial density.
      snapshot_steps: ``K`` increasing step indices (ints, static): snapshot ``k`` is at
        ``t_k = snapshot_steps[k]·dt``.
      dt: solver step; must satisfy the CFL bound at the prior's largest speed (:func:`model_dt`).
      num_points: ``n`` when ``snapshots`` is None.
      policy: ``"linear"`` (site ``gain``) or ``"rbf"`` (site ``weights``, fixed ``centers``,
        ``width``, ``u_max``).
      infer_diffusion: sample ``D`` (site ``diffusion``); ``False``: ``D = system.diffusion``.

    Sites: ``gain`` or ``weights``, ``diffusion`` (unless known), ``snapshots``.

    Example:
      >>> system = dc.circle_system(num_cells=64, diffusion=0.3)
      >>> p0 = ic.von_mises_density(64, 0.0, 1.0)
      >>> kw = dict(system=system, density0=p0, snapshot_steps=(20, 40), dt=0.02)
      >>> # numpyro.infer.MCMC(numpyro.infer.NUTS(continuum_model), ...).run(key, x, **kw)
    """
    steps = tuple(int(s) for s in snapshot_steps)
    if (
        not steps
        or any(b <= a for a, b in zip(steps, steps[1:], strict=False))
        or steps[0] < 0
        or steps[-1] < 1
    ):
        raise ValueError(f"snapshot_steps: expected increasing non-negative ints, got {steps}")
    if snapshots is None:
        if num_points is None:
            raise ValueError("num_points: needed when snapshots is None, got None")
        integer("num_points", num_points, minimum=1)
    if snapshots is not None:
        snapshots = jnp.asarray(snapshots)
        if snapshots.ndim not in (2, 3) or snapshots.shape[-2] != len(steps):
            raise ValueError(
                f"snapshots: expected shape [{len(steps)}, n] or [B, {len(steps)}, n] (one row "
                f"per snapshot step), got {snapshots.shape}"
            )
        num_points = snapshots.shape[-1]
        num_swarms = snapshots.shape[0] if snapshots.ndim == 3 else None
    if policy == "linear":
        real("gain_max", gain_max, positive=True)
        limit = model_dt(system, max_speed=gain_max, dt_max=math.inf)
    elif policy == "rbf":
        if centers is None:
            raise ValueError("centers: the rbf policy needs its centres [C], got None")
        centers = jnp.asarray(centers, dtype=float)
        real("u_max", u_max, positive=True)
        real("weight_scale", weight_scale, positive=True)
        limit = model_dt(system, max_speed=u_max, dt_max=math.inf)
    else:
        raise ValueError(f"policy: expected 'linear' or 'rbf', got {policy!r}")
    if real("dt", dt, positive=True) > limit * (1 + 1e-9):
        raise ValueError(
            f"dt: {dt} violates the CFL condition at the prior's largest speed; "
            f"the largest stable dt is {limit:.6g}"
        )
    if infer_diffusion:
        real("diffusion_loc", diffusion_loc, positive=True)
        real("diffusion_scale", diffusion_scale, positive=True)
    density0 = jnp.asarray(density0, dtype=float)
    plate = (
        numpyro.plate("swarms", num_swarms) if num_swarms is not None else contextlib.nullcontext()
    )
    with plate:
        if policy == "linear":
            theta = numpyro.sample("gain", dist.Uniform(0.0, gain_max))
        else:
            theta = numpyro.sample(
                "weights", dist.Normal(0.0, weight_scale).expand([centers.shape[0]]).to_event(1)
            )
        if infer_diffusion:
            d = numpyro.sample(
                "diffusion", dist.LogNormal(math.log(diffusion_loc), diffusion_scale)
            )
        else:
            d = jnp.broadcast_to(
                system.diffusion, jnp.shape(theta)[: jnp.ndim(theta) - (policy == "rbf")]
            )

    def densities(theta, d):
        if policy == "linear":
            pol = dc.LinearPolicy(theta)
        else:
            pol = dc.RBFPolicy(theta, centers, jnp.asarray(width), jnp.asarray(u_max))
        p_t = ic.propagate(system.replace(diffusion=d), pol, density0, num_steps=max(steps), dt=dt)
        return p_t[jnp.array(steps)]  # [K, M]

    p_k = densities(theta, d) if num_swarms is None else jax.vmap(densities)(theta, d)
    with plate:
        snap = PeriodicGridDensity(p_k, num_points)
        numpyro.sample("snapshots", snap, obs=snapshots)
