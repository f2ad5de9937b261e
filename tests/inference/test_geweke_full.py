"""Geweke (2004) tests of the *full* collapsed kernel, as ``CollapsedGibbs`` runs it.

The other Geweke tests check one block at a time (a partition sweep, the latent-action sweep,
a subgoal sweep with fixed parameters).  Here one iteration is everything a user's ``fit``
runs -- the partition sweep, the split-merge move, the latent-action sweeps (Part I), a slice
step for every parameter that carries a prior, and the table draws (Part II) -- read from the
model file by :func:`~behaviorzoo.inference.numpyro.trace.read_model`, hyperpriors included:

* Part I, the DPMM (``policy_recognition.dpmm_model``) with priors on the Dirichlet
  concentration ``α`` and the CRP concentration ``γ``;
* Part II, BNIRL (``subgoal.bnirl_model``) with priors on the rationality ``β`` and the CRP
  concentration.

Marginal-conditional simulator: independent forward draws of the whole model -- parameters,
partition, table parameters, data -- written here in NumPy from the model's story, not from
the library's samplers.  Successive-conditional simulator: chains that alternate "redraw the
data given the latent variables" and one kernel iteration given the data.  If the kernel
leaves the posterior invariant, the chains' stationary distribution is the joint prior, so
every test function (number of tables, the parameters, data statistics, statistics that
couple the partition with the data, and the collapsed log joint) has the same mean under both
simulators.  The chains start far from typical values (every customer alone, parameters at 1)
and drop a burn-in, so a kernel that never moves cannot pass; their draws are autocorrelated,
so standard errors come from batch means (:func:`stats_helpers.geweke_z`).  The log joint's
reference values come from a NumPy formula of their own, so they also check the kernel's.

Every test function is compared at one declared false-alarm rate (Bonferroni over the
statistics and the two tests, Student-t reference for the batch-means error).  A third test
breaks the split-merge move on purpose and checks that the same harness then fails.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from scipy import stats
from scipy.special import gammaln, logsumexp
from stats_helpers import geweke_z

from behaviorzoo.datasets import MDP, Trajectories
from behaviorzoo.inference.numpyro.trace import read_model
from behaviorzoo.inference.samplers import collapsed, partition, split_merge
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import priors
from behaviorzoo.models import subgoal as sg

FALSE_ALARM = 1e-3
NUM_TESTS = 2  # the false-alarm rate is shared by the tests of this module

# Gamma(shape, rate) hyperpriors of the models below.
ALPHA_PRIOR = (2.0, 2.0)  # Dirichlet concentration (Part I)
CRP_PRIOR = (2.0, 2.0)  # CRP concentration (both)
BETA_PRIOR = (4.0, 1.0)  # rationality (Part II)


class GewekeCase(NamedTuple):
    """A model read as the kernel sees it, with the two simulators' model-specific parts.

    ``forward(rng, n) -> [n, k]``: test functions of ``n`` independent draws of the model
    (NumPy).  ``redraw(key, state) -> (state, observed)``: new data given the state's latent
    variables, put into the state.  ``test_functions(state, observed) -> [k]``.
    """

    names: tuple[str, ...]
    spec: collapsed.CollapsedSpec
    data: collapsed.CollapsedData
    params: dict
    forward: Any
    redraw: Any
    test_functions: Any


def _gamma(rng, shape_rate, n):
    shape, rate = shape_rate
    return rng.gamma(shape, 1.0 / rate, size=n)


def _gamma_log_pdf(x, shape_rate):
    shape, rate = shape_rate
    return stats.gamma.logpdf(x, shape, scale=1.0 / rate)


def _categorical(rng, log_p):
    """One draw per row of ``log_p [..., K]`` (Gumbel-max)."""
    return np.argmax(log_p + rng.gumbel(size=log_p.shape), -1)


def _crp_labels(rng, concentration, num_customers):
    """``[n, M]`` table labels (in order of first occurrence) of ``n`` CRP draws, seated one
    customer at a time: an occupied table ``k`` with weight ``m_k``, a new one with ``γ``."""
    n = concentration.shape[0]
    labels = np.zeros((n, num_customers), int)
    sizes = np.zeros((n, num_customers + 1))
    rows = np.arange(n)
    for i in range(num_customers):
        num_tables = (sizes > 0).sum(1)
        w = sizes.copy()
        w[rows, num_tables] = concentration
        with np.errstate(divide="ignore"):  # empty slots: weight 0
            labels[:, i] = _categorical(rng, np.log(w))
        sizes[rows, labels[:, i]] += 1
    return labels


def _crp_log_prob(labels, concentration):
    M = labels.shape[1]
    sizes = np.stack([(labels == k).sum(1) for k in range(M)], 1)
    occupied = sizes > 0
    return (
        occupied.sum(1) * np.log(concentration)
        + gammaln(concentration)
        - gammaln(concentration + M)
        + np.where(occupied, gammaln(np.maximum(sizes, 1)), 0.0).sum(1)
    )


def _with_component_data(spec, state, component_data):
    """The state with new component data: customer and table statistics recomputed, the
    latent variables, parameters and table draws kept."""
    comp, params = spec.component, state.params
    stats_ = comp.customer_stats(component_data, params, state.latent, spec.num_customers)
    ev = comp.log_evidence_fn(component_data, params)
    pst = partition.init(state.partition.labels, state.partition.links, stats_, spec.num_slots, ev)
    data = state.data._replace(component=component_data)
    return state._replace(partition=pst, stats=stats_, data=data)


# -- Part I: the DPMM of local policies ------------------------------------------------------
def dpmm_case() -> GewekeCase:
    """Customers are the ``S = 4`` states of a random MDP with ``A = 2`` actions; three steps
    start at every state (trajectories of length 2), their actions latent, their successors
    the data."""
    S, A = 4, 2
    rng = np.random.default_rng(3)
    T = rng.dirichlet(np.full(S, 0.5), size=(S, A))
    mdp = MDP(transitions=T, coords=np.c_[np.arange(S), np.zeros(S)].astype(float))
    source = np.repeat(np.arange(S), 3)
    N = source.size
    demos = Trajectories(states=np.c_[source, np.zeros(N, int)])
    alpha, concentration = dist.Gamma(*ALPHA_PRIOR), dist.Gamma(*CRP_PRIOR)
    problem = read_model(
        pr.dpmm_model, (demos,), {"mdp": mdp, "alpha": alpha, "concentration": concentration}
    )
    spec = problem.spec
    assert spec.hyper_names == ("alpha", "concentration") and spec.split_merge_moves > 0
    comp = problem.data.component
    steps = np.flatnonzero(np.asarray(comp["latent"]))  # the flat steps with a successor
    assert np.array_equal(np.asarray(comp["customer"])[steps], source)
    log_T = jnp.log(jnp.asarray(T))

    def log_lik(next_state):
        return jnp.zeros_like(comp["log_lik"]).at[steps].set(log_T[source, :, next_state])

    # The data enter the kernel only through log T(s' | s, a): this is the model's reading.
    np.testing.assert_allclose(log_lik(jnp.zeros(N, int)), comp["log_lik"])

    names = (
        "tables",
        "alpha",
        "log alpha",
        "concentration",
        "log concentration",
        "steps at state 0 act alike",
        "steps at state 0 move alike",
        "moves that stay",
        "same table x same action",
        "log joint",
    )

    def test_functions(labels, alpha, conc, action, next_state, log_joint, xp):
        num_tables = xp.stack([(labels == k).any(-1) for k in range(S)], -1).sum(-1)
        return xp.stack(
            [
                num_tables,
                alpha,
                xp.log(alpha),
                conc,
                xp.log(conc),
                action[..., 0] == action[..., 1],
                next_state[..., 0] == next_state[..., 1],
                (next_state == source).mean(-1),
                (labels[..., 0] == labels[..., 1]) & (action[..., 0] == action[..., 2]),
                log_joint,
            ],
            -1,
        ).astype(float)

    def forward(rng, n):
        conc = _gamma(rng, CRP_PRIOR, n)
        alpha = _gamma(rng, ALPHA_PRIOR, n)
        labels = _crp_labels(rng, conc, S)
        # θ_k ~ Dir(α 1_A) via log-gamma draws (Gamma(α) = Gamma(α + 1) U^(1/α)): no
        # underflow to an all-zero row for small α.
        log_g = np.log(rng.gamma(alpha[:, None, None] + 1, size=(n, S, A)))
        log_g += np.log(rng.uniform(size=(n, S, A))) / alpha[:, None, None]
        log_theta = log_g - logsumexp(log_g, -1, keepdims=True)
        table = np.take_along_axis(labels, np.broadcast_to(source, (n, N)), 1)
        action = _categorical(rng, np.take_along_axis(log_theta, table[..., None], 1))
        next_state = _categorical(rng, np.log(T[source, action]))
        # The collapsed log joint: hyperpriors, CRP, Dirichlet-multinomial per table, moves.
        counts = np.zeros((n, S, A))
        np.add.at(counts, (np.arange(n)[:, None], table, action), 1.0)
        a = alpha[:, None, None]
        evidence = (gammaln(A * a[..., 0]) - gammaln(A * a[..., 0] + counts.sum(-1))).sum(-1)
        evidence += (gammaln(a + counts) - gammaln(a)).sum((-1, -2))
        log_joint = (
            _gamma_log_pdf(alpha, ALPHA_PRIOR)
            + _gamma_log_pdf(conc, CRP_PRIOR)
            + _crp_log_prob(labels, conc)
            + evidence
            + np.log(T[source, action, next_state]).sum(-1)
        )
        return test_functions(labels, alpha, conc, action, next_state, log_joint, np)

    def redraw(key, state):
        action = state.latent[steps]
        next_state = jax.random.categorical(key, log_T[source, action])
        new = _with_component_data(spec, state, {**comp, "log_lik": log_lik(next_state)})
        return new, next_state

    def chain_functions(state, next_state):
        p = state.params
        return test_functions(
            state.partition.labels,
            p["alpha"],
            p["concentration"],
            state.latent[steps],
            next_state,
            state.log_joint,
            jnp,
        )

    return GewekeCase(names, spec, problem.data, problem.params, forward, redraw, chain_functions)


# -- Part II: BNIRL -----------------------------------------------------------------------
def bnirl_case() -> GewekeCase:
    """Customers are ``N = 6`` observed steps of a random MDP with ``S = 4`` states (every
    state a candidate subgoal) and ``A = 3`` actions; their actions are the data."""
    S, A = 4, 3
    rng = np.random.default_rng(5)
    mdp = MDP(
        transitions=rng.dirichlet(np.full(S, 0.4), size=(S, A)),
        coords=np.c_[np.arange(S), np.zeros(S)].astype(float),
    )
    states = np.array([[0, 1, 2], [3, 0, 1]])
    demos = Trajectories(states=states, actions=np.zeros_like(states))
    N = states.size
    beta, concentration = dist.Gamma(*BETA_PRIOR), dist.Gamma(*CRP_PRIOR)
    problem = read_model(
        sg.bnirl_model,
        (demos,),
        {
            "mdp": mdp,
            "discount": 0.8,
            "beta": beta,
            "prior": priors.ChineseRestaurantProcess(N, concentration),
        },
    )
    spec = problem.spec
    assert spec.hyper_names == ("beta", "concentration") and spec.split_merge_moves > 0
    comp = problem.data.component
    scores = np.asarray(comp["scores"])  # [G, S, A]
    G = scores.shape[0]
    step_state = np.asarray(comp["state"])
    assert np.array_equal(step_state, states.reshape(-1))
    assert np.allclose(np.asarray(comp["log_prior_g"]), -np.log(G))
    scores_j = jnp.asarray(scores)

    names = (
        "tables",
        "beta",
        "log beta",
        "concentration",
        "log concentration",
        "steps at state 0 act alike",
        "actions 0",
        "log likelihood under the subgoals",
        "same table x same action",
        "log joint",
    )

    def test_functions(labels, goal, beta, conc, action, log_joint, xp):
        num_tables = xp.stack([(labels == k).any(-1) for k in range(N)], -1).sum(-1)
        step_goal = xp.take_along_axis(goal, labels, -1)  # [..., N]
        logits = beta[..., None, None] * xp.asarray(scores)[step_goal, step_state]  # [.., N, A]
        log_p = logits - _logsumexp(logits, xp)[..., None]
        log_lik = xp.take_along_axis(log_p, action[..., None], -1)[..., 0].sum(-1)
        return xp.stack(
            [
                num_tables,
                beta,
                xp.log(beta),
                conc,
                xp.log(conc),
                action[..., 0] == action[..., 4],
                (action == 0).mean(-1),
                log_lik,
                (labels[..., 0] == labels[..., 4]) & (action[..., 0] == action[..., 4]),
                log_joint,
            ],
            -1,
        ).astype(float)

    def forward(rng, n):
        conc = _gamma(rng, CRP_PRIOR, n)
        beta = _gamma(rng, BETA_PRIOR, n)
        labels = _crp_labels(rng, conc, N)
        goal = rng.integers(0, G, size=(n, N))  # one uniform subgoal per table slot
        step_goal = np.take_along_axis(goal, labels, 1)
        logits = beta[:, None, None] * scores[step_goal, step_state]
        action = _categorical(rng, logits - logsumexp(logits, -1, keepdims=True))
        # The collapsed log joint: hyperpriors, CRP, per table log Σ_g p(g) Π p(a | s, g).
        per_goal = beta[:, None, None, None] * scores[:, step_state]  # [n, G, N, A]
        per_goal = per_goal - logsumexp(per_goal, -1, keepdims=True)
        step_ll = np.take_along_axis(per_goal, action[:, None, :, None], -1)[..., 0]
        evidence = np.zeros(n)
        for k in range(N):
            member = labels == k  # [n, N]
            table_ll = (step_ll * member[:, None, :]).sum(-1)  # [n, G]
            ev = logsumexp(table_ll - np.log(G), -1)
            evidence += np.where(member.any(1), ev, 0.0)
        log_joint = (
            _gamma_log_pdf(beta, BETA_PRIOR)
            + _gamma_log_pdf(conc, CRP_PRIOR)
            + _crp_log_prob(labels, conc)
            + evidence
        )
        return test_functions(labels, goal, beta, conc, action, log_joint, np)

    def redraw(key, state):
        goal = state.table_draws[state.partition.labels]
        logits = state.params["beta"] * scores_j[goal, step_state]
        action = jax.random.categorical(key, logits).astype(jnp.int32)
        return _with_component_data(spec, state, {**comp, "action": action}), action

    def chain_functions(state, action):
        p = state.params
        return test_functions(
            state.partition.labels,
            state.table_draws,
            p["beta"],
            p["concentration"],
            action,
            state.log_joint,
            jnp,
        )

    return GewekeCase(names, spec, problem.data, problem.params, forward, redraw, chain_functions)


def _logsumexp(x, xp):
    if xp is np:
        return logsumexp(x, -1)
    return jax.nn.logsumexp(x, -1)


CASES = {"dpmm": dpmm_case, "bnirl": bnirl_case}


def successive_conditional(case: GewekeCase, *, length, burn, seed=1):
    """Test functions ``[1, length, k]`` along one successive-conditional chain, after
    ``burn`` dropped iterations.  The chain starts from the kernel's own ``init`` (each
    customer alone) with every sampled parameter at 1.

    One long chain, not many short ones under ``vmap``: the kernel's compilation, not its
    run, is what this test spends most of its time on, and a batched kernel (its slice
    sampler's ``while_loop`` s turned into masked loops) takes about twice as long to compile.
    """
    spec = case.spec
    start = {**case.params, **{h: jnp.ones_like(case.params[h]) for h in spec.hyper_names}}

    def chain(key):
        k_init, k_run = jax.random.split(key)
        state = collapsed.init(spec, k_init, case.data, start)

        def body(state, key):
            k_data, k_step = jax.random.split(key)
            state, observed = case.redraw(k_data, state)
            state, _ = collapsed.step(spec, k_step, state)
            return state, case.test_functions(state, observed)

        _, out = jax.lax.scan(body, state, jax.random.split(k_run, burn + length))
        return out[burn:]

    return np.asarray(jax.jit(chain)(jax.random.PRNGKey(seed)))[None]


#: Sizes of the two simulators: chain length, burn-in, batches for the chain's standard
#: errors, independent prior draws.
LENGTH, BURN, NUM_BATCHES, NUM_PRIOR = 40_000, 200, 100, 40_000


def geweke_full_z(name, *, length=LENGTH, burn=BURN, seed=1):
    """``(z [k], dof, names)`` of :func:`stats_helpers.geweke_z` for the case ``name``."""
    case = CASES[name]()
    prior = case.forward(np.random.default_rng(seed), NUM_PRIOR)
    chain = successive_conditional(case, length=length, burn=burn, seed=seed)
    z, dof = geweke_z(chain, prior, NUM_BATCHES)
    return z, dof, case.names


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_geweke_full_kernel(name):
    """The successive-conditional chains of the full kernel keep the model's joint."""
    z, dof, names = geweke_full_z(name)
    threshold = stats.t.isf(FALSE_ALARM / NUM_TESTS / (2 * z.size), dof)
    bad = {n: round(float(v), 2) for n, v in zip(names, z, strict=True) if abs(v) >= threshold}
    assert not bad, (bad, threshold)


@pytest.mark.slow
def test_geweke_full_kernel_fails_without_the_split_merge_proposal_ratio(monkeypatch):
    """The test above has power: with the split-merge acceptance ratio missing its proposal
    ratio ``q(c | c') / q(c' | c)`` (a plausible slip), a chain an eighth as long already
    fails on the number of tables (expected ``z`` about -14)."""
    proposal = split_merge.split_merge_proposal

    def without_proposal_ratio(*args, **kwargs):
        prop = proposal(*args, **kwargs)
        return prop._replace(log_proposal_ratio=jnp.zeros_like(prop.log_proposal_ratio))

    monkeypatch.setattr(split_merge, "split_merge_proposal", without_proposal_ratio)
    z, dof, names = geweke_full_z("bnirl", length=LENGTH // 8)
    threshold = stats.t.isf(FALSE_ALARM / NUM_TESTS / (2 * z.size), dof)
    assert z[names.index("tables")] < -threshold, dict(zip(names, z.round(2), strict=True))
