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
