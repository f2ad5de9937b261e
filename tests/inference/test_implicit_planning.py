"""Implicit differentiation at the soft-Bellman fixed point (planning.soft_bellman_fixed_point):
values equal soft value iteration's; gradients agree with central finite differences (float64)
and with the unrolled loop; memory does not grow with the iteration count."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from behaviorzoo.datasets import MDP, gridworld
from behaviorzoo.inference import planning

NUM_ITER = 400  # γ^n ≈ 5e-19 at γ = 0.9: the iterate is the fixed point in float64


def _dense(rng, S=6, A=3):
    return MDP(transitions=rng.dirichlet(np.ones(S) * 0.5, size=(S, A)))


def _mdps():
    rng = np.random.default_rng(7)
    return {"dense": _dense(rng), "sparse": gridworld(3, 2, actions=4, slip=0.2)}


def _loss_fn(mdp, c, **kw):
    """A scalar that depends on V and Q nonlinearly."""

    def loss(reward, discount, temperature):
        v, q = planning.soft_bellman_fixed_point(
            mdp, reward, discount, temperature=temperature, num_iterations=NUM_ITER, **kw
        )
        return jnp.sum(c * jax.nn.log_softmax(2.0 * q, -1)) + 0.1 * jnp.sum(v**2)

    return loss


def _central_difference(f, x, eps=1e-6):
    x = np.asarray(x, np.float64)
    out = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        out[i] = (float(f(x + e)) - float(f(x - e))) / (2 * eps)
    return out


@pytest.mark.parametrize("kind", ["dense", "sparse"])
@pytest.mark.parametrize("reward_kind", ["state", "state-action"])
@pytest.mark.parametrize("adjoint", ["iterative", "direct"])
def test_implicit_gradient_matches_finite_differences(kind, reward_kind, adjoint):
    with jax.enable_x64(True):
        mdp = _mdps()[kind]
        S, A = mdp.num_states, mdp.num_actions
        rng = np.random.default_rng(3)
        shape = (S,) if reward_kind == "state" else (S, A)
        reward = rng.normal(size=shape)
        c = jnp.asarray(rng.normal(size=(S, A)))
        loss = _loss_fn(mdp, c, adjoint=adjoint)
        g_r, g_d, g_t = jax.grad(loss, argnums=(0, 1, 2))(jnp.asarray(reward), 0.85, 0.7)
        fd_r = _central_difference(lambda r: loss(jnp.asarray(r), 0.85, 0.7), reward)
        fd_d = _central_difference(lambda d: loss(jnp.asarray(reward), d[()], 0.7), 0.85)
        fd_t = _central_difference(lambda t: loss(jnp.asarray(reward), 0.85, t[()]), 0.7)
        scale = max(1.0, float(np.abs(fd_r).max()))
        np.testing.assert_allclose(np.asarray(g_r), fd_r, atol=1e-6 * scale, rtol=1e-5)
        np.testing.assert_allclose(float(g_d), fd_d, rtol=1e-5)
        np.testing.assert_allclose(float(g_t), fd_t, rtol=1e-5)


@pytest.mark.parametrize("kind", ["dense", "sparse"])
def test_implicit_gradient_matches_unrolled(kind):
    with jax.enable_x64(True):
        mdp = _mdps()[kind]
        S, A = mdp.num_states, mdp.num_actions
        rng = np.random.default_rng(4)
        reward = jnp.asarray(rng.normal(size=(S, A)))
        c = jnp.asarray(rng.normal(size=(S, A)))
        g_imp = jax.grad(_loss_fn(mdp, c), argnums=(0, 1, 2))(reward, 0.9, 1.3)
        g_unr = jax.grad(_loss_fn(mdp, c, gradient="unrolled"), argnums=(0, 1, 2))(reward, 0.9, 1.3)
        for a, b in zip(g_imp, g_unr, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-10)
        # The transition model's gradient too (the probabilities of the MDP's own layout).
        field = "probs" if mdp.is_sparse else "transitions"

        def loss_t(m, gradient):
            v, _ = planning.soft_bellman_fixed_point(
                m, reward, 0.9, num_iterations=NUM_ITER, gradient=gradient
            )
            return jnp.sum(v**2)

        t_imp = jax.grad(loss_t, allow_int=True)(mdp, "implicit")
        t_unr = jax.grad(loss_t, allow_int=True)(mdp, "unrolled")
        np.testing.assert_allclose(
            np.asarray(getattr(t_imp, field)), np.asarray(getattr(t_unr, field)), rtol=1e-9
        )


def test_default_precision_gradient_agrees_with_unrolled():
    with jax.enable_x64(False):
        mdp = gridworld(4, 3, actions=4, slip=0.1)
        rng = np.random.default_rng(5)
        reward = jnp.asarray(rng.normal(size=12), jnp.float32)
        c = jnp.asarray(rng.normal(size=(12, 4)), jnp.float32)

        def loss(r, gradient):
            _, q = planning.soft_bellman_fixed_point(mdp, r, 0.9, gradient=gradient)
            return jnp.sum(c * jax.nn.log_softmax(q, -1))

        g_imp = jax.grad(loss)(reward, "implicit")
        g_unr = jax.grad(loss)(reward, "unrolled")
        assert g_imp.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(g_imp), np.asarray(g_unr), rtol=2e-3, atol=2e-4)


def test_values_equal_soft_value_iteration_and_batch_with_vmap():
    mdp = _mdps()["sparse"]
    rng = np.random.default_rng(6)
    rewards = jnp.asarray(rng.normal(size=(5, mdp.num_states)))
    v, q = jax.vmap(lambda r: planning.soft_bellman_fixed_point(mdp, r, 0.8, temperature=0.5))(
        rewards
    )
    for i in range(5):
        v_ref, q_ref = planning.soft_value_iteration(mdp, rewards[i], 0.8, temperature=0.5)
        np.testing.assert_allclose(np.asarray(v[i]), np.asarray(v_ref), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(q[i]), np.asarray(q_ref), rtol=1e-12)
    # Per-reward gradients under vmap equal one-at-a-time gradients.
    grads = jax.vmap(jax.grad(lambda r: planning.soft_bellman_fixed_point(mdp, r, 0.8)[0].sum()))(
        rewards
    )
    one = jax.grad(lambda r: planning.soft_bellman_fixed_point(mdp, r, 0.8)[0].sum())(rewards[2])
    np.testing.assert_allclose(np.asarray(grads[2]), np.asarray(one), rtol=1e-10)
    # The fixed point's gradient of Σ_s V(s) w.r.t. a state reward is the discounted occupancy
    # of the soft policy from a uniform start, scaled by S: every entry positive and
    # summing to S / (1 - γ).
    np.testing.assert_allclose(float(one.sum()), mdp.num_states / (1 - 0.8), rtol=1e-6)


def _temp_bytes(fn, *args):
    compiled = jax.jit(fn).lower(*args).compile()
    analysis = compiled.memory_analysis()
    if analysis is None:
        pytest.skip("this backend reports no memory analysis")
    return analysis.temp_size_in_bytes


def test_implicit_gradient_memory_does_not_grow_with_iterations():
    rng = np.random.default_rng(8)
    mdp = _dense(rng, S=40, A=4)
    reward = jnp.asarray(rng.normal(size=40))

    def grad_fn(n, gradient):
        def loss(r):
            return planning.soft_bellman_fixed_point(
                mdp, r, 0.99, num_iterations=n, gradient=gradient
            )[0].sum()

        return jax.grad(loss)

    implicit = [_temp_bytes(grad_fn(n, "implicit"), reward) for n in (50, 800)]
    unrolled = [_temp_bytes(grad_fn(n, "unrolled"), reward) for n in (50, 800)]
    assert implicit[1] == implicit[0]
    # The unrolled reverse pass stores every iterate (at least [n, S] values).
    assert unrolled[1] - unrolled[0] >= (800 - 50) * 40 * 8


def test_bad_arguments_name_themselves():
    mdp = _mdps()["dense"]
    r = jnp.zeros(mdp.num_states)
    with pytest.raises(ValueError, match="gradient"):
        planning.soft_bellman_fixed_point(mdp, r, gradient="adjoint")
    with pytest.raises(ValueError, match="adjoint"):
        planning.soft_bellman_fixed_point(mdp, r, adjoint="cg")
    with pytest.raises(ValueError, match="temperature"):
        planning.soft_bellman_fixed_point(mdp, r, temperature=0.0)
    with pytest.raises(ValueError, match="discount"):
        planning.soft_bellman_fixed_point(mdp, r, 1.0)
    with pytest.raises(ValueError, match="num_iterations"):
        planning.soft_bellman_fixed_point(mdp, r, num_iterations=0)
    with pytest.raises(ValueError, match="reward"):
        planning.soft_bellman_fixed_point(mdp, jnp.zeros(mdp.num_states + 1))
