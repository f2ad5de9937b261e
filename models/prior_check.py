"""``check_prior``: a partition prior exercised against the whole contract on a tiny problem.

The contract is :class:`~behaviorzoo.inference.samplers.partition.PartitionPriorProtocol`
(what the collapsed sampler, ``fit`` and the predictions call).  :func:`check_prior` calls
every method of it on a few partitions of the prior's own customers and checks what comes back
against the prior's own density -- the oracle is ``log_prob``, i.e. ``partition_log_prob``:

* the members exist, the sweep is one of the sampler's and the prior has its sweep's method;
* every scalar attribute is a declared parameter (``sampler_params``), the formulas read the
  parameters from ``params`` (``with_params`` and a changed ``params`` give the same density),
  and ``with_params`` leaves the original alone;
* ``log_prob`` is a finite scalar at the test values, batched ``log_prob`` agrees, and
  ``sample`` draws a value in the support;
* the sweep's conditional (``label_log_weights`` or ``link_log_weights``) is the joint's
  conditional of one customer given the others (ratios of ``log_prob``);
* the rule for a new customer (``predictive_log_weights``), at the sizes of (or the distances
  to) the other customers, is that same conditional: the sequential prediction rule agrees
  with the joint;
* ``spec()`` is plain JSON data naming every parameter and a registered class, and
  ``for_prediction(spec)`` rebuilds a prior with the same rule.

A prior that breaks the contract raises :class:`PriorContractError` naming the method.  Use a
prior over a handful of customers (the checks evaluate ``log_prob`` once per slot or link
candidate of a few customers).
"""

from __future__ import annotations

import json
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.distributions import Distribution

from behaviorzoo.inference.samplers.partition import (
    NO_CANDIDATE,
    PROTOCOL_MEMBERS,
    SWEEP_FIXED,
    SWEEP_LABELS,
    SWEEP_METHODS,
    SWEEPS,
    canonical_labels,
    registered_prior_class,
)

__all__ = ["PriorContractError", "check_prior"]

#: Probabilities (of one customer's conditional) must agree to this absolute tolerance.  A
#: ddCRP drops links below float32 resolution (2^-24 of a row's mass) from its sampler's
#: lists, so exact agreement is not expected; 1e-5 is far above that and far below any
#: formula error worth finding.
PROBABILITY_TOLERANCE = 1e-5
#: Relative tolerance of two evaluations of the same log density.
LOG_DENSITY_RTOL = 1e-6
#: Factor applied to a parameter to see whether the formulas read it from ``params``.
PERTURBATION = 1.25


class PriorContractError(ValueError):
    """A partition prior does not do what the protocol says; the message names the method."""


def _name(prior) -> str:
    return prior.__name__ if isinstance(prior, type) else type(prior).__name__


def _fail(prior, method: str, message: str):
    raise PriorContractError(f"{_name(prior)}.{method}: {message}")


def _call(prior, method: str, *args, **kwargs):
    """``prior.method(*args, **kwargs)``; an exception it raises names the method."""
    try:
        return getattr(prior, method)(*args, **kwargs)
    except PriorContractError:
        raise
    except Exception as err:  # a broken prior may raise anything: name the method
        raise PriorContractError(
            f"{_name(prior)}.{method}: raised {type(err).__name__}: {err}"
        ) from err


def _close(a, b) -> bool:
    """Two log densities agree: the same infinities, finite values to :data:`LOG_DENSITY_RTOL`."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    same_inf = np.isinf(a) & (a == b)
    finite = np.isfinite(a) & np.isfinite(b)
    diff = np.abs(np.where(finite, a, 0.0) - np.where(finite, b, 0.0))
    scale = np.maximum(1.0, np.abs(np.where(finite, a, 0.0)))
    return bool(np.all(same_inf | (finite & (diff <= LOG_DENSITY_RTOL * scale))))


def _plain(x):
    a = np.asarray(x)
    return a.item() if a.ndim == 0 else a.tolist()


def _softmax(log_w) -> np.ndarray:
    w = np.asarray(log_w, np.float64)
    top = np.max(w)
    if not np.isfinite(top):
        return np.full(w.shape, np.nan)
    p = np.exp(w - top)
    return p / p.sum()


# -- the pieces of the contract ---------------------------------------------------------------
def _check_members(prior) -> str:
    missing = [m for m in PROTOCOL_MEMBERS if getattr(prior, m, None) is None]
    if missing:
        _fail(prior, missing[0], f"missing from the prior (it lacks {missing} of the protocol)")
    M, T = prior.num_customers, prior.num_slots
    for name, value in (("num_customers", M), ("num_slots", T)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            _fail(prior, name, f"expected an integer >= 1, got {value!r}")
    sweep = prior.sampler_sweep()
    if sweep not in SWEEPS:
        _fail(prior, "sampler_sweep", f"expected one of {SWEEPS}, got {sweep!r}")
    for method in SWEEP_METHODS[sweep]:
        if not callable(getattr(prior, method, None)):
            _fail(prior, method, f"missing: the {sweep!r} sweep calls it")
    link_sweep = sweep in SWEEP_METHODS and "link_log_weights" in SWEEP_METHODS[sweep]
    if bool(getattr(prior, "link_valued", False)) != link_sweep:
        _fail(
            prior,
            "sampler_sweep",
            f"returns {sweep!r} but link_valued is {getattr(prior, 'link_valued', False)!r} "
            "(link sweeps and link values go together)",
        )
    if link_sweep and T != M:
        _fail(prior, "num_slots", f"a link prior has a table per customer ({M}), got {T}")
    return sweep


def _fixed_prior(prior):
    """The prior with every parameter that has a prior set to a value inside its support
    (its mean where finite, else 1), and the declared-parameter checks."""
    params = _call(prior, "sampler_params")
    if not isinstance(params, dict) or not all(isinstance(k, str) for k in params):
        _fail(prior, "sampler_params", f"expected a dict of names to values, got {params!r}")
    for k, v in params.items():
        if isinstance(v, Distribution):
            if v.batch_shape != () or v.event_shape != ():
                _fail(prior, "sampler_params", f"{k}: expected a scalar prior, got {v}")
        elif np.ndim(v) != 0:
            _fail(prior, "sampler_params", f"{k}: expected a scalar, got shape {np.shape(v)}")
    declared = set(params)
    if isinstance(getattr(prior, "param_names", None), tuple):
        declared |= set(prior.param_names)
    for name, value in vars(prior).items():
        if name.startswith("_") or name in declared:
            continue
        scalar_float = isinstance(value, float | np.floating) or (
            isinstance(value, np.ndarray | jax.Array)
            and value.ndim == 0
            and np.issubdtype(value.dtype, np.floating)
        )
        if scalar_float or isinstance(value, Distribution):
            _fail(
                prior,
                "sampler_params",
                f"the scalar attribute {name!r} = {value!r} is not a declared parameter (add it "
                "to param_names, or to sampler_params and with_params): it could not carry a "
                "prior, and predictions would not know it",
            )
    drawn = {}
    for k, v in params.items():
        if isinstance(v, Distribution):
            mean = float(np.asarray(v.mean)) if np.ndim(v.mean) == 0 else np.nan
            inside = np.isfinite(mean) and bool(v.support(jnp.asarray(mean)))
            drawn[k] = mean if inside else 1.0
    fixed = _call(prior, "with_params", drawn) if drawn else prior
    got = _call(fixed, "sampler_params")
    for k, v in drawn.items():
        if not np.isclose(float(np.asarray(got.get(k, np.nan))), v):
            _fail(prior, "with_params", f"{k}: set to {v}, sampler_params() then says {got.get(k)}")
    original = _call(prior, "sampler_params")
    if drawn and any(not isinstance(original[k], Distribution) for k in drawn):
        _fail(prior, "with_params", "changed the prior it was called on (expected a new prior)")
    return fixed


def _test_values(prior, sweep, data, params, sample) -> list[np.ndarray]:
    M, T = prior.num_customers, prior.num_slots
    if sweep == SWEEP_FIXED:
        return [sample]
    if sweep == SWEEP_LABELS:
        idx = np.arange(M)
        values = [np.zeros(M, np.int32), idx % T, (idx // 2) % T, (idx * 2 // 3) % T]
        values = [np.asarray(canonical_labels(jnp.asarray(v, jnp.int32), T)) for v in values]
    else:
        dense = _dense_links(prior, data, params)
        other = np.where(np.eye(M, dtype=bool), -np.inf, dense)
        best = np.argmax(other, axis=1)
        nearest = np.where(np.isfinite(other.max(axis=1)), best, np.arange(M))
        values = [np.arange(M), nearest]
    values.append(sample)
    unique = {tuple(int(x) for x in v): np.asarray(v, np.int32) for v in values}
    return list(unique.values())


def _dense_links(prior, data, params) -> np.ndarray:
    """``[M, M]`` link log weights of the sampler's candidate lists (``-inf`` elsewhere)."""
    cand, lw = _call(prior, "link_log_weights", data, params)
    cand, lw = np.asarray(cand), np.asarray(lw, np.float64)
    M = prior.num_customers
    if cand.ndim != 2 or cand.shape[0] != M or lw.shape != cand.shape:
        _fail(
            prior,
            "link_log_weights",
            f"expected (candidates [{M}, Kn], log_weights [{M}, Kn]), got shapes {cand.shape}, "
            f"{lw.shape}",
        )
    if not np.issubdtype(cand.dtype, np.integer):
        _fail(prior, "link_log_weights", f"candidates: expected integers, got {cand.dtype}")
    valid = cand != NO_CANDIDATE
    if np.any((cand[valid] < 0) | (cand[valid] >= M)):
        _fail(prior, "link_log_weights", f"candidates: expected indices in [0, {M}) or padding")
    dense = np.full((M, M), -np.inf)
    rows = np.broadcast_to(np.arange(M)[:, None], cand.shape)
    dense[rows[valid], cand[valid]] = lw[valid]
    return dense


def _log_probs(prior, values) -> np.ndarray:
    """``log_prob`` of each row of ``values [n, M]``, one at a time (bounded memory)."""
    stacked = jnp.asarray(np.asarray(values, np.int32))
    lp = _call(jax.lax, "map", prior.log_prob, stacked, batch_size=16)
    return np.asarray(lp, np.float64)


def _check_density(prior, values, data, params):
    M = prior.num_customers
    out = []
    for v in values:
        lp = _call(prior, "log_prob", jnp.asarray(v))
        if np.shape(lp) != () or not np.issubdtype(np.asarray(lp).dtype, np.floating):
            _fail(prior, "log_prob", f"expected a real scalar, got {np.asarray(lp)!r}")
        if not np.isfinite(float(lp)):
            _fail(prior, "log_prob", f"expected a finite value at {v.tolist()}, got {float(lp)}")
        labels = np.asarray(_call(prior, "table_labels", jnp.asarray(v)))
        if labels.shape != (M,) or not np.issubdtype(labels.dtype, np.integer):
            _fail(
                prior, "table_labels", f"expected [{M}] integers, got {labels.dtype} {labels.shape}"
            )
        if np.any((labels < 0) | (labels >= prior.num_slots)):
            _fail(prior, "table_labels", f"expected labels in [0, {prior.num_slots})")
        sizes = jnp.zeros(prior.num_slots, jnp.asarray(lp).dtype).at[labels].add(1.0)
        direct = _call(
            prior, "partition_log_prob", data, params, jnp.asarray(labels), jnp.asarray(v), sizes
        )
        if np.shape(direct) != () or not _close(direct, lp):
            _fail(
                prior,
                "partition_log_prob",
                f"gives {np.asarray(direct)!r} where log_prob gives {float(lp)} (at {v.tolist()})",
            )
        out.append(float(lp))
    batched = np.asarray(_call(prior, "log_prob", jnp.asarray(np.stack(values))))
    if batched.shape != (len(values),) or not _close(batched, out):
        _fail(prior, "log_prob", f"a batch of values gives {batched}, one at a time {out}")
    return np.asarray(out)


def _check_parameters_are_read(prior, values, data, params):
    """Each fixed parameter changed in ``params`` and through ``with_params`` gives the same
    density: the formulas read it from ``params``, as a sampler moving it needs."""
    v = jnp.asarray(values[-1])
    labels = _call(prior, "table_labels", v)
    for k, value in params.items():
        new = float(np.asarray(value)) * PERTURBATION
        if k == "discount":  # a probability-like parameter stays inside (0, 1)
            new = float(np.asarray(value)) / PERTURBATION
        moved = _call(prior, "with_params", {k: new})
        by_params = {**params, k: jnp.asarray(new)}
        sizes = jnp.zeros(prior.num_slots, jnp.result_type(float)).at[labels].add(1.0)
        direct = _call(prior, "partition_log_prob", data, by_params, labels, v, sizes)
        expected = _call(moved, "log_prob", v)
        if not _close(direct, expected):
            _fail(
                prior,
                "partition_log_prob",
                f"ignores params[{k!r}] (with {k} = {new}: {float(direct)} from params, "
                f"{float(expected)} from with_params); read parameters from params",
            )


def _label_conditionals(prior, values, data, params, has_rule, report):
    """Customer ``i``'s conditional over the slots, from the sampler and from the joint.

    Two readings of a label density exist, and the sampler's weights say which one a prior
    uses: a density over *label vectors* (finite mixture, Potts: every empty slot is a cluster
    of its own, each with its weight) or over *partitions* (CRP, Pitman-Yor: every empty slot
    gives the same partition, and the new-table weight goes to one of them).
    """
    T = prior.num_slots
    M = prior.num_customers
    for v in values:
        for i in sorted({0, M // 2, M - 1}):
            sizes = np.bincount(np.delete(v, i), minlength=T).astype(np.float64)[:T]
            empty = sizes == 0
            cand = np.tile(v, (T, 1))
            cand[:, i] = np.arange(T)
            lp = _log_probs(prior, cand)
            lw = np.asarray(
                _call(
                    prior, "label_log_weights", data, params, i, jnp.asarray(v), jnp.asarray(sizes)
                ),
                np.float64,
            )
            if lw.shape != (T,):
                _fail(prior, "label_log_weights", f"expected [{T}] log weights, got {lw.shape}")
            partitions = empty.sum() > 1 and np.isfinite(lw[empty]).sum() == 1
            if partitions:
                if not _close(lp[empty], np.full(empty.sum(), lp[empty][0])):
                    _fail(
                        prior,
                        "label_log_weights",
                        "gives one empty slot the new-table weight (a density over partitions), "
                        "but log_prob differs between the empty slots",
                    )
                joint = _softmax(np.append(lp[~empty], lp[empty][0]))
                _compare(prior, "label_log_weights", _aggregate(lw, empty), joint, v, i)
            else:
                joint = _aggregate(lp, empty)
                _compare(prior, "label_log_weights", _softmax(lw), _softmax(lp), v, i)
            if has_rule:
                log_w, log_new = prior.predictive_log_weights(params, sizes=jnp.asarray(sizes))
                log_w = np.asarray(log_w, np.float64)
                if log_w.shape != (T,) or np.shape(log_new) != ():
                    _fail(
                        prior,
                        "predictive_log_weights",
                        f"expected ([{T}], scalar) from sizes, got {log_w.shape}, "
                        f"{np.shape(log_new)}",
                    )
                rule = _aggregate(log_w, empty, float(log_new))
                _compare(prior, "predictive_log_weights", rule, joint, v, i)
    report.append("label_log_weights = the joint's conditional")
    if has_rule:
        report.append("predictive_log_weights = the joint's conditional (sequential rule)")


def _aggregate(log_w, empty, log_new=-np.inf) -> np.ndarray:
    """Occupied slots one by one, then every empty slot (and a new table) together: what a
    new customer's prediction sees (an empty table's policy is the prior's, whichever)."""
    log_w = np.asarray(log_w, np.float64)
    rest = np.logaddexp(np.logaddexp.reduce(log_w[empty]) if empty.any() else -np.inf, log_new)
    return _softmax(np.append(log_w[~empty], rest))


def _compare(prior, method, got, want, value, i):
    if not np.all(np.isfinite(got)) or np.max(np.abs(got - want)) > PROBABILITY_TOLERANCE:
        _fail(
            prior,
            method,
            f"customer {i}'s conditional at {value.tolist()} is {np.round(got, 6).tolist()}, the "
            f"joint (log_prob ratios) gives {np.round(want, 6).tolist()}",
        )


def _link_conditionals(prior, values, data, params, distances, report):
    M = prior.num_customers
    dense = _dense_links(prior, data, params)
    for v in values:
        for i in sorted({0, M // 2, M - 1}):
            cand = np.tile(v, (M, 1))
            cand[:, i] = np.arange(M)
            joint = _softmax(_log_probs(prior, cand))
            _compare(prior, "link_log_weights", _softmax(dense[i]), joint, v, i)
            row = np.array(distances[i], np.float64)
            row[i] = np.inf  # the new customer is customer i, seen from the others
            log_w, log_self = prior.predictive_log_weights(
                params, distances=jnp.asarray(row[None], jnp.asarray(distances).dtype)
            )
            log_w = np.asarray(log_w, np.float64)
            if log_w.shape != (1, M) or np.shape(log_self) != (1,):
                _fail(
                    prior,
                    "predictive_log_weights",
                    f"expected ([1, {M}], [1]) from distances [1, {M}], got {log_w.shape}, "
                    f"{np.shape(log_self)}",
                )
            rule = log_w[0].copy()
            rule[i] = float(np.asarray(log_self)[0])
            _compare(prior, "predictive_log_weights", _softmax(rule), joint, v, i)
    report.append("link_log_weights = the joint's conditional")
    report.append("predictive_log_weights = the joint's conditional (a new customer's links)")


def _has_rule(prior, params, sweep, distances) -> bool:
    """Whether the prior predicts a new customer (a prior without a rule raises ValueError)."""
    try:
        if sweep == SWEEP_LABELS:
            prior.predictive_log_weights(params, sizes=jnp.zeros(prior.num_slots))
        elif sweep != SWEEP_FIXED:
            prior.predictive_log_weights(params, distances=jnp.asarray(distances)[:1])
        else:
            prior.predictive_log_weights(params, sizes=jnp.zeros(prior.num_slots))
    except ValueError:
        return False
    return True


def _check_spec(prior, fixed, sweep, has_rule, values, params, distances, report):
    spec = _call(prior, "spec")
    try:
        stored = json.loads(json.dumps(spec, default=_plain))
    except (TypeError, ValueError) as err:
        _fail(prior, "spec", f"expected plain JSON data, got {spec!r} ({err})")
    for key in ("prior", "class", "num_customers", "num_slots"):
        if key not in stored:
            _fail(prior, "spec", f"expected the key {key!r}, got {sorted(stored)}")
    if stored["num_customers"] != prior.num_customers or stored["num_slots"] != prior.num_slots:
        _fail(prior, "spec", "num_customers / num_slots differ from the prior's")
    for k, v in _call(prior, "sampler_params").items():
        if k not in stored:
            _fail(prior, "spec", f"the parameter {k!r} is missing (predictions read it there)")
        want = None if isinstance(v, Distribution) else _plain(v)
        if want is None and stored[k] is not None:
            _fail(prior, "spec", f"{k} has a prior (its draws are per sample): expected None")
        if want is not None and not np.isclose(float(stored[k]), float(want)):
            _fail(prior, "spec", f"{k}: stores {stored[k]}, the prior has {want}")
    cls = registered_prior_class(stored["class"])
    if cls is not type(prior):
        _fail(
            prior,
            "spec",
            f"'class' is {stored['class']!r}, which names {cls!r} in the registry of prior "
            f"classes, not {type(prior).__name__} (subclass behaviorzoo.models.PartitionPrior, "
            "or call register_prior_class)",
        )
    rebuilt = _call(type(prior), "for_prediction", stored)
    if rebuilt.num_customers != prior.num_customers:
        _fail(prior, "for_prediction", "rebuilt a prior over another number of customers")
    if set(rebuilt.sampler_params()) != set(_call(prior, "sampler_params")):
        _fail(
            prior,
            "for_prediction",
            f"the rebuilt prior's parameters are {sorted(rebuilt.sampler_params())}, expected "
            f"{sorted(params)}",
        )
    report.append("spec() -> JSON -> for_prediction")
    if not has_rule:
        return
    if sweep == SWEEP_LABELS:
        for v in values:
            sizes = jnp.asarray(np.bincount(v, minlength=prior.num_slots).astype(np.float64))
            a = fixed.predictive_log_weights(params, sizes=sizes)
            b = _call_rebuilt(prior, rebuilt, params, sizes=sizes)
            if not all(_close(x, y) for x, y in zip(a, b, strict=True)):
                _fail(prior, "for_prediction", "the rebuilt prior predicts another rule")
    else:
        d = jnp.asarray(distances)
        a = fixed.predictive_log_weights(params, distances=d)
        b = _call_rebuilt(prior, rebuilt, params, distances=d)
        if not all(_close(x, y) for x, y in zip(a, b, strict=True)):
            _fail(prior, "for_prediction", "the rebuilt prior predicts another rule")
    report.append("for_prediction keeps the rule for a new customer")


def _call_rebuilt(prior, rebuilt, params, **kwargs):
    try:
        return rebuilt.predictive_log_weights(params, **kwargs)
    except Exception as err:  # the rebuilt prior is for_prediction's work
        raise PriorContractError(
            f"{_name(prior)}.for_prediction: the rebuilt prior's predictive_log_weights raised "
            f"{type(err).__name__}: {err}"
        ) from err


def _check_sample(prior, sweep, key) -> np.ndarray:
    M, T = prior.num_customers, prior.num_slots
    value = np.asarray(_call(prior, "sample", key))
    if value.shape != (M,) or not np.issubdtype(value.dtype, np.integer):
        _fail(prior, "sample", f"expected [{M}] integers, got {value.dtype} {value.shape}")
    high = M if sweep not in (SWEEP_LABELS, SWEEP_FIXED) else T
    if np.any((value < 0) | (value >= high)):
        _fail(prior, "sample", f"expected values in [0, {high}), got {value.tolist()}")
    return value.astype(np.int32)


def check_prior(prior, *, distances=None) -> tuple[str, ...]:
    """Check that ``prior`` implements the partition prior contract; return what was checked.

    Args:
      prior: a partition prior (a subclass of :class:`~behaviorzoo.models.PartitionPrior`,
        or any object implementing the protocol), best over a handful of customers.
      distances: ``[M, M]`` distances between the customers, for a link prior's rule for a
        new customer (default: the prior's own ``distances`` attribute).

    Returns:
      the names of the checks that ran (a prior without a rule for a new customer, such as
      ``PottsPartition``, skips the rule's checks).

    Raises:
      PriorContractError: (a ``ValueError``) naming the method that breaks the contract.

    Example:
      >>> from behaviorzoo.models import check_prior, priors
      >>> "spec() -> JSON -> for_prediction" in check_prior(priors.ChineseRestaurantProcess(4))
      True
    """
    report: list[str] = []
    sweep = _check_members(prior)
    report.append(f"protocol members, sweep {sweep!r}")
    fixed = _fixed_prior(prior)
    params = (
        fixed.fixed_params() if hasattr(fixed, "fixed_params") else _call(fixed, "sampler_params")
    )
    data = _call(fixed, "sampler_data")
    if sweep not in (SWEEP_LABELS, SWEEP_FIXED):
        distances = getattr(prior, "distances", None) if distances is None else distances
        if distances is None or np.shape(distances) != (prior.num_customers,) * 2:
            raise ValueError(
                "distances: a link prior's rule for a new customer takes the distances to the "
                f"customers; expected an [{prior.num_customers}, {prior.num_customers}] matrix "
                f"(or a prior with a distances attribute), got {np.shape(distances)}"
            )
    report.append("declared parameters, with_params")
    # A fixed key: the check is deterministic.
    sample = _check_sample(fixed, sweep, jax.random.PRNGKey(0))
    values = _test_values(fixed, sweep, data, params, sample)
    # log_prob's own data (a ddCRP keeps pruned candidate lists for its sampler only).
    density_data = fixed.log_prob_data() if hasattr(fixed, "log_prob_data") else data
    _check_density(fixed, values, density_data, params)
    report.append("log_prob = partition_log_prob, batched; sample")
    _check_parameters_are_read(fixed, values, density_data, params)
    report.append("formulas read params")
    has_rule = _has_rule(fixed, params, sweep, distances)
    if sweep == SWEEP_LABELS:
        _label_conditionals(fixed, values, data, params, has_rule, report)
    elif sweep != SWEEP_FIXED:
        if not has_rule:
            _fail(prior, "predictive_log_weights", "a link prior must predict a new customer")
        _link_conditionals(fixed, values, data, params, distances, report)
    _check_spec(prior, fixed, sweep, has_rule, values, params, distances, report)
    return tuple(report)
