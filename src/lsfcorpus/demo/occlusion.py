"""Occlusion gaps of the demo takes: where and how long markers go missing."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["occlusion_mask", "occlusion_propensity"]


def occlusion_mask(rng: np.random.Generator, n_frames: int, propensity: np.ndarray,
                   rate: float, fraction: float = 0.02) -> np.ndarray:
    """Occluded samples of a take: many short gaps and a few long ones.

    Short gaps last 1–20 frames; about one long gap (0.15–0.5 s) per 20 s of take. Gaps
    fall on markers in proportion to ``propensity`` (lips and lids more often, head
    markers rarely); their total is about ``fraction`` of the samples (a little less,
    where gaps overlap).

    Parameters
    ----------
    rng : numpy.random.Generator
    n_frames : int
    propensity : (n_markers,) float
        Relative gap rate of each marker.
    rate : float
        Frame rate, Hz.
    fraction : float
        Target fraction of occluded samples.

    Returns
    -------
    (n_frames, n_markers) bool
        True where the marker is occluded.
    """
    n_markers = propensity.size
    mask = np.zeros((n_markers, n_frames + 1), dtype=np.int64)
    budget = fraction * n_frames * n_markers
    if budget <= 0 or n_frames < 2:
        return np.zeros((n_frames, n_markers), dtype=bool)
    weights = propensity / propensity.sum()
    n_long = int(rng.poisson(n_frames / rate / 20.0))
    long_len = np.round(rng.uniform(0.15, 0.5, n_long) * rate).astype(np.int64)
    long_len = np.clip(long_len, 1, n_frames - 1)
    short_budget = max(budget - long_len.sum(), 0.0)
    lengths_pool = np.arange(1, 21)
    p_len = 1.0 / np.sqrt(lengths_pool)
    p_len /= p_len.sum()
    n_short = round(short_budget / float((lengths_pool * p_len).sum()))
    short_len = rng.choice(lengths_pool, size=n_short, p=p_len)
    lengths = np.minimum(np.concatenate([long_len, short_len]), n_frames - 1)
    who = rng.choice(n_markers, size=lengths.size, p=weights)
    starts = (rng.uniform(0.0, 1.0, lengths.size) * (n_frames - lengths)).astype(np.int64)
    np.add.at(mask, (who, starts), 1)
    np.add.at(mask, (who, starts + lengths), -1)
    return (np.cumsum(mask, axis=1)[:, :n_frames] > 0).T


def occlusion_propensity(labels: Sequence[str]) -> np.ndarray:
    """Relative occlusion rate per marker label: lips and lids high, head markers low."""
    out = []
    for lab in labels:
        if lab.startswith("head"):
            out.append(0.3)
        elif lab.startswith(("lip", "lid")):
            out.append(3.0)
        elif lab.startswith(("mouth", "nose_wing", "eye")):
            out.append(1.8)
        else:
            out.append(1.0)
    return np.asarray(out)

