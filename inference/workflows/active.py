"""Active learning of a subgoal policy (thesis §10.4 / §11.4).

Each round fits the model, scores every candidate state the expert has not been asked about
yet, asks the expert at the best one (the state of highest predictive entropy -- the thesis'
rule --, of highest mutual information between the expert's action and the subgoal, or a
random state, the baseline), adds the answer to the demonstrations and repeats.  An answer is
the expert's action at the queried state, or (``answer_length = L > 1``) a short expert
trajectory of ``L`` state-action steps that starts there and is rolled out in the MDP.  Because
the ddCRP is not marginally invariant, the states that may be queried must be customers from
the start -- which is why ddBNIRL-S, whose customers are all states, is the natural model.

Random numbers are *paired* across strategies: for one ``rng_key`` every strategy starts from
the same first query, refits round ``q`` with the same seed, and hears the same answer when it
asks at the same state (the expert's randomness is keyed by the state, not by the round), so
the strategies' learning curves differ only through the states they choose.  Round 0 is
therefore the same fit for every strategy: a run returns it (``initial_posterior``) and the
next strategy's run can take it instead of fitting it again.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from behaviorzoo.datasets.core import MDP, Trajectories
from behaviorzoo.inference.keys import seed_of
from behaviorzoo.inference.metrics import policy_error
from behaviorzoo.inference.numpyro.fit import fit
from behaviorzoo.inference.numpyro.predict import draws as variable_draws
from behaviorzoo.inference.numpyro.predict import predictive_policy

STRATEGIES = ("entropy", "information", "random")


class ActiveLearningResult(NamedTuple):
    queried_states: np.ndarray  # [Q] state asked at each round (never the same twice)
    answers: np.ndarray  # [Q] the expert's action at each queried state
    errors: np.ndarray  # [Q + 1] policy error before any query and after each (NaN: no truth)
    # [Q + 1] largest predictive entropy over the open candidates (NaN: none)
    max_entropy: np.ndarray
    demos: Trajectories  # the final demonstrations (initial ones + one trajectory per query)
    idata: Any  # the final posterior
    errors_unvisited: np.ndarray  # [Q + 1] error over the states the fitted data never visit
    answer_states: np.ndarray  # [Q, L] each answer's states (the first is the queried one)
    answer_actions: np.ndarray  # [Q, L] each answer's actions (the first is ``answers``)
    initial_posterior: Any  # the round-0 posterior (before any query)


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


def _next_state_fn(mdp: MDP):
    """``(rng_key, state, action) -> next state`` sampled from ``T(· | s, a)``."""
    if mdp.is_sparse:
        succ, probs = np.asarray(mdp.successors), np.asarray(mdp.probs, float)

        def step(key, s, a):
            return int(succ[s, a, int(jax.random.choice(key, succ.shape[-1], p=probs[s, a]))])

    else:
        T = np.asarray(mdp.transitions, float)

        def step(key, s, a):
            return int(jax.random.choice(key, T.shape[-1], p=T[s, a]))

    return step


def _answer(key, state, length, ask, step, num_actions):
    """The expert's answer at ``state``: ``length`` steps ``(s_t, a_t)`` from ``s_1 = state``,
    ``a_t`` from the expert and ``s_{t+1} ~ T(· | s_t, a_t)`` (the move after the last
    action is not part of the answer)."""
    states, actions = [], []
    s = int(state)
    for t in range(length):
        k_a, k_s = jax.random.split(jax.random.fold_in(key, t))
        a = int(ask(k_a, s))
        if not 0 <= a < num_actions:
            raise ValueError(f"expert: expected an action in [0, {num_actions}), got {a}")
        states.append(s)
        actions.append(a)
        if t + 1 < length:
            s = step(k_s, s, a)
    return np.asarray(states), np.asarray(actions)


def _append(demos: Trajectories | None, states, actions) -> Trajectories:
    seqs_s, seqs_a = [], []
    if demos is not None:
        mask = np.asarray(demos.mask)
        for n in range(demos.num_trajectories):
            seqs_s.append(np.asarray(demos.states)[n, mask[n]])
            seqs_a.append(np.asarray(demos.actions)[n, mask[n]])
    seqs_s.append(np.asarray(states))
    seqs_a.append(np.asarray(actions))
    return Trajectories.from_sequences(seqs_s, seqs_a)


def _visited(demos: Trajectories, num_states: int) -> np.ndarray:
    mask = np.asarray(demos.mask)
    return np.bincount(np.asarray(demos.states)[mask], minlength=num_states) > 0


def _check_initial_posterior(idata, model, demos, seed, fit_kwargs, model_kwargs) -> None:
    """Refuse a round-0 posterior that another fit produced: other seed, data, draws or
    settings than ``fit(model, demos, seed=seed, **fit_kwargs, **model_kwargs)`` would use."""
    try:
        attrs, obs = idata.posterior.attrs, idata.observed_data
        shape = variable_draws(idata, "partition").shape[:2]
    except (AttributeError, KeyError, ValueError) as err:
        raise ValueError(
            f"initial_posterior: expected the InferenceData of a subgoal model's fit ({err})"
        ) from None
    draws = fit_kwargs["num_samples"] // fit_kwargs.get("thinning", 1)
    scalars = {k: v for k, v in model_kwargs.items() if isinstance(v, int | float | str)}
    found = {
        "seed": attrs.get("seed"),
        "model": attrs.get("model"),
        "num_warmup": attrs.get("num_warmup"),
        "thinning": attrs.get("thinning"),
        "chains x draws": tuple(shape),
        "model_kwargs": attrs.get("model_kwargs"),
    }
    wanted = {
        "seed": seed,
        "model": getattr(model, "__name__", str(model)),
        "num_warmup": fit_kwargs["num_warmup"],
        "thinning": fit_kwargs.get("thinning", 1),
        "chains x draws": (fit_kwargs["num_chains"], draws),
        "model_kwargs": repr(scalars),
    }
    wrong = [f"{k} {found[k]!r} (expected {wanted[k]!r})" for k in wanted if found[k] != wanted[k]]
    # ``fit`` stores the actions as ``observed_actions_grid`` (diagnostics.to_inference_data).
    for name, stored in (("states", "states"), ("actions", "observed_actions_grid"), ("mask",) * 2):
        given = np.asarray(getattr(demos, name))
        if stored not in obs or not np.array_equal(obs[stored].values, given):
            wrong.append(f"observed {name} differ from the round-0 demonstrations")
    if wrong:
        raise ValueError("initial_posterior: not the round-0 fit of this run: " + "; ".join(wrong))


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
    answer_length: int = 1,
    fit_kwargs: dict | None = None,
    initial_posterior=None,
    **model_kwargs,
) -> ActiveLearningResult:
    """Query the expert ``num_queries`` times and refit after each answer.

    Round ``q`` fits the model to the demonstrations so far and computes the posterior
    predictive policy ``π̂(a|s) = E[p(a | s, g_{z_s})]``; the next query is

    * ``"entropy"``: ``argmax_s H[π̂(·|s)]`` (the thesis' rule);
    * ``"information"``: ``argmax_s H[π̂(·|s)] − E[H(p(·|s, g))]``, the mutual information
      between the expert's action and the subgoal, which ignores states where every subgoal
      leaves the action uncertain;
    * ``"random"``: a uniformly random state;

    always over the candidates not asked yet (a state is never queried twice).

    Args:
      rng_key: JAX PRNG key.  The first query (without ``initial``), the fits' seeds and the
        expert's answers derive from it so that different strategies run with the same key
        are paired (see the module docstring).
      model: a subgoal model, e.g. ``subgoal.ddbnirl_s_model``.
      mdp: the known MDP.
      expert: ``(rng_key, state) -> action`` (e.g. asking a person), or an ``[S, A]`` policy
        from which a simulated expert samples.
      num_queries: number of rounds (>= 1, at most the number of candidates; one fewer
        without ``initial``, whose first query uses one).
      strategy: ``"entropy"``, ``"information"`` or ``"random"``.
      initial: demonstrations to start from (default: one query at a random candidate first).
      truth: ``[S, A]`` expert policy for the learning curve (default: ``expert`` if it is
        an array).
      candidates_to_query: distinct states that may be queried (default: all).
      answer_length: steps per answer.  1 (default): the expert's action at the queried
        state.  ``L > 1``: a trajectory of ``L`` state-action steps from the queried state,
        the expert acting and the MDP moving (``L − 1`` moves); the states it passes stay
        candidates for later queries.
      fit_kwargs: ``fit`` settings (``num_samples``, ``num_chains``, ...).
      initial_posterior: the round-0 posterior of a run with the same ``rng_key``,
        ``initial``, model, settings and model arguments (its ``initial_posterior``; another
        strategy's run, for example), used instead of fitting round 0 again: the fit would
        give the same draws.  Its seed, draws, data and settings are checked.
      model_kwargs: passed to the model (``beta=``, ``decay=``, ...).

    Returns:
      :class:`ActiveLearningResult` with the learning curves over all states and over the
      states the data of that round never visit.

    Example:
      >>> # res = active_learning(key, subgoal.ddbnirl_s_model, task.mdp, task.expert, 10,
      >>> #                       "entropy", answer_length=5)
      >>> # res.errors, res.errors_unvisited   # [11] each
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: expected one of {STRATEGIES}, got {strategy!r}")
    if isinstance(num_queries, bool) or not isinstance(num_queries, int) or num_queries < 1:
        raise ValueError(f"num_queries: expected an integer >= 1, got {num_queries!r}")
    if isinstance(answer_length, bool) or not isinstance(answer_length, int) or answer_length < 1:
        raise ValueError(f"answer_length: expected an integer >= 1, got {answer_length!r}")
    if not isinstance(mdp, MDP):
        raise ValueError(f"mdp: expected a finite MDP, got {type(mdp).__name__}")
    if initial is not None and not isinstance(initial, Trajectories):
        raise ValueError(f"initial: expected Trajectories or None, got {type(initial).__name__}")
    S, A = mdp.num_states, mdp.num_actions
    ask = _expert_fn(expert, A)
    step = _next_state_fn(mdp)
    if truth is None and not callable(expert):
        truth = np.asarray(expert, float)
    pool = np.arange(S) if candidates_to_query is None else np.asarray(candidates_to_query)
    if (
        pool.ndim != 1
        or pool.size == 0
        or not np.issubdtype(pool.dtype, np.integer)
        or pool.min() < 0
        or pool.max() >= S
        or np.unique(pool).size != pool.size
    ):
        raise ValueError(f"candidates_to_query: expected distinct state indices in [0, {S})")
    needed = num_queries + (initial is None)
    if needed > pool.size:
        raise ValueError(
            f"num_queries: {num_queries} queries{' and the first one' if initial is None else ''}"
            f" need {needed} distinct states, but only {pool.size} may be queried "
            "(a state is never queried twice)"
        )
    fit_kwargs = {"num_samples": 300, "num_warmup": 100, "num_chains": 1, **(fit_kwargs or {})}
    fit_kwargs.setdefault("progress_bar", False)
    k_start, k_answer, k_fit, k_choice = jax.random.split(rng_key, 4)

    def answer(state):
        return _answer(jax.random.fold_in(k_answer, state), state, answer_length, ask, step, A)

    open_ = np.ones(pool.size, bool)  # candidates not asked yet
    demos = initial
    if demos is None:
        i = int(jax.random.randint(k_start, (), 0, pool.size))
        open_[i] = False
        demos = _append(None, *answer(int(pool[i])))
    queried, ans_s, ans_a = [], [], []
    errors, errors_unv, max_ent = [], [], []
    idata = None
    first = None
    for q in range(num_queries + 1):
        seed = seed_of(jax.random.fold_in(k_fit, q))
        if q == 0 and initial_posterior is not None:
            _check_initial_posterior(
                initial_posterior, model, demos, seed, fit_kwargs, model_kwargs
            )
            idata = initial_posterior
        else:
            idata = fit(model, demos, mdp=mdp, seed=seed, **fit_kwargs, **model_kwargs)
        if q == 0:
            first = idata
        pi = predictive_policy(idata)
        ent = -np.sum(pi * np.log(np.clip(pi, 1e-300, None)), axis=1)
        if truth is not None:
            errors.append(policy_error(pi, truth))
            errors_unv.append(policy_error(pi, truth, ~_visited(demos, S)))
        else:
            errors.append(np.nan)
            errors_unv.append(np.nan)
        idx = np.flatnonzero(open_)
        max_ent.append(float(ent[pool[idx]].max()) if idx.size else np.nan)
        if q == num_queries:
            break
        if strategy == "entropy":
            i = int(idx[np.argmax(ent[pool[idx]])])
        elif strategy == "information":
            if "predictive" not in idata.groups():
                raise ValueError("strategy: 'information' needs a subgoal model's posterior")
            info = ent - np.asarray(idata.predictive["expected_entropy"].values)
            i = int(idx[np.argmax(info[pool[idx]])])
        else:
            i = int(idx[int(jax.random.randint(jax.random.fold_in(k_choice, q), (), 0, idx.size))])
        open_[i] = False
        state = int(pool[i])
        s_t, a_t = answer(state)
        queried.append(state)
        ans_s.append(s_t)
        ans_a.append(a_t)
        demos = _append(demos, s_t, a_t)
    return ActiveLearningResult(
        np.asarray(queried, int),
        np.asarray([a[0] for a in ans_a], int),
        np.asarray(errors),
        np.asarray(max_ent),
        demos,
        idata,
        np.asarray(errors_unv),
        np.asarray(ans_s, int).reshape(num_queries, answer_length),
        np.asarray(ans_a, int).reshape(num_queries, answer_length),
        first,
    )
