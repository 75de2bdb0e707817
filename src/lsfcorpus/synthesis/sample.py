"""The frames the report's comparison of the solve modes solves (issue 27 §3).

Every mode on every frame of every take cost the workflow as much as the corpus solve
seven times over; windows of consecutive frames around each take's most expressive and
quietest frames (:func:`sample_windows`) keep the comparison (its peak frame, its rest
frames, its roughness over consecutive frames) at a fraction of the cost.
"""

from __future__ import annotations

import numpy as np

from lsfcorpus.synthesis.solve import SolveParams, SolveResult, solve_frames

__all__ = ["frames_read", "restrict", "sample_windows", "solve_windows"]


def sample_windows(
    reference: np.ndarray, rate: float, window_s: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the frames the mode comparison solves: ``window_s`` seconds of
    consecutive frames around the take's most expressive frame and as many around its
    quietest (largest and smallest ``Σ_j |x_j|`` of ``reference``, the ground truth when
    known, else the corpus solve), merged where they overlap; every frame when
    ``window_s`` is None or the windows would cover the take.

    Examples
    --------
    >>> X = np.full((1000, 2), 0.1); X[700, 0] = 1.0; X[100, 1] = 0.0
    >>> sample_windows(X, 100.0, 1.0)
    (array([ 50, 650]), array([150, 750]))
    """
    ref = np.asarray(reference, dtype=np.float64)
    n = len(ref)
    w = n if window_s is None else max(3, round(window_s * rate))
    score = np.abs(ref).sum(axis=1)
    finite = np.isfinite(score)
    if 2 * w >= n or not finite.any():
        return np.array([0]), np.array([n])
    anchors = (int(np.argmax(np.where(finite, score, -np.inf))),
               int(np.argmin(np.where(finite, score, np.inf))))
    starts = sorted(min(max(a - w // 2, 0), n - w) for a in anchors)
    spans: list[list[int]] = []
    for a in starts:
        if spans and a <= spans[-1][1]:
            spans[-1][1] = max(spans[-1][1], a + w)
        else:
            spans.append([a, a + w])
    return np.array([a for a, _ in spans]), np.array([b for _, b in spans])


def restrict(res: SolveResult, idx: np.ndarray) -> SolveResult:
    """A solve result at the frames ``idx``."""
    return SolveResult(res.X[idx], res.residual_mm[idx], res.n_visible[idx], res.valid[idx],
                       res.iterations[idx], res.converged[idx])


def _margin(p: SolveParams, rate: float) -> int:
    """Frames solved on either side of a window in the ``temporal`` mode: six roughness time
    constants, at least 0.25 s (the pull of frames beyond it is below e⁻⁶)."""
    return int(np.ceil(max(0.25, 6.0 * p.temporal_s) * rate))


def frames_read(windows: tuple[np.ndarray, np.ndarray], n: int, p: SolveParams,
                rate: float | None) -> np.ndarray:
    """The frames a mode's comparison on ``windows`` reads: the windows' frames, with the
    margins of :func:`solve_windows` in the ``temporal`` mode; sorted, each once."""
    pad = _margin(p, rate) if p.mode == "temporal" and rate else 0
    return np.unique(np.concatenate([np.arange(max(0, a - pad), min(n, b + pad))
                                     for a, b in zip(*windows, strict=True)]))


def solve_windows(targets, rest, basis, G, p: SolveParams, rate: float,
                  windows: tuple[np.ndarray, np.ndarray]) -> SolveResult:
    """The ``temporal`` mode on each window, solved with a margin on either side
    (:func:`frames_read`), the windows' frames in order."""
    pad = _margin(p, rate)
    n, parts = len(targets), []
    for a, b in zip(*windows, strict=True):
        lo, hi = max(0, a - pad), min(n, b + pad)
        res = solve_frames(targets[lo:hi], rest, basis, G, p, rate=rate)
        parts.append(restrict(res, np.arange(a - lo, b - lo)))
    return SolveResult(*(np.concatenate([getattr(r, f) for r in parts])
                         for f in SolveResult.__dataclass_fields__))
