"""Part I -- policy recognition (subintentional modeling), Šošić et al., TPAMI 2018.

The expert follows a stochastic policy ``π(a|s)``; we observe its state trajectories and,
possibly, some of its actions.  One trajectory has the joint

    p(s, a | π) = p(s_1) Π_t π(a_t | s_t) T(s_{t+1} | s_t, a_t),

and the start state is conditioned on (not modelled).  Each step is one entry of a
``"steps"`` plate over the flattened ``(trajectory, t)`` grid; padding steps are masked out.

Latent actions sit at the site ``"actions"``; observed ones at ``"observed_actions"``.  Both
carry ``infer={"collapsed": "dirichlet-categorical", "parent": ..., "parent_index": ...}``:
the model's statement that the action's distribution is a Dirichlet-distributed row of the
``parent`` site, so that inference may integrate that row out (the kernel reads this from
the trace; nothing here says how to sample).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from behaviorzoo.datasets.core import MDP, MISSING_ACTION, Trajectories, _is_concrete

from .distributions import TransitionDistribution

COLLAPSED_DIRICHLET_CATEGORICAL = "dirichlet-categorical"


class Steps(NamedTuple):
    """The flattened ``(trajectory, t)`` steps of a dataset, ``[N * T]`` each."""

    state: jnp.ndarray  # s_t
    next_state: jnp.ndarray  # s_{t+1} (0 where there is none)
    has_next: jnp.ndarray  # a successor was observed
    observed: jnp.ndarray  # the action a_t was observed
    observed_action: jnp.ndarray  # a_t where observed, else 0
    latent: jnp.ndarray  # a_t is latent and informative (a successor exists)
    trajectory: jnp.ndarray
    time: jnp.ndarray


def demo_steps(demos: Trajectories) -> Steps:
    """Flatten finite-state demonstrations into :class:`Steps`.

    A latent action at the last step of a trajectory has no successor, hence no likelihood;
    integrating it out leaves the posterior of the policy unchanged, so it is not a site.
    """
    N, T = demos.states.shape[:2]
    mask = demos.mask
    has_next = jnp.concatenate([mask[:, 1:], jnp.zeros((N, 1), bool)], axis=1)
    next_state = jnp.concatenate([demos.states[:, 1:], jnp.zeros((N, 1), jnp.int32)], axis=1)
    if demos.actions is None:
        observed = jnp.zeros((N, T), bool)
        obs_action = jnp.zeros((N, T), jnp.int32)
    else:
        observed = mask & (demos.actions != MISSING_ACTION)
        obs_action = jnp.where(observed, demos.actions, 0)
    latent = mask & ~observed & has_next
    traj, time = jnp.meshgrid(jnp.arange(N), jnp.arange(T), indexing="ij")
    return Steps(
        *(
            x.reshape(-1)
            for x in (
                demos.states,
                jnp.where(has_next, next_state, 0),
                has_next,
                observed,
                obs_action,
                latent,
                traj,
                time,
            )
        )
    )


def _check_inputs(demos, mdp, alpha) -> None:
    if not isinstance(demos, Trajectories):
        raise ValueError(f"demos: expected a Trajectories object, got {type(demos).__name__}")
    if not isinstance(mdp, MDP):
        raise ValueError(
            f"mdp: expected a finite MDP (behaviorzoo.datasets.MDP), got {type(mdp).__name__}"
        )
    demos.validate_for(mdp)
    a = jnp.asarray(alpha)
    if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != mdp.num_actions):
        raise ValueError(f"alpha: expected a scalar or [{mdp.num_actions}], got shape {a.shape}")
    if _is_concrete(a) and bool(jnp.any(a <= 0)):
        raise ValueError(f"alpha: expected a Dirichlet concentration > 0, got {alpha}")


def _action_sites(policy_rows, steps: Steps, parent: str) -> jnp.ndarray:
    """The latent and observed action sites of a Dirichlet-categorical policy; returns a_t."""
    probs = policy_rows
    infer = {
        "collapsed": COLLAPSED_DIRICHLET_CATEGORICAL,
        "parent": parent,
        "parent_index": steps.state,
    }
    latent = numpyro.sample(
        "actions", dist.Categorical(probs=probs).mask(steps.latent), infer=dict(infer)
    )
    numpyro.sample(
        "observed_actions",
        dist.Categorical(probs=probs).mask(steps.observed),
        obs=steps.observed_action,
        infer=dict(infer),
    )
    return jnp.where(steps.observed, steps.observed_action, latent)


def static_model(demos: Trajectories, *, mdp: MDP, alpha=1.0):
    """The static model (thesis ch. 4.1): an independent Dirichlet policy at every state.

    ``θ_s ~ Dir(α 1_A)`` for each state ``s``; ``a_t ~ Cat(θ_{s_t})``;
    ``s_{t+1} ~ T(· | s_t, a_t)``.  At unvisited states the posterior predictive stays
    uniform: the static model does not generalise across states.

    Args:
      demos: finite-state :class:`~behaviorzoo.datasets.Trajectories`; actions may be absent
        (latent), observed, or partly missing (``MISSING_ACTION``).
      mdp: the known transition model.
      alpha: Dirichlet concentration ``α > 0`` (scalar, or ``[A]``).

    Example:
      >>> import jax
      >>> from numpyro import handlers
      >>> from behaviorzoo.datasets import gridworld, Trajectories
      >>> mdp = gridworld(2, 2)
      >>> demos = Trajectories(states=[[0, 1, 3]])
      >>> tr = handlers.trace(handlers.seed(static_model, 0)).get_trace(demos, mdp=mdp)
      >>> tr["policy"]["value"].shape
      (4, 4)
    """
    _check_inputs(demos, mdp, alpha)
    S, A = mdp.num_states, mdp.num_actions
    steps = demo_steps(demos)
    concentration = jnp.broadcast_to(jnp.asarray(alpha, mdp.initial.dtype), (S, A))
    with numpyro.plate("states", S):
        policy = numpyro.sample("policy", dist.Dirichlet(concentration))
    with numpyro.plate("steps", steps.state.shape[0]):
        action = _action_sites(policy[steps.state], steps, parent="policy")
        numpyro.sample(
            "next_state",
            TransitionDistribution(mdp, steps.state, action).mask(steps.has_next),
            obs=steps.next_state,
        )
