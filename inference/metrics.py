"""Policy-comparison metrics."""

from __future__ import annotations

import numpy as np


def circular_emd(p, q) -> np.ndarray:
    """Earth mover's distance between distributions over ``A`` equally spaced directions.

    The ground distance is the angle between directions (thesis ch. 6).  On a circle with
    equal bins, ``EMD = (2π / A) · min_c Σ_k |D_k − c|`` with ``D`` the cumulative difference
    ``cumsum(p − q)``; the minimising ``c`` is a median of ``D`` (Werman et al. 1985).

    Args:
      p, q: ``[..., A]`` probability vectors.

    Returns:
      ``[...]`` distances in radians (between 0 and π).
    """
    p, q = np.asarray(p, float), np.asarray(q, float)
    if p.shape != q.shape:
        raise ValueError(f"p, q: expected equal shapes, got {p.shape} and {q.shape}")
    A = p.shape[-1]
    d = np.cumsum(p - q, axis=-1)
    c = np.median(d, axis=-1, keepdims=True)
    return 2 * np.pi / A * np.sum(np.abs(d - c), axis=-1)


def total_variation(p, q) -> np.ndarray:
    """``½ Σ_a |p(a) − q(a)|`` along the last axis."""
    return 0.5 * np.sum(np.abs(np.asarray(p) - np.asarray(q)), axis=-1)


def policy_error(predicted, truth, states=None) -> float:
    """Mean total variation between two policies ``[S, A]`` over ``states`` (default all).

    Returns NaN for an empty ``states`` selection (e.g. no unvisited state is left).
    """
    tv = total_variation(predicted, truth)
    if states is not None:
        tv = tv[np.asarray(states)]
    return float(tv.mean()) if tv.size else float("nan")


def adjusted_rand_index(a, b) -> float:
    """Adjusted Rand index between two labellings of the same items (Hubert & Arabie 1985)."""
    a, b = np.asarray(a).ravel(), np.asarray(b).ravel()
    if a.shape != b.shape:
        raise ValueError(f"a, b: expected equal lengths, got {a.shape} and {b.shape}")
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1)

    def pairs(x):
        return (x * (x - 1) / 2).sum()

    n = a.size
    index = pairs(table)
    ra, rb = pairs(table.sum(1)), pairs(table.sum(0))
    expected = ra * rb / max(n * (n - 1) / 2, 1)
    top = 0.5 * (ra + rb) - expected
    return float((index - expected) / top) if top > 0 else 1.0
