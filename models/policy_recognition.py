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


HYPER = "hyper"


def _hyper(name: str, value):
    """A fixed hyperparameter, or a latent one if ``value`` is a (positive) Distribution."""
    if isinstance(value, dist.Distribution):
        return numpyro.sample(name, value, infer={HYPER: name})
    return value


def _check_hyper(name: str, value) -> bool:
    if isinstance(value, dist.Distribution):
        if value.batch_shape != () or value.event_shape != ():
            raise ValueError(f"{name}: expected a scalar prior distribution, got {value}")
        if value.support is not dist.constraints.positive:
            raise ValueError(
                f"{name}: expected a prior on (0, inf) such as dist.Gamma(1, 1), got support "
                f"{value.support}"
            )
        return True
    return False


def _check_inputs(demos, mdp, alpha) -> None:
    if not isinstance(demos, Trajectories):
        raise ValueError(f"demos: expected a Trajectories object, got {type(demos).__name__}")
    if not isinstance(mdp, MDP):
        raise ValueError(
            f"mdp: expected a finite MDP (behaviorzoo.datasets.MDP), got {type(mdp).__name__}"
        )
    demos.validate_for(mdp)
    if _check_hyper("alpha", alpha):
        return
    a = jnp.asarray(alpha)
    if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != mdp.num_actions):
        raise ValueError(f"alpha: expected a scalar or [{mdp.num_actions}], got shape {a.shape}")
    if _is_concrete(a) and bool(jnp.any(a <= 0)):
        raise ValueError(f"alpha: expected a Dirichlet concentration > 0, got {alpha}")


def _action_sites(
    policy_rows, steps: Steps, parent: str, customer, partition: str | None = None
) -> jnp.ndarray:
    """The latent and observed action sites of a Dirichlet-categorical policy; returns a_t.

    ``customer [N]`` names the customer (a state, or a data point) of every step; with a
    ``partition`` site, the step's policy row is that customer's table, otherwise the
    customer's own row.
    """
    probs = policy_rows
    infer = {
        "collapsed": COLLAPSED_DIRICHLET_CATEGORICAL,
        "parent": parent,
        "customer": jnp.asarray(customer, jnp.int32),
    }
    if partition is not None:
        infer["partition"] = partition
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
    if isinstance(alpha, dist.Distribution):
        raise ValueError("alpha: the static model takes a fixed concentration (a number > 0)")
    _check_inputs(demos, mdp, alpha)
    S, A = mdp.num_states, mdp.num_actions
    steps = demo_steps(demos)
    concentration = jnp.broadcast_to(jnp.asarray(alpha, mdp.initial.dtype), (S, A))
    with numpyro.plate("states", S):
        policy = numpyro.sample("policy", dist.Dirichlet(concentration))
    with numpyro.plate("steps", steps.state.shape[0]):
        action = _action_sites(policy[steps.state], steps, "policy", steps.state)
        numpyro.sample(
            "next_state",
            TransitionDistribution(mdp, steps.state, action).mask(steps.has_next),
            obs=steps.next_state,
        )


def _finite_policy_model(demos, mdp, alpha, prior, site: str, labels_fn):
    """Shared story of the finite-state partition models.

    ``c ~ prior`` (labels, or ddCRP links turned into labels by ``labels_fn``); a Dirichlet
    policy per table; every state's actions follow its table's policy.
    """
    A = mdp.num_actions
    steps = demo_steps(demos)
    alpha = _hyper("alpha", alpha)
    value = numpyro.sample(site, prior)
    labels = labels_fn(value)
    concentration = jnp.broadcast_to(jnp.asarray(alpha, mdp.initial.dtype), (prior.num_slots, A))
    with numpyro.plate("tables", prior.num_slots):
        policy = numpyro.sample("policy", dist.Dirichlet(concentration))
    with numpyro.plate("steps", steps.state.shape[0]):
        rows = policy[labels[steps.state]]
        action = _action_sites(rows, steps, "policy", steps.state, partition=site)
        numpyro.sample(
            "next_state",
            TransitionDistribution(mdp, steps.state, action).mask(steps.has_next),
            obs=steps.next_state,
        )


def clustering_model(
    demos: Trajectories,
    *,
    mdp: MDP,
    num_clusters: int,
    alpha=1.0,
    concentration: float = 1.0,
    partition_prior=None,
):
    """Policy recognition by clustering states (thesis ch. 4.2).

    ``z ~ partition_prior`` over the states (default: a finite mixture with weights
    ``Dir(γ/K)``, ``γ = concentration``, integrated out); ``θ_k ~ Dir(α)`` per cluster;
    ``a_t ~ Cat(θ_{z(s_t)})``.  The learned partition is the state representation.

    Args:
      num_clusters: ``K >= 1``.
      partition_prior: a ``priors.FiniteDirichletPartition`` or ``priors.PottsPartition``
        over the ``S`` states with ``K`` clusters (e.g. Potts on the grid graph,
        ``priors.PottsPartition(K, J, priors.grid_neighbours(mdp.coords))``).
    """
    from behaviorzoo.datasets.environments import GaussianMotion

    from . import priors

    if isinstance(mdp, GaussianMotion):
        if partition_prior is not None:
            raise ValueError(
                "partition_prior: only the default prior is supported on a continuous space"
            )
        _continuous_partition_model(
            demos,
            mdp,
            alpha,
            lambda M: priors.FiniteDirichletPartition(M, num_clusters, concentration),
            "partition",
            lambda z: z,
        )
        return
    _check_inputs(demos, mdp, alpha)
    if partition_prior is None:
        partition_prior = priors.FiniteDirichletPartition(
            mdp.num_states, num_clusters, concentration
        )
    if not isinstance(partition_prior, priors.FiniteDirichletPartition | priors.PottsPartition):
        raise ValueError(
            "partition_prior: expected priors.FiniteDirichletPartition or priors.PottsPartition, "
            f"got {type(partition_prior).__name__}"
        )
    if partition_prior.num_customers != mdp.num_states or partition_prior.num_slots != num_clusters:
        raise ValueError(
            f"partition_prior: expected {mdp.num_states} customers and {num_clusters} clusters, "
            f"got {partition_prior.num_customers} and {partition_prior.num_slots}"
        )
    _finite_policy_model(demos, mdp, alpha, partition_prior, "partition", lambda z: z)


def dpmm_model(demos: Trajectories, *, mdp: MDP, alpha=1.0, concentration: float = 1.0):
    """Dirichlet-process mixture of local policies (thesis ch. 5.1).

    ``z ~ CRP(η)`` over the states (``η = concentration``), ``θ_k ~ Dir(α)`` per table: it
    learns how many local policies there are, but the CRP is exchangeable, so at unvisited
    states the prediction is the same global mixture everywhere.
    """
    from behaviorzoo.datasets.environments import GaussianMotion

    from . import priors

    if isinstance(mdp, GaussianMotion):
        _continuous_partition_model(
            demos,
            mdp,
            alpha,
            lambda M: priors.ChineseRestaurantProcess(M, concentration),
            "partition",
            lambda z: z,
        )
        return
    _check_inputs(demos, mdp, alpha)
    prior = priors.ChineseRestaurantProcess(mdp.num_states, concentration)
    _finite_policy_model(demos, mdp, alpha, prior, "partition", lambda z: z)


def ddcrp_model(
    demos: Trajectories,
    *,
    mdp,
    alpha=1.0,
    self_weight: float = 1.0,
    decay=None,
    distances=None,
):
    """Policy recognition with the distance-dependent CRP (thesis ch. 5.2).

    Customer ``i`` links to ``j`` with probability ``∝ f(d_ij)`` (``∝ η`` to itself); tables
    are the connected components of the links; ``θ_k ~ Dir(α)`` per table.  On a finite MDP
    the customers are *all* states (visited or not: their links carry information to
    unvisited states); on a continuous space (``mdp`` a ``GaussianMotion``) they are the data
    points with an observed successor, in (trajectory, t) order.

    Args:
      alpha: Dirichlet concentration of the local policies, or a prior on it (e.g.
        ``dist.Gamma(1, 1)``): it is then sampled by a slice-sampling block.
      self_weight: ``η > 0``, or a prior on it (sampled by its own slice-sampling block).
      decay: ``priors.ExponentialDecay(scale)`` (default scale 1.5 state spacings),
        ``priors.WindowDecay(width)`` or ``priors.LogisticDecay(midpoint, width)``.
      distances: ``[M, M]`` customer distances (default: Euclidean on ``mdp.coords``, or on
        the data points for a continuous space).
    """
    from behaviorzoo.datasets.environments import GaussianMotion

    from . import priors

    decay = priors.ExponentialDecay(1.5) if decay is None else decay
    if isinstance(mdp, GaussianMotion):

        def make_prior(M, points):
            d = priors.euclidean_distances(points) if distances is None else distances
            return priors.DistanceDependentCRP(self_weight, decay, priors.check_distances(d, M))

        _continuous_partition_model(
            demos, mdp, alpha, make_prior, "links", priors.link_components, with_points=True
        )
        return
    _check_inputs(demos, mdp, alpha)
    if distances is None:
        if mdp.coords is None:
            raise ValueError("distances: the MDP has no coords; pass a [S, S] distance matrix")
        distances = priors.euclidean_distances(mdp.coords)
    distances = priors.check_distances(distances, mdp.num_states)
    _check_hyper("self_weight", self_weight)
    prior = priors.DistanceDependentCRP(_hyper("self_weight", self_weight), decay, distances)
    _finite_policy_model(demos, mdp, alpha, prior, "links", priors.link_components)


def continuous_customers(demos: Trajectories) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Flat step indices of the data points with a successor, and each step's customer."""
    import numpy as np

    N, T = demos.mask.shape
    mask = np.asarray(demos.mask)
    has_next = np.concatenate([mask[:, 1:], np.zeros((N, 1), bool)], axis=1).reshape(-1)
    points = np.flatnonzero(has_next)
    customer = np.zeros(N * T, np.int32)
    customer[points] = np.arange(len(points))
    return jnp.asarray(points, jnp.int32), jnp.asarray(customer)


def _continuous_partition_model(demos, env, alpha, make_prior, site, labels_fn, with_points=False):
    """Partition models on a continuous space: the customers are the data points."""
    if not isinstance(demos, Trajectories) or not demos.is_continuous:
        raise ValueError(
            "demos: a continuous space (GaussianMotion) needs [N, T, d] coordinate "
            "trajectories, got finite-state trajectories"
        )
    if demos.states.shape[2] != env.dim:
        raise ValueError(
            f"demos.states: expected {env.dim}-D points, got {demos.states.shape[2]}-D"
        )
    a = jnp.asarray(alpha)
    if _is_concrete(a) and bool(jnp.any(a <= 0)):
        raise ValueError(f"alpha: expected a Dirichlet concentration > 0, got {alpha}")
    N, T, d = demos.states.shape
    A = env.num_actions
    points, customer = continuous_customers(demos)
    flat = demos.states.reshape(N * T, d)
    nxt = jnp.concatenate([demos.states[:, 1:], jnp.zeros((N, 1, d), flat.dtype)], 1)
    nxt = nxt.reshape(N * T, d)
    informative = jnp.zeros(N * T, bool).at[points].set(True)
    M = int(points.shape[0])
    if M == 0:
        raise ValueError("demos: no step has a successor, so there is nothing to learn from")
    prior = make_prior(M, flat[points]) if with_points else make_prior(M)
    value = numpyro.sample(site, prior)
    labels = labels_fn(value)
    concentration = jnp.broadcast_to(jnp.asarray(alpha, flat.dtype), (prior.num_slots, A))
    with numpyro.plate("tables", prior.num_slots):
        policy = numpyro.sample("policy", dist.Dirichlet(concentration))
    steps = Steps(
        state=customer,
        next_state=jnp.zeros(N * T, jnp.int32),
        has_next=informative,
        observed=jnp.zeros(N * T, bool),
        observed_action=jnp.zeros(N * T, jnp.int32),
        latent=informative,
        trajectory=jnp.repeat(jnp.arange(N), T),
        time=jnp.tile(jnp.arange(T), N),
    )
    with numpyro.plate("steps", N * T):
        rows = policy[labels[customer]]
        action = _action_sites(rows, steps, "policy", customer, partition=site)
        numpyro.sample(
            "next_state",
            dist.Normal(env.mean(flat, action), env.noise_std).to_event(1).mask(informative),
            obs=nxt,
        )
