"""Numbers that say whether solved coefficients can be trusted (issue 10 §5–6).

Plain numpy over ``(n_frames, b)`` coefficient arrays, NaN rows being invalid frames. Kept
apart from :mod:`lsfcorpus.synthesis.quality` (which imports the compiled solver) so the
quality gates and the report read them without loading numba.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ACTIVE_THRESHOLD", "cardinality", "rest_coef_sum", "roughness", "valid_rows"]

#: A shape counts as active in a frame when ``|x| > ACTIVE_THRESHOLD``.
ACTIVE_THRESHOLD = 0.05


def valid_rows(X: np.ndarray) -> np.ndarray:
    """Boolean (n_frames,): frames whose coefficients are all finite."""
    return np.isfinite(np.asarray(X, dtype=np.float64)).all(axis=1)


def rest_coef_sum(X: np.ndarray, neutral: np.ndarray | None) -> float:
    """Mean over valid neutral frames of ``Σ_j |x_j|`` (the sum of the coefficients when they
    are non-negative): 0 for a face solved exactly at rest. NaN without a neutral frame."""
    X = np.asarray(X, dtype=np.float64)
    if neutral is None:
        return float("nan")
    rows = np.asarray(neutral, dtype=bool) & valid_rows(X)
    return float(np.abs(X[rows]).sum(axis=1).mean()) if rows.any() else float("nan")


def cardinality(X: np.ndarray, threshold: float = ACTIVE_THRESHOLD) -> float:
    """Mean over valid frames of the number of shapes with ``|x| > threshold`` (NaN if none)."""
    X = np.asarray(X, dtype=np.float64)
    Xv = X[valid_rows(X)]
    return float((np.abs(Xv) > threshold).sum(axis=1).mean()) if len(Xv) else float("nan")


def roughness(X: np.ndarray, chain_start: np.ndarray | None = None) -> float:
    """Mean ``|x[t+1] − 2x[t] + x[t−1]|`` over shapes and over every run of three consecutive
    valid frames (a gap or an invalid frame breaks the chain; nothing is differenced across
    it, nor across a frame flagged in ``chain_start``, the first of a new run of consecutive
    frames: a sample of several windows). Coefficient units per frame step squared; NaN when
    no three frames qualify."""
    X = np.asarray(X, dtype=np.float64)
    if len(X) < 3:
        return float("nan")
    ok = valid_rows(X)
    triple = ok[:-2] & ok[1:-1] & ok[2:]
    if chain_start is not None:
        new = np.asarray(chain_start, dtype=bool)
        triple &= ~new[1:-1] & ~new[2:]
    if not triple.any():
        return float("nan")
    d2 = X[2:][triple] - 2.0 * X[1:-1][triple] + X[:-2][triple]
    return float(np.abs(d2).mean())
