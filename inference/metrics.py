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
