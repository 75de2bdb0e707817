"""A take's blendshape weights as both animation exports take them.

The glTF writer (:func:`lsfcorpus.corpus.gltf.write_glb`) and the Live Link Face CSV writer
(:func:`lsfcorpus.corpus.livelink.write_arkit_csv`) check the weights the same way and share
one rule for invalid frames: a frame with any non-finite weight must not put NaN in a file,
so it **holds the last valid frame** (all-zero weights, the neutral, before the first valid
frame).
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_weights", "hold_last_valid"]


def check_weights(weights: np.ndarray, n_shapes: int, rate: float) -> np.ndarray:
    """``weights`` as a float64 ``(n_frames >= 1, n_shapes)`` array, ``rate`` checked.

    Raises
    ------
    ValueError
        Another shape, no frame, or a rate that is not a positive number of Hz.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != n_shapes:
        raise ValueError(f"weights must be (n_frames, {n_shapes}), got {w.shape}")
    if w.shape[0] < 1:
        raise ValueError("weights must hold at least one frame")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive frame rate in Hz, got {rate}")
    return w


def hold_last_valid(weights: np.ndarray) -> tuple[np.ndarray, int]:
    """Replace invalid frames by the last valid one.

    Parameters
    ----------
    weights : (n_frames, n_shapes) float
        Blendshape weights; a frame with any non-finite value is invalid.

    Returns
    -------
    filled : (n_frames, n_shapes) float64
        ``weights`` with every invalid frame replaced by the last valid frame before it, or
        by zeros (the neutral) when no valid frame precedes it.
    n_invalid : int
        Number of invalid frames.

    Examples
    --------
    >>> w = np.array([[np.nan], [0.5], [np.nan], [0.7]])
    >>> hold_last_valid(w)[0].ravel().tolist()
    [0.0, 0.5, 0.5, 0.7]
    """
    w = np.asarray(weights, dtype=np.float64)
    valid = np.isfinite(w).all(axis=1)
    src = np.where(valid, np.arange(w.shape[0]), -1)
    np.maximum.accumulate(src, out=src)
    filled = np.zeros_like(w)
    ok = src >= 0
    filled[ok] = w[src[ok]]
    return filled, int((~valid).sum())
