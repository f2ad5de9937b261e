"""Part II subgoal models through `fit`: the kernels against enumerated exact posteriors
(partition and table subgoals jointly), the β block against quadrature, the model's log
density against the kernel's collapsed joint, the subgoal tables against a NumPy planner,
and bad input."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from numpyro import handlers
from numpyro.infer.util import log_density
from scipy.special import gammaln, logsumexp
from scipy.stats import gamma as gamma_dist
from stats_helpers import canon, chi_square_pvalue, set_partitions

from behaviorzoo.datasets import MDP, Trajectories, gridworld
from behaviorzoo.inference import fit, planning, predictive_policy
from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs, kernel_for
from behaviorzoo.inference.numpyro.trace import read_model
from behaviorzoo.inference.samplers import collapsed, partition
from behaviorzoo.models import priors
from behaviorzoo.models import subgoal as sg

FALSE_ALARM = 1e-3
GAMMA = 0.8
BETA = 2.0


def tiny():
    rng = np.random.default_rng(5)
    T = rng.dirichlet(np.ones(3) * 0.6, size=(3, 2))
    mdp = MDP(transitions=T, coords=np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    demos = Trajectories(
        states=np.array([[0, 1, 2], [2, 1, 0]]),
        actions=np.array([[0, 1, 1], [1, 0, 0]]),
        mask=np.array([[True, True, False], [True, True, True]]),
    )
    return mdp, demos


STEPS = [(0, 0, 0, 0), (1, 1, 0, 1), (2, 1, 1, 0), (1, 0, 1, 1), (0, 0, 1, 2)]  # s, a, traj, t


def numpy_q(T, goal, gamma, iters=2000):
    S, A, _ = T.shape
    R = (np.arange(S) == goal).astype(float)
    V = np.zeros(S)
    for _ in range(iters):
        Q = R[:, None] + gamma * T @ V
        V = Q.max(1)
    return Q


def numpy_loglik(mdp, beta=BETA, likelihood="normalized", tables=None):
    """``ℓ[n, g] = log p(a_n | s_n, g)`` for the STEPS, all three candidates (plain NumPy)."""
    T = np.asarray(mdp.transitions)
    out = np.zeros((len(STEPS), 3))
    for g in range(3):
        Q = numpy_q(T, g, GAMMA) if tables is None else tables[g]
        if likelihood == "normalized":
            lo, hi = Q.min(1, keepdims=True), Q.max(1, keepdims=True)
            Q = np.where(hi - lo > 1e-9, (Q - lo) / np.maximum(hi - lo, 1e-300), 0.0)
        lp = beta * Q - logsumexp(beta * Q, axis=1, keepdims=True)
        for n, (s, a, _, _) in enumerate(STEPS):
            out[n, g] = lp[s, a]
    return out


def crp_log_prior(z, eta):
    sizes = np.bincount(z)
    M = len(z)
    return len(sizes) * np.log(eta) + gammaln(eta) - gammaln(eta + M) + gammaln(sizes).sum()


def _find(parent, a):
    while parent[a] != a:
        a = parent[a]
    return a


def link_partitions(lw):
    """Every link vector of a ddCRP with log weights ``lw [M, M]``: (canonical z, log prior)."""
    M = lw.shape[0]
    norm = logsumexp(lw, axis=1).sum()
    choices = [np.flatnonzero(np.isfinite(lw[i])) for i in range(M)]
    for links in itertools.product(*choices):
        parent = list(range(M))
        for i, j in enumerate(links):
            parent[_find(parent, i)] = _find(parent, j)
        yield (
            canon([_find(parent, i) for i in range(M)]),
            sum(lw[i, j] for i, j in enumerate(links)) - norm,
        )


def exact_joint(partitions, customer_loglik):
    """``p(z, g | D)`` over canonical partitions and per-customer subgoal vectors (G = 3)."""
    out = {}
    for z, lp in partitions:
        K = max(z) + 1
        for goals in itertools.product(range(3), repeat=K):
            v = lp + K * np.log(1 / 3)
            for i, k in enumerate(z):
                v += customer_loglik[i, goals[k]]
            key = (z, tuple(goals[k] for k in z))
            out[key] = np.logaddexp(out.get(key, -np.inf), v)
    keys = list(out)
    v = np.array([out[k] for k in keys])
    return keys, np.exp(v - logsumexp(v))


def merge_partitions(pairs):
    acc = {}
    for z, lp in pairs:
        acc[z] = np.logaddexp(acc.get(z, -np.inf), lp)
    return list(acc.items())


ETA = 0.8
DECAY = priors.ExponentialDecay(1.3)
DIST_S = np.array([[0.0, 1.0, 2.5], [1.0, 0.0, 1.2], [2.5, 1.2, 0.0]])


def bnirl_case(mdp):
    ll = numpy_loglik(mdp)
    parts = [(z, crp_log_prior(np.array(z), ETA)) for z in set_partitions(len(STEPS))]
    return ll, parts


def ddbnirl_s_case(mdp, relative=False):
    ll_steps = numpy_loglik(mdp)
    ll = np.zeros((3, 3))
    for n, (s, *_) in enumerate(STEPS):
        ll[s] += ll_steps[n]
    lw = np.array(DECAY.log_weight(DIST_S))
    # relative_self_weight: eta times the state's strongest link, exp(-min_j d_ij / scale)
    others = np.where(np.eye(3, dtype=bool), np.inf, DIST_S)
    np.fill_diagonal(lw, np.log(ETA) - (others.min(1) / DECAY.scale if relative else 0.0))
    return ll, merge_partitions(link_partitions(lw))


def ddbnirl_t_case(mdp):
    ll = numpy_loglik(mdp)
    traj = np.array([s[2] for s in STEPS])
    time = np.array([s[3] for s in STEPS])
    lag = time[:, None] - time[None, :]
    ok = (traj[:, None] == traj[None, :]) & (lag > 0)
    lw = np.where(ok, np.asarray(DECAY.log_weight(np.where(ok, lag, 0.0))), -np.inf)
    np.fill_diagonal(lw, np.log(ETA))
    return ll, merge_partitions(link_partitions(lw))


CASES = {
    "bnirl": (sg.bnirl_model, {"concentration": ETA}, bnirl_case),
    "ddbnirl_s": (
        sg.ddbnirl_s_model,
        {"self_weight": ETA, "decay": DECAY, "distances": DIST_S},
        ddbnirl_s_case,
    ),
    "ddbnirl_s_relative_eta": (
        sg.ddbnirl_s_model,
        {"self_weight": ETA, "decay": DECAY, "distances": DIST_S, "relative_self_weight": True},
        lambda mdp: ddbnirl_s_case(mdp, relative=True),
    ),
    "ddbnirl_t": (sg.ddbnirl_t_model, {"self_weight": ETA, "decay": DECAY}, ddbnirl_t_case),
}


def _fit_many(model, demos, mdp, seed=2, **kwargs):
    return fit(
        model,
        demos,
        mdp=mdp,
        discount=GAMMA,
        num_samples=1,
        num_warmup=20,
        num_chains=4000,
        chain_method="vectorized",
        seed=seed,
        progress_bar=False,
        **kwargs,
    )


@pytest.mark.parametrize("name", list(CASES))
def test_joint_posterior_over_partition_and_subgoals_matches_enumeration(name):
    model, kwargs, case = CASES[name]
    mdp, demos = tiny()
    ll, parts = case(mdp)
    keys, probs = exact_joint(parts, ll)
    idata = _fit_many(model, demos, mdp, beta=BETA, **kwargs)
    z = idata.assignments["partition"].values[:, 0]
    goals = idata.assignments["subgoal"].values[:, 0]
    index = {k: i for i, k in enumerate(keys)}
    counts = np.zeros(len(keys))
    for zi, gi in zip(z, goals, strict=True):
        counts[index[(canon(zi), tuple(int(v) for v in gi))]] += 1
    assert chi_square_pvalue(counts, probs) > FALSE_ALARM
    # The Rao-Blackwellised subgoal posterior of every customer agrees with the exact one.
    exact = np.zeros((len(ll), 3))
    for (_, g), p in zip(keys, probs, strict=True):
        exact[np.arange(len(ll)), list(g)] += p
    got = idata.predictive["subgoal_posterior"].values
    assert np.abs(got - exact).max() < 0.04


def test_beta_block_matches_quadrature():
    """β ~ Gamma(2, 1) under BNIRL: the sampled marginal of β against numerical quadrature."""
    mdp, demos = tiny()
    prior = dist.Gamma(2.0, 1.0)
    grid = np.linspace(1e-3, 12.0, 1200)
    qn = []  # normalised Q rows of every step under every goal: [N, G, A]
    for g in range(3):
        Q = numpy_q(np.asarray(mdp.transitions), g, GAMMA)
        lo, hi = Q.min(1, keepdims=True), Q.max(1, keepdims=True)
        qn.append(np.where(hi - lo > 1e-9, (Q - lo) / np.maximum(hi - lo, 1e-300), 0.0))
    qn = np.stack([[qn[g][s] for g in range(3)] for s, *_ in STEPS])
    acts = np.array([a for _, a, *_ in STEPS])
    bq = grid[:, None, None, None] * qn[None]  # [B, N, G, A]
    ll = np.take_along_axis(bq, acts[None, :, None, None], -1)[..., 0] - logsumexp(bq, -1)
    terms = []
    for z in set_partitions(len(STEPS)):
        oh = np.eye(max(z) + 1)[list(z)]  # [N, K]
        stats = np.einsum("nk,bng->bkg", oh, ll)
        lse = logsumexp(np.log(1 / 3) + stats, axis=2).sum(1)
        terms.append(crp_log_prior(np.array(z), ETA) + lse)
    log_post = gamma_dist.logpdf(grid, 2.0, scale=1.0) + logsumexp(np.stack(terms), axis=0)
    w = np.exp(log_post - log_post.max())
    cdf = np.cumsum(w) / w.sum()
    # Candidates in a non-sorted order: β's block must pair steps with their tables' subgoals
    # by candidate index, not by state (the posterior of β does not depend on the order).
    idata = _fit_many(
        sg.bnirl_model, demos, mdp, beta=prior, concentration=ETA, seed=4, candidates=[2, 0, 1]
    )
    draws = idata.posterior["beta"].values[:, 0]
    edges = np.interp(np.linspace(0, 1, 11)[1:-1], cdf, grid)
    counts = np.bincount(np.searchsorted(edges, draws), minlength=10)
    assert chi_square_pvalue(counts, np.full(10, 0.1)) > FALSE_ALARM


@pytest.mark.parametrize("name", ["bnirl", "ddbnirl_s", "ddbnirl_t"])
def test_model_log_density_marginalised_over_subgoals_equals_kernel_joint(name):
    model, kwargs, _ = CASES[name]
    mdp, demos = tiny()
    mkw = {"mdp": mdp, "discount": GAMMA, "beta": BETA, **kwargs}
    kernel, _ = kernel_for(model, (demos,), mkw)
    assert isinstance(kernel, CollapsedGibbs)
    problem = read_model(model, (demos,), mkw)
    spec, data = problem.spec, problem.data
    # A partition with two tables: labels (BNIRL's CRP) or links (ddCRPs).
    value = jnp.array(
        {"bnirl": [0, 0, 1, 1, 1], "ddbnirl_s": [0, 0, 2], "ddbnirl_t": [0, 0, 2, 2, 3]}[name]
    )
    labels = value if name == "bnirl" else priors.link_components(value)
    stats = spec.component.customer_stats(data.component, problem.params, None, spec.num_customers)
    ev = spec.component.log_evidence_fn(data.component, problem.params)
    pst = partition.init(labels, value, stats, spec.num_slots, ev)
    log_joint = collapsed.collapsed_log_joint(spec, data, problem.params, labels, value, None)
    site = problem.info["partition_site"]
    M = spec.num_slots
    occupied = np.flatnonzero(np.asarray(pst.table_sizes) > 0)
    assert len(occupied) == 2
    dens = []
    for goals in itertools.product(range(3), repeat=len(occupied)):
        g = np.zeros(M, np.int32)
        g[occupied] = goals
        lp, _ = log_density(model, (demos,), mkw, {site: value, "table_subgoal": jnp.asarray(g)})
        dens.append(float(lp))
    # An empty slot's subgoal is drawn from its prior and summed out: log 3 each.
    marginal = logsumexp(dens) + (M - len(occupied)) * np.log(3)
    np.testing.assert_allclose(marginal, float(log_joint), rtol=1e-6, atol=1e-8)


def test_subgoal_scores_against_numpy_value_iteration():
    mdp, _ = tiny()
    for likelihood in ("normalized", "bnirl"):
        got = sg.subgoal_scores(mdp, np.arange(3), discount=GAMMA, likelihood=likelihood)
        for g in range(3):
            Q = numpy_q(np.asarray(mdp.transitions), g, GAMMA)
            if likelihood == "normalized":
                lo, hi = Q.min(1, keepdims=True), Q.max(1, keepdims=True)
                Q = (Q - lo) / (hi - lo)
            np.testing.assert_allclose(got[g], Q, rtol=1e-5, atol=1e-6)


def test_normalized_likelihood_is_affine_invariant_over_random_rewards():
    """p(a|s) = softmax(β Q•) is unchanged by R → xR + y (x > 0), for random rewards."""
    rng = np.random.default_rng(0)
    mdp = gridworld(4, 3, actions=4, slip=0.2)
    for _ in range(20):
        r = rng.normal(size=mdp.num_states)
        x, y = np.exp(rng.normal()), rng.normal() * 5
        _, q1 = planning.value_iteration(mdp, jnp.asarray(r), 0.9)
        _, q2 = planning.value_iteration(mdp, jnp.asarray(x * r + y), 0.9)
        p1 = jax.nn.softmax(BETA * planning.normalized_q(q1), -1)
        p2 = jax.nn.softmax(BETA * planning.normalized_q(q2), -1)
        np.testing.assert_allclose(p1, p2, atol=1e-5)


def test_predictive_policy_covers_unvisited_states_and_generalises_spatially():
    """ddBNIRL-S predicts each region's subgoal policy at states no demonstration visited;
    BNIRL (no spatial context) predicts one mixture there."""
    mdp = gridworld(10, 1, actions=4)
    scores = sg.subgoal_scores(mdp, np.arange(10), discount=0.9)
    pol = np.asarray(jax.nn.softmax(sg.DEFAULT_BETA * scores, -1))
    goal_of = np.array([0] * 5 + [9] * 5)  # west half heads west, east half east
    rng = np.random.default_rng(1)
    states = np.array([[1, 2, 7, 8]] * 8)  # states 3..6 are never visited
    actions = np.array([[rng.choice(4, p=pol[goal_of[s], s]) for s in row] for row in states])
    demos = Trajectories(states=states, actions=actions)
    common = dict(mdp=mdp, num_samples=300, num_warmup=100, num_chains=2, progress_bar=False)
    pi = predictive_policy(fit(sg.ddbnirl_s_model, demos, self_weight=0.1, **common))
    pb = predictive_policy(fit(sg.bnirl_model, demos, **common))
    assert pi.shape == pb.shape == (10, 4)
    np.testing.assert_allclose(pi.sum(1), 1.0, atol=1e-6)
    truth = pol[goal_of, np.arange(10)]

    def error(p):  # total variation at the unvisited states next to the demonstrations
        return 0.5 * np.abs(p - truth)[[3, 6]].sum(1).mean()

    assert error(pi) < 0.3  # measured 0.20
    assert error(pi) + 0.12 < error(pb)  # BNIRL measured 0.42


# -- bad input ---------------------------------------------------------------------------------


def test_bad_input_gives_clear_errors():
    mdp, demos = tiny()
    states_only = Trajectories(states=np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="demos: subgoal models need state-action"):
        fit(sg.ddbnirl_s_model, states_only, mdp=mdp, num_samples=2, progress_bar=False)
    partly = Trajectories(states=np.array([[0, 1, 2]]), actions=np.array([[0, -1, 1]]))
    with pytest.raises(ValueError, match="MISSING_ACTION, the first at trajectory 0, t = 1"):
        fit(sg.bnirl_model, partly, mdp=mdp, num_samples=2, progress_bar=False)
    with pytest.raises(ValueError, match=r"candidates: expected state indices in \[0, 3\)"):
        fit(sg.bnirl_model, demos, mdp=mdp, candidates=[0, 5], num_samples=2, progress_bar=False)
    for beta in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="beta: expected a finite number > 0"):
            fit(sg.ddbnirl_t_model, demos, mdp=mdp, beta=beta, num_samples=2, progress_bar=False)
    with pytest.raises(ValueError, match="beta: expected a prior on"):
        fit(sg.bnirl_model, demos, mdp=mdp, beta=dist.Normal(0, 1), num_samples=2)
    with pytest.raises(ValueError, match="likelihood: expected one of"):
        fit(sg.bnirl_model, demos, mdp=mdp, likelihood="boltzmann", num_samples=2)
    with pytest.raises(ValueError, match="distances: expected 'hitting-time', 'grid'"):
        fit(sg.ddbnirl_s_model, demos, mdp=mdp, distances="manhattan", num_samples=2)


def test_unreachable_goal_gives_uniform_likelihood_not_nan():
    """State 2 is a trap that cannot be left; goals 0 and 1 are unreachable from it."""
    T = np.zeros((3, 2, 3))
    T[0, 0, 1] = T[0, 1, 0] = 1.0
    T[1, 0, 2] = T[1, 1, 0] = 1.0
    T[2, :, 2] = 1.0
    mdp = MDP(transitions=T)
    demos = Trajectories(states=np.array([[0, 1, 2, 2]]), actions=np.array([[0, 0, 1, 0]]))
    scores = sg.subgoal_scores(mdp, np.arange(3))
    np.testing.assert_array_equal(scores[0, 2], scores[0, 2, 0])  # all actions tie at the trap
    for model in (sg.bnirl_model, sg.ddbnirl_s_model, sg.ddbnirl_t_model):
        idata = fit(
            model, demos, mdp=mdp, num_samples=20, num_warmup=5, num_chains=1, progress_bar=False
        )
        pi = predictive_policy(idata)
        assert np.all(np.isfinite(pi)) and np.all(np.isfinite(idata.sample_stats.log_joint))
        np.testing.assert_allclose(pi[2], 0.5, atol=1e-6)  # uniform at the trap
    d = np.asarray(planning.hitting_time_distance(mdp))
    assert np.isinf(d[2, 0]) and not np.isnan(d).any()


def test_same_seed_same_result():
    mdp, demos = tiny()
    kw = {"num_samples": 30, "num_chains": 1, "seed": 3, "progress_bar": False}
    a = fit(sg.ddbnirl_t_model, demos, mdp=mdp, **kw)
    b = fit(sg.ddbnirl_t_model, demos, mdp=mdp, **kw)
    np.testing.assert_array_equal(a.assignments.partition.values, b.assignments.partition.values)
    np.testing.assert_array_equal(a.predictive.policy.values, b.predictive.policy.values)


def test_trace_marks_the_collapsed_site():
    mdp, demos = tiny()
    tr = handlers.trace(handlers.seed(sg.ddbnirl_s_model, 0)).get_trace(demos, mdp=mdp)
    assert tr["actions"]["infer"]["collapsed"] == "subgoal"
    assert tr["links"]["fn"].num_customers == 3  # customers are the states
    tr = handlers.trace(handlers.seed(sg.ddbnirl_t_model, 0)).get_trace(demos, mdp=mdp)
    assert tr["links"]["fn"].num_customers == 5  # customers are the observed steps


def geweke_subgoal(name, sweep_fn=partition.step, *, n=6000, rounds=12):
    """Geweke's successive-conditional check for a subgoal kernel: independent replicates
    start from all-singletons with prior subgoals (not from the prior, so a kernel that never
    moves cannot pass), then alternate "draw the actions from the likelihood" and "one kernel
    sweep (partition, then subgoals)".  A correct kernel keeps the joint invariant.

    Returns the chi-square p-value of the final partitions against the prior, and z-scores of
    statistics that depend on the partition, the subgoals and the actions together (the log
    likelihood of the actions, same table x same action) against draws from the model.
    """
    model, kwargs, case = CASES[name]
    mdp, demos = tiny()
    mkw = {"mdp": mdp, "discount": GAMMA, "beta": BETA, **kwargs}
    problem = read_model(model, (demos,), mkw)
    spec, comp = problem.spec, problem.data.component
    lik = handlers.trace(handlers.seed(model, 0)).get_trace(demos, **mkw)["actions"]["fn"]
    pfn, kind = spec.prior, spec.sweep
    M, T = spec.num_customers, spec.num_slots
    inputs = partition.sweep_inputs(pfn, problem.data.prior)
    log_pg = comp["log_prior_g"]
    ev = spec.component.log_evidence_fn(comp, problem.params)
    cust = comp["customer"]
    is_links = name != "bnirl"

    def labels_of(value):
        return priors.link_components(value) if is_links else value

    def stats(labels, goals, actions):
        per_goal = lik.goal_log_prob(actions)  # [steps, G]
        log_lik = per_goal[jnp.arange(actions.shape[0]), goals[labels[cust]]]
        tables = jax.ops.segment_sum(jax.ops.segment_sum(per_goal, cust, M), labels, T)
        same = labels[cust[0]] == labels[cust[1]]  # steps 0 and 1 may share a table in all
        return jnp.stack(
            [
                jnp.sum(log_lik),  # the actions under the sampled subgoals
                jnp.sum(ev(tables)),  # the actions under the partition, subgoals summed out
                (same & (actions[0] == actions[1])).astype(float),
            ]
        )

    def marginal(key):
        k_z, k_g, k_a = jax.random.split(key, 3)
        labels = labels_of(pfn.sample(k_z).astype(jnp.int32)).astype(jnp.int32)
        goals = jax.random.categorical(k_g, log_pg, shape=(T,))
        actions = SubgoalPolicyLike(lik, goals[labels[cust]]).sample(k_a)
        return stats(labels, goals, actions)

    def one(key):
        k_g, k_run = jax.random.split(key)
        singletons = jnp.arange(M, dtype=jnp.int32)
        goals = jax.random.categorical(k_g, log_pg, shape=(T,))

        def body(carry, key):
            labels, links, goals, _ = carry
            k_a, k_s, k_d = jax.random.split(key, 3)
            actions = SubgoalPolicyLike(lik, goals[labels[cust]]).sample(k_a).astype(jnp.int32)
            stats_ = jax.ops.segment_sum(lik.goal_log_prob(actions), cust, M)
            pst = partition.init(labels, links, stats_, T, ev)
            pst, _ = sweep_fn(kind, k_s, pst, stats_, ev, **inputs)
            goals = jax.random.categorical(k_d, log_pg + pst.table_stats)
            return (pst.labels, pst.links, goals, actions), None

        start = (singletons, singletons, goals, jnp.zeros(cust.shape[0], jnp.int32))
        (labels, _, goals, actions), _ = jax.lax.scan(body, start, jax.random.split(k_run, rounds))
        return labels, stats(labels, goals, actions)

    z, g_succ = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(7), n))
    g_prior = np.asarray(jax.jit(jax.vmap(marginal))(jax.random.split(jax.random.PRNGKey(8), n)))
    g_succ = np.asarray(g_succ)
    _, parts = case(mdp)
    keys = [k for k, _ in parts]
    probs = np.exp(np.array([lp for _, lp in parts]))
    probs = probs / probs.sum()
    index = {k: i for i, k in enumerate(keys)}
    counts = np.zeros(len(keys))
    for zi in np.asarray(z):
        counts[index[canon(zi)]] += 1
    zscores = (g_succ.mean(0) - g_prior.mean(0)) / np.sqrt(
        g_succ.var(0, ddof=1) / n + g_prior.var(0, ddof=1) / n
    )
    return chi_square_pvalue(counts, probs), zscores


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_geweke_successive_conditional_keeps_the_prior(name):
    """See :func:`geweke_subgoal`; three tests share the false-alarm rate (Bonferroni)."""
    from scipy.stats import norm

    p_value, z = geweke_subgoal(name)
    assert p_value > FALSE_ALARM / 3
    assert np.all(np.abs(z) < norm.isf(FALSE_ALARM / 3 / (2 * z.size))), z


def test_geweke_subgoal_check_fails_for_broken_kernels():
    """The harness of :func:`geweke_subgoal` has power: a partition sweep that never moves, and
    one that ignores the actions (zero statistics: the prior partition, and subgoals drawn from
    their prior), each fail the test's own criterion, at a third of its draws."""
    from scipy.stats import norm

    def stuck(kind, key, pst, stats, ev, **inputs):
        return pst, None

    def ignores_data(kind, key, pst, stats, ev, **inputs):
        zero = jnp.zeros_like(stats)
        return partition.step(kind, key, partition.refresh(pst, zero, ev), zero, ev, **inputs)

    for broken in (stuck, ignores_data):
        p_value, z = geweke_subgoal("ddbnirl_s", broken, n=2000)
        threshold = norm.isf(FALSE_ALARM / 3 / (2 * z.size))
        assert p_value <= FALSE_ALARM / 3 or np.max(np.abs(z)) >= threshold, (
            broken.__name__,
            p_value,
            z,
        )


def SubgoalPolicyLike(lik, goal):
    """The model's likelihood with the steps' subgoals replaced (same scores, β, states)."""
    from behaviorzoo.models.distributions import SubgoalPolicy

    return SubgoalPolicy(lik.scores, lik.beta, lik.state, goal)


def test_soft_q_scores_against_numpy_soft_value_iteration():
    """q="soft": the log-sum-exp Q (temperature τ) feeds the same likelihoods."""
    mdp, _ = tiny()
    T = np.asarray(mdp.transitions)
    tau = 0.5
    got = sg.subgoal_scores(
        mdp, np.arange(3), discount=GAMMA, likelihood="bnirl", q="soft", temperature=tau
    )
    for g in range(3):
        R = (np.arange(3) == g).astype(float)
        V = np.zeros(3)
        for _ in range(3000):
            Q = R[:, None] + GAMMA * T @ V
            V = tau * logsumexp(Q / tau, axis=1)
        np.testing.assert_allclose(got[g], Q, rtol=1e-4, atol=1e-5)


def _trace(model, demos, **kwargs):
    return handlers.trace(handlers.seed(model, rng_seed=0)).get_trace(demos, **kwargs)


def test_score_tables_are_planned_at_each_trace_or_passed_in(monkeypatch):
    """No hidden cache: every trace of a subgoal model plans its tables, unless the caller
    passes the tables it planned (``scores=``), which gives the model the same tables."""
    mdp, demos = tiny()
    calls = []
    real = planning.subgoal_q_values

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(planning, "subgoal_q_values", counted)
    planned = [_trace(sg.bnirl_model, demos, mdp=mdp, discount=GAMMA) for _ in range(2)]
    assert len(calls) == 2
    scores = sg.score_tables(mdp, np.arange(3), discount=GAMMA)
    assert len(calls) == 3
    given = _trace(sg.bnirl_model, demos, mdp=mdp, discount=GAMMA, scores=scores)
    assert len(calls) == 3
    np.testing.assert_array_equal(
        np.asarray(given["actions"]["fn"].scores), np.asarray(planned[0]["actions"]["fn"].scores)
    )
    np.testing.assert_array_equal(scores.tables, sg.subgoal_scores(mdp, [0, 1, 2], discount=GAMMA))


def test_passed_in_scores_give_the_same_fit_and_must_match_the_settings():
    mdp, demos = tiny()
    kw = dict(num_samples=15, num_warmup=5, num_chains=1, seed=4, progress_bar=False)
    scores = sg.score_tables(mdp, np.arange(3), discount=GAMMA)
    a = fit(sg.ddbnirl_s_model, demos, mdp=mdp, discount=GAMMA, **kw)
    b = fit(sg.ddbnirl_s_model, demos, mdp=mdp, discount=GAMMA, scores=scores, **kw)
    np.testing.assert_array_equal(a.assignments["partition"], b.assignments["partition"])
    np.testing.assert_array_equal(a.predictive["policy"], b.predictive["policy"])
    with pytest.raises(ValueError, match="discount: the scores were planned with discount=0.8"):
        _trace(sg.ddbnirl_s_model, demos, mdp=mdp, scores=scores)
    with pytest.raises(ValueError, match="likelihood: the scores were planned with"):
        _trace(sg.bnirl_model, demos, mdp=mdp, discount=GAMMA, likelihood="bnirl", scores=scores)
    with pytest.raises(ValueError, match=r"scores: planned for the candidates \[0, 1, 2\]"):
        _trace(sg.bnirl_model, demos, mdp=mdp, discount=GAMMA, candidates=[0, 2], scores=scores)
    with pytest.raises(ValueError, match="scores: expected the SubgoalScores"):
        _trace(sg.bnirl_model, demos, mdp=mdp, discount=GAMMA, scores=scores.tables)


def test_prior_given_with_the_default_priors_options_is_an_error():
    """``prior=`` replaces the default prior; an option of the default prior given as well is
    named, with which to keep, instead of being ignored."""
    mdp, demos = tiny()
    N = int(np.asarray(demos.mask).sum())
    ddcrp_states = priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(2.0), DIST_S)
    cases = [
        (sg.bnirl_model, priors.ChineseRestaurantProcess(N), {"concentration": 2.0}),
        (sg.ddbnirl_s_model, ddcrp_states, {"decay": priors.WindowDecay(1.0)}),
        (sg.ddbnirl_s_model, ddcrp_states, {"self_weight": 0.5, "distances": "grid"}),
        (sg.ddbnirl_s_model, ddcrp_states, {"relative_self_weight": True}),
        (sg.ddbnirl_t_model, None, {"self_weight": 0.5}),
    ]
    for model, prior, options in cases:
        if prior is None:
            steps = sg.observed_steps(demos, mdp)
            d = sg.sequential_distances(steps.trajectory, steps.time)
            prior = priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(3.0), d)
        names = ", ".join(options)
        with pytest.raises(ValueError, match=f"prior: given together with {names}.*keep prior="):
            _trace(model, demos, mdp=mdp, discount=GAMMA, prior=prior, **options)
        _trace(model, demos, mdp=mdp, discount=GAMMA, prior=prior)  # alone: fine


def test_prior_factories_get_the_customers_and_their_points():
    """Every subgoal model calls a prior factory as ``prior(num_customers, points)``, the same
    call as the policy-recognition models."""
    mdp, demos = tiny()
    steps = sg.observed_steps(demos, mdp)
    N = steps.state.shape[0]
    coords = np.asarray(mdp.coords)
    seen = {}

    def factory(name, make):
        def prior(num_customers, points):
            seen[name] = (num_customers, np.asarray(points))
            return make(num_customers)

        return prior

    d_t = sg.sequential_distances(steps.trajectory, steps.time)
    _trace(sg.bnirl_model, demos, mdp=mdp, prior=factory("bnirl", priors.ChineseRestaurantProcess))
    _trace(
        sg.ddbnirl_s_model,
        demos,
        mdp=mdp,
        prior=factory("s", lambda n: priors.ChineseRestaurantProcess(n, 0.5)),
    )
    _trace(
        sg.ddbnirl_t_model,
        demos,
        mdp=mdp,
        prior=factory("t", lambda n: priors.DistanceDependentCRP(1.0, DECAY, d_t)),
    )
    assert seen["bnirl"][0] == N and np.array_equal(seen["bnirl"][1], coords[steps.state])
    assert seen["s"][0] == 3 and np.array_equal(seen["s"][1], coords)
    assert seen["t"][0] == N and np.array_equal(seen["t"][1], coords[steps.state])
