"""The generic partition sampler against exact posteriors by enumeration, for every prior."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import gammaln, logsumexp
from stats_helpers import canon, chi_square_pvalue, set_partitions

from behaviorzoo.inference.samplers import partition as part
from behaviorzoo.models import priors

FALSE_ALARM = 1e-3
ALPHA = np.array([0.6, 0.9, 0.5])
# Five customers with action counts (the statistic of policy recognition).
STATS = np.array([[3, 0, 1], [2, 1, 0], [0, 3, 1], [0, 2, 2], [1, 1, 1]], float)
M = STATS.shape[0]


def log_ev(counts):
    def lb(x):
        return gammaln(x).sum(-1) - gammaln(x.sum(-1))

    return lb(ALPHA + counts) - lb(ALPHA)


def partition_evidence(z):
    z = np.asarray(z)
    return sum(log_ev(STATS[z == k].sum(0)) for k in np.unique(z))


def components(links):
    n = len(links)
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a

    for i, j in enumerate(links):
        parent[find(i)] = find(int(j))
    return canon([find(i) for i in range(n)])


def _chains(sweep, prior_inputs, init_labels, init_links, keys, num_slots, sweeps, step_kwargs):
    stats = jnp.asarray(STATS)
    ev = part.dirichlet_multinomial_evidence(jnp.asarray(ALPHA))
    inputs = {**prior_inputs, **dict(step_kwargs)}

    def one(key):
        st = part.init(init_labels, init_links, stats, num_slots, ev)

        def body(st, k):
            return part.step(sweep, k, st, stats, ev, **inputs)[0], None

        st, _ = jax.lax.scan(body, st, jax.random.split(key, sweeps))
        return st.labels, st.links, st

    return jax.vmap(one)(keys)


# Link sweeps take the prior only through its candidate arrays, so one compiled program serves
# every decay (and dense or sparse lists of one width): the arrays are arguments, not constants.
_link_chains = jax.jit(_chains, static_argnums=(0, 5, 6, 7))


def run_chains(
    prior,
    init_labels,
    init_links,
    sweep=None,
    data=None,
    num_chains=5000,
    sweeps=15,
    seed=0,
    **step_kwargs,
):
    """Chains of the partition sweep of ``prior`` (its own sweep, or ``sweep`` with ``data``)."""
    sweep = prior.sampler_sweep() if sweep is None else sweep
    inputs = part.sweep_inputs(prior, data, sweep=sweep)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_chains)
    args = (inputs, jnp.asarray(init_labels), jnp.asarray(init_links), keys, prior.num_slots)
    kwargs = tuple(sorted(step_kwargs.items()))
    if sweep in (part.SWEEP_LINKS, part.SWEEP_LINKS_LOCAL):
        labels, links, states = _link_chains(sweep, *args, sweeps, kwargs)
    else:  # label sweeps close over the prior's own weight function: compiled per prior
        labels, links, states = jax.jit(
            lambda il, ik, k: _chains(sweep, inputs, il, ik, k, prior.num_slots, sweeps, kwargs)
        )(*args[1:4])
    return np.asarray(labels), np.asarray(links), states


def check(draw_keys, exact):
    keys = list(exact)
    probs = np.array([exact[k] for k in keys])
    index = {k: i for i, k in enumerate(keys)}
    counts = np.zeros(len(keys))
    for k in draw_keys:
        counts[index[k]] += 1
    p = chi_square_pvalue(counts, probs)
    assert p > FALSE_ALARM, p


def normalise(logp):
    keys = list(logp)
    v = np.array([logp[k] for k in keys])
    return dict(zip(keys, np.exp(v - logsumexp(v)), strict=True))


def crp_log_prior(z, eta):
    """The CRP's EPPF: ``K log η + log Γ(η) − log Γ(η + M) + Σ_k log Γ(n_k)``."""
    sizes = np.bincount(z)
    return len(sizes) * np.log(eta) + gammaln(eta) - gammaln(eta + M) + gammaln(sizes).sum()


def crp_posterior(eta):
    return normalise({z: crp_log_prior(z, eta) + partition_evidence(z) for z in set_partitions(M)})


def test_crp_matches_enumeration():
    eta = 0.8
    crp = priors.ChineseRestaurantProcess(M, eta)
    labels, _, states = run_chains(crp, jnp.arange(M), jnp.arange(M))
    check([canon(z) for z in labels], crp_posterior(eta))
    # The prior's own log_prob agrees with the sampler's log prior and the enumeration.
    z = (0, 0, 1, 2, 1)
    want = crp_log_prior(z, eta)
    assert float(crp.log_prob(jnp.array(z))) == pytest.approx(want)
    st = part.init(
        jnp.array(z),
        jnp.arange(M),
        jnp.asarray(STATS),
        M,
        part.dirichlet_multinomial_evidence(jnp.asarray(ALPHA)),
    )
    assert float(part.log_prior(crp, st)) == pytest.approx(want)


def test_label_sweep_over_occupied_slots_matches_enumeration():
    """With room for only two joinable slots the sweep switches between the compact draw
    (occupied tables + the CRP's empty slot) and the full one; still the exact posterior."""
    eta = 0.8
    crp = priors.ChineseRestaurantProcess(M, eta)
    labels, _, _ = run_chains(crp, jnp.arange(M), jnp.arange(M), label_candidates=2)
    check([canon(z) for z in labels], crp_posterior(eta))


def test_label_sweep_compact_draw_equals_the_full_one():
    """Same key, same draws: evaluating only the joinable slots changes the cost, not the
    sampler (200 customers, 2 actions each, a CRP with some 10-20 tables)."""
    n = 200
    rng = np.random.default_rng(4)
    stats = jnp.asarray(rng.multinomial(2, [0.7, 0.2, 0.1], size=n), float)
    ev = part.dirichlet_multinomial_evidence(jnp.asarray(ALPHA))
    crp = priors.ChineseRestaurantProcess(n, 2.0)
    inputs = part.sweep_inputs(crp)

    def run(cap):
        @jax.jit
        def go(key):
            st = part.init(jnp.arange(n), jnp.arange(n), stats, n, ev)

            def body(st, k):
                return part.step("labels", k, st, stats, ev, label_candidates=cap, **inputs)[
                    0
                ], None

            return jax.lax.scan(body, st, jax.random.split(key, 4))[0]

        return go(jax.random.PRNGKey(7))

    full, compact = run(None), run(part.LABEL_CANDIDATES)
    assert 1 < int(jnp.sum(full.table_sizes > 0)) < part.LABEL_CANDIDATES
    np.testing.assert_array_equal(np.asarray(full.labels), np.asarray(compact.labels))
    np.testing.assert_allclose(full.table_log_evidence, compact.table_log_evidence, rtol=1e-12)


def test_pitman_yor_matches_enumeration():
    """The generic label sweep with Pitman-Yor's own conditional weights (a prior built only
    on the protocol) against the exact posterior; EPPF by the sequential seating rule."""
    theta, d = 1.1, 0.5
    exact = {}
    for z in set_partitions(M):
        sizes, lp = [], 0.0
        for n, k in enumerate(z):
            new = k == len(sizes)
            lp += np.log(theta + d * len(sizes) if new else sizes[k] - d) - np.log(n + theta)
            sizes.append(1) if new else sizes.__setitem__(k, sizes[k] + 1)
        exact[z] = lp + partition_evidence(z)
    py = priors.PitmanYorProcess(M, theta, d)
    labels, _, _ = run_chains(py, jnp.arange(M), jnp.arange(M))
    check([canon(z) for z in labels], normalise(exact))


@pytest.mark.parametrize("K", [2, 3])
def test_finite_dirichlet_matches_enumeration(K):
    gamma = 1.5
    exact = {}
    for z in itertools.product(range(K), repeat=M):
        m = np.bincount(z, minlength=K)
        lp = (
            gammaln(gamma)
            - gammaln(gamma + M)
            + np.sum(gammaln(m + gamma / K) - gammaln(gamma / K))
        )
        exact[z] = lp + partition_evidence(z)
    fdp = priors.FiniteDirichletPartition(M, K, gamma)
    labels, _, _ = run_chains(fdp, jnp.zeros(M, jnp.int32), jnp.arange(M))
    check([tuple(int(v) for v in z) for z in labels], normalise(exact))
    z = np.array([0, 1, 1, 0, 0]) % K
    assert float(fdp.log_prob(jnp.asarray(z))) == pytest.approx(
        exact[tuple(z)] - partition_evidence(z)
    )


def test_potts_matches_enumeration():
    K, J = 2, 0.7
    nb = priors.grid_neighbours(np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1]], float))
    edges = {(i, j) for i in range(M) for j in nb[i] if j >= 0 and i < j}
    exact = {}
    for z in itertools.product(range(K), repeat=M):
        exact[z] = J * sum(z[i] == z[j] for i, j in edges) + partition_evidence(z)
    potts = priors.PottsPartition(K, J, nb)
    labels, _, _ = run_chains(potts, jnp.zeros(M, jnp.int32), jnp.arange(M))
    check([tuple(int(v) for v in z) for z in labels], normalise(exact))
    z = jnp.array([0, 0, 1, 1, 0])
    assert float(potts.log_prob(z)) == pytest.approx(J * sum(int(z[i] == z[j]) for i, j in edges))


COORDS5 = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1]], float)
DIST5 = np.sqrt(((COORDS5[:, None] - COORDS5[None]) ** 2).sum(-1))


def hand_link_log_weights(decay_kind, eta, relative):
    """``[M, M]`` ddCRP link log weights on ``DIST5``, written out by hand (the oracle of the
    enumeration test for the k-NN decay and the relative self weight)."""
    d = DIST5.copy()
    np.fill_diagonal(d, np.inf)
    if decay_kind == "exp":
        lw = -d / 1.5
    else:  # the two nearest other customers, ties at the second distance kept
        second = np.sort(d, axis=1)[:, 1:2]
        lw = np.where(d <= second, 0.0, -np.inf)
    top = lw.max(1)
    self_lw = np.log(eta) + (top if relative else 0.0)
    np.fill_diagonal(lw, self_lw)
    return lw


LINK_CASES = {
    "exponential": (priors.ExponentialDecay(1.5), False, None),
    "window": (priors.WindowDecay(1.0), False, None),
    "logistic": (priors.LogisticDecay(1.0, 0.5), False, None),
    "exponential-relative-eta": (priors.ExponentialDecay(1.5), True, "exp"),
    "knn2-relative-eta": (priors.NearestNeighbourDecay(2), True, "knn"),
}


def test_knn_decay_and_relative_self_weight_by_hand():
    # customer 1 = (1, 0) has three others at distance 1 (a tie at its 2nd distance: all kept)
    knn = priors.DistanceDependentCRP(0.9, priors.NearestNeighbourDecay(2), DIST5)
    want = hand_link_log_weights("knn", 0.9, False)
    np.testing.assert_array_equal(np.isfinite(np.asarray(knn.log_weights)), np.isfinite(want))
    assert np.isfinite(want[1]).sum() == 4 and np.isfinite(want[2]).sum() == 3
    for kind, decay in (
        ("exp", priors.ExponentialDecay(1.5)),
        ("knn", priors.NearestNeighbourDecay(2)),
    ):
        for relative in (False, True):
            prior = priors.DistanceDependentCRP(0.9, decay, DIST5, relative_self_weight=relative)
            np.testing.assert_allclose(
                np.asarray(prior.log_weights), hand_link_log_weights(kind, 0.9, relative)
            )
    # The sparse candidate lists give the same self weight as the dense matrix.
    rel = priors.DistanceDependentCRP(
        0.9, priors.ExponentialDecay(1.5), DIST5, relative_self_weight=True
    )
    for data in (
        rel.log_prob_data(),
        dict(
            zip(("candidates", "distances"), map(jnp.asarray, rel.neighbour_lists()), strict=True)
        ),
    ):
        cand, lw = rel.link_log_weights(data, rel.sampler_params())
        self_lw = np.asarray(lw)[np.asarray(cand) == np.arange(M)[:, None]]
        np.testing.assert_allclose(self_lw, np.diag(hand_link_log_weights("exp", 0.9, True)))
    # A new customer sees its own k nearest among the customers, and eta against its best link.
    new = np.array([[0.5, 0.6, 1.5, 1.2, 1.0], [3.0, 2.0, 1.0, 3.0, 2.0]])
    knn_rel = priors.DistanceDependentCRP(
        2.0, priors.NearestNeighbourDecay(2), DIST5, relative_self_weight=True
    )
    lw, log_self = knn_rel.predictive_log_weights(knn_rel.sampler_params(), distances=new)
    np.testing.assert_array_equal(np.isfinite(np.asarray(lw)), [[1, 1, 0, 0, 0], [0, 1, 1, 0, 1]])
    np.testing.assert_allclose(np.asarray(log_self), [np.log(2.0)] * 2)
    ex_rel = priors.DistanceDependentCRP(
        2.0, priors.ExponentialDecay(1.5), DIST5, relative_self_weight=True
    )
    _, log_self = ex_rel.predictive_log_weights(ex_rel.sampler_params(), distances=new)
    np.testing.assert_allclose(np.asarray(log_self), np.log(2.0) - np.array([0.5, 1.0]) / 1.5)


def test_relative_self_weight_keeps_the_strongest_link_when_eta_is_huge():
    # With an absolute eta of 1e9 every other link carries < 2^-24 and is dropped; measured
    # against the strongest link, that link must stay in the list (or the lists would give a
    # different self weight than the dense matrix).
    rel = priors.DistanceDependentCRP(
        1e9, priors.ExponentialDecay(1.5), DIST5, relative_self_weight=True
    )
    allowed = rel._allowed()
    lw = hand_link_log_weights("exp", 1e9, True)
    np.fill_diagonal(lw, -np.inf)
    assert allowed[np.arange(M), lw.argmax(1)].all()
    idx, dist = rel.neighbour_lists()
    cand, lwl = rel.link_log_weights(
        {"candidates": jnp.asarray(idx), "distances": jnp.asarray(dist)}, rel.sampler_params()
    )
    np.testing.assert_allclose(
        np.asarray(lwl)[np.asarray(cand) == np.arange(M)[:, None]],
        np.diag(hand_link_log_weights("exp", 1e9, True)),
    )


def test_knn_decay_spec_parse_and_bad_input():
    from behaviorzoo.models.decay import decay_from_spec, parse_decay

    decay = parse_decay("knn:3")
    assert isinstance(decay, priors.NearestNeighbourDecay) and decay.k == 3
    assert decay_from_spec(decay.spec()).k == 3
    prior = priors.DistanceDependentCRP(0.5, decay, DIST5, relative_self_weight=True)
    back = priors.DistanceDependentCRP.for_prediction(prior.spec())
    assert back.relative_self_weight and back.decay.k == 3
    for bad in (0, 2.5, -1, True, "2"):
        with pytest.raises(ValueError, match="k: expected an integer >= 1"):
            priors.NearestNeighbourDecay(bad)
    with pytest.raises(ValueError, match="k: expected an integer"):
        parse_decay("knn:1.5")
    with pytest.raises(ValueError, match="relative_self_weight: expected True or False"):
        priors.DistanceDependentCRP(0.5, decay, DIST5, relative_self_weight="yes")


@pytest.mark.parametrize("case", list(LINK_CASES))
def test_ddcrp_matches_enumeration_over_link_vectors(case):
    decay, relative, hand = LINK_CASES[case]
    dist = DIST5
    ddcrp = priors.DistanceDependentCRP(0.9, decay, dist, relative_self_weight=relative)
    logw = np.asarray(ddcrp.log_weights)
    if hand is not None:  # the oracle is the hand-written matrix, not the prior's own
        np.testing.assert_allclose(logw, hand_link_log_weights(hand, 0.9, relative))
        logw = hand_link_log_weights(hand, 0.9, relative)
    exact = {}
    for links in itertools.product(range(M), repeat=M):
        lw = sum(logw[i, j] for i, j in enumerate(links))
        if not np.isfinite(lw):
            continue
        z = components(links)
        lp = lw - logsumexp(logw, axis=1).sum() + partition_evidence(z)
        exact[z] = np.logaddexp(exact.get(z, -np.inf), lp)
    # Dense candidate lists (every customer) and sparse ones (finite weights only).
    dense = ddcrp.log_prob_data()
    idx, dist_c = ddcrp.neighbour_lists()
    sparse = {"candidates": jnp.asarray(idx), "distances": jnp.asarray(dist_c)}
    assert part.symmetric_candidates(idx)
    for kind, data in [
        (part.SWEEP_LINKS, dense),
        (part.SWEEP_LINKS, sparse),
        (part.SWEEP_LINKS_LOCAL, dense),
        (part.SWEEP_LINKS_LOCAL, sparse),
    ]:
        labels, links, states = run_chains(ddcrp, jnp.arange(M), jnp.arange(M), kind, data)
        # Table statistics stay consistent with the labels.
        sizes = np.asarray(states.table_sizes)
        for c in range(5):
            np.testing.assert_array_equal(np.bincount(labels[c], minlength=M), sizes[c])
        # Labels stay consistent with the links (tables = components of the link graph).
        for lab, lk in zip(labels[:200], links[:200], strict=True):
            assert canon(lab) == components(lk)
        check([canon(z) for z in labels], normalise(exact))
    st = part.init(
        jnp.array([0, 0, 2, 0, 2]),
        jnp.array([1, 0, 4, 0, 2]),
        jnp.asarray(STATS),
        M,
        part.dirichlet_multinomial_evidence(jnp.asarray(ALPHA)),
    )
    want = float(ddcrp.log_prob(jnp.array([1, 0, 4, 0, 2])))
    if np.isfinite(want):
        assert float(part.log_prior(ddcrp, st, dense)) == pytest.approx(want)
        assert float(part.log_prior(ddcrp, st, sparse)) == pytest.approx(want)


def test_link_components_and_canonical_labels():
    links = jnp.array([1, 2, 0, 3, 3, 4, 7, 6])
    z = np.asarray(priors.link_components(links))
    assert canon(z) == (0, 0, 0, 1, 1, 1, 2, 2)
    np.testing.assert_array_equal(
        priors.canonical_labels(jnp.array([4, 4, 1, 9, 1]), 10), [0, 0, 1, 2, 1]
    )
    np.testing.assert_array_equal(priors.canonical_labels(jnp.array([3, 0, 3, 1])), [0, 1, 0, 2])
    assert int(priors.num_tables(jnp.array([4, 4, 1, 9, 1]), 10)) == 3
    rng = np.random.default_rng(0)
    for _ in range(20):
        lk = rng.integers(0, 12, 12)
        assert canon(np.asarray(priors.link_components(jnp.asarray(lk)))) == components(lk)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: priors.ExponentialDecay(0.0), "scale"),
        (lambda: priors.WindowDecay(-1), "width"),
        (lambda: priors.LogisticDecay(1.0, 0.0), "width"),
        (
            lambda: priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(1), np.ones((3, 2))),
            "distances",
        ),
        (
            lambda: priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(1), -np.ones((2, 2))),
            "non-negative",
        ),
        (
            lambda: priors.DistanceDependentCRP(0.0, priors.ExponentialDecay(1), np.ones((2, 2))),
            "self_weight",
        ),
        (lambda: priors.DistanceDependentCRP(1.0, "exp", np.ones((2, 2))), "decay"),
        (lambda: priors.FiniteDirichletPartition(4, 0), "num_clusters"),
        (lambda: priors.ChineseRestaurantProcess(4, -1.0), "concentration"),
        (lambda: priors.PottsPartition(2, -1.0, np.zeros((3, 1), int)), "coupling"),
    ],
)
def test_prior_bad_arguments(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def geweke_partition_z(kind, sweep_fn=part.step, *, n=10_000, rounds=25):
    """Geweke (2004) joint test statistics (z-scores) for a partition sweep ``sweep_fn``.

    Marginal draws: partition from the prior, then counts from the model.  Successive-
    conditional draws: independent simulator chains started from all-singletons (not from the
    prior, so a sweep that never moves cannot pass), alternating "counts given the tables" and
    one sweep given the counts, final state kept.  The statistics include two that depend on
    the partition and the data together (the collapsed log evidence of the counts under the
    partition, and same-table x count agreement), so a sweep that ignores the data fails too.
    """
    n_per = 3  # actions per customer
    coords = np.array([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1]], float)
    dist_ = np.sqrt(((coords[:, None] - coords[None]) ** 2).sum(-1))
    alpha = jnp.asarray(ALPHA)
    ev = part.dirichlet_multinomial_evidence(alpha)
    if kind == part.SWEEP_LABELS:
        crp = priors.ChineseRestaurantProcess(M, 0.8)
        inputs = part.sweep_inputs(crp)

        def prior_partition(key):
            return crp.sample(key).astype(jnp.int32)
    else:
        ddcrp = priors.DistanceDependentCRP(0.9, priors.WindowDecay(1.0), dist_)
        inputs = part.sweep_inputs(ddcrp)  # sparse window lists (both link sweeps take them)

        def prior_partition(key):
            return priors.link_components(ddcrp.sample(key).astype(jnp.int32)).astype(jnp.int32)

    def counts_given(key, z):
        k1, k2 = jax.random.split(key)
        theta = jax.random.dirichlet(k1, alpha, (M,))  # one row per table slot
        keys = jax.random.split(k2, M)
        draw = jax.vmap(
            lambda k, p: jnp.sum(
                jax.nn.one_hot(jax.random.categorical(k, jnp.log(p), shape=(n_per,)), 3), 0
            )
        )
        return draw(keys, theta[z])

    def stats_one(z, counts):
        table_counts = jax.ops.segment_sum(counts, z, M)
        return jnp.stack(
            [
                (z[0] == z[1]).astype(float),
                (z[2] == z[4]).astype(float),
                priors.num_tables(z).astype(float),
                counts[0, 0],
                counts[2, 1],
                jnp.sum(ev(table_counts)),  # log evidence of the data under the partition
                (z[0] == z[3]) * jnp.dot(counts[0], counts[3]),  # same table x agreement
            ]
        )

    def marginal(key):
        k1, k2 = jax.random.split(key)
        z = prior_partition(k1)
        return stats_one(z, counts_given(k2, z))

    def successive(key):
        singletons = jnp.arange(M, dtype=jnp.int32)
        st = part.init(singletons, singletons, jnp.zeros((M, 3)), M, ev)

        def body(st, k):
            ka, kb = jax.random.split(k)
            counts = counts_given(ka, st.labels)
            st = part.refresh(st, counts, ev)
            return sweep_fn(kind, kb, st, counts, ev, **inputs)[0], counts

        st, counts = jax.lax.scan(body, st, jax.random.split(key, rounds))
        return stats_one(st.labels, counts[-1])

    g_prior = np.asarray(jax.jit(jax.vmap(marginal))(jax.random.split(jax.random.PRNGKey(0), n)))
    g_succ = np.asarray(jax.jit(jax.vmap(successive))(jax.random.split(jax.random.PRNGKey(1), n)))
    return (g_succ.mean(0) - g_prior.mean(0)) / np.sqrt(
        g_succ.var(0, ddof=1) / n + g_prior.var(0, ddof=1) / n
    )


@pytest.mark.slow
@pytest.mark.parametrize("kind", [part.SWEEP_LABELS, part.SWEEP_LINKS, part.SWEEP_LINKS_LOCAL])
def test_geweke_partition_sampler(kind):
    """The successive-conditional simulator of :func:`geweke_partition_z` matches the prior."""
    from scipy.stats import norm

    z = geweke_partition_z(kind)
    assert np.all(np.abs(z) < norm.isf(FALSE_ALARM / (2 * z.size))), z


def test_ddcrp_drops_only_links_below_float32_resolution():
    """Candidate lists of a dense decay drop a customer's least likely links while their prior
    probabilities add up to less than 2^-24 (float32 resolution), and no more; with a sampled
    parameter none."""
    x = np.arange(60, dtype=float)[:, None]
    d = np.abs(x - x.T)
    ddcrp = priors.DistanceDependentCRP(1.0, priors.ExponentialDecay(0.5), d)
    allowed = ddcrp._allowed()
    assert not allowed.all() and np.all(np.diag(allowed))
    lw = np.asarray(ddcrp.log_weights)
    p = np.exp(lw - logsumexp(lw, axis=1, keepdims=True))
    dropped = (p * ~allowed).sum(1)
    assert np.all(dropped < ddcrp.RESOLUTION)
    # Tight: the smallest kept links (a tie group, kept whole) would push a row past 2^-24.
    off = allowed & ~np.eye(len(x), dtype=bool)
    smallest = np.where(off, p, np.inf).min(1)
    ties = np.sum(off & np.isclose(p, smallest[:, None], rtol=1e-9, atol=0), 1)
    assert np.all(dropped + ties * smallest >= ddcrp.RESOLUTION)
    assert ddcrp.sampler_sweep() == part.SWEEP_LINKS_LOCAL
    idx, _ = ddcrp.neighbour_lists()
    assert part.symmetric_candidates(idx) and idx.shape[1] < len(x)
    sampled = ddcrp.with_params({"self_weight": 1.0})
    assert sampled._allowed().all()


def test_geweke_partition_statistics_fail_for_broken_sweeps():
    """The harness of :func:`geweke_partition_z` has power: a sweep that never moves and one
    that samples the partition ignoring the data (zero counts: the prior) both fail the
    test's own threshold, at a fifth of its draws."""
    from scipy.stats import norm

    def stuck(kind, key, st, counts, ev, **inputs):
        return st, None

    def ignores_data(kind, key, st, counts, ev, **inputs):
        zero = jnp.zeros_like(counts)
        return part.step(kind, key, part.refresh(st, zero, ev), zero, ev, **inputs)

    for broken in (stuck, ignores_data):
        z = geweke_partition_z(part.SWEEP_LABELS, broken, n=2000)
        assert np.max(np.abs(z)) > norm.isf(FALSE_ALARM / (2 * z.size)), (broken.__name__, z)
