"""Phases of an IE take from its segmentation: which HMM state is neutral, transition or peak
(:func:`map_states`, by activation), or the phases of each repetition on its own scale
(:func:`find_peaks`). :mod:`lsfcorpus.annotation.segment` fits the HMM and calls these.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lsfcorpus.annotation.features import runs, smooth_features, valid_frames


def activation(X: np.ndarray) -> np.ndarray:
    """Per-frame activation ``mean_d |x_d|`` of raw coefficients.

    Parameters
    ----------
    X : (n_frames, n_shapes) float

    Returns
    -------
    (n_frames,) float (NaN where the frame has NaN)
    """
    return np.abs(np.asarray(X, dtype=float)).mean(axis=1)


def map_states(state: np.ndarray, act: np.ndarray, n_states: int) -> tuple[dict[int, str],
                                                                             dict[int, float]]:
    """Map HMM states to phases by mean activation (lowest neutral, highest peak).

    Parameters
    ----------
    state : (n_frames,) int
        State per frame, -1 where invalid.
    act : (n_frames,) float
        Activation per frame (:func:`activation`).
    n_states : int

    Returns
    -------
    state_map : dict of int to str
    mean_activation : dict of int to float
        NaN for states never visited.

    Examples
    --------
    >>> m, _ = map_states(np.array([0, 0, 1, 2, 2]), np.array([.9, .8, .5, .0, .1]), 3)
    >>> m
    {0: 'peak', 1: 'transition', 2: 'neutral'}
    """
    ok = state >= 0
    counts = np.bincount(state[ok], minlength=n_states).astype(float)
    sums = np.bincount(state[ok], weights=act[ok], minlength=n_states)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts > 0, sums / np.where(counts > 0, counts, 1.0), np.nan)
    mapping = {s: "transition" for s in range(n_states)}
    visited = np.flatnonzero(counts > 0)
    if visited.size:
        order = visited[np.argsort(mean[visited], kind="stable")]
        mapping[int(order[0])] = "neutral"
        if order.size > 1:
            mapping[int(order[-1])] = "peak"
    return mapping, {s: float(mean[s]) for s in range(n_states)}


def half_sample_mode(x: np.ndarray) -> float:
    """Robust mode of a sample (Bickel's half-sample mode): repeatedly keep the densest half.

    Unlike the median it stays at the main cluster when up to half the sample is spread to
    one side of it.

    Examples
    --------
    >>> half_sample_mode(np.array([0.0, 0.01, -0.01, 0.02, 0.5, 0.7, 0.9]))
    -0.005
    """
    x = np.sort(np.asarray(x, dtype=float).ravel())
    if x.size == 0:
        return float("nan")
    while x.size > 3:  # log2(n) halvings
        h = (x.size + 1) // 2
        i = int(np.argmin(x[h - 1:] - x[: x.size - h + 1]))
        x = x[i : i + h]
    if x.size == 3:  # the closer pair
        x = x[:2] if x[1] - x[0] < x[2] - x[1] else x[1:] if x[1] - x[0] > x[2] - x[1] else x
    return float(np.mean(x))


def find_peaks(
    X: np.ndarray,
    neutral: np.ndarray,
    rate: float,
    *,
    smooth_s: float = 0.05,
    peak_fraction: float = 0.5,
    min_height: float = 0.1,
    noise_k: float = 8.0,
    min_peak_s: float = 0.4,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Neutral / transition / peak from the repetitions of an IE take, each on its own scale.

    The displacement of each frame from the take's neutral pose (median of the ``neutral``
    frames) along the take's expression axis (the first principal axis of the
    displacements: other movements, e.g. blinks, project little on it), smoothed over
    ``smooth_s``, rises once per repetition. A repetition is a run of frames where it
    exceeds the neutral level (its mode on neutral frames, :func:`half_sample_mode`) by
    ``max(noise_k * noise, min_height)`` (noise: its scaled median deviation below that
    level on neutral frames, which expression frames left in the neutral state do not
    reach) and holds within
    ``peak_fraction`` of its own height for at least ``min_peak_s`` (a blink does not); those
    frames are ``"peak"``, its other frames ``"transition"``, every frame outside a repetition
    ``"neutral"``. A weak repetition is a peak like a strong one; a take without a
    repetition gets no peak frame.

    Returns
    -------
    phase : (n_frames,) object
        None on invalid frames.
    info : dict
        ``n_repetitions``, ``threshold``, ``neutral_level`` and ``noise`` (coefficient
        units), ``heights`` (one per repetition).
    """
    X = np.asarray(X, dtype=float)
    valid = valid_frames(X)
    neutral = np.asarray(neutral, dtype=bool) & valid
    phase = np.full(X.shape[0], None, dtype=object)
    if not neutral.any():
        neutral = valid
    pose = np.median(X[neutral], axis=0)
    D = X[valid] - pose
    _, _, vt = np.linalg.svd(D, full_matrices=False)
    u = vt[0] * (np.sign(vt[0] @ D.mean(axis=0)) or 1.0)
    d = np.full(X.shape[0], np.nan)
    d[valid] = D @ u
    d = smooth_features(d[:, None], rate, smooth_s)[:, 0]
    # The rest level is the mode of the neutral frames' displacement and the noise its spread
    # below that mode: expressions only raise d, so frames of an expression that the
    # segmentation HMM left in its neutral state (short or unconverged takes) move neither.
    dn = d[neutral]
    level = half_sample_mode(dn)
    below = level - dn[dn <= level]
    noise = 1.4826 * float(np.median(below)) if below.size else 0.0
    threshold = level + max(noise_k * noise, min_height)
    phase[valid] = "neutral"
    heights = []
    for a, b in runs(valid & (d > threshold)):  # loop over repetitions, not frames
        h = float(d[a:b].max()) - level
        top = d[a:b] >= level + peak_fraction * h
        if top.sum() < min_peak_s * rate:  # a blink, not a held expression
            continue
        heights.append(h)
        phase[a:b] = np.where(top, "peak", "transition")
    info = {"n_repetitions": len(heights), "threshold": threshold, "neutral_level": level,
            "noise": noise, "heights": heights}
    return phase, info
