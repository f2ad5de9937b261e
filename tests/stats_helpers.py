"""Statistical helpers shared by the tests."""

import numpy as np


def chi_square_pvalue(observed: np.ndarray, expected_probs: np.ndarray) -> float:
    """Pearson chi-square goodness-of-fit p-value, pooling cells with expected count < 5."""
    from scipy import stats

    n = observed.sum()
    expected = expected_probs * n
    order = np.argsort(expected)
    obs, exp = observed[order].astype(float), expected[order]
    pooled_o, pooled_e, acc_o, acc_e = [], [], 0.0, 0.0
    for o, e in zip(obs, exp, strict=True):
        acc_o += o
        acc_e += e
        if acc_e >= 5:
            pooled_o.append(acc_o)
            pooled_e.append(acc_e)
            acc_o = acc_e = 0.0
    if acc_e > 0:
        if pooled_e:
            pooled_o[-1] += acc_o
            pooled_e[-1] += acc_e
        else:
            pooled_o.append(acc_o)
            pooled_e.append(acc_e)
    pooled_o, pooled_e = np.array(pooled_o), np.array(pooled_e)
    if len(pooled_e) < 2:
        return 1.0
    stat = np.sum((pooled_o - pooled_e) ** 2 / pooled_e)
    return float(stats.chi2.sf(stat, len(pooled_e) - 1))


def set_partitions(n):
    """All set partitions of range(n) as canonical label tuples."""
    out = []

    def rec(i, labels, k):
        if i == n:
            out.append(tuple(labels))
            return
        for j in range(k + 1):
            rec(i + 1, labels + [j], max(k, j + 1))

    rec(0, [], 0)
    return out


def canon(z):
    """Labels relabelled by first occurrence, as a tuple."""
    seen = {}
    return tuple(seen.setdefault(int(v), len(seen)) for v in z)


def batch_means_se(draws: np.ndarray, num_batches: int) -> np.ndarray:
    """Standard errors of the mean of autocorrelated draws ``[C, L, k]`` (``C`` independent
    chains of ``L`` draws of ``k`` statistics), by non-overlapping batch means.

    Each chain is cut into ``num_batches`` consecutive batches (``L`` must be a multiple);
    with batches much longer than the autocorrelation time the ``C · num_batches`` batch
    means are close to independent, and their spread gives the standard error of the grand
    mean, ``sd(batch means) / sqrt(C · num_batches)``, whatever the autocorrelation inside a
    batch.  Returns ``[k]``.
    """
    C, L, k = draws.shape
    if L % num_batches:
        raise ValueError(f"num_batches: {num_batches} does not divide the chain length {L}")
    means = draws.reshape(C * num_batches, L // num_batches, k).mean(1)
    return means.std(0, ddof=1) / np.sqrt(C * num_batches)


def geweke_z(chain_draws: np.ndarray, prior_draws: np.ndarray, num_batches: int):
    """Geweke (2004) two-sample statistics: successive-conditional chains against
    independent marginal-conditional (prior) draws.

    ``chain_draws [C, L, k]``: the test functions along ``C`` independent chains (standard
    errors by :func:`batch_means_se`); ``prior_draws [n, k]``: independent draws.  Returns
    ``(z [k], dof)``: the difference of means in units of its standard error, and the
    degrees of freedom of the chains' error estimate (``C · num_batches − 1``) for a
    Student-t reference distribution.
    """
    se_chain = batch_means_se(chain_draws, num_batches)
    se_prior = prior_draws.std(0, ddof=1) / np.sqrt(prior_draws.shape[0])
    diff = chain_draws.mean((0, 1)) - prior_draws.mean(0)
    return diff / np.sqrt(se_chain**2 + se_prior**2), chain_draws.shape[0] * num_batches - 1
