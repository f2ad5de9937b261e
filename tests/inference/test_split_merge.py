"""Split-merge moves against exact posteriors over set partitions, by enumeration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import gammaln, logsumexp
from stats_helpers import canon, chi_square_pvalue, set_partitions

from behaviorzoo.inference.samplers import partition as part
from behaviorzoo.inference.samplers import split_merge as sm
from behaviorzoo.models import priors

FALSE_ALARM = 1e-3
# The five customers of test_partition.py (action counts) and their Dirichlet prior.
ALPHA = np.array([0.6, 0.9, 0.5])
STATS = np.array([[3, 0, 1], [2, 1, 0], [0, 3, 1], [0, 2, 2], [1, 1, 1]], float)
M = STATS.shape[0]
ETA = 0.8
EV = part.dirichlet_multinomial_evidence(jnp.asarray(ALPHA))
CRP = sm.exchangeable_log_prior(priors.ChineseRestaurantProcess(5, ETA))


def log_ev(counts):
    def lb(x):
        return gammaln(x).sum(-1) - gammaln(x.sum(-1))

    return lb(ALPHA + counts) - lb(ALPHA)


def crp_logp(sizes):
    return len(sizes) * np.log(ETA) + gammaln(sizes).sum()


def py_logp(sizes, d, theta):
    K = len(sizes)
    return np.log(theta + d * np.arange(1, K)).sum() + (gammaln(sizes - d) - gammaln(1 - d)).sum()


def exact_posterior(log_prior, max_tables=M):
    logp = {}
    for z in set_partitions(M):
        z_arr = np.asarray(z)
        if z_arr.max() + 1 > max_tables:
            continue
        ev = sum(log_ev(STATS[z_arr == k].sum(0)) for k in np.unique(z_arr))
        logp[z] = log_prior(np.bincount(z_arr)) + ev
    keys = list(logp)
    v = np.array([logp[k] for k in keys])
    return dict(zip(keys, np.exp(v - logsumexp(v)), strict=True))


def check_pvalue(labels, exact):
    index = {k: n for n, k in enumerate(exact)}
    counts = np.zeros(len(exact))
    for z in labels:
        counts[index[canon(z)]] += 1
    return chi_square_pvalue(counts, np.array(list(exact.values())))


def crp_gibbs_sweep(key, st, stats):
    """One label sweep of the project's collapsed CRP Gibbs sampler (the prior's own weights)."""
    crp = priors.ChineseRestaurantProcess(M, ETA)
    new, _ = part.step(part.SWEEP_LABELS, key, st, stats, EV, **part.sweep_inputs(crp))
    return new


def run_chains(
    move,
    init_labels,
    num_slots=M,
    *,
    iters=40,
    moves_per_iter=1,
    gibbs=False,
    num_chains=4000,
    seed=0,
):
    """Final states and per-move infos of ``num_chains`` independent chains."""
    stats = jnp.asarray(STATS)

    def one(key):
        st = part.init(init_labels, jnp.arange(M), stats, num_slots, EV)

        def body(st, k):
            kg, km = jax.random.split(k)
            if gibbs:
                st = crp_gibbs_sweep(kg, st, stats)
            st, info = jax.lax.scan(
                lambda s, kk: move(kk, s, stats), st, jax.random.split(km, moves_per_iter)
            )
            return st, info

        return jax.lax.scan(body, st, jax.random.split(key, iters))

    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    return jax.jit(jax.vmap(one))(keys)


def sm_move(log_prior_fn, num_scans=0):
    def move(key, st, stats):
        return sm.split_merge_step(key, st, stats, EV, log_prior_fn, num_scans=num_scans)

    return move


def broken_move(key, st, stats):
    """Split-merge that forgets the proposal probability: not reversible for π."""
    k_prop, k_acc = jax.random.split(key)
    prop = sm.split_merge_proposal(k_prop, st, stats, EV, CRP)
    log_ratio = jnp.where(prop.is_possible, prop.log_target_ratio, -jnp.inf)
    accept = jnp.log(jax.random.uniform(k_acc)) < log_ratio
    return jax.tree.map(lambda p, o: jnp.where(accept, p, o), prop.state, st), accept


def assert_tables_consistent(states, stats, num_slots):
    """Table statistics, sizes and evidences equal a recomputation from the labels."""
    again = jax.vmap(lambda z: part.init(z, jnp.arange(stats.shape[0]), stats, num_slots, EV))(
        states.labels
    )
    np.testing.assert_array_equal(states.table_sizes, again.table_sizes)
    # Incremental updates add and subtract statistics: exact up to rounding of the dtype.
    tol = 1e-9 if states.table_stats.dtype == np.float64 else 2e-5
    np.testing.assert_allclose(states.table_stats, again.table_stats, atol=tol, rtol=tol)
    np.testing.assert_allclose(
        states.table_log_evidence, again.table_log_evidence, atol=tol, rtol=tol
    )


@pytest.mark.parametrize(
    "log_prior_fn, host_logp, num_scans",
    [
        pytest.param(CRP, crp_logp, 0, id="crp-sequential"),
        pytest.param(CRP, crp_logp, 2, id="crp-restricted-gibbs"),
        pytest.param(
            sm.exchangeable_log_prior(priors.PitmanYorProcess(5, ETA, 0.3)),
            lambda s: py_logp(s, 0.3, ETA),
            0,
            id="pitman-yor-sequential",
        ),
    ],
)
def test_split_merge_only_matches_enumeration(log_prior_fn, host_logp, num_scans):
    states, infos = run_chains(sm_move(log_prior_fn, num_scans), jnp.arange(M))
    p = check_pvalue(np.asarray(states.labels), exact_posterior(host_logp))
    assert p > FALSE_ALARM, p
    assert_tables_consistent(states, jnp.asarray(STATS), M)
    np.testing.assert_array_equal(states.links, np.tile(np.arange(M), (states.links.shape[0], 1)))
    assert np.all(np.asarray(infos.is_possible))  # T = M: a split always finds a free slot
    assert 0.05 < float(np.mean(infos.is_accepted)) < 0.95


def test_alternating_with_gibbs_matches_enumeration():
    states, _ = run_chains(sm_move(CRP), jnp.arange(M), iters=8, moves_per_iter=3, gibbs=True)
    p = check_pvalue(np.asarray(states.labels), exact_posterior(crp_logp))
    assert p > FALSE_ALARM, p
    assert_tables_consistent(states, jnp.asarray(STATS), M)


def test_table_arrays_stay_consistent_on_a_larger_problem():
    rng = np.random.default_rng(3)
    n = 14
    stats = jnp.asarray(rng.integers(0, 4, (n, 3)), float)
    init = part.init(jnp.zeros(n, jnp.int32), jnp.arange(n), stats, n, EV)

    def chain(key):
        def body(st, k):
            return sm.split_merge_step(k, st, stats, EV, CRP, num_scans=1)

        return jax.lax.scan(body, init, jax.random.split(key, 60))

    states, infos = jax.jit(jax.vmap(chain))(jax.random.split(jax.random.PRNGKey(1), 16))
    assert_tables_consistent(states, stats, n)
    assert np.any(np.asarray(infos.is_accepted) & np.asarray(infos.is_split))
    assert np.any(np.asarray(infos.is_accepted) & ~np.asarray(infos.is_split))


def test_no_free_slot_makes_a_split_a_no_op_and_targets_the_restricted_posterior():
    # T = 3 < M slots: the sampler targets the posterior over partitions with <= 3 tables.
    states, infos = run_chains(sm_move(CRP), jnp.zeros(M, jnp.int32), num_slots=3)
    p = check_pvalue(np.asarray(states.labels), exact_posterior(crp_logp, max_tables=3))
    assert p > FALSE_ALARM, p
    assert_tables_consistent(states, jnp.asarray(STATS), 3)
    blocked = ~np.asarray(infos.is_possible)
    assert blocked.any()
    assert np.all(np.asarray(infos.is_split)[blocked])
    assert not np.asarray(infos.is_accepted)[blocked].any()
    # Every slot occupied: every split proposal returns the state unchanged.
    full = part.init(jnp.array([0, 0, 1, 2, 2]), jnp.arange(M), jnp.asarray(STATS), 3, EV)
    step = jax.jit(jax.vmap(lambda k: sm.split_merge_step(k, full, jnp.asarray(STATS), EV, CRP)))
    new, info = step(jax.random.split(jax.random.PRNGKey(2), 50))
    split = np.asarray(info.is_split)
    assert split.any() and not np.asarray(info.is_possible)[split].any()
    assert not np.asarray(info.is_accepted)[split].any()
    for a, b in zip(new, full, strict=True):
        np.testing.assert_array_equal(np.asarray(a)[split], np.broadcast_to(b, a[split].shape))


def test_dropping_the_proposal_term_is_detected():
    """The check has power: without q the chain converges elsewhere (deterministic seed)."""

    states, _ = run_chains(broken_move, jnp.arange(M))
    p = check_pvalue(np.asarray(states.labels), exact_posterior(crp_logp))
    assert p < 1e-8, p
