"""Agents on the circle of angles (thesis Part IV, ch. 18-22): the system, reactive policies and an
Euler–Maruyama simulator of N interacting agents.

Each agent ``n`` obeys ``dX_n = u_n dt + √(2D) dW_n`` on the circle ``[0, 2π)``, with the
deterministic reactive control ``u_n = π_θ(Y_n, X_n)`` of its observation

    Y_n = (1 / |N_n|) Σ_{m ∈ N_n} sin(X_m − X_n),   N_n = {m : X_m − X_n ∈ [−ε, ε) (mod 2π)},

the neighbourhood average of ``sin`` over the angular window of half-width ``ε ∈ (0, π]``
(``ε = π``: every agent sees every other, and with ``u = K·y`` this is the noisy Kuramoto model
``dX_n = (K/N) Σ_m sin(X_m − X_n) dt + √(2D) dW_n``).  ``N_n`` contains the agent itself (its own
term is ``sin 0 = 0``), so it is never empty; the window is half-open so that at ``ε = π`` every
agent is counted exactly once.  The half-open window and the self term are our choices (the
paper's are not available); both vanish in the continuum limit.

The window observation costs O(N log N) per step (``method="sorted"``; O(N) at ``ε = π``, where
the sums over all agents suffice): sort the angles, append
copies shifted by ``±2π`` (the wrap-around), take prefix sums of ``sin``, ``cos`` and counts,
find both window ends with ``searchsorted`` and use
``Σ sin(X_m − x) = cos x Σ sin X_m − sin x Σ cos X_m``.
``method="dense"`` forms all ``N²`` pairs and is kept as the test oracle.

A *policy* is a pytree (so it passes through ``jit``/``grad``/``vmap``) that is called as
``policy(y, x) -> u`` elementwise and has ``max_speed``, a bound on ``|u|`` used for the CFL check
of the continuum solver (``behaviorzoo.inference.continuum``).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .checks import integer, is_concrete, real

__all__ = [
    "AgentTrajectory",
    "CircleSystem",
    "ConstantPolicy",
    "LinearPolicy",
    "RBFPolicy",
    "cell_centers",
    "circle_system",
    "constant_policy",
    "linear_policy",
    "order_parameter_of_angles",
    "rbf_policy",
    "sample_from_density",
    "simulate_agents",
    "window_observation",
]

TWO_PI = 2.0 * math.pi


def _window_ok(window):
    """A window half-width ``ε ∈ (0, π]`` (a traced one passes unchecked)."""
    v = real("window", window, positive=True, allow_traced=True)
    if is_concrete(v) and v > math.pi * (1 + 1e-6):  # float32 π rounds up
        raise ValueError(f"window: expected a half-width ε in (0, π], got {window}")


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["diffusion", "window"],
    meta_fields=["num_cells"],
)
@dataclasses.dataclass(frozen=True)
class CircleSystem:
    """Agents on the circle: noise ``D`` (``dX = u dt + √(2D) dW``), window half-width ``ε``, and
    the number of grid cells the continuum solver uses (static)."""

    num_cells: int
    diffusion: jax.Array
    window: jax.Array

    @property
    def cell_width(self) -> float:
        return TWO_PI / self.num_cells

    def replace(self, **changes) -> CircleSystem:
        """A copy with some fields changed (e.g. a traced ``diffusion`` inside a model)."""
        return dataclasses.replace(self, **changes)


def circle_system(*, num_cells: int = 256, diffusion, window=math.pi) -> CircleSystem:
    """The circle system of Part IV.

    Args:
      num_cells: cells of the periodic grid of the continuum solver (an int ≥ 8).
      diffusion: ``D > 0`` of ``dX = u dt + √(2D) dW``.
      window: half-width ``ε ∈ (0, π]`` of the observation window (``π``: full observability).

    Example:
      >>> system = circle_system(num_cells=128, diffusion=0.5, window=math.pi / 2)
    """
    num_cells = integer("num_cells", num_cells, minimum=8)
    real("diffusion", diffusion, positive=True, allow_traced=True)
    _window_ok(window)
    return CircleSystem(
        num_cells, jnp.asarray(diffusion, dtype=float), jnp.asarray(window, dtype=float)
    )


def cell_centers(num_cells: int) -> jax.Array:
    """Cell centres ``x_j = j·2π/M``, ``[M]``; cell ``j`` is ``[x_j − h/2, x_j + h/2)``."""
    return jnp.arange(num_cells) * (TWO_PI / num_cells)


# --------------------------------------------------------------------------- policies


@partial(jax.tree_util.register_dataclass, data_fields=["gain"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class LinearPolicy:
    """``u = K·y`` (the noisy Kuramoto model at ``ε = π``); ``|u| ≤ |K|`` since ``|y| ≤ 1``."""

    gain: jax.Array

    def __call__(self, y, x):
        del x
        return self.gain * y

    @property
    def max_speed(self):
        return jnp.abs(self.gain)


@partial(jax.tree_util.register_dataclass, data_fields=["speed"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class ConstantPolicy:
    """``u = c`` whatever the agent sees: no interaction (the ordinary Fokker–Planck case)."""

    speed: jax.Array

    def __call__(self, y, x):
        return self.speed + 0.0 * y * x

    @property
    def max_speed(self):
        return jnp.abs(self.speed)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["weights", "centers", "width", "u_max"],
    meta_fields=["target"],
)
@dataclasses.dataclass(frozen=True)
class RBFPolicy:
    """``u = u_max · tanh(Σ_c w_c exp(−‖z − c_c‖² / (2 width²)))``.

    The features are ``z = y`` (centres ``[C]``) or, with a ``target`` angle ``x*``,
    ``z = (y, ∠(x − x*)/π)`` (centres ``[C, 2]``), the agent's own angle relative to the target
    in units of π, whose distance to a centre is measured along the chord (periodic).  The
    ``tanh`` squashing keeps ``|u| ≤ u_max`` (our choice).
    """

    weights: jax.Array
    centers: jax.Array
    width: jax.Array
    u_max: jax.Array
    target: float | None = None

    def features(self, y, x):
        y = jnp.asarray(y)
        if self.target is None:
            return ((y[..., None] - self.centers) ** 2) / (2.0 * self.width**2)
        # the angle coordinate uses the chord distance (2/π²)(1 − cos(π Δ)) ≈ Δ², which is
        # periodic, so u stays continuous across the antipode x* ± π
        rel = (jnp.asarray(x) - self.target)[..., None] / math.pi - self.centers[:, 1]
        dist = (y[..., None] - self.centers[:, 0]) ** 2
        dist = dist + (2.0 / math.pi**2) * (1.0 - jnp.cos(math.pi * rel))
        return dist / (2.0 * self.width**2)

    def __call__(self, y, x):
        act = jnp.exp(-self.features(y, x)) @ self.weights
        return self.u_max * jnp.tanh(act)

    @property
    def max_speed(self):
        return self.u_max


def linear_policy(gain) -> LinearPolicy:
    """``u = K·y``.  Example: ``linear_policy(1.5)``."""
    return LinearPolicy(jnp.asarray(gain, dtype=float))


def constant_policy(speed) -> ConstantPolicy:
    """``u = c`` (no interaction).  Example: ``constant_policy(0.3)``."""
    return ConstantPolicy(jnp.asarray(speed, dtype=float))


def rbf_policy(weights, *, centers, width, u_max, target=None) -> RBFPolicy:
    """An RBF network of the observation (and, with ``target``, of the own relative angle).

    Args:
      weights: ``[C]`` output weights θ.
      centers: ``[C]`` centres in ``y ∈ [−1, 1]``, or ``[C, 2]`` centres in
        ``(y, ∠(x − x*)/π)`` when ``target`` is given.
      width: RBF width (> 0).
      u_max: the bound of ``|u|`` (> 0).
      target: optional target angle ``x*``.

    Example:
      >>> pi = rbf_policy(jnp.zeros(7), centers=jnp.linspace(-1, 1, 7), width=0.3, u_max=2.0)
    """
    weights = jnp.asarray(weights, dtype=float)
    centers = jnp.asarray(centers, dtype=float)
    if weights.ndim != 1:
        raise ValueError(f"weights: expected shape [C], got {weights.shape}")
    want = (weights.shape[0],) if target is None else (weights.shape[0], 2)
    if centers.shape != want:
        raise ValueError(f"centers: expected shape {list(want)}, got {centers.shape}")
    real("width", width, positive=True, allow_traced=True)
    real("u_max", u_max, positive=True, allow_traced=True)
    return RBFPolicy(
        weights,
        centers,
        jnp.asarray(width, dtype=float),
        jnp.asarray(u_max, dtype=float),
        None if target is None else float(target),
    )


# --------------------------------------------------------------------------- observations


def _window_sorted(x, window):
    """O(N log N) window observation of every agent, ``[N]``; O(N) at ``ε = π``, where every
    agent sees every other and the totals suffice (no sort)."""
    return lax.cond(window >= math.pi, _window_all, _window_part, x, window)


def _window_all(x, window):
    """``ε = π``: ``Σ_m sin(X_m − x) = cos x Σ sin X − sin x Σ cos X`` over all ``N`` agents."""
    del window
    s, c = jnp.sum(jnp.sin(x)), jnp.sum(jnp.cos(x))
    return (jnp.cos(x) * s - jnp.sin(x) * c) / x.shape[0]


def _window_part(x, window):
    """``ε < π``: sorted angles, prefix sums and ``searchsorted`` for the window ends."""
    xs = jnp.sort(x)
    ext = jnp.concatenate([xs - TWO_PI, xs, xs + TWO_PI])  # sorted, covers [−2π, 4π)
    zero = jnp.zeros((1,), x.dtype)
    ps = jnp.concatenate([zero, jnp.cumsum(jnp.sin(ext))])
    pc = jnp.concatenate([zero, jnp.cumsum(jnp.cos(ext))])
    lo = jnp.searchsorted(ext, x - window, side="left")
    hi = jnp.searchsorted(ext, x + window, side="left")  # window [x − ε, x + ε)
    s, c = ps[hi] - ps[lo], pc[hi] - pc[lo]
    count = (hi - lo).astype(x.dtype)
    return (jnp.cos(x) * s - jnp.sin(x) * c) / jnp.maximum(count, 1.0)


def _window_dense(x, window):
    """O(N²) oracle of :func:`_window_sorted`, ``[N]``."""
    d = x[None, :] - x[:, None]  # d[n, m] = x_m − x_n
    inside = jnp.mod(d + window, TWO_PI) < 2.0 * window
    inside = inside | jnp.eye(x.shape[0], dtype=bool)
    inside = inside | (window >= math.pi)
    return jnp.sum(jnp.where(inside, jnp.sin(d), 0.0), 1) / jnp.sum(inside, 1)


def window_observation(angles, window, *, method: str = "sorted") -> jax.Array:
    """``Y_n`` of every agent (module docstring), ``[N]`` from angles ``[N]``."""
    if method not in ("sorted", "dense"):
        raise ValueError(f"method: expected 'sorted' or 'dense', got {method!r}")
    _window_ok(window)
    x = jnp.mod(jnp.asarray(angles, dtype=float), TWO_PI)
    fn = _window_sorted if method == "sorted" else _window_dense
    return fn(x, jnp.asarray(window, dtype=x.dtype))


def order_parameter_of_angles(angles) -> jax.Array:
    """``r = |(1/N) Σ_n e^{i X_n}|`` over the last axis."""
    angles = jnp.asarray(angles)
    return jnp.hypot(jnp.mean(jnp.cos(angles), -1), jnp.mean(jnp.sin(angles), -1))


# --------------------------------------------------------------------------- simulation


class AgentTrajectory(NamedTuple):
    """An agent simulation: ``positions_t [R, N]`` (every ``record_every`` steps, from ``t = 0``),
    ``order_t [num_steps + 1]`` (the order parameter ``r_G`` after every step), and
    ``mean_phase_t [num_steps + 1]`` (``arg Σ e^{iX}``).  A leading ``[num_runs]`` axis when
    simulated with ``num_runs``."""

    positions_t: jax.Array
    order_t: jax.Array
    mean_phase_t: jax.Array


def sample_from_density(key, density, num_agents: int) -> jax.Array:
    """``num_agents`` angles from a piecewise-constant density on the grid (``[M]`` values per
    unit angle, integrating to 1): a cell by its mass, then uniformly inside it."""
    density = jnp.asarray(density)
    m = density.shape[-1]
    h = TWO_PI / m
    kc, ku = jax.random.split(key)
    cells = jax.random.categorical(kc, jnp.log(jnp.maximum(density, 1e-300)), shape=(num_agents,))
    u = jax.random.uniform(ku, (num_agents,), dtype=density.dtype)
    return jnp.mod((cells + u - 0.5) * h, TWO_PI)


def _stats(x):
    c, s = jnp.mean(jnp.cos(x)), jnp.mean(jnp.sin(x))
    return jnp.hypot(c, s), jnp.arctan2(s, c)


@partial(jax.jit, static_argnames=("num_steps", "record_every", "method"))
def _simulate(key, system, policy, x0, dt, num_steps, record_every, method):
    obs = _window_sorted if method == "sorted" else _window_dense
    noise_scale = jnp.sqrt(2.0 * system.diffusion * dt)

    def step(x, k):
        y = obs(x, system.window)
        u = policy(y, x)
        x = jnp.mod(x + u * dt + noise_scale * jax.random.normal(k, x.shape, x.dtype), TWO_PI)
        return x, _stats(x)

    def chunk(x, keys):
        x, (r, psi) = lax.scan(step, x, keys)
        return x, (x, r, psi)

    keys = jax.random.split(key, num_steps)  # typed keys [S] or raw uint32 keys [S, 2]
    keys = keys.reshape((num_steps // record_every, record_every) + keys.shape[1:])
    _, (xs, r, psi) = lax.scan(chunk, x0, keys)
    r0, psi0 = _stats(x0)
    return AgentTrajectory(
        jnp.concatenate([x0[None], xs]),
        jnp.concatenate([r0[None], r.reshape(-1)]),
        jnp.concatenate([psi0[None], psi.reshape(-1)]),
    )


def simulate_agents(
    key,
    system: CircleSystem,
    policy,
    num_agents: int,
    num_steps: int,
    dt,
    *,
    initial=None,
    initial_density=None,
    num_runs: int | None = None,
    record_every: int = 1,
    method: str = "sorted",
) -> AgentTrajectory:
    """Euler–Maruyama simulation of ``num_agents`` agents,
    ``X ← (X + π(Y, X) Δt + √(2DΔt) Z) mod 2π``.

    Args:
      key: PRNG key.
      system: a :func:`circle_system`.
      policy: a policy (``policy(y, x)``), e.g. :func:`linear_policy`.
      num_agents, num_steps: sizes (ints).
      dt: step ``Δt > 0``.
      initial: ``None`` (uniform angles) or starting angles ``[num_agents]``.
      initial_density: alternatively a grid density ``[M]`` to draw the starting angles from
        (:func:`sample_from_density`), fresh draws per run.
      num_runs: if given, that many independent runs (``vmap`` over keys) and a leading axis.
      record_every: positions are kept every that many steps (must divide ``num_steps``).
      method: ``"sorted"`` (O(N log N)) or ``"dense"`` (O(N²) oracle).

    Returns:
      :class:`AgentTrajectory`.

    Example:
      >>> system = circle_system(diffusion=0.5)
      >>> traj = simulate_agents(jax.random.key(0), system, linear_policy(2.0), 100, 50, 0.02)
      >>> traj.order_t.shape
      (51,)
    """
    num_agents = integer("num_agents", num_agents, minimum=1)
    num_steps = integer("num_steps", num_steps, minimum=1)
    if not isinstance(system, CircleSystem):
        raise ValueError(f"system: expected a CircleSystem, got {type(system).__name__}")
    real("dt", dt, positive=True, allow_traced=True)
    if not callable(policy):
        raise ValueError(f"policy: expected a callable policy(y, x), got {type(policy).__name__}")
    if method not in ("sorted", "dense"):
        raise ValueError(f"method: expected 'sorted' or 'dense', got {method!r}")
    record_every = integer("record_every", record_every, minimum=1)
    if num_steps % record_every:
        raise ValueError(
            f"record_every: expected a positive divisor of num_steps={num_steps}, "
            f"got {record_every}"
        )
    if num_runs is not None:
        num_runs = integer("num_runs", num_runs, minimum=1)
    if initial is not None and initial_density is not None:
        raise ValueError("initial/initial_density: give at most one of them, got both")
    if initial is not None:
        initial = jnp.asarray(initial, dtype=float)
        if initial.shape != (num_agents,):
            raise ValueError(f"initial: expected angles [{num_agents}], got {initial.shape}")
    if initial_density is not None:
        initial_density = jnp.asarray(initial_density, dtype=float)
        if initial_density.ndim != 1 or initial_density.shape[0] < 2:
            raise ValueError(f"initial_density: expected [M] values, got {initial_density.shape}")
        try:
            negative = bool(np.any(np.asarray(initial_density) < 0))
        except jax.errors.TracerArrayConversionError:
            negative = False  # traced: the caller vouches for it
        if negative:
            raise ValueError("initial_density: expected non-negative values, got a negative one")

    def one(k):
        k0, k1 = jax.random.split(k)
        if initial is not None:
            x0 = jnp.mod(initial, TWO_PI)
        elif initial_density is not None:
            x0 = sample_from_density(k0, initial_density, num_agents)
        else:
            x0 = jax.random.uniform(k0, (num_agents,), minval=0.0, maxval=TWO_PI)
        return _simulate(
            k1, system, policy, x0, jnp.asarray(dt, x0.dtype), num_steps, record_every, method
        )  # fmt: skip

    if num_runs is None:
        return one(key)
    return jax.vmap(one)(jax.random.split(key, num_runs))
