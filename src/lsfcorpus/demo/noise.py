"""Seeded random streams and smooth random signals of the demo generator.

Every random draw of :func:`lsfcorpus.demo.captures.generate_demo` comes from a generator
seeded by the demo's ``seed`` and the names of what is drawn (:func:`seeded_rng`), so a
smaller demo is a subset of a bigger one and switching one part off leaves the others as
they were.
"""

from __future__ import annotations

import zlib

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

__all__ = ["seeded_rng", "smooth_noise"]


def seeded_rng(seed: int, *keys: str) -> np.random.Generator:
    """A generator seeded by ``seed`` and names (CRC-32), independent of other streams."""
    words = [int(seed) & 0xFFFFFFFF] + [zlib.crc32(k.encode()) for k in keys]
    return np.random.default_rng(np.random.SeedSequence(words))


def smooth_noise(rng: np.random.Generator, n_frames: int, n_dims: int, rate: float,
                  timescale_s: float) -> np.ndarray:
    """Smooth random signals (Gaussian-filtered white noise), zero mean, unit std per column.

    The noise is drawn and filtered on a grid ``timescale/8`` apart (a Gaussian of width
    ``timescale`` has no detail finer than that), then interpolated by a cubic spline to
    every frame, which keeps long timescales cheap.

    Returns
    -------
    (n_frames, n_dims) float64
    """
    sigma = max(timescale_s * rate, 1e-3)  # in frames
    step = max(1, int(sigma // 8))
    n_coarse = (n_frames - 1) // step + 2
    white = rng.normal(size=(n_coarse, n_dims))
    coarse = gaussian_filter1d(white, sigma=sigma / step, axis=0, mode="reflect")
    if step > 1:
        knots = np.arange(n_coarse) * step
        sm = CubicSpline(knots, coarse, axis=0)(np.arange(n_frames))
    else:
        sm = coarse[:n_frames]
    sm -= sm.mean(axis=0)
    std = sm.std(axis=0)
    return sm / np.where(std > 0, std, 1.0)

