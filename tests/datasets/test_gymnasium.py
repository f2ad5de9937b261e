"""datasets.from_gymnasium: tabular Gymnasium environments as MDPs.

Oracles: the transition tensor and reward built directly from ``env.unwrapped.P`` in NumPy;
episodic value iteration ``Q = Σ p (r + γ (1 − terminated) V(s'))`` run on ``P`` itself;
episodes recorded in the Gymnasium environment, which must be paths of the MDP; a ddBNIRL-S
fit on FrozenLake demonstrations of an expert planned on ``P`` (not on the converted MDP).
"""

import inspect

import jax
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium.envs.toy_text import CliffWalkingEnv, FrozenLakeEnv, TaxiEnv  # noqa: E402

from behaviorzoo.datasets import Trajectories, from_gymnasium, sample_trajectories  # noqa: E402
from behaviorzoo.inference import fit, planning, predictive_policy  # noqa: E402
from behaviorzoo.models import subgoal as sg  # noqa: E402

GAMMA = 0.9


def rainy_taxi():
    """Taxi, with slips where this Gymnasium has them (``is_rainy``, >= 1.2): its ``P``
    lists then repeat next states (at walls), which must add up."""
    if "is_rainy" in inspect.signature(TaxiEnv).parameters:
        return TaxiEnv(is_rainy=True)
    return TaxiEnv()


ENVS = {
    "lake": lambda: FrozenLakeEnv(is_slippery=False),
    "lake-slippery": lambda: FrozenLakeEnv(is_slippery=True),
    "cliff": CliffWalkingEnv,
    "taxi": rainy_taxi,
}


def expected_terminal(env) -> list[int]:
    """The states an episode ends in, read off each environment's own description."""
    if isinstance(env, FrozenLakeEnv):
        return np.flatnonzero(np.isin(env.desc.ravel(), [b"H", b"G"])).tolist()
    if isinstance(env, CliffWalkingEnv):
        return [env.observation_space.n - 1]  # the bottom-right goal
    # Taxi: delivered -- the taxi and the passenger at the passenger's destination.
    return sorted(env.encode(*loc, i, i) for i, loc in enumerate(env.locs))


def p_entries(env):
    """Every entry of ``env.P`` as arrays ``s, a, p, s', r, terminated`` (duplicates kept)."""
    rows = [
        (s, a, p, int(s2), r, d)
        for s in range(env.observation_space.n)
        for a in range(env.action_space.n)
        for p, s2, r, d in env.P[s][a]
    ]
    s, a, p, s2, r, d = (np.array(c) for c in zip(*rows, strict=True))
    return s, a, p.astype(float), s2, r.astype(float), d.astype(bool)


def dense_of(mdp) -> np.ndarray:
    """``T [S, A, S]`` of a sparse MDP, in NumPy (repeated successors add up)."""
    succ, probs = np.asarray(mdp.successors), np.asarray(mdp.probs)
    S, A, K = succ.shape
    T = np.zeros((S, A, S))
    np.add.at(T, (np.arange(S)[:, None, None], np.arange(A)[None, :, None], succ), probs)
    return T


def reference_mdp(env, terminal: str):
    """``T [S+1, A, S+1]`` and ``R [S+1, A]`` straight from ``env.P``."""
    S, A = env.observation_space.n, env.action_space.n
    X = S
    term = set(expected_terminal(env)) if terminal == "keep" else set()
    T = np.zeros((S + 1, A, S + 1))
    R = np.zeros((S + 1, A))
    for s, a, p, s2, r, d in zip(*p_entries(env), strict=True):
        if s in term:
            continue
        T[s, a, s2 if (not d or s2 in term) else X] += p
        R[s, a] += p * r
    for s in term:
        T[s, :, X] = 1.0
    T[X, :, X] = 1.0
    return T, R


def live_states(env) -> np.ndarray:
    """The states an episode can be in before it ends: reached from a start state by
    non-terminating transitions (Taxi's states with the passenger delivered are not)."""
    seen = set(np.flatnonzero(env.initial_state_distrib > 0).tolist())
    todo = list(seen)
    while todo:
        s = todo.pop()
        for row in env.P[s].values():
            new = {int(s2) for p, s2, _, d in row if p > 0 and not d} - seen
            seen |= new
            todo.extend(new)
    return np.array(sorted(seen))


def episodic_q(env, discount, tol=1e-12):
    """Plain value iteration on ``env.P``: ``Q(s, a) = Σ p (r + γ (1 − d) V(s'))``."""
    S, A = env.observation_space.n, env.action_space.n
    s, a, p, s2, r, d = p_entries(env)
    V = np.zeros(S)
    for _ in range(10_000):
        Q = np.zeros((S, A))
        np.add.at(Q, (s, a), p * (r + discount * np.where(d, 0.0, V[s2])))
        V_new = Q.max(1)
        if np.abs(V_new - V).max() < tol:
            return Q
        V = V_new
    raise AssertionError("reference value iteration did not converge")


@pytest.mark.parametrize("terminal", ["keep", "absorb"])
@pytest.mark.parametrize("name", list(ENVS))
def test_matrices_equal_a_direct_construction_from_p(name, terminal):
    env = ENVS[name]()
    S = env.observation_space.n
    out = from_gymnasium(env, terminal=terminal)
    T, R = reference_mdp(env, terminal)
    dense = dense_of(out.mdp)
    assert out.mdp.is_sparse and out.absorbing == S and out.mdp.num_states == S + 1
    np.testing.assert_allclose(dense.sum(-1), 1.0, atol=1e-12)  # row-stochastic
    assert dense.min() >= 0
    np.testing.assert_allclose(dense, T, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.reward), R, atol=1e-12)
    kept = expected_terminal(env) if terminal == "keep" else []
    assert out.terminal.tolist() == kept
    init = np.append(env.initial_state_distrib, 0.0)
    np.testing.assert_allclose(np.asarray(out.mdp.initial), init, atol=1e-12)
    # A sparse list holds each successor once: K is the most distinct successors of a row.
    assert out.mdp.num_successors == int((T > 0).sum(-1).max())
    if name == "lake-slippery":
        rows = [row for r in env.P.values() for row in r.values()]
        assert any(len({e[1] for e in row}) < len(row) for row in rows)  # duplicates exist
        again = from_gymnasium(env, terminal=terminal, dense=True)
        assert not again.mdp.is_sparse
        np.testing.assert_array_equal(np.asarray(again.mdp.transitions), dense)


@pytest.mark.parametrize("terminal", ["keep", "absorb"])
@pytest.mark.parametrize("name", ["lake-slippery", "cliff", "taxi"])
def test_value_iteration_matches_episodic_value_iteration_on_p(name, terminal):
    env = ENVS[name]()
    S = env.observation_space.n
    out = from_gymnasium(env, terminal=terminal)
    V, Q = planning.value_iteration(out.mdp, out.reward, GAMMA, tol=1e-12)
    V, Q = np.asarray(V), np.asarray(Q)
    ref = episodic_q(env, GAMMA)
    # "absorb" keeps every state's own row; "keep" ignores rows that no episode uses.
    acting = np.arange(S) if terminal == "absorb" else live_states(env)
    if name == "taxi" and terminal == "keep":
        # Taxi's 500 states: 300 with the passenger waiting, 100 with it aboard, and 100 with
        # it delivered (where no episode is; the rows of those states are never used).
        assert len(acting) == 400
    np.testing.assert_allclose(Q[acting], ref[acting], atol=1e-8)
    # Nothing is collected after an episode ends.
    np.testing.assert_allclose(V[out.terminal], 0.0, atol=1e-12)
    assert abs(V[out.absorbing]) < 1e-12


@pytest.mark.parametrize("name", ["lake-slippery", "cliff", "taxi"])
def test_recorded_episodes_are_paths_of_the_mdp(name):
    """Gymnasium's episodes end with the terminal observation: with ``terminal="keep"`` every
    recorded step is possible; with ``"absorb"`` exactly the final step of each terminated
    episode is not (it would enter the absorbing state instead).  The episodes are recorded
    in the environment itself, half the actions greedy (so that episodes end), half random."""
    env = ENVS[name]()
    greedy = episodic_q(env, GAMMA).argmax(1)
    rng = np.random.default_rng(0)
    states, actions, ended = [], [], 0
    for episode in range(20):
        s, _ = env.reset(seed=episode)
        path, acts = [int(s)], []
        for _ in range(100):
            a = int(greedy[s] if rng.random() < 0.5 else rng.integers(env.action_space.n))
            s, _, terminated, truncated, _ = env.step(a)
            path.append(int(s))
            acts.append(a)
            if terminated or truncated:
                ended += bool(terminated)
                break
        states.append(path)
        actions.append(acts)
    demos = Trajectories.from_sequences(states, actions)
    assert ended >= 10
    assert demos.impossible_steps(from_gymnasium(env).mdp).shape == (0, 2)
    bad = demos.impossible_steps(from_gymnasium(env, terminal="absorb").mdp)
    assert len(bad) == ended
    lengths = np.asarray(demos.lengths)
    assert np.all(bad[:, 1] == lengths[bad[:, 0]] - 2)


def test_coordinates_and_initial_distribution():
    lake = from_gymnasium(FrozenLakeEnv(map_name="8x8"))
    xy = np.asarray(lake.mdp.coords)
    # State 9 is row 1, column 1 of the 8x8 map; y points up as the map is drawn.
    np.testing.assert_array_equal(xy[9], [1.0, 6.0])
    np.testing.assert_allclose(xy[lake.absorbing], xy[lake.terminal].mean(0))
    cliff = from_gymnasium(CliffWalkingEnv())
    np.testing.assert_array_equal(np.asarray(cliff.mdp.coords)[[36, 47]], [[0, 0], [11, 0]])
    assert float(cliff.mdp.initial[36]) == 1.0
    assert from_gymnasium(TaxiEnv()).mdp.coords is None
    assert from_gymnasium(TaxiEnv(), coords=None).mdp.coords is None
    given = from_gymnasium(FrozenLakeEnv(), coords=np.arange(32.0).reshape(16, 2))
    assert given.mdp.coords.shape == (17, 2)
    # Another start distribution, and an environment id with gymnasium.make's arguments.
    start = np.eye(16)[3]
    custom = from_gymnasium("FrozenLake-v1", is_slippery=False, initial=start)
    np.testing.assert_array_equal(np.asarray(custom.mdp.initial), np.append(start, 0.0))
    np.testing.assert_array_equal(
        dense_of(custom.mdp), dense_of(from_gymnasium(FrozenLakeEnv(is_slippery=False)).mdp)
    )


class Corridor(gym.Env):
    """A tabular environment without ``initial_state_distrib``: two cells, the right one
    ends the episode; ``reset`` starts on the left."""

    def __init__(self, obs=None, act=None, P="default"):
        self.observation_space = gym.spaces.Discrete(2) if obs is None else obs
        self.action_space = gym.spaces.Discrete(2) if act is None else act
        if P == "default":
            P = {
                0: {0: [(1.0, 0, 0.0, False)], 1: [(0.5, 1, 1.0, True), (0.5, 0, 0.0, False)]},
                1: {0: [(1.0, 1, 0.0, True)], 1: [(1.0, 1, 0.0, True)]},
            }
        if P is not None:
            self.P = P

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}


def test_an_environment_without_a_start_distribution_starts_where_reset_does():
    out = from_gymnasium(Corridor())
    np.testing.assert_array_equal(np.asarray(out.mdp.initial), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(out.reward), [[0.0, 0.5], [0.0, 0.0], [0.0, 0.0]])
    assert out.terminal.tolist() == [1]


def test_a_terminating_move_into_a_state_also_occupied_mid_episode_goes_to_absorbing():
    """State 1 ends the episode when entered by action 1 but not by action 0: it cannot be a
    terminal observation, so the terminating move goes straight to the absorbing state and
    state 1 keeps its own dynamics."""
    P = {
        0: {0: [(1.0, 1, 0.0, False)], 1: [(1.0, 1, 1.0, True)]},
        1: {0: [(1.0, 0, 0.0, False)], 1: [(1.0, 1, 0.0, False)]},
    }
    out = from_gymnasium(Corridor(P=P))
    assert out.terminal.tolist() == [] and out.absorbing == 2
    np.testing.assert_array_equal(dense_of(out.mdp).argmax(-1), [[1, 2], [0, 1], [2, 2]])
    V, _ = planning.value_iteration(out.mdp, out.reward, GAMMA, tol=1e-12)
    np.testing.assert_allclose(np.asarray(V), [1.0, GAMMA, 0.0], atol=1e-9)


def test_bad_input():
    box = gym.spaces.Box(-1.0, 1.0, (2,))
    with pytest.raises(ValueError, match=r"env: expected .* Discrete observation_space.*Box"):
        from_gymnasium(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match=r"Discrete observation_space.*Tuple"):
        from_gymnasium(gym.make("Blackjack-v1"))
    with pytest.raises(ValueError, match=r"Discrete action_space.*Box"):
        from_gymnasium(Corridor(act=box))
    with pytest.raises(ValueError, match=r"start at 0"):
        from_gymnasium(Corridor(obs=gym.spaces.Discrete(2, start=1)))
    with pytest.raises(ValueError, match=r"env.unwrapped.P .*Corridor has no attribute P"):
        from_gymnasium(Corridor(P=None))
    with pytest.raises(ValueError, match=r"terminal: expected 'keep' or 'absorb', got 'drop'"):
        from_gymnasium(Corridor(), terminal="drop")
    with pytest.raises(ValueError, match=r"is_slippery: .* only with an environment id"):
        from_gymnasium(FrozenLakeEnv(), is_slippery=False)
    cases = [
        ({0: {0: [(1.0, 0, 0.0, False)], 1: [(1.0, 0, 0.0, False)]}}, r"one entry per state"),
        ({0: {0: [(1.0, 0, 0.0, False)]}, 1: {0: [], 1: []}}, r"P\[0\]: expected one entry"),
        (
            {0: {0: [(0.5, 0, 0.0, False)], 1: [(1.0, 0, 0.0, False)]}, 1: {0: [], 1: []}},
            r"P\[0\]\[0\]: expected transition probabilities that sum to 1, got 0.5",
        ),
        (
            {0: {0: [(1.0, 2, 0.0, False)], 1: [(1.0, 0, 0.0, False)]}, 1: {0: [], 1: []}},
            r"P\[0\]\[0\]\[0\]: expected a next state in \[0, 2\), got 2",
        ),
        (
            {0: {0: [(1.0, 0, float("nan"), False)], 1: []}, 1: {0: [], 1: []}},
            r"P\[0\]\[0\]\[0\]: expected a finite real reward",
        ),
        (
            {0: {0: [(1.0, 0, 0.0)], 1: []}, 1: {0: [], 1: []}},
            r"P\[0\]\[0\]\[0\]: expected \(prob, next_state, reward, terminated\)",
        ),
    ]
    for P, message in cases:
        with pytest.raises(ValueError, match=message):
            from_gymnasium(Corridor(P=P))
    with pytest.raises(ValueError, match=r"initial: expected a distribution \[2\]"):
        from_gymnasium(Corridor(), initial=[1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"coords: expected shape \[2, d\]"):
        from_gymnasium(Corridor(), coords=np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"coords: expected 'auto', None or an array"):
        from_gymnasium(Corridor(), coords="grid")


@pytest.mark.slow
def test_ddbnirl_s_finds_the_goal_of_a_frozenlake_expert():
    """An expert planned on ``env.P`` walks shortest paths to the goal; ddBNIRL-S, fitted on
    four demonstrations in the converted MDP, puts its subgoal on the goal and predicts the
    expert's actions at the states it saw."""
    env = FrozenLakeEnv(is_slippery=False)
    lake = from_gymnasium(env)
    goal = int(np.flatnonzero(env.desc.ravel() == b"G")[0])
    q = episodic_q(env, GAMMA)
    optimal = q >= q.max(1, keepdims=True) - 1e-9
    expert = np.vstack([optimal / optimal.sum(1, keepdims=True), np.full((1, 4), 0.25)])
    demos = sample_trajectories(jax.random.PRNGKey(0), lake.mdp, expert, 4, 7)
    states = np.asarray(demos.states)
    assert np.all(states[:, -1] == goal)  # six moves, the shortest way, and the goal is seen
    idata = fit(
        sg.ddbnirl_s_model,
        demos,
        mdp=lake.mdp,
        discount=GAMMA,
        num_samples=100,
        num_warmup=50,
        num_chains=1,
        seed=0,
        progress_bar=False,
    )
    acting = np.setdiff1d(np.unique(states), lake.terminal)
    subgoal = idata.assignments["subgoal"].values.reshape(-1, lake.mdp.num_states)
    on_goal = (subgoal[:, acting] == goal).mean(0)
    # Measured 0.75-0.91 (0.97-0.98 next to the goal, where only the goal explains the
    # step); the prior puts 1/17 on each state.
    assert on_goal.min() > 0.5, dict(zip(acting.tolist(), on_goal.round(2), strict=True))
    assert on_goal[acting == goal - 1][0] > 0.9
    pi = predictive_policy(idata)
    best = pi[acting].argmax(1)
    assert np.all(optimal[acting, best]), (acting, best)
