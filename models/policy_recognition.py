"""Part I -- policy recognition (subintentional modeling), Šošić et al., TPAMI 2018.

The expert follows a stochastic policy ``π(a|s)``; we observe its state trajectories and,
possibly, some of its actions.  One trajectory has the joint

    p(s, a | π) = p(s_1) Π_t π(a_t | s_t) T(s_{t+1} | s_t, a_t),

and the start state is conditioned on (not modelled).  The actions are summed out of the
likelihood: the observed site ``"trajectories"`` (batch ``[N]``, one term per trajectory)
scores each trajectory's successors given the policy rows of its steps,
``Π_t Σ_a π(a|s_t) T(s_{t+1}|s_t, a)`` where an action is latent and ``π(a_t|s_t)
T(s_{t+1}|s_t, a_t)`` where it is observed (:class:`~.distributions.PolicyTrajectories`).  The
site carries ``infer={"collapsed": "dirichlet-categorical", "parent": ..., "customer": ...}``:
the model's statement that every step's action distribution is a Dirichlet-distributed row of
the ``parent`` site, so that inference may integrate those rows out (augmenting the latent
actions; the kernel reads this from the trace; nothing here says how to sample).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from behaviorzoo.datasets.checks import is_concrete
from behaviorzoo.datasets.core import (
    MDP,
    MISSING_ACTION,
    Trajectories,
    UninformativeDataWarning,
)

from . import priors
from .distributions import (
    InferArray,
    PolicyTrajectories,
    finite_move_log_prob,
    gaussian_move_log_prob,
)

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


def _check_alpha(alpha) -> bool:
    return priors.check_parameter_prior("alpha", alpha)


def _check_concentration(alpha, num_actions: int | None = None) -> None:
    """``alpha``: a prior on it, or finite values > 0 (a scalar, or ``[A]`` if sized)."""
    if _check_alpha(alpha) or not is_concrete(alpha):
        return
    try:
        a = np.asarray(alpha, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"alpha: expected a Dirichlet concentration (a number > 0, an array of them, or a "
            f"prior distribution), got {alpha!r}"
        ) from None
    if num_actions is not None and (a.ndim > 1 or (a.ndim == 1 and a.shape[0] != num_actions)):
        raise ValueError(f"alpha: expected a scalar or [{num_actions}], got shape {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"alpha: expected a finite Dirichlet concentration > 0, got {alpha!r}")


def _check_inputs(demos, mdp, alpha) -> None:
    if not isinstance(demos, Trajectories):
        raise ValueError(f"demos: expected a Trajectories object, got {type(demos).__name__}")
    if not isinstance(mdp, MDP):
        raise ValueError(
            f"mdp: expected a finite MDP (behaviorzoo.datasets.MDP), got {type(mdp).__name__}"
        )
    demos.validate_for(mdp)
    # These models score every move s -> s': an impossible one is an error, not -inf.
    demos.check_transitions(mdp)
    _warn_if_uninformative(demos)
    _check_concentration(alpha, mdp.num_actions)


def _warn_if_uninformative(demos: Trajectories) -> None:
    """The local policies are learned from moves and observed actions; with neither, the
    posterior is the prior."""
    if not is_concrete(demos.states):
        return
    mask = np.asarray(demos.mask)
    moves = int((mask[:, :-1] & mask[:, 1:]).sum())
    observed = 0 if demos.actions is None else int((np.asarray(demos.actions)[mask] >= 0).sum())
    if moves == 0 and observed == 0:
        warnings.warn(
            "demos: no trajectory has a second step and no action is observed, so the data "
            "carry no information about the policy: the posterior is the prior",
            UninformativeDataWarning,
            stacklevel=4,
        )


def _trajectory_site(
    policy_rows,
    steps: Steps,
    move_log_prob,
    successors,
    parent: str,
    customer,
    partition: str | None = None,
    support=None,
) -> None:
    """The observed ``"trajectories"`` site: each trajectory's successors given the steps'
    policy rows, with the latent actions summed out (:class:`PolicyTrajectories`).

    ``customer [N·T]`` names the customer (a state, or a data point) of every step; with a
    ``partition`` site, the step's policy row is that customer's table, otherwise the
    customer's own row.  ``successors`` is the ``[N, T, ...]`` grid of ``s_{t+1}``.
    """
    infer = {
        "collapsed": COLLAPSED_DIRICHLET_CATEGORICAL,
        "parent": parent,
        "customer": InferArray(jnp.asarray(customer, jnp.int32)),
        "event_dims": ["time"] if successors.ndim == 2 else ["time", "coord"],
    }
    if partition is not None:
        infer["partition"] = partition
    with numpyro.plate("trajectory", successors.shape[0]):
        numpyro.sample(
            "trajectories",
            PolicyTrajectories(
                policy_rows,
                move_log_prob,
                observed=steps.observed,
                observed_action=steps.observed_action,
                latent=steps.latent,
                has_next=steps.has_next,
                trajectory=steps.trajectory,
                time=steps.time,
                grid_shape=successors.shape,
                support=support,
            ),
            obs=successors,
            infer=infer,
        )


def _link_valued(prior) -> bool:
    return bool(getattr(prior, "link_valued", False))


def partition_model(demos: Trajectories, *, mdp, prior, alpha=1.0):
    """Policy recognition with any partition prior over the customers (thesis ch. 4-5).

    ``c ~ prior`` (cluster labels, CRP tables or ddCRP links); a Dirichlet policy
    ``θ_k ~ Dir(α)`` per table; ``a_t ~ Cat(θ_{z(s_t)})``; ``s_{t+1} ~ T(· | s_t, a_t)``.  The
    learned partition is the state representation.  On a finite MDP the customers are the
    ``S`` states (visited or not); on a continuous space (``mdp`` a ``GaussianMotion``) they
    are the data points with an observed successor, in (trajectory, t) order.

    Args:
      demos: :class:`~behaviorzoo.datasets.Trajectories`; actions may be absent (latent),
        observed, or partly missing (``MISSING_ACTION``).
      mdp: the known transition model (finite :class:`MDP` or ``GaussianMotion``).
      prior: any partition prior over the customers: ``priors.FiniteDirichletPartition``,
        ``PottsPartition``, ``ChineseRestaurantProcess``, ``PitmanYorProcess``,
        ``DistanceDependentCRP``, ``SingletonPartition`` or your own (a subclass of
        ``behaviorzoo.models.PartitionPrior``).  Its scalar parameters may be distributions
        (sampled by slice steps).  Or a factory ``prior(num_customers, points)`` returning one,
        with ``points [M, d]`` the customers' coordinates (``mdp.coords`` on a finite MDP, or
        None; the data points on a continuous space) -- the call the subgoal models make.
      alpha: Dirichlet concentration ``α > 0`` (scalar or ``[A]``), or a prior on it.

    Example:
      >>> from behaviorzoo.datasets import gridworld, Trajectories
      >>> from behaviorzoo.models import priors
      >>> mdp = gridworld(2, 2)
      >>> demos = Trajectories(states=[[0, 1, 3]])
      >>> prior = priors.PitmanYorProcess(mdp.num_states, concentration=1.0, discount=0.3)
      >>> # idata = fit(partition_model, demos, mdp=mdp, prior=prior)
    """
    if _is_continuous(mdp):
        _continuous_partition_model(demos, mdp, alpha, prior)
        return
    _check_inputs(demos, mdp, alpha)
    prior = priors.resolve_prior(prior, mdp.num_states, mdp.coords, "states")
    _finite_policy_model(demos, mdp, alpha, prior)


def static_model(demos: Trajectories, *, mdp: MDP, alpha=1.0):
    """The static model (thesis ch. 4.1): an independent Dirichlet policy at every state.

    ``θ_s ~ Dir(α 1_A)`` for each state ``s``; ``a_t ~ Cat(θ_{s_t})``;
    ``s_{t+1} ~ T(· | s_t, a_t)`` -- :func:`partition_model` with every state at its own
    table (``priors.SingletonPartition``).  At unvisited states the posterior predictive stays
    uniform: the static model does not generalise across states.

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
    _finite_policy_model(demos, mdp, alpha, priors.SingletonPartition(mdp.num_states))


def _finite_policy_model(demos, mdp, alpha, prior):
    """The story on a finite MDP: partition of the states, a Dirichlet policy per table."""
    A = mdp.num_actions
    steps = demo_steps(demos)
    site = "links" if _link_valued(prior) else "partition"
    alpha = priors.sample_parameter("alpha", alpha, site="policy")
    prior = priors.sample_parameters(site, prior)
    labels = prior.table_labels(numpyro.sample(site, prior))
    concentration = jnp.broadcast_to(jnp.asarray(alpha, mdp.initial.dtype), (prior.num_slots, A))
    with numpyro.plate("tables", prior.num_slots):
        policy = numpyro.sample("policy", dist.Dirichlet(concentration))
    N, T = demos.states.shape[:2]
    _trajectory_site(
        policy[labels[steps.state]],
        steps,
        finite_move_log_prob(mdp, steps.state),
        steps.next_state.reshape(N, T),
        "policy",
        steps.state,
        partition=site,
        support=dist.constraints.integer_interval(0, mdp.num_states - 1),
    )


def clustering_model(
    demos: Trajectories,
    *,
    mdp: MDP,
    num_clusters: int,
    alpha=1.0,
    concentration=None,
    partition_prior=None,
):
    """Policy recognition by clustering states (thesis ch. 4.2).

    :func:`partition_model` with ``priors.FiniteDirichletPartition(S, num_clusters,
    concentration)`` (weights ``Dir(γ/K)`` integrated out; ``concentration`` γ, default 1.0,
    or a prior on it), or ``partition_prior`` (e.g. a ``priors.PottsPartition`` on the grid
    graph) over the ``S`` states with ``K`` clusters, which replaces the finite Dirichlet
    prior (so ``concentration`` is not given with it).

    Args:
      num_clusters: ``K``, the number of clusters (local policies); required.
      alpha: Dirichlet concentration of the local policies, or a prior on it.
      concentration: ``γ > 0`` of the cluster weights ``Dir(γ/K)`` (default 1.0), or a prior
        on it.
      partition_prior: a cluster-label prior over the states with ``K`` clusters (e.g.
        ``priors.PottsPartition``) instead of the finite Dirichlet one.
    """
    priors.check_no_prior_options(
        partition_prior, name="partition_prior", concentration=concentration
    )
    concentration = 1.0 if concentration is None else concentration
    if _is_continuous(mdp):
        if partition_prior is not None:
            raise ValueError(
                "partition_prior: only the default prior is supported on a continuous space"
            )
        return partition_model(
            demos,
            mdp=mdp,
            alpha=alpha,
            prior=lambda M, _: priors.FiniteDirichletPartition(M, num_clusters, concentration),
        )
    if partition_prior is None:
        partition_prior = priors.FiniteDirichletPartition(
            mdp.num_states, num_clusters, concentration
        )
    if (
        not priors.is_partition_prior(partition_prior)
        or partition_prior.sampler_sweep() != priors.SWEEP_LABELS
    ):
        raise ValueError(
            "partition_prior: expected a cluster-label prior such as priors.PottsPartition, got "
            f"{type(partition_prior).__name__} (use partition_model for any prior)"
        )
    if partition_prior.num_customers != mdp.num_states or partition_prior.num_slots != num_clusters:
        raise ValueError(
            f"partition_prior: expected {mdp.num_states} customers and {num_clusters} clusters, "
            f"got {partition_prior.num_customers} and {partition_prior.num_slots}"
        )
    return partition_model(demos, mdp=mdp, alpha=alpha, prior=partition_prior)


def dpmm_model(demos: Trajectories, *, mdp: MDP, alpha=1.0, concentration=1.0):
    """Dirichlet-process mixture of local policies (thesis ch. 5.1).

    :func:`partition_model` with ``priors.ChineseRestaurantProcess(S, concentration)``: it
    learns how many local policies there are, but the CRP is exchangeable, so at unvisited
    states the prediction is the same global mixture everywhere.

    Args:
      alpha: Dirichlet concentration of the local policies, or a prior on it.
      concentration: the CRP's concentration ``> 0`` (new tables are opened in proportion to
        it), or a prior on it.
    """
    if _is_continuous(mdp):
        prior = lambda M, _: priors.ChineseRestaurantProcess(M, concentration)  # noqa: E731
    else:
        prior = priors.ChineseRestaurantProcess(_num_states(mdp), concentration)
    return partition_model(demos, mdp=mdp, alpha=alpha, prior=prior)


def _is_continuous(mdp) -> bool:
    from behaviorzoo.datasets.environments import GaussianMotion

    return isinstance(mdp, GaussianMotion)


def _num_states(mdp) -> int:
    if not isinstance(mdp, MDP):
        raise ValueError(
            f"mdp: expected a finite MDP (behaviorzoo.datasets.MDP), got {type(mdp).__name__}"
        )
    return mdp.num_states


def ddcrp_model(
    demos: Trajectories,
    *,
    mdp,
    alpha=1.0,
    self_weight=1.0,
    decay=None,
    distances=None,
    relative_self_weight: bool = False,
):
    """Policy recognition with the distance-dependent CRP (thesis ch. 5.2).

    :func:`partition_model` with ``priors.DistanceDependentCRP(self_weight, decay,
    distances)``: customer ``i`` links to ``j`` with probability ``∝ f(d_ij)`` (``∝ η`` to
    itself); tables are the connected components of the links.

    Args:
      alpha: Dirichlet concentration of the local policies, or a prior on it.
      self_weight: ``η > 0``, or a prior on it (e.g. ``dist.Gamma(1, 1)``).
      decay: ``priors.ExponentialDecay(scale)`` (default scale 1.5 state spacings),
        ``priors.WindowDecay(width)``, ``priors.LogisticDecay(midpoint, width)`` or
        ``priors.NearestNeighbourDecay(k)``; a decay's scale may be a prior too.
      distances: ``[M, M]`` customer distances (default: Euclidean on ``mdp.coords``, or on
        the data points for a continuous space).
      relative_self_weight: ``η`` relative to each customer's largest link weight (see
        :class:`~behaviorzoo.models.priors.DistanceDependentCRP`).
    """
    decay = priors.ExponentialDecay(1.5) if decay is None else decay
    rel = {"relative_self_weight": relative_self_weight}
    if _is_continuous(mdp):

        def make_prior(M, points):
            d = priors.euclidean_distances(points) if distances is None else distances
            d = priors.check_distances(d, M)
            return priors.DistanceDependentCRP(self_weight, decay, d, **rel)

        return partition_model(demos, mdp=mdp, alpha=alpha, prior=make_prior)
    S = _num_states(mdp)
    if distances is None:
        if mdp.coords is None:
            raise ValueError("distances: the MDP has no coords; pass a [S, S] distance matrix")
        distances = priors.euclidean_distances(mdp.coords)
    distances = priors.check_distances(distances, S)
    prior = priors.DistanceDependentCRP(self_weight, decay, distances, **rel)
    return partition_model(demos, mdp=mdp, alpha=alpha, prior=prior)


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


def _continuous_partition_model(demos, env, alpha, prior):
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
    _check_concentration(alpha, env.num_actions)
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
    prior = priors.resolve_prior(prior, M, flat[points], "data points with a successor")
    site = "links" if _link_valued(prior) else "partition"
    alpha = priors.sample_parameter("alpha", alpha, site="policy")
    prior = priors.sample_parameters(site, prior)
    labels = prior.table_labels(numpyro.sample(site, prior))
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
    _trajectory_site(
        policy[labels[customer]],
        steps,
        gaussian_move_log_prob(env, flat),
        nxt.reshape(N, T, d),
        "policy",
        customer,
        partition=site,
    )
