"""Active learning of a subgoal policy (thesis §10.4 / §11.4).

Each round fits the model, scores every state by the entropy of its posterior predictive
policy, asks the expert for an action at the most uncertain state (or at a random state, the
baseline), adds that state-action pair to the demonstrations and repeats.  Because the
ddCRP is not marginally invariant, the states that may be queried must be customers from
the start -- which is why ddBNIRL-S, whose customers are all states, is the natural model.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from behaviorzoo.datasets.core import MDP, Trajectories
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.runner import fit, predictive_policy

STRATEGIES = ("entropy", "information", "random")


class ActiveLearningResult(NamedTuple):
    queried_states: np.ndarray  # [Q] state asked at each round
    answers: np.ndarray  # [Q] the expert's actions
    errors: np.ndarray  # [Q + 1] policy error before any query and after each (NaN: no truth)
    max_entropy: np.ndarray  # [Q + 1] largest predictive entropy at each round
    demos: Trajectories  # the final demonstrations (initial ones + one step per query)
    idata: Any  # the final posterior


def _expert_fn(expert, num_actions: int):
    """A callable ``(rng_key, state) -> action`` from a callable or an ``[S, A]`` policy."""
    if callable(expert):
        return expert
    pol = np.asarray(expert, float)
    if pol.ndim != 2 or pol.shape[1] != num_actions or not np.allclose(pol.sum(1), 1.0):
        raise ValueError(
            f"expert: expected a callable (rng_key, state) -> action or a [S, {num_actions}] "
            f"policy whose rows sum to 1, got an array of shape {pol.shape}"
        )

    def ask(key, state):
        return int(jax.random.choice(key, num_actions, p=pol[state]))

    return ask


def _append(demos: Trajectories | None, state: int, action: int) -> Trajectories:
    seqs_s, seqs_a = [], []
    if demos is not None:
        mask = np.asarray(demos.mask)
        for n in range(demos.num_trajectories):
            seqs_s.append(np.asarray(demos.states)[n, mask[n]])
            seqs_a.append(np.asarray(demos.actions)[n, mask[n]])
    seqs_s.append(np.array([state]))
    seqs_a.append(np.array([action]))
    return Trajectories.from_sequences(seqs_s, seqs_a)


def active_learning(
    rng_key,
    model,
    mdp: MDP,
    expert,
    num_queries: int,
    strategy: str = "entropy",
    *,
    initial: Trajectories | None = None,
    truth=None,
    candidates_to_query=None,
    fit_kwargs: dict | None = None,
    **model_kwargs,
) -> ActiveLearningResult:
    """Query the expert ``num_queries`` times and refit after each answer.

    Args:
      rng_key: JAX PRNG key (queries, expert answers and fits derive from it).
      model: a subgoal model, e.g. ``subgoal.ddbnirl_s_model``.
      mdp: the known MDP.
      expert: ``(rng_key, state) -> action`` (e.g. asking a person), or an ``[S, A]`` policy
        from which a simulated expert samples.
      num_queries: number of rounds (>= 1).
      strategy: ``"entropy"`` (the state of highest predictive entropy), ``"information"``
        (highest mutual information between the expert's action and the subgoal: the
        predictive entropy minus its expected part ``E[H(p(·|s, g))]``, which ignores states
        where every subgoal leaves the action uncertain) or ``"random"``.
      initial: demonstrations to start from (default: one query at a random state first).
      truth: ``[S, A]`` expert policy for the learning curve (default: ``expert`` if it is
        an array).
      candidates_to_query: states that may be queried (default: all).
      fit_kwargs: ``fit`` settings (``num_samples``, ``num_chains``, ...).
      model_kwargs: passed to the model (``beta=``, ``decay=``, ...).

    Returns:
      :class:`ActiveLearningResult` with the learning curve.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: expected one of {STRATEGIES}, got {strategy!r}")
    if isinstance(num_queries, bool) or not isinstance(num_queries, int) or num_queries < 1:
        raise ValueError(f"num_queries: expected an integer >= 1, got {num_queries!r}")
    if not isinstance(mdp, MDP):
        raise ValueError(f"mdp: expected a finite MDP, got {type(mdp).__name__}")
    S, A = mdp.num_states, mdp.num_actions
    ask = _expert_fn(expert, A)
    if truth is None and not callable(expert):
        truth = np.asarray(expert, float)
    pool = np.arange(S) if candidates_to_query is None else np.asarray(candidates_to_query)
    if pool.ndim != 1 or pool.size == 0 or pool.min() < 0 or pool.max() >= S:
        raise ValueError(f"candidates_to_query: expected state indices in [0, {S})")
    fit_kwargs = {"num_samples": 300, "num_warmup": 100, "num_chains": 1, **(fit_kwargs or {})}
    fit_kwargs.setdefault("progress_bar", False)
    key = rng_key
    demos = initial
    if demos is None:
        key, k_s, k_a = jax.random.split(key, 3)
        s0 = int(pool[int(jax.random.randint(k_s, (), 0, pool.size))])
        demos = _append(None, s0, ask(k_a, s0))
    queried, answers, errors, max_ent = [], [], [], []
    idata = None
    for q in range(num_queries + 1):
        key, k_fit, k_q, k_a = jax.random.split(key, 4)
        seed = int(jax.random.randint(k_fit, (), 0, 2**30))
        idata = fit(model, demos, mdp=mdp, seed=seed, **fit_kwargs, **model_kwargs)
        pi = predictive_policy(idata)
        ent = -np.sum(pi * np.log(np.clip(pi, 1e-300, None)), axis=1)
        errors.append(policy_error(pi, truth) if truth is not None else np.nan)
        max_ent.append(float(ent[pool].max()))
        if q == num_queries:
            break
        if strategy == "entropy":
            state = int(pool[int(np.argmax(ent[pool]))])
        elif strategy == "information":
            if "predictive" not in idata.groups():
                raise ValueError("strategy: 'information' needs a subgoal model's posterior")
            info = ent - np.asarray(idata.predictive["expected_entropy"].values)
            state = int(pool[int(np.argmax(info[pool]))])
        else:
            state = int(pool[int(jax.random.randint(k_q, (), 0, pool.size))])
        action = int(ask(k_a, state))
        if not 0 <= action < A:
            raise ValueError(f"expert: expected an action in [0, {A}), got {action}")
        queried.append(state)
        answers.append(action)
        demos = _append(demos, state, action)
    return ActiveLearningResult(
        np.asarray(queried),
        np.asarray(answers),
        np.asarray(errors),
        np.asarray(max_ent),
        demos,
        idata,
    )
