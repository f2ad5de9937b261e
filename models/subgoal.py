"""Part II -- subgoal inverse reinforcement learning (intentional modeling).

Šošić, Rueckert, Peters, Zoubir, Koeppl, JMLR 2018; Michini & How, ECML 2012 (BNIRL).

The expert explains its behaviour locally: in each context it pursues one subgoal ``g`` from a
candidate set ``G``.  Subgoal ``g`` induces the reward ``R_g(s) = 1[s = g]`` (collected at every
visit) and the optimal Q-function ``Q_g`` of that subgoal MDP; all candidates are planned in
one batched call (:func:`score_tables`).  A model plans them when it runs, or is handed tables
planned once by the caller (``scores=``, e.g. for many fits of one task).  A step's action
follows ``p(a | s, g) ∝ exp(β · score_g(s, a))`` with

* ``likelihood="normalized"`` (default, thesis §10.1): ``score = Q•_g``, the per-state min-max
  normalised Q; ``β = log β0`` means the best action is chosen β0 times as often as the worst
  (β0 = 100 by default), and the likelihood is invariant to affine changes of the reward;
* ``likelihood="bnirl"``: ``score = Q*_g`` (BNIRL's ``exp(α Q*)``, ``α = beta``).

``q="hard"`` feeds the optimal Q, ``q="soft"`` the log-sum-exp Q of soft value iteration.

The contexts are the tables of a partition prior whose customers are the observations (BNIRL),
the states (ddBNIRL-S) or the time steps (ddBNIRL-T).  Each table carries one subgoal,
``g_k ~ Uniform(G)``.  The models mark their action site with
``infer={"collapsed": "subgoal", ...}``: the kernel integrates the table subgoals out
(evidence ``logsumexp_g(log p(g) + Σ_members log p(a|s,g))``) and runs the generic partition
sampler of Part I with that evidence; nothing here says how to sample.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from behaviorzoo.datasets.checks import in_interval, positive_parameter, real
from behaviorzoo.datasets.core import MDP, MISSING_ACTION, Trajectories
from behaviorzoo.inference import planning

from . import priors
from .distributions import InferArray, SubgoalTrajectories

COLLAPSED_SUBGOAL = "subgoal"
#: The model site of the tables' subgoals (an index into the candidates, one per table).
TABLE_SUBGOAL_SITE = "table_subgoal"
LIKELIHOODS = ("normalized", "bnirl")
Q_KINDS = ("hard", "soft")
#: Default rationality: the best action is chosen 100 times as often as the worst.
DEFAULT_BETA = math.log(100.0)

__all__ = [
    "DEFAULT_BETA",
    "ObservedSteps",
    "SubgoalScores",
    "bnirl_model",
    "candidate_states",
    "ddbnirl_s_model",
    "ddbnirl_t_model",
    "observed_steps",
    "score_tables",
    "sequential_distances",
    "subgoal_scores",
]


class ObservedSteps(NamedTuple):
    """The demonstrated state-action pairs in (trajectory, t) order (NumPy arrays ``[N]``)."""

    state: np.ndarray
    action: np.ndarray
    trajectory: np.ndarray
    time: np.ndarray


def observed_steps(demos: Trajectories, mdp: MDP) -> ObservedSteps:
    """Flatten demonstrations into observed steps; every valid step must carry an action."""
    if not isinstance(demos, Trajectories):
        raise ValueError(f"demos: expected a Trajectories object, got {type(demos).__name__}")
    if not isinstance(mdp, MDP):
        raise ValueError(
            f"mdp: expected a finite MDP (behaviorzoo.datasets.MDP), got {type(mdp).__name__}"
        )
    demos.validate_for(mdp)
    # The subgoal likelihood scores actions, never moves: a move the MDP cannot make leaves
    # the posterior defined, so it is a warning (the user may know the MDP is approximate).
    demos.check_transitions(mdp, scored="none")
    if demos.actions is None:
        raise ValueError(
            "demos: subgoal models need state-action demonstrations, got states only "
            "(Trajectories.actions is None)"
        )
    mask = np.asarray(demos.mask)
    actions = np.asarray(demos.actions)
    missing = mask & (actions == MISSING_ACTION)
    if missing.any():
        n, t = np.argwhere(missing)[0]
        raise ValueError(
            f"demos: subgoal models need the action of every step; {int(missing.sum())} "
            f"step(s) have MISSING_ACTION, the first at trajectory {n}, t = {t}"
        )
    traj, time = np.nonzero(mask)  # row-major: (trajectory, t) order
    if traj.size == 0:
        raise ValueError("demos: expected at least one observed step")
    states = np.asarray(demos.states)
    return ObservedSteps(
        states[traj, time].astype(np.int32),
        actions[traj, time].astype(np.int32),
        traj.astype(np.int32),
        time.astype(np.int32),
    )


def candidate_states(candidates, mdp: MDP, steps: ObservedSteps) -> np.ndarray:
    """The candidate subgoal set: ``None`` (all states), ``"visited"``, or state indices."""
    S = mdp.num_states
    if candidates is None or (isinstance(candidates, str) and candidates == "all"):
        return np.arange(S, dtype=np.int32)
    if isinstance(candidates, str):
        if candidates != "visited":
            raise ValueError(
                f"candidates: expected None, 'all', 'visited' or state indices, got {candidates!r}"
            )
        return np.unique(steps.state).astype(np.int32)
    c = np.asarray(candidates)
    if c.ndim != 1 or c.size == 0 or not np.issubdtype(c.dtype, np.integer):
        raise ValueError(
            f"candidates: expected a non-empty 1-D array of state indices, got {c.dtype} "
            f"array of shape {c.shape}"
        )
    if c.min() < 0 or c.max() >= S:
        raise ValueError(
            f"candidates: expected state indices in [0, {S}), got values in [{c.min()}, {c.max()}]"
        )
    if len(np.unique(c)) != len(c):
        raise ValueError("candidates: expected distinct state indices")
    return c.astype(np.int32)


# -- the subgoal score tables ---------------------------------------------------------------
class SubgoalScores(NamedTuple):
    """Score tables of the candidate subgoals and the settings they were planned with.

    ``tables [G, S, A]`` (``Q•_g`` or ``Q*_g``) for the states ``candidates [G]``; a model
    handed these (``scores=``) checks that its own settings are the same ones.
    """

    tables: np.ndarray
    candidates: np.ndarray
    discount: float
    likelihood: str
    q: str
    temperature: float


def _check_concrete_mdp(mdp: MDP) -> None:
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(mdp)):
        raise ValueError(
            "mdp: subgoal models plan from the MDP's arrays and need a concrete MDP, got one "
            "traced under a JAX transformation"
        )


def score_tables(
    mdp: MDP,
    candidates: np.ndarray,
    *,
    discount: float = 0.9,
    likelihood: str = "normalized",
    q: str = "hard",
    temperature: float = 1.0,
) -> SubgoalScores:
    """Plan every candidate subgoal: one batched
    :func:`~behaviorzoo.inference.planning.subgoal_q_values` call, scored by ``likelihood``.

    Planning runs eagerly (``jax.ensure_compile_time_eval``) even while a model is traced
    under ``jit`` (NUTS traces its potential), so the tables are concrete data; nothing is
    cached, and only the scores are kept.  A caller fitting one task many times plans once and
    passes the result to the model (``scores=``).
    """
    if likelihood not in LIKELIHOODS:
        raise ValueError(f"likelihood: expected one of {LIKELIHOODS}, got {likelihood!r}")
    if q not in Q_KINDS:
        raise ValueError(f"q: expected one of {Q_KINDS}, got {q!r}")
    in_interval("discount", discount, 0.0, 1.0, closed_high=False)
    real("temperature", temperature, positive=True)
    _check_concrete_mdp(mdp)
    cand = np.asarray(candidates, np.int32)
    with jax.ensure_compile_time_eval():
        qv = planning.subgoal_q_values(
            mdp, jnp.asarray(cand), float(discount), soft=(q == "soft"), temperature=temperature
        )
        scores = planning.normalized_q(qv) if likelihood == "normalized" else qv
        scores = np.asarray(scores)
    if not np.all(np.isfinite(scores)):
        raise ValueError("mdp: the subgoal Q-values are not finite (check the transition model)")
    return SubgoalScores(scores, cand, float(discount), likelihood, q, float(temperature))


def subgoal_scores(
    mdp: MDP,
    candidates: np.ndarray,
    *,
    discount: float = 0.9,
    likelihood: str = "normalized",
    q: str = "hard",
    temperature: float = 1.0,
) -> np.ndarray:
    """Score tables ``[G, S, A]`` of the candidate subgoals (``Q•_g`` or ``Q*_g``): the
    ``tables`` of :func:`score_tables`."""
    return score_tables(
        mdp, candidates, discount=discount, likelihood=likelihood, q=q, temperature=temperature
    ).tables


def _check_beta(beta) -> None:
    if priors.check_parameter_prior("beta", beta):  # a prior: scalar, on (0, inf)
        return
    positive_parameter("beta", beta)


def _state_points(mdp: MDP, states):
    """The customers' coordinates for a prior factory: ``mdp.coords`` at ``states``, or None."""
    return None if mdp.coords is None else np.asarray(mdp.coords)[np.asarray(states)]


def _subgoal_story(steps, scores, beta, prior, customer, extra_infer, grid_shape):
    """Partition → one subgoal per table → every step's action given its table's subgoal.

    The actions are observed at one site ``"actions"`` of batch ``[N]`` (one term per
    trajectory, :class:`~.distributions.SubgoalTrajectories`), its value the ``[N, T]`` action
    grid (0 at padding steps, which are not scored)."""
    G = scores.shape[0]
    site = "links" if getattr(prior, "link_valued", False) else "partition"
    beta = priors.sample_parameter("beta", beta, site="actions")
    prior = priors.sample_parameters(site, prior)
    labels = prior.table_labels(numpyro.sample(site, prior))
    with numpyro.plate("tables", prior.num_slots):
        goals = numpyro.sample(
            TABLE_SUBGOAL_SITE, dist.Categorical(logits=jnp.zeros((prior.num_slots, G)))
        )  # index into the candidate set, uniform prior
    infer = {
        "collapsed": COLLAPSED_SUBGOAL,
        "partition": site,
        "subgoal": TABLE_SUBGOAL_SITE,
        "customer": InferArray(np.asarray(customer, np.int32)),
        "event_dims": ["time"],
        **extra_infer,
    }
    grid = np.zeros(grid_shape, np.int32)
    grid[steps.trajectory, steps.time] = steps.action
    with numpyro.plate("trajectory", grid_shape[0]):
        numpyro.sample(
            "actions",
            SubgoalTrajectories(
                scores,
                beta,
                steps.state,
                goals[labels[customer]],
                steps.trajectory,
                steps.time,
                grid_shape,
            ),
            obs=grid,
            infer=infer,
        )


def _setup(demos, mdp, discount, beta, candidates, likelihood, q, temperature, scores):
    steps = observed_steps(demos, mdp)
    _check_beta(beta)
    cand = candidate_states(candidates, mdp, steps)
    settings = {"discount": discount, "likelihood": likelihood, "q": q}
    settings["temperature"] = temperature
    if scores is None:
        return steps, cand, score_tables(mdp, cand, **settings).tables
    if not isinstance(scores, SubgoalScores):
        raise ValueError(
            f"scores: expected the SubgoalScores of score_tables(mdp, candidates, ...), got "
            f"{type(scores).__name__}"
        )
    if not np.array_equal(np.asarray(scores.candidates), cand):
        raise ValueError(
            f"scores: planned for the candidates {np.asarray(scores.candidates).tolist()}, the "
            f"model's candidates are {cand.tolist()}"
        )
    for name, value in settings.items():
        planned = getattr(scores, name)
        if (planned != value) if isinstance(value, str) else (planned != float(value)):
            raise ValueError(
                f"{name}: the scores were planned with {name}={planned!r}, the model has "
                f"{name}={value!r}; pass the same settings or leave scores out"
            )
    shape = (len(cand), mdp.num_states, mdp.num_actions)
    if np.shape(scores.tables) != shape:
        raise ValueError(
            f"scores: expected tables of shape {list(shape)} for this MDP, got "
            f"{list(np.shape(scores.tables))}"
        )
    return steps, cand, np.asarray(scores.tables)


def _subgoal_site_infer(cand, likelihood, q, discount, customers):
    """The ``infer`` dict of the collapsed action site: what the kernel reads besides the
    likelihood (the candidate set, who the customers are) and what the posterior records."""
    return {
        "candidates": InferArray(cand),
        "likelihood": likelihood,
        "q": q,
        "discount": float(discount),
        "customers": customers,
    }


def bnirl_model(
    demos: Trajectories,
    *,
    mdp: MDP,
    discount: float = 0.9,
    beta=DEFAULT_BETA,
    concentration=None,
    candidates=None,
    likelihood: str = "normalized",
    q: str = "hard",
    temperature: float = 1.0,
    prior=None,
    scores: SubgoalScores | None = None,
):
    """Bayesian nonparametric IRL (Michini & How 2012; thesis ch. 9).

    ``z ~ CRP(η)`` over the *observations* (η = ``concentration``), ``g_k ~ Uniform(G)`` per
    table, ``a_d ~ p(· | s_d, g_{z_d})``.  No spatial or temporal context: at an unvisited state
    the prediction is the same mixture of subgoal policies everywhere.

    Args:
      demos: state-action demonstrations of ``mdp`` (every step needs its action).
      discount: γ of the subgoal MDPs (default 0.9).
      beta: rationality ``β > 0``, or a prior on it (then sampled by a slice-sampling block).
      concentration: η of the default CRP (default 1.0), or a prior on it.
      candidates: ``None`` (all states), ``"visited"`` (BNIRL's choice) or state indices.
      likelihood: ``"normalized"`` (``exp(β Q•)``) or ``"bnirl"`` (``exp(β Q*)``).
      q: ``"hard"`` (optimal Q) or ``"soft"`` (soft value iteration at ``temperature``).
      temperature: the temperature of soft value iteration (``q="soft"`` only; default 1.0).
      prior: another partition prior over the ``N`` observations, or a factory
        ``prior(num_customers, points)`` (``points``: the observed states' ``mdp.coords``, or
        None), e.g. ``lambda n, _: priors.PitmanYorProcess(n, 1.0, 0.3)``; it replaces the
        default CRP, so ``concentration`` is not given with it.
      scores: the candidates' score tables planned once by the caller
        (:func:`score_tables` with the same ``candidates``, ``discount``, ``likelihood``,
        ``q`` and ``temperature``); default: planned here.
    """
    priors.check_no_prior_options(prior, concentration=concentration)
    setup = (discount, beta, candidates, likelihood, q, temperature, scores)
    steps, cand, tables = _setup(demos, mdp, *setup)
    N = steps.state.shape[0]
    if prior is None:
        prior = priors.ChineseRestaurantProcess(N, 1.0 if concentration is None else concentration)
    prior = priors.resolve_prior(prior, N, _state_points(mdp, steps.state), "observations")
    infer = _subgoal_site_infer(cand, likelihood, q, discount, "observations")
    _subgoal_story(steps, tables, beta, prior, np.arange(N), infer, demos.states.shape[:2])


def _state_distances(mdp: MDP, distances):
    if distances is None or (isinstance(distances, str) and distances == "hitting-time"):
        _check_concrete_mdp(mdp)
        with jax.ensure_compile_time_eval():  # data, even while the model is traced
            return np.asarray(planning.hitting_time_distance(mdp))
    if isinstance(distances, str):
        if distances not in ("grid", "euclidean"):
            raise ValueError(
                f"distances: expected 'hitting-time', 'grid', or a [S, S] matrix, got {distances!r}"
            )
        if mdp.coords is None:
            raise ValueError("distances: 'grid' needs an MDP with coords")
        return priors.euclidean_distances(jnp.asarray(mdp.coords))
    return distances


def ddbnirl_s_model(
    demos: Trajectories,
    *,
    mdp: MDP,
    discount: float = 0.9,
    beta=DEFAULT_BETA,
    self_weight=None,
    decay=None,
    distances=None,
    candidates=None,
    likelihood: str = "normalized",
    q: str = "hard",
    temperature: float = 1.0,
    prior=None,
    relative_self_weight: bool | None = None,
    scores: SubgoalScores | None = None,
):
    """ddBNIRL-S: time-invariant intentions (thesis §10.2).

    A ddCRP over **all states** (visited or not) -- ``p(c_i = j) ∝ f(Δ_ij)``, ``∝ η`` for
    ``j = i`` -- whose tables share a subgoal; every observation inherits its state's table.
    Nearby states (by the dynamics) tend to share a subgoal, which generalises the policy to
    unvisited states.

    Args:
      self_weight: ``η > 0`` (default 1.0), or a prior on it.
      decay: a ``priors`` decay (default ``ExponentialDecay(2.0)``); ``NearestNeighbourDecay(k)``
        links each state only to its ``k`` nearest states, so every state has candidates
        however far apart the states are.
      distances: ``None``/``"hitting-time"`` (the symmetrised expected first-arrival time
        under the fastest policy; unreachable pairs never link), ``"grid"`` (Euclidean on
        ``mdp.coords``), or a ``[S, S]`` matrix.
      relative_self_weight: ``η`` relative to each state's largest link weight (``η = 1``:
        sitting alone is as likely as linking to the nearest state, whatever the distances'
        scale; see :class:`~behaviorzoo.models.ddcrp.DistanceDependentCRP`); default False.
      prior: another partition prior over the ``S`` states, or a factory
        ``prior(num_customers, points)`` (``points``: ``mdp.coords`` or None); it replaces the
        default ddCRP, so ``self_weight``, ``decay``, ``distances`` and
        ``relative_self_weight`` are not given with it.

    The other arguments are those of :func:`bnirl_model`.
    """
    priors.check_no_prior_options(
        prior,
        self_weight=self_weight,
        decay=decay,
        distances=distances,
        relative_self_weight=relative_self_weight,
    )
    setup = (discount, beta, candidates, likelihood, q, temperature, scores)
    steps, cand, tables = _setup(demos, mdp, *setup)
    if prior is None:
        decay = priors.ExponentialDecay(2.0) if decay is None else decay
        d = priors.check_distances(_state_distances(mdp, distances), mdp.num_states)
        prior = priors.DistanceDependentCRP(
            1.0 if self_weight is None else self_weight,
            decay,
            d,
            relative_self_weight=False if relative_self_weight is None else relative_self_weight,
        )
    S = mdp.num_states
    prior = priors.resolve_prior(prior, S, _state_points(mdp, np.arange(S)), "states")
    infer = _subgoal_site_infer(cand, likelihood, q, discount, "states")
    _subgoal_story(steps, tables, beta, prior, steps.state, infer, demos.states.shape[:2])


def sequential_distances(trajectory: np.ndarray, time: np.ndarray) -> np.ndarray:
    """``[N, N]`` time lags ``t_i − t_j`` for earlier steps ``j`` of the same trajectory, else ∞.

    With these distances a ddCRP links every step only backwards in time within its own
    trajectory (the sequential ddCRP of ddBNIRL-T); the diagonal is the self link.
    """
    trajectory = np.asarray(trajectory)
    time = np.asarray(time)
    lag = (time[:, None] - time[None, :]).astype(float)
    allowed = (trajectory[:, None] == trajectory[None, :]) & (lag > 0)
    out = np.where(allowed, lag, np.inf)
    np.fill_diagonal(out, 0.0)
    return out


def ddbnirl_t_model(
    demos: Trajectories,
    *,
    mdp: MDP,
    discount: float = 0.9,
    beta=DEFAULT_BETA,
    self_weight=None,
    decay=None,
    candidates=None,
    likelihood: str = "normalized",
    q: str = "hard",
    temperature: float = 1.0,
    prior=None,
    relative_self_weight: bool | None = None,
    scores: SubgoalScores | None = None,
):
    """ddBNIRL-T: time-varying intentions (thesis §10.3).

    A sequential ddCRP over the **time steps**: step ``t`` links to an earlier step ``t' < t``
    of its own trajectory with weight ``f(t − t')`` or to itself with weight ``η``; the tables
    segment each trajectory into intentions.  ``WindowDecay(1)`` is a change-point model;
    wider decays let the expert return to an earlier intention (loops, periodic tasks).

    Args:
      self_weight: ``η > 0`` (default 1.0), or a prior on it.
      decay: a ``priors`` decay of the time lag (default ``ExponentialDecay(3.0)``).
      relative_self_weight: ``η`` relative to each step's largest link weight (default False).
      prior: another link prior over the ``N`` steps (a ddCRP-type prior: the next step is
        predicted by links back in time), or a factory ``prior(num_customers, points)``
        (``points``: the steps' states' ``mdp.coords``, or None); it replaces the default
        sequential ddCRP, so ``self_weight``, ``decay`` and ``relative_self_weight`` are not
        given with it.

    The other arguments are those of :func:`bnirl_model`.
    """
    priors.check_no_prior_options(
        prior, self_weight=self_weight, decay=decay, relative_self_weight=relative_self_weight
    )
    setup = (discount, beta, candidates, likelihood, q, temperature, scores)
    steps, cand, tables = _setup(demos, mdp, *setup)
    N = steps.state.shape[0]
    if prior is None:
        decay = priors.ExponentialDecay(3.0) if decay is None else decay
        d = sequential_distances(steps.trajectory, steps.time)
        prior = priors.DistanceDependentCRP(
            1.0 if self_weight is None else self_weight,
            decay,
            d,
            relative_self_weight=False if relative_self_weight is None else relative_self_weight,
        )
    prior = priors.resolve_prior(prior, N, _state_points(mdp, steps.state), "time steps")
    if not getattr(prior, "link_valued", False):
        raise ValueError(
            "prior: ddBNIRL-T predicts the next step by links back in time; expected a "
            f"ddCRP-type (link) prior over the {N} steps, got {type(prior).__name__}"
        )
    infer = _subgoal_site_infer(cand, likelihood, q, discount, "time steps")
    infer.update(trajectory=InferArray(steps.trajectory), time=InferArray(steps.time))
    _subgoal_story(steps, tables, beta, prior, np.arange(N), infer, demos.states.shape[:2])
