"""The mean-field density of agents on the circle, and reinforcement learning through it.

Agents (``behaviorzoo.datasets.continuum``) obey ``dX = π_θ(Y, X) dt + √(2D) dW`` with ``Y`` the
window average of ``sin(X_m − X)``.  As ``N → ∞`` their density ``p(x, t)`` solves the nonlocal
Fokker–Planck (McKean–Vlasov) equation (thesis Part IV)

    ∂_t p = −∂_x(p · v),   v(x, t) = π_θ(ξ(x, p), x),   plus  D ∂²_x p,

    ξ(x, p) = ∫_{|x'−x|≤ε} sin(x' − x) p(x') dx' / ∫_{|x'−x|≤ε} p(x') dx'.

Numerics (our design; the paper's solver is not available).  ``M`` cells of width ``h = 2π/M``
centred at ``x_j = j h`` hold cell averages ``p_j`` with ``Σ_j p_j h = 1``.  One step of ``Δt`` is
a Strang splitting: half a diffusion step, one advection step, half a diffusion step.

* Diffusion is applied exactly in time for the three-point Laplacian by FFT: Fourier mode ``k``
  is multiplied by ``exp(−D τ (4/h²) sin²(πk/M))``.  The semigroup of the discrete Laplacian is
  positive (its generator has non-negative off-diagonals) and keeps mode 0, so this conserves
  mass and positivity for any ``τ`` (a spectral ``exp(−Dk²τ)`` would not stay positive).
* Advection is a finite-volume MUSCL scheme with the van Leer limiter, upwind face fluxes and
  two-stage SSP Runge–Kutta (Heun).  Face values of the limited reconstruction lie between the
  neighbouring averages, and the outflow of a cell is at most ``2·max|v|·Δt/h`` of its mass,
  so each stage keeps ``p ≥ 0`` if ``max|v| Δt / h ≤ 1/2`` (the CFL condition checked here);
  fluxes telescope, so mass is conserved to round-off.
* The window averages at the faces ``x_{j+1/2}`` are circular correlations of ``p`` with the
  exact cell integrals of ``sin(s)·1{|s| ≤ ε}`` and ``1{|s| ≤ ε}``, computed by FFT.

Everything is a pure function of pytrees with static sizes (``lax.scan`` over steps), so
``jit``, ``grad`` and ``vmap`` go through it; the policy's parameters, ``D`` and the initial
density may be traced.  A policy is any pytree called as ``policy(y, x)`` with a ``max_speed``
bound on ``|u|``; a system has ``num_cells`` (static), ``diffusion`` and ``window``.

Reinforcement learning (thesis ch. 21; the method here is ours): the return of the order
parameter ``r_G(t) = |∫ e^{ix} p(x, t) dx|`` over a horizon ``T`` is a deterministic function of
θ; :func:`gradient_ascent` follows its gradient through the solver with optax, and
:func:`openes` is a gradient-free baseline.  Both take any ``value_fn(params, key)``, so the
same optimisers run on noisy agent-based estimates of the return.  Each reports the evaluations
it made (:class:`TrainResult` ``num_values``, ``num_gradients``), so methods can be compared at
equal budgets; their compiled loops are kept per static configuration (see
:func:`gradient_ascent`), so repeated runs, other starts and other step sizes do not recompile.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from behaviorzoo.datasets.checks import integer, is_concrete, real

__all__ = [
    "TrainResult",
    "cfl_max_dt",
    "continuum_return",
    "first_moment",
    "first_moment_trajectory",
    "gradient_ascent",
    "openes",
    "order_parameter",
    "propagate",
    "return_of",
    "uniform_density",
    "von_mises_density",
]

TWO_PI = 2.0 * math.pi
#: Largest Courant number ``max|v| Δt / h`` for which the advection step keeps ``p ≥ 0``.
MAX_COURANT = 0.5


# --------------------------------------------------------------------------- densities


def _centers(num_cells):
    return jnp.arange(num_cells) * (TWO_PI / num_cells)


def uniform_density(num_cells: int) -> jax.Array:
    """The uniform density ``1/(2π)`` on ``num_cells`` cells, ``[M]``."""
    return jnp.full((num_cells,), 1.0 / TWO_PI)


def von_mises_density(num_cells: int, mean, concentration) -> jax.Array:
    """Cell averages (midpoint values, renormalised) of the von Mises density
    ``∝ exp(κ cos(x − μ))``, ``[M]``."""
    x = _centers(num_cells)
    log_p = concentration * (jnp.cos(x - mean) - 1.0)
    p = jnp.exp(log_p)
    return p / (jnp.sum(p) * (TWO_PI / num_cells))


def first_moment(density) -> jax.Array:
    """``(Re, Im)`` of ``Z = ∫ e^{ix} p(x) dx``, ``[..., 2]`` (midpoint rule on the averages)."""
    density = jnp.asarray(density)
    m = density.shape[-1]
    x = _centers(m)
    h = TWO_PI / m
    return jnp.stack([density @ jnp.cos(x) * h, density @ jnp.sin(x) * h], -1)


def order_parameter(density) -> jax.Array:
    """``r = |∫ e^{ix} p(x) dx|`` of densities ``[..., M]`` → ``[...]`` (0: uniform, 1: a point).

    Example:
      >>> float(order_parameter(uniform_density(64)))  # doctest: +SKIP
      0.0
    """
    z = first_moment(density)
    return jnp.sqrt(jnp.sum(z**2, -1) + 1e-30)


def _check_density(density, num_cells):
    p = np.asarray(density, dtype=float)
    if p.shape != (num_cells,):
        raise ValueError(f"density0: expected shape [{num_cells}] (num_cells), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("density0: expected finite values, got NaN or inf")
    if p.min() < 0:
        raise ValueError(f"density0: expected non-negative values, got a minimum of {p.min():.3g}")
    mass = p.sum() * TWO_PI / num_cells
    if abs(mass - 1.0) > 1e-4:
        raise ValueError(
            f"density0: expected a density with Σ_j p_j·h = 1 (h = 2π/{num_cells}), got {mass:.6g}"
        )


# --------------------------------------------------------------------------- the solver


def _window_kernels(num_cells, window, dtype):
    """rfft of the face kernels: ``w_m = ∫ sin(s) 1{|s|≤ε} ds`` and ``c_m = ∫ 1{|s|≤ε} ds`` over
    ``s ∈ [(m−1)h, mh]``, the offsets of cell ``j + m`` from face ``j + 1/2``."""
    h = TWO_PI / num_cells
    m = jnp.arange(num_cells, dtype=dtype)
    a, b = (m - 1.0) * h, m * h  # within [−h, 2π − h]: windows centred at 0 and 2π matter
    w = jnp.zeros(num_cells, dtype)
    c = jnp.zeros(num_cells, dtype)
    for centre in (0.0, TWO_PI):
        lo = jnp.maximum(a, centre - window)
        hi = jnp.minimum(b, centre + window)
        inside = hi > lo
        w = w + jnp.where(inside, jnp.cos(lo) - jnp.cos(hi), 0.0)
        c = c + jnp.where(inside, hi - lo, 0.0)
    return jnp.fft.rfft(w), jnp.fft.rfft(c)


def _van_leer(a, b):
    prod = a * b
    safe = jnp.where(prod > 0, a + b, 1.0)
    return jnp.where(prod > 0, 2.0 * prod / safe, 0.0)


def _face_velocity(p, policy, kernels, faces):
    w_hat, c_hat = kernels
    p_hat = jnp.fft.rfft(p)
    n = p.shape[-1]
    num = jnp.fft.irfft(p_hat * jnp.conj(w_hat), n)
    den = jnp.fft.irfft(p_hat * jnp.conj(c_hat), n)
    ok = den > 1e-12
    xi = jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
    return policy(jnp.clip(xi, -1.0, 1.0), faces)


def _advection_rate(p, policy, kernels, faces, h):
    """``−(F_{j+1/2} − F_{j−1/2}) / h`` with limited upwind face fluxes."""
    v = _face_velocity(p, policy, kernels, faces)  # at x_{j+1/2}
    left, right = p - jnp.roll(p, 1), jnp.roll(p, -1) - p
    slope = _van_leer(left, right)
    p_minus = p + 0.5 * slope  # value at x_{j+1/2} from cell j
    p_plus = jnp.roll(p - 0.5 * slope, -1)  # value at x_{j+1/2} from cell j + 1
    flux = jnp.maximum(v, 0.0) * p_minus + jnp.minimum(v, 0.0) * p_plus
    return -(flux - jnp.roll(flux, 1)) / h


def _diffusion_factor(num_cells, diffusion, tau, dtype):
    h = TWO_PI / num_cells
    k = jnp.arange(num_cells // 2 + 1, dtype=dtype)
    eig = (4.0 / h**2) * jnp.sin(math.pi * k / num_cells) ** 2
    return jnp.exp(-diffusion * tau * eig)


def _make_step(system, policy, dt, dtype):
    m = system.num_cells
    h = TWO_PI / m
    kernels = _window_kernels(m, jnp.asarray(system.window, dtype), dtype)
    faces = (jnp.arange(m, dtype=dtype) + 0.5) * h
    half = _diffusion_factor(m, jnp.asarray(system.diffusion, dtype), 0.5 * dt, dtype)

    def diffuse(p):
        # round-off of the FFT may leave −1e-18 where p ≈ 0; the exact map is positive
        return jnp.maximum(jnp.fft.irfft(jnp.fft.rfft(p) * half, m), 0.0)

    def advect(p):
        p1 = p + dt * _advection_rate(p, policy, kernels, faces, h)
        p2 = p1 + dt * _advection_rate(p1, policy, kernels, faces, h)
        return 0.5 * (p + p2)

    def step(p):
        return diffuse(advect(diffuse(p)))

    return step


@partial(jax.jit, static_argnames=("num_steps", "keep"))
def _run(system, policy, density0, dt, num_steps, keep):
    step = _make_step(system, policy, dt, density0.dtype)

    def body(p, _):
        p = step(p)
        return p, (p if keep else first_moment(p))

    final, out = lax.scan(body, density0, None, length=num_steps)
    head = density0 if keep else first_moment(density0)
    return final, jnp.concatenate([head[None], out])


def cfl_max_dt(system, policy) -> float:
    """The largest step the advection keeps positive: ``h / (2 max|u|)`` (``inf`` if u ≡ 0)."""
    speed = float(policy.max_speed)
    h = TWO_PI / system.num_cells
    return math.inf if speed == 0.0 else MAX_COURANT * h / speed


def _validate(system, policy, density0, num_steps, dt):
    for name in ("num_cells", "diffusion", "window"):
        if not hasattr(system, name):
            raise ValueError(f"system: expected a circle_system(...), it lacks `{name}`")
    if not callable(policy) or not hasattr(policy, "max_speed"):
        raise ValueError(
            f"policy: expected a policy(y, x) with `max_speed`, got {type(policy).__name__}"
        )
    integer("num_steps", num_steps, minimum=1)
    # a traced step, noise or window is checked where it was concrete
    real("dt", dt, positive=True, allow_traced=True)
    real("diffusion", system.diffusion, positive=True, allow_traced=True)
    window = real("window", system.window, positive=True, allow_traced=True)
    if is_concrete(window) and window > math.pi * (1 + 1e-6):  # float32 π rounds up
        raise ValueError(f"window: expected a half-width ε in (0, π], got {system.window}")
    try:
        density0 = np.asarray(density0, dtype=float)
    except (TypeError, jax.errors.TracerArrayConversionError):
        density0 = None  # traced
    if density0 is not None:
        _check_density(density0, system.num_cells)
    try:
        limit = cfl_max_dt(system, policy)
        dt_value = float(dt)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return  # a traced gain or step: the caller chooses dt for the largest value
    if dt_value > limit * (1.0 + 1e-9):
        raise ValueError(
            f"dt: {dt_value:.4g} violates the CFL condition max|u|·dt/h ≤ {MAX_COURANT} "
            f"(max|u| = {float(policy.max_speed):.4g}, h = 2π/{system.num_cells}); "
            f"the largest stable dt is {limit:.6g}"
        )


def propagate(system, policy, density0, *, num_steps: int, dt) -> jax.Array:
    """Densities ``[num_steps + 1, M]`` of the mean-field equation from ``density0 [M]``.

    Args:
      system: a ``circle_system`` (``num_cells = M``, ``diffusion = D``, ``window = ε``).
      policy: ``policy(y, x) -> u`` with ``max_speed``.
      density0: ``[M]`` non-negative cell averages with ``Σ_j p_j h = 1``.
      num_steps: number of steps (static).
      dt: the step; must satisfy ``max|u| dt / h ≤ 1/2`` (:func:`cfl_max_dt`).

    Row ``k`` is the density at ``t = k·dt``; every row is non-negative with the mass of
    ``density0`` (to round-off).

    Example:
      >>> from behaviorzoo.datasets.continuum import circle_system, linear_policy
      >>> system = circle_system(num_cells=64, diffusion=0.5)
      >>> p = propagate(system, linear_policy(2.0), von_mises_density(64, 0.0, 0.5),
      ...               num_steps=100, dt=0.02)
      >>> p.shape
      (101, 64)
    """
    _validate(system, policy, density0, num_steps, dt)
    density0 = jnp.asarray(density0, dtype=float)
    return _run(system, policy, density0, jnp.asarray(dt, density0.dtype), int(num_steps), True)[1]


def first_moment_trajectory(system, policy, density0, *, num_steps: int, dt) -> jax.Array:
    """``(Re, Im)`` of ``Z(t_k) = ∫ e^{ix} p(x, t_k) dx``, ``[num_steps + 1, 2]``, without keeping
    the densities (the same solver as :func:`propagate`)."""
    _validate(system, policy, density0, num_steps, dt)
    density0 = jnp.asarray(density0, dtype=float)
    return _run(system, policy, density0, jnp.asarray(dt, density0.dtype), int(num_steps), False)[1]


# --------------------------------------------------------------------------- returns


def return_of(values_t, *, dt, objective: str = "average", discount_rate=1.0) -> jax.Array:
    """The return of a reward path ``values_t [..., K + 1]`` sampled every ``dt``:

    * ``"average"``: ``(1/T) ∫_0^T r dt`` (trapezoid rule), the default;
    * ``"discounted"``: ``∫_0^T e^{−βt} r dt / ∫_0^T e^{−βt} dt`` with ``β = discount_rate``;
    * ``"terminal"``: ``r(T)``.
    """
    values_t = jnp.asarray(values_t)
    k = values_t.shape[-1] - 1
    if objective == "terminal":
        return values_t[..., -1]
    weights = jnp.ones(k + 1).at[0].set(0.5).at[-1].set(0.5)
    if objective == "discounted":
        weights = weights * jnp.exp(-discount_rate * dt * jnp.arange(k + 1))
    elif objective != "average":
        raise ValueError(
            f"objective: expected 'average', 'discounted' or 'terminal', got {objective!r}"
        )
    return values_t @ weights / jnp.sum(weights)


def _reward_t(z_t, target):
    if target is None:
        return jnp.sqrt(jnp.sum(z_t**2, -1) + 1e-30)  # r_G
    # localisation: Re(e^{−ix*} Z) = r cos(ψ − x*), 1 iff every agent sits at x*
    return z_t[..., 0] * jnp.cos(target) + z_t[..., 1] * jnp.sin(target)


def continuum_return(
    system,
    policy,
    density0,
    *,
    horizon,
    dt,
    objective: str = "average",
    discount_rate=1.0,
    target=None,
) -> jax.Array:
    """The return of ``r_G`` (or, with ``target``, of ``r cos(ψ − x*)``) over ``[0, horizon]``
    under the mean-field equation; differentiable in the policy, ``D`` and ``density0``."""
    num_steps = int(round(float(horizon) / float(dt)))
    z_t = first_moment_trajectory(system, policy, density0, num_steps=num_steps, dt=dt)
    return return_of(
        _reward_t(z_t, target), dt=dt, objective=objective, discount_rate=discount_rate
    )


# --------------------------------------------------------------------------- optimisers


class TrainResult(NamedTuple):
    """``params [P]`` after training; ``value_t [I]`` the value estimate at each iteration's
    parameters (before its update; NaN where it was not computed); ``params_t [I, P]`` those
    parameters; ``num_values`` and ``num_gradients`` the evaluations of ``value_fn`` the
    optimiser made (forward evaluations, and value-and-gradient evaluations), the budget it
    spent: with the continuum return a forward evaluation is one PDE solve, a gradient one
    solve and one reverse sweep through it."""

    params: jax.Array
    value_t: jax.Array
    params_t: jax.Array
    num_values: int = 0
    num_gradients: int = 0


def _as_pytree_fn(value_fn):
    """``value_fn`` as a pytree whose tree structure names the function and whose leaves are
    its arrays: a registered pytree callable (``jax.tree_util.Partial``, a dataclass) is used
    as it is, any other callable becomes a leafless ``Partial``.  Passed to a jitted function
    as an ordinary argument, calls with equal structures (the same function, array leaves of
    the same shapes) share one compilation; the leaves are traced, not baked in."""
    if not callable(value_fn):
        raise ValueError(f"value_fn: expected a callable value_fn(params, key), got {value_fn!r}")
    leaves, _ = jax.tree_util.tree_flatten(value_fn)
    if len(leaves) == 1 and leaves[0] is value_fn:  # not a pytree: a plain function
        return jax.tree_util.Partial(value_fn)
    return value_fn


def _check_rate(name, value):
    return real(name, value, positive=True, allow_traced=True)


# The compiled training loops live at module level, keyed (by jit) on the static sizes and the
# tree structure of ``value_fn``: a repeated call with the same function, shapes and sizes runs
# the compiled scan again instead of tracing and compiling it anew.  Step sizes and σ are
# traced, so a sweep over them compiles once.
@partial(jax.jit, static_argnames=("num_iterations",))
def _ascent_scan(value_fn, key, params0, learning_rate, num_iterations):
    opt = optax.adam(learning_rate)
    vg = jax.value_and_grad(lambda p, k: -value_fn(p, k))

    def body(carry, k):
        params, state = carry
        loss, g = vg(params, k)
        updates, state = opt.update(g, state, params)
        return (optax.apply_updates(params, updates), state), (-loss, params)

    keys = jax.random.split(key, num_iterations)
    (params, _), (values, params_t) = lax.scan(body, (params0, opt.init(params0)), keys)
    return params, values, params_t


def gradient_ascent(
    key,
    value_fn: Callable,
    params0,
    *,
    num_iterations: int,
    learning_rate=0.05,
) -> TrainResult:
    """Maximise ``value_fn(params, key)`` with Adam on its gradient (a fresh key each iteration;
    a deterministic ``value_fn``, such as the continuum return, ignores it).

    Budget: one value-and-gradient evaluation per iteration (``num_gradients =
    num_iterations``); ``value_t`` is the value that comes with each gradient.  On agent
    simulations the gradient is the pathwise (reparameterised) derivative of the estimate with
    its noise held fixed.  ``learning_rate`` may be traced (e.g. ``vmap`` over a grid of
    them).  ``value_fn`` may be a pytree callable (``jax.tree_util.Partial``, a registered
    dataclass): its array leaves are then arguments of the compiled loop, so another callable
    of the same tree structure and leaf shapes reuses it; a plain function is its own key.

    Example:
      >>> res = gradient_ascent(jax.random.key(0), lambda w, k: -jnp.sum((w - 1.0) ** 2),
      ...                       jnp.zeros(2), num_iterations=200, learning_rate=0.1)
      >>> bool(jnp.allclose(res.params, 1.0, atol=1e-2))
      True
    """
    num_iterations = integer("num_iterations", num_iterations, minimum=1)
    learning_rate = _check_rate("learning_rate", learning_rate)
    params0 = jnp.asarray(params0, dtype=float)
    params, values, params_t = _ascent_scan(
        _as_pytree_fn(value_fn), key, params0, jnp.asarray(learning_rate, params0.dtype),
        num_iterations,
    )  # fmt: skip
    return TrainResult(params, values, params_t, 0, num_iterations)


def _centred_ranks(x):
    ranks = jnp.argsort(jnp.argsort(x)).astype(x.dtype)
    return ranks / (x.shape[0] - 1) - 0.5


@partial(jax.jit, static_argnames=("num_iterations", "population", "monitor"))
def _openes_scan(value_fn, key, params0, sigma, learning_rate, num_iterations, population,
                 monitor):  # fmt: skip
    opt = optax.adam(learning_rate)
    half = population // 2

    def body(carry, k):
        params, state = carry
        ke, kv = jax.random.split(k)
        eps = jax.random.normal(ke, (half, params.shape[0]), params.dtype)
        eps = jnp.concatenate([eps, -eps])
        scores = jax.vmap(lambda e: value_fn(params + sigma * e, kv))(eps)
        g = _centred_ranks(scores) @ eps / (population * sigma)
        updates, state = opt.update(-g, state, params)
        value = value_fn(params, kv) if monitor else jnp.full((), jnp.nan, params.dtype)
        return (optax.apply_updates(params, updates), state), (value, params)

    keys = jax.random.split(key, num_iterations)
    (params, _), (values, params_t) = lax.scan(body, (params0, opt.init(params0)), keys)
    return params, values, params_t


def openes(
    key,
    value_fn: Callable,
    params0,
    *,
    num_iterations: int,
    population: int = 16,
    sigma=0.1,
    learning_rate=0.05,
    monitor: bool = True,
) -> TrainResult:
    """OpenAI-style evolution strategy (Salimans et al. 2017), gradient-free.

    Each iteration draws ``population/2`` antithetic pairs ``θ ± σε``, scores them with one
    common key (common random numbers for noisy estimates), replaces scores by centred ranks
    and steps Adam along ``ĝ = Σ_i rank_i ε_i / (population σ)``.

    Budget: ``population`` evaluations of ``value_fn`` per iteration, plus one at the centre
    ``θ`` for ``value_t`` when ``monitor`` (``monitor=False``: ``value_t`` is NaN and the
    centre is never evaluated), so ``num_values = num_iterations · (population + monitor)``.
    ``sigma`` and ``learning_rate`` may be traced.
    """
    population = integer("population", population, minimum=2)
    if population % 2:
        raise ValueError(f"population: expected an even int ≥ 2, got {population}")
    num_iterations = integer("num_iterations", num_iterations, minimum=1)
    sigma = _check_rate("sigma", sigma)
    learning_rate = _check_rate("learning_rate", learning_rate)
    monitor = bool(monitor)
    params0 = jnp.asarray(params0, dtype=float)
    params, values, params_t = _openes_scan(
        _as_pytree_fn(value_fn), key, params0, jnp.asarray(sigma, params0.dtype),
        jnp.asarray(learning_rate, params0.dtype), num_iterations, population, monitor,
    )  # fmt: skip
    num_values = num_iterations * (population + int(monitor))
    return TrainResult(params, values, params_t, num_values, 0)
