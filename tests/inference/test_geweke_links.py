"""Geweke (2004) tests of the full collapsed kernel on the distance-dependent CRP.

``test_geweke_full.py`` checks the kernel ``fit`` runs on exchangeable priors (label sweeps
and split-merge moves); ``test_partition.py`` checks one link sweep with fixed counts.  Here
one iteration is everything ``CollapsedGibbs`` runs for ``policy_recognition.ddcrp_model`` --
the ddCRP link sweep, the latent-action sweeps and, where the decay's scale carries a prior,
its slice step -- read from the model file by
:func:`~behaviorzoo.inference.numpyro.trace.read_model`:

* ``exponential``: ``ExponentialDecay`` at a fixed scale, whose candidate lists are dense
  (``SWEEP_LINKS``; at ``M = 5`` the float32-resolution truncation drops no link, which the
  case asserts, so the kernel targets the model's joint exactly);
* ``window``: ``WindowDecay(1)``, sparse candidate lists and the local sweep
  (``SWEEP_LINKS_LOCAL``);
* ``scale prior``: ``ExponentialDecay(Gamma(2, 1))``, the scale moved by the slice block on
  ``log p(scale) + log p(links | scale)`` (dense lists, every link kept).

The customers are the ``S = 5`` states of a line MDP with random transitions and ``A = 2``
actions; two steps start at every state, their actions latent and their successors the data.

Marginal-conditional simulator: independent forward draws of the model -- scale, links,
tables, table policies, actions, successors -- written in NumPy from the model's story, not
from the library's samplers.  Successive-conditional simulator: one chain alternating
"redraw the successors given the actions" with one kernel iteration given the data.  If the
kernel leaves the posterior invariant, the chain's stationary distribution is the joint
prior, so every test function has the same mean under both simulators.  The chain starts far
from typical values (every customer alone, a sampled scale at 1) and drops a burn-in, so a
kernel that never moves cannot pass; its draws are autocorrelated, so standard errors come
from batch means (:func:`stats_helpers.geweke_z`).  The log prior and the collapsed log joint
of the chain are the kernel's own values; their reference values come from a NumPy formula
of their own, so they check the kernel's formulas too.

Every test function is compared at one declared false-alarm rate (Bonferroni over the
statistics and the cases, Student-t reference for the batch-means error).  The harness was
shown to fail on broken kernels (a self-link weight off by one in the link conditional, a
link conditional without the data term, the scale's slice step without its prior term or
without the log-scale Jacobian); see the report of issue #7.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from scipy import stats
from scipy.special import gammaln
from stats_helpers import geweke_z

from behaviorzoo.datasets import MDP, Trajectories
from behaviorzoo.inference.numpyro.trace import read_model
from behaviorzoo.inference.samplers import collapsed, partition
from behaviorzoo.models import policy_recognition as pr
from behaviorzoo.models import priors

FALSE_ALARM = 1e-3
NUM_STATES, NUM_ACTIONS, STEPS_PER_STATE = 5, 2, 2
SELF_WEIGHT = 0.8  # η
ALPHA = 1.0  # Dirichlet concentration of the table policies
SCALE = 1.5  # fixed exponential-decay scale
WIDTH = 1.0  # window width: neighbours on the line only
SCALE_PRIOR = (2.0, 1.0)  # Gamma(shape, rate) on the exponential scale

#: Chain length, burn-in, batches for the chain's standard errors, independent prior draws.
LENGTH, BURN, NUM_BATCHES, NUM_PRIOR = 20_000, 200, 100, 40_000


class LinkCase(NamedTuple):
    """The kernel's problem and the NumPy forward model of one ddCRP decay.

    ``log_weight(rng, n) -> (scale [n], log p(scale) [n], log W [n, M, M])``: link log
    weights (``-inf``: never) of ``n`` independent prior draws.
    """

    names: tuple[str, ...]
    spec: collapsed.CollapsedSpec
    data: collapsed.CollapsedData
    params: dict
    sampled_scale: bool
    log_weight: Any


def _line_mdp():
    rng = np.random.default_rng(7)
    S, A = NUM_STATES, NUM_ACTIONS
    T = rng.dirichlet(np.full(S, 0.6), size=(S, A))
    return MDP(transitions=T, coords=np.c_[np.arange(S), np.zeros(S)].astype(float))


MDP_ = _line_mdp()
SOURCE = np.repeat(np.arange(NUM_STATES), STEPS_PER_STATE)  # the state of every step
DISTANCES = np.abs(np.arange(NUM_STATES)[:, None] - np.arange(NUM_STATES)[None]).astype(float)


def _decay_log_weights(d, scale):
    """``[n, M, M]`` log weights of ``f(d) = exp(-d / scale)`` off the diagonal, ``log η`` on."""
    lw = -d[None] / np.asarray(scale)[:, None, None]
    eye = np.eye(NUM_STATES, dtype=bool)
    return np.where(eye, np.log(SELF_WEIGHT), lw)


def make_case(kind: str) -> LinkCase:
    S = NUM_STATES
    demos = Trajectories(states=np.c_[SOURCE, np.zeros_like(SOURCE)])
    if kind == "exponential":
        decay = priors.ExponentialDecay(SCALE)
    elif kind == "window":
        decay = priors.WindowDecay(WIDTH)
    elif kind == "scale prior":
        decay = priors.ExponentialDecay(dist.Gamma(*SCALE_PRIOR))
    else:
        raise ValueError(kind)
    problem = read_model(
        pr.ddcrp_model,
        (demos,),
        {"mdp": MDP_, "alpha": ALPHA, "self_weight": SELF_WEIGHT, "decay": decay},
    )
    spec = problem.spec
    comp = problem.data.component
    assert np.array_equal(np.asarray(comp["customer"])[np.asarray(comp["latent"])], SOURCE)
    sampled = kind == "scale prior"
    if kind == "window":
        assert spec.sweep == partition.SWEEP_LINKS_LOCAL
        cand = np.asarray(problem.data.prior["candidates"])
        assert cand.shape == (S, 3)  # self and the two neighbours (padding at the ends)

        def log_weight(rng, n):
            lw = np.where(DISTANCES <= WIDTH, 0.0, -np.inf)
            np.fill_diagonal(lw, np.log(SELF_WEIGHT))
            return np.ones(n), np.zeros(n), np.broadcast_to(lw, (n, S, S))
    else:
        assert spec.sweep == partition.SWEEP_LINKS
        assert spec.prior._allowed().all()  # nothing dropped: the kernel is exact here
        assert spec.hyper_names == (("decay_scale",) if sampled else ())

        def log_weight(rng, n):
            if not sampled:
                return np.full(n, SCALE), np.zeros(n), _decay_log_weights(DISTANCES, [SCALE] * n)
            shape, rate = SCALE_PRIOR
            scale = rng.gamma(shape, 1.0 / rate, size=n)
            log_p = stats.gamma.logpdf(scale, shape, scale=1.0 / rate)
            return scale, log_p, _decay_log_weights(DISTANCES, scale)

    names = (
        "tables",
        "customer 0 links to itself",
        "customer 2 links to itself",
        "customer 1 links to 0",
        *(("scale", "log scale") if sampled else ()),
        "steps at state 0 act alike",
        "steps at state 0 move alike",
        "moves that stay",
        "states 0 and 1 together x same action",
        "log prior",
        "log joint",
    )
    return LinkCase(names, spec, problem.data, problem.params, sampled, log_weight)


def _test_functions(case, links, labels, scale, action, next_state, log_prior, log_joint, xp):
    """``[..., k]`` test functions of draws of ``links``/``labels [..., M]``, ``action``/
    ``next_state [..., N]`` and scalars ``[...]`` (``xp``: NumPy or jax.numpy)."""
    # Occupied slots (the kernel's labels are table slots, the forward model's least members).
    tables = xp.stack([(labels == k).any(-1) for k in range(NUM_STATES)], -1).sum(-1)
    columns = [
        tables,
        links[..., 0] == 0,
        links[..., 2] == 2,
        links[..., 1] == 0,
        *((scale, xp.log(scale)) if case.sampled_scale else ()),
        action[..., 0] == action[..., 1],
        next_state[..., 0] == next_state[..., 1],
        (next_state == SOURCE).mean(-1),
        (labels[..., 0] == labels[..., 1]) & (action[..., 1] == action[..., 2]),
        log_prior,
        log_joint,
    ]
    return xp.stack([xp.asarray(c, dtype=float) for c in columns], -1)


def _components(links):
    """``[n, M]`` tables of link vectors ``[n, M]``, each labelled by its least customer."""
    n, M = links.shape
    adj = np.zeros((n, M, M), bool)
    adj[np.arange(n)[:, None], np.arange(M), links] = True
    reach = adj | adj.transpose(0, 2, 1) | np.eye(M, dtype=bool)
    for _ in range(int(np.ceil(np.log2(M)))):  # paths of length up to 2^k
        reach = np.einsum("nij,njk->nik", reach, reach) > 0
    return np.argmax(reach, -1)


def _categorical(rng, log_p):
    return np.argmax(log_p + rng.gumbel(size=log_p.shape), -1)


def forward(case: LinkCase, rng, n):
    """Test functions ``[n, k]`` of ``n`` independent draws of the model (NumPy)."""
    S, A = NUM_STATES, NUM_ACTIONS
    T = np.asarray(MDP_.transitions)
    scale, log_p_scale, lw = case.log_weight(rng, n)
    links = _categorical(rng, lw)
    labels = _components(links)
    # θ_k ~ Dir(α 1_A) per table slot, a_t ~ θ_{z(s_t)}, s_{t+1} ~ T(· | s_t, a_t).
    theta = rng.dirichlet(np.full(A, ALPHA), size=(n, S))
    table = labels[:, SOURCE]
    with np.errstate(divide="ignore"):
        action = _categorical(rng, np.log(np.take_along_axis(theta, table[..., None], 1)))
        next_state = _categorical(rng, np.log(T[SOURCE, action]))
    # log p(links | scale) = Σ_i log W_{i c_i} − log Σ_j W_ij (the ddCRP's links are independent)
    chosen = np.take_along_axis(lw, links[..., None], -1)[..., 0]
    log_prior = log_p_scale + (chosen - np.logaddexp.reduce(lw, -1)).sum(-1)
    counts = np.zeros((n, S, A))
    np.add.at(counts, (np.arange(n)[:, None], table, action), 1.0)
    evidence = (gammaln(A * ALPHA) - gammaln(A * ALPHA + counts.sum(-1))).sum(-1)
    evidence += (gammaln(ALPHA + counts) - gammaln(ALPHA)).sum((-1, -2))
    log_joint = log_prior + evidence + np.log(T[SOURCE, action, next_state]).sum(-1)
    return _test_functions(case, links, labels, scale, action, next_state, log_prior, log_joint, np)


def successive_conditional(case: LinkCase, *, length=LENGTH, burn=BURN, seed=1):
    """Test functions ``[1, length, k]`` along one successive-conditional chain (one ``jit``
    of the whole chain: the kernel's compilation, not its run, dominates at this size)."""
    spec, data = case.spec, case.data
    comp = data.component
    steps = np.flatnonzero(np.asarray(comp["latent"]))  # flat steps with a successor
    log_T = jnp.log(jnp.asarray(MDP_.transitions))
    start = {**case.params, **{h: jnp.ones_like(case.params[h]) for h in spec.hyper_names}}
    prior_names = spec.prior_params

    def redraw(key, state):
        """New successors given the actions.  They enter the kernel only through
        ``log T(s' | s, a)``; the customer and table statistics count actions, so they stay."""
        action = state.latent[steps]
        next_state = jax.random.categorical(key, log_T[SOURCE, action])
        log_lik = jnp.zeros_like(comp["log_lik"]).at[steps].set(log_T[SOURCE, :, next_state])
        new_data = data._replace(component={**comp, "log_lik": log_lik})
        return state._replace(data=new_data), next_state

    def functions(state, next_state):
        params = state.params
        scale = params.get("decay_scale", jnp.asarray(1.0))
        log_prior = partition.log_prior(
            spec.prior, state.partition, data.prior, {k: params[k] for k in prior_names}
        )
        for name, fn in zip(spec.hyper_names, spec.hyper_priors, strict=True):
            log_prior = log_prior + fn.log_prob(params[name])
        return _test_functions(
            case,
            state.partition.links,
            state.partition.labels,
            scale,
            state.latent[steps],
            next_state,
            log_prior,
            state.log_joint,
            jnp,
        )

    def chain(key):
        k_init, k_run = jax.random.split(key)
        state = collapsed.init(spec, k_init, data, start)

        def body(state, key):
            k_data, k_step = jax.random.split(key)
            state, next_state = redraw(k_data, state)
            state, _ = collapsed.step(spec, k_step, state)
            return state, functions(state, next_state)

        _, out = jax.lax.scan(body, state, jax.random.split(k_run, burn + length))
        return out[burn:]

    return np.asarray(jax.jit(chain)(jax.random.PRNGKey(seed)))[None]


CASES = ("exponential", "window", "scale prior")


def geweke_links_z(kind, *, length=LENGTH, seed=1):
    """``(z [k], dof, names)`` of :func:`stats_helpers.geweke_z` for the case ``kind``."""
    case = make_case(kind)
    prior = forward(case, np.random.default_rng(seed), NUM_PRIOR)
    chain = successive_conditional(case, length=length, seed=seed)
    z, dof = geweke_z(chain, prior, NUM_BATCHES)
    return z, dof, case.names


def threshold(z, dof):
    """Two-sided bound on ``|z|`` at :data:`FALSE_ALARM`, shared by the cases."""
    return stats.t.isf(FALSE_ALARM / len(CASES) / (2 * z.size), dof)


@pytest.mark.slow
@pytest.mark.parametrize("kind", CASES)
def test_geweke_ddcrp_full_kernel(kind):
    """The successive-conditional chain of the full ddCRP kernel keeps the model's joint."""
    z, dof, names = geweke_links_z(kind)
    bound = threshold(z, dof)
    # A NaN (a chain that ran off to an infinite scale, say) fails too.
    bad = {n: round(float(v), 2) for n, v in zip(names, z, strict=True) if not abs(v) < bound}
    assert not bad, (bad, bound)
