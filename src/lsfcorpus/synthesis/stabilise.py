"""Head stabilisation, gap filling and zero-phase low-pass filtering of marker takes.

Everything here works on plain arrays, frames first: positions are
``(n_frames, n_markers, 3)`` float64 in millimetres, NaN where a marker is occluded.

Stabilisation (issue 3 §1) removes the rigid head motion frame by frame with a weighted
least-squares rigid fit (:func:`kabsch`) of a rigid marker subset (the marker map's
``head`` markers, or :func:`choose_rigid_markers`) to a *reference pose*.

The reference pose is a property of the rigid marker set, not of the take. In the workflow
it is built once per actor from all its takes, with one rigidity-checked rigid set
(:mod:`lsfcorpus.synthesis.headframe`, passed as ``stabilise(..., reference=...)``); a take
stabilised alone builds it from its own frames, the same way:

1. *Shape*: the generalised-Procrustes mean shape of the rigid markers over the take's
   frames (alternate: fit every frame to the current mean; take the per-coordinate median
   of the fitted frames). The median makes it robust to a minority of bad frames.
2. *Frame*: that shape is expressed in a canonical frame built from the shape itself:
   origin at the centroid of the rigid markers, axes the principal axes of the shape
   (decreasing spread), each of the first two axes signed so that the marker-order
   moment ``sum_k (k - (K-1)/2) * proj_k`` is positive (``k`` the rigid marker's position
   in ``rigid_idx``), the third the cross product of the first two (a proper rotation).

Two takes of the same rigid marker set therefore give the same reference to the noise
level of their mean shapes. The construction is ill-conditioned only when two principal
spreads are nearly equal or a sign moment is nearly zero: :class:`Stabilised` reports both
margins (``frame_margins``) so a caller can check them.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lsfcorpus.arrays import column_runs, nanmedian
from lsfcorpus.errors import InputError

if TYPE_CHECKING:
    from lsfcorpus.synthesis.headframe import HeadFrame

__all__ = [
    "Stabilised",
    "StabilisedTake",
    "canonical_frame",
    "choose_rigid_markers",
    "fill_gaps",
    "kabsch",
    "lowpass",
    "rigid_reference",
    "rigid_transform_columns",
    "stabilise",
    "stabilise_take",
]

#: Columns of the stabilised table holding each frame's rigid transform: the rotation
#: ``R_i`` as a unit quaternion (scalar last) and the translation ``t_i`` (mm), with
#: stabilised = ``R_i @ raw + t_i``; NaN where the fit failed.
TRANSFORM_COLUMNS = ("head_qx", "head_qy", "head_qz", "head_qw",
                     "head_tx_mm", "head_ty_mm", "head_tz_mm")


def _check_positions(positions: np.ndarray, name: str = "positions") -> np.ndarray:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise ValueError(f"{name} must be (n_frames, n_markers, 3), got {pos.shape}")
    return pos


def nanpercentiles(x: np.ndarray, q: Sequence[float]) -> np.ndarray:
    """Percentiles along axis 0 ignoring NaN, as ``np.nanpercentile(x, q, axis=0)`` (linear
    interpolation) but vectorised: numpy loops over the columns in Python when NaN are
    present. Returns shape ``(len(q), *x.shape[1:])``, NaN for an all-NaN column."""
    x = np.asarray(x, dtype=np.float64)
    srt = np.sort(x, axis=0)  # NaN sort last
    n = (~np.isnan(x)).sum(axis=0)
    out = np.empty((len(q), *x.shape[1:]))
    for j, qj in enumerate(q):
        pos = np.maximum(n - 1, 0) * (float(qj) / 100.0)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, np.maximum(n - 1, 0))
        vlo = np.take_along_axis(srt, lo[None], axis=0)[0]
        vhi = np.take_along_axis(srt, hi[None], axis=0)[0]
        out[j] = np.where(n > 0, vlo + (vhi - vlo) * (pos - lo), np.nan)
    return out


def _missing(pos: np.ndarray) -> np.ndarray:
    """(f, m) bool: marker missing in frame (any coordinate NaN)."""
    return np.isnan(pos).any(axis=-1)


def kabsch(
    points: np.ndarray,
    reference: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    min_points: int = 3,
    with_scale: bool = False,
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares rigid (or similarity) fit of every frame onto a reference.

    For each frame ``i`` finds the rotation ``R_i`` (det +1, no reflections) and
    translation ``t_i`` that minimise ``sum_k w_ik ||R_i p_ik + t_i - q_k||^2``, so
    ``points @ R.transpose(0, 2, 1) + t[:, None]`` is the frame moved onto the reference.
    With ``with_scale`` it is Umeyama's (1991) similarity fit: also a scale ``s_i``, with
    ``s_i R_i p_ik + t_i`` fitted. The one rigid fit of the synthesis wing (stabilisation
    and the marker-map alignment).

    Parameters
    ----------
    points : ndarray, shape (n_frames, k, 3)
        Marker positions, mm; NaN markers get weight 0.
    reference : ndarray, shape (k, 3)
        Reference positions, mm; NaN markers get weight 0 in every frame.
    weights : ndarray, shape (n_frames, k) or (k,), optional
        Non-negative weights; default 1.
    min_points : int
        Frames with fewer markers of positive weight (or a degenerate, collinear set) get
        NaN rotation and translation.
    with_scale : bool
        Also fit a scale per frame, and return it third.

    Returns
    -------
    R : ndarray, shape (n_frames, 3, 3)
    t : ndarray, shape (n_frames, 3)
        mm.
    scale : ndarray, shape (n_frames,)
        Only with ``with_scale`` (NaN where the fit failed).

    Examples
    --------
    >>> import numpy as np
    >>> q = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> R0 = np.array([[0., -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> p = (q @ R0.T + [5., 0, 0])[None]
    >>> R, t = kabsch(p, q)
    >>> bool(np.allclose(p[0] @ R[0].T + t[0], q))
    True
    """
    pts = _check_positions(points, "points")
    ref = np.asarray(reference, dtype=np.float64)
    if ref.shape != pts.shape[1:]:
        raise ValueError(f"reference must be {pts.shape[1:]}, got {ref.shape}")
    n_f, k = pts.shape[:2]
    w = np.ones((n_f, k)) if weights is None else np.broadcast_to(
        np.asarray(weights, dtype=np.float64), (n_f, k)).copy()
    if (w < 0).any():
        raise ValueError("weights must be non-negative")
    ok = ~_missing(pts) & ~np.isnan(ref).any(axis=-1)[None, :]
    w = np.where(ok, w, 0.0)
    p = np.where(ok[..., None], pts, 0.0)
    q = np.where(np.isnan(ref), 0.0, ref)
    wsum = w.sum(axis=1)
    n_used = (w > 0).sum(axis=1)
    safe = np.where(wsum > 0, wsum, 1.0)
    pc = np.einsum("fk,fkc->fc", w, p) / safe[:, None]
    qc = (w @ q) / safe[:, None]
    pd_ = p - pc[:, None, :]
    qd = q[None, :, :] - qc[:, None, :]
    H = np.einsum("fk,fki,fkj->fij", w, pd_, qd)
    U, S, Vt = np.linalg.svd(H)
    V = Vt.transpose(0, 2, 1)
    d = np.sign(np.linalg.det(V @ U.transpose(0, 2, 1)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros((n_f, 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = V @ D @ U.transpose(0, 2, 1)
    if with_scale:  # Umeyama: s = tr(S D) / sum_k w_k |p_k - p_c|^2
        var = np.einsum("fk,fkc->f", w, pd_**2)
        s = np.where(var > 0, (S * np.diagonal(D, axis1=1, axis2=2)).sum(axis=1)
                     / np.where(var > 0, var, 1.0), 1.0)
        t = qc - s[:, None] * np.einsum("fij,fj->fi", R, pc)
    else:
        t = qc - np.einsum("fij,fj->fi", R, pc)
    top = np.where(S[:, 0] > 0, S[:, 0], 1.0)
    bad = (n_used < max(min_points, 3)) | (S[:, 1] <= 1e-10 * top)
    R[bad] = np.nan
    t[bad] = np.nan
    if with_scale:
        s[bad] = np.nan
        return R, t, s
    return R, t


def _apply(R: np.ndarray, t: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Move every frame: ``positions @ R^T + t``; (f, m, 3)."""
    return np.einsum("fij,fmj->fmi", R, positions) + t[:, None, :]


def choose_rigid_markers(
    positions: np.ndarray | Sequence[np.ndarray],
    n: int = 6,
    *,
    min_visible: float = 0.9,
    max_frames: int = 2000,
    quantiles: tuple[float, float] = (25.0, 75.0),
) -> np.ndarray:
    """Pick the subset of markers that move least relative to each other.

    For captures without head markers. Rigidly attached markers keep their mutual
    distances. The score of a pair is its *strain*: the robust spread over frames of its
    distance (inter-quartile range) divided by its median distance, so that a wide, rigid
    set (which fixes the rotation well) beats a compact cluster whose tiny distances barely
    change. Starting from all markers visible in at least ``min_visible`` of the frames,
    the marker with the largest mean strain to the remaining ones is dropped until ``n``
    are left (deterministic). On Facial-Sing.c3d, from all 37 markers, this picks exactly
    the six ``root-*`` head markers.

    Several takes of one actor (a sequence of arrays, same markers) give one subset for all
    of them: a pair's strain is then its largest strain over the takes, so a marker that
    moves in any take is not rigid; visibility is counted over all takes.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3), or a sequence of them
        mm, NaN where occluded (any head-motion state: distances are pose-invariant).
    n : int
        Number of markers to keep (at least 3).
    min_visible : float
        Minimum fraction of frames a candidate marker must be visible in.
    max_frames : int
        At most this many evenly spaced frames are used for the statistics (shared by the
        takes, at least 200 per take).
    quantiles : (float, float)
        Percentiles whose range is the robust spread of a distance. The default
        inter-quartile range ignores motion in fewer than ~25 % of the frames; frames pooled
        from many takes (one head frame per actor) use (5, 95), so that a marker moving in
        one take only is not called rigid.

    Returns
    -------
    idx : ndarray of int64, shape (n,)
        Marker indices, ascending.
    """
    takes = [positions] if isinstance(positions, np.ndarray) else list(positions)
    takes = [_check_positions(t) for t in takes]
    if n < 3:
        raise ValueError(f"need at least 3 rigid markers, got n={n}")
    if not takes or any(t.shape[1] != takes[0].shape[1] for t in takes):
        raise ValueError("give one or more takes with the same markers")
    per_take = max(max_frames // len(takes), 200)
    takes = [t[np.linspace(0, t.shape[0] - 1, per_take).round().astype(np.int64)]
             if t.shape[0] > per_take else t for t in takes]
    vis = (~_missing(np.concatenate(takes))).mean(axis=0)
    cand = np.nonzero(vis >= min_visible)[0]
    if cand.size < n:
        raise InputError(
            None, "rigid markers",
            f"only {cand.size} markers are visible in >= {min_visible:.0%} of the frames, "
            f"{n} wanted",
            "name head markers in the marker map (role 'head') or lower the number of rigid "
            "markers",
        )
    strain = []
    for pos in takes:
        p = pos[:, cand]
        d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)  # (f, c, c)
        lo, hi, med = nanpercentiles(d, [quantiles[0], quantiles[1], 50.0])
        strain.append((hi - lo) / np.maximum(med, 1e-9))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanmax(np.stack(strain), axis=0)
    spread = np.where(np.isnan(spread), np.inf, spread)  # a pair never seen together
    keep = np.ones(cand.size, dtype=bool)
    while keep.sum() > n:
        sub = spread[np.ix_(keep, keep)]
        score = sub.sum(axis=1) / (keep.sum() - 1)
        drop = np.nonzero(keep)[0][int(np.argmax(score))]
        keep[drop] = False
    return np.sort(cand[keep]).astype(np.int64)


def canonical_frame(shape: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Canonical head-fixed frame of a rigid marker shape (see the module docstring).

    Parameters
    ----------
    shape : ndarray, shape (k, 3)
        Rigid marker positions, mm, in marker order; NaN rows are ignored.

    Returns
    -------
    axes : ndarray, shape (3, 3)
        Rows are the frame's unit axes (a proper rotation): canonical = (x - origin) @ axes.T.
    origin : ndarray, shape (3,)
        Centroid of the valid markers, mm.
    margins : (float, float)
        ``(eigen_gap, sign_margin)``: the smallest relative gap between consecutive
        principal spreads, and the smallest of the two sign moments relative to the shape's
        RMS radius times the marker count. Both near 0 mean an ill-conditioned frame.
    """
    x = np.asarray(shape, dtype=np.float64)
    ok = ~np.isnan(x).any(axis=1)
    if ok.sum() < 3:
        raise ValueError("a canonical frame needs at least 3 valid markers")
    origin = x[ok].mean(axis=0)
    xc = x[ok] - origin
    evals, evecs = np.linalg.eigh(xc.T @ xc)
    order = np.argsort(evals)[::-1]
    evals, evecs = evals[order], evecs[:, order]
    k = np.nonzero(ok)[0].astype(np.float64)
    wk = k - k.mean()
    axes = np.empty((3, 3))
    moments = []
    for a in range(2):
        m = float(wk @ (xc @ evecs[:, a]))
        moments.append(abs(m))
        axes[a] = evecs[:, a] * (1.0 if m >= 0 else -1.0)
    axes[2] = np.cross(axes[0], axes[1])
    total = max(float(evals.sum()), 1e-300)
    gaps = -np.diff(evals) / total
    rms = np.sqrt(total / xc.shape[0])
    sign_margin = min(moments) / max(rms * np.abs(wk).sum(), 1e-300)
    return axes, origin, (float(gaps.min()), float(sign_margin))


def rigid_reference(
    rigid_positions: np.ndarray,
    *,
    n_iter: int = 10,
    tol_mm: float = 1e-6,
) -> tuple[np.ndarray, tuple[float, float]]:
    """Robust generalised-Procrustes mean shape of rigid markers, in its canonical frame.

    Parameters
    ----------
    rigid_positions : ndarray, shape (n_frames, k, 3)
        The rigid markers, mm, NaN where occluded.
    n_iter : int
        Maximum alternations (fit all frames to the mean, per-coordinate median).
    tol_mm : float
        Stop when the mean shape moves less than this (mm, max over markers).

    Returns
    -------
    reference : ndarray, shape (k, 3)
        mm, in the canonical frame of :func:`canonical_frame` (NaN for a marker never seen).
    margins : (float, float)
        The canonical frame's conditioning margins.
    """
    pos = _check_positions(rigid_positions, "rigid_positions")
    vis = ~_missing(pos)
    n_vis = vis.sum(axis=1)
    if n_vis.max(initial=0) < 3:
        raise InputError(None, "rigid markers", "no frame shows 3 or more rigid markers",
                         "choose rigid (head) markers that are visible in the take")
    # Seed: the frame showing the most rigid markers. A marker missing there is filled by
    # the median of the fitted frames after the first alternation.
    ref = pos[int(np.argmax(n_vis))].copy()
    for _ in range(n_iter):
        R, t = kabsch(pos, ref)
        aligned = _apply(R, t, pos)
        good = ~np.isnan(R[:, 0, 0])
        new = nanmedian(aligned[good], axis=0) if good.any() else ref
        new = np.where(np.isnan(new), ref, new)
        # Re-centre on the canonical frame each step so the iteration cannot drift.
        axes, origin, _ = canonical_frame(new)
        new = (new - origin) @ axes.T
        change = np.nanmax(np.abs(new - ref)) if np.isfinite(ref).any() else np.inf
        ref = new
        if change < tol_mm:
            break
    axes, origin, margins = canonical_frame(ref)
    return (ref - origin) @ axes.T, margins


@dataclass(frozen=True, eq=False)
class Stabilised:
    """A take with the rigid head motion removed.

    Attributes
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        All markers in the head-fixed canonical frame, mm; NaN where occluded or where
        the frame's rigid fit failed.
    residual_mm : ndarray, shape (n_frames,)
        RMS distance of the visible rigid markers to the reference after the fit, mm
        (NaN where the fit failed).
    rotation : ndarray, shape (n_frames, 3, 3)
        ``R_i``: stabilised = raw @ R_i.T + t_i.
    translation : ndarray, shape (n_frames, 3)
        ``t_i``, mm.
    rigid_idx : ndarray of int64, shape (k,)
        Indices of the rigid markers used.
    reference : ndarray, shape (k, 3)
        Reference pose of the rigid markers in the canonical frame, mm.
    n_rigid_visible : ndarray of int64, shape (n_frames,)
        Rigid markers visible per frame.
    frame_margins : (float, float)
        Conditioning of the canonical frame (see :func:`canonical_frame`).
    """

    positions: np.ndarray
    residual_mm: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    rigid_idx: np.ndarray
    reference: np.ndarray
    n_rigid_visible: np.ndarray
    frame_margins: tuple[float, float]


def stabilise(
    positions: np.ndarray,
    rigid_idx: np.ndarray | list[int] | None = None,
    *,
    n_rigid: int = 6,
    robust: bool = True,
    n_iter: int = 10,
    reference: np.ndarray | None = None,
) -> Stabilised:
    """Remove rigid head motion frame by frame (issue 3 §1).

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        Raw marker positions, mm, NaN where occluded.
    rigid_idx : sequence of int, optional
        Indices of the rigid (head) markers; default :func:`choose_rigid_markers`.
    n_rigid : int
        Number of markers chosen when ``rigid_idx`` is None.
    robust : bool
        After the first fit, refit with Cauchy weights on each rigid marker's residual
        (scale 2.5 × the take's robust residual, at least 0.5 mm), so one bumped or
        mislabelled rigid marker does not tilt the head. Exact data is unaffected.
    n_iter : int
        Maximum generalised-Procrustes alternations for the reference shape.
    reference : ndarray, shape (k, 3), optional
        Reference shape of the rigid markers in its canonical frame, mm: the actor's head
        frame (:func:`lsfcorpus.synthesis.headframe.head_frame`), so that every take of the
        actor lands in the same frame. Default: the take's own :func:`rigid_reference`.

    Returns
    -------
    Stabilised
        Positions in the head-fixed canonical frame (module docstring), per-frame rigid
        residual, transforms, and the reference.
    """
    pos = _check_positions(positions)
    if rigid_idx is None:
        idx = choose_rigid_markers(pos, n=n_rigid)
    else:
        idx = np.asarray(rigid_idx, dtype=np.int64).ravel()
        if idx.size < 3:
            raise InputError(None, "rigid markers", f"{idx.size} rigid markers given",
                             "name at least 3 head markers (role 'head') in the marker map")
        if idx.min() < 0 or idx.max() >= pos.shape[1] or np.unique(idx).size != idx.size:
            raise ValueError(f"rigid_idx must be distinct indices in 0..{pos.shape[1] - 1}")
    rig = pos[:, idx]
    if (~_missing(rig)).sum(axis=1).max(initial=0) < 3:
        raise InputError(None, "rigid markers", "no frame shows 3 or more rigid markers",
                         "choose rigid (head) markers that are visible in the take")
    if reference is None:
        ref, margins = rigid_reference(rig, n_iter=n_iter)
    else:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.shape != (idx.size, 3):
            raise ValueError(f"reference must be ({idx.size}, 3), got {ref.shape}")
        margins = canonical_frame(ref)[2]
    R, t = kabsch(rig, ref)
    if robust:
        for _ in range(2):
            res = np.linalg.norm(_apply(R, t, rig) - ref, axis=-1)  # (f, k)
            med = nanmedian(res) if np.isfinite(res).any() else 0.0
            c = max(2.5 * 1.4826 * float(med), 0.5)
            w = 1.0 / (1.0 + (np.nan_to_num(res, nan=0.0) / c) ** 2)
            R, t = kabsch(rig, ref, w)
    moved = _apply(R, t, pos)
    res = np.linalg.norm(_apply(R, t, rig) - ref, axis=-1)
    vis = ~np.isnan(res)
    n_vis = vis.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        residual = np.sqrt(np.nansum(res**2, axis=1) / n_vis)
    residual[np.isnan(R[:, 0, 0])] = np.nan
    return Stabilised(
        positions=moved,
        residual_mm=residual,
        rotation=R,
        translation=t,
        rigid_idx=idx,
        reference=ref,
        n_rigid_visible=(~_missing(rig)).sum(axis=1).astype(np.int64),
        frame_margins=margins,
    )


def rigid_transform_columns(rotation: np.ndarray, translation: np.ndarray
                            ) -> dict[str, np.ndarray]:
    """Per-frame rigid transforms as table columns (:data:`TRANSFORM_COLUMNS`)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    q = np.full((R.shape[0], 4), np.nan)
    ok = np.isfinite(R).all(axis=(1, 2))
    if ok.any():
        q[ok] = Rotation.from_matrix(R[ok]).as_quat()
    values = np.hstack([q, t])
    return {c: values[:, j] for j, c in enumerate(TRANSFORM_COLUMNS)}


def fill_gaps(positions: np.ndarray, rate: float, max_gap_s: float) -> np.ndarray:
    """Fill short interior gaps of occluded markers; leave long and edge gaps NaN.

    A gap is a run of ``n`` consecutive frames where a marker is missing; it is filled
    when it has a visible frame on both sides and ``n / rate <= max_gap_s``. With two
    visible frames on each side (``s-2, s-1`` and ``e, e+1``) the fill is the cubic
    through those four samples (exact for motion up to cubic in time); otherwise it is
    linear between the two neighbours.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        mm, NaN where occluded (a marker with any NaN coordinate counts as missing).
    rate : float
        Frame rate, Hz.
    max_gap_s : float
        Longest gap filled, seconds (0 fills nothing).

    Returns
    -------
    ndarray, shape (n_frames, n_markers, 3)
        A new array; the input is not modified.
    """
    pos = _check_positions(positions).copy()
    if not rate > 0:
        raise InputError(None, "rate", f"frame rate must be > 0 Hz, got {rate}",
                         "give the capture's frame rate")
    if not max_gap_s >= 0:
        raise InputError(None, "max_gap_s", f"must be >= 0 s, got {max_gap_s}",
                         "set the longest gap to fill in seconds, e.g. 0.1")
    miss = _missing(pos)
    pos[miss] = np.nan
    n_max = int(np.floor(max_gap_s * rate + 1e-9))
    if n_max == 0 or not miss.any():
        return pos
    f = pos.shape[0]
    col, s, e = column_runs(miss)
    length = e - s
    ok = (s > 0) & (e < f) & (length <= n_max)
    col, s, e, length = col[ok], s[ok], e[ok], length[ok]
    if col.size == 0:
        return pos
    cubic = (s >= 2) & (e + 1 < f)
    cubic[cubic] &= ~miss[s[cubic] - 2, col[cubic]] & ~miss[e[cubic] + 1, col[cubic]]
    g = np.repeat(np.arange(col.size), length)
    t = (np.arange(g.size) - np.repeat(np.cumsum(length) - length, length) + s[g]).astype(
        np.float64)
    c, sg, eg, cub = col[g], s[g], e[g], cubic[g]
    p1, p2 = pos[sg - 1, c], pos[eg, c]
    t1, t2 = (sg - 1).astype(np.float64), eg.astype(np.float64)
    u = ((t - t1) / (t2 - t1))[:, None]
    fill = (1 - u) * p1 + u * p2
    if cub.any():
        tc = t[cub]
        nodes = np.stack([sg[cub] - 2, sg[cub] - 1, eg[cub], eg[cub] + 1], axis=1)  # (n, 4)
        vals = pos[nodes, c[cub][:, None]]  # (n, 4, 3)
        tn = nodes.astype(np.float64)
        lag = np.ones((tc.size, 4))
        for i in range(4):
            for j in range(4):
                if i != j:
                    lag[:, i] *= (tc - tn[:, j]) / (tn[:, i] - tn[:, j])
        fill[cub] = np.einsum("ni,nic->nc", lag, vals)
    pos[t.astype(np.int64), c] = fill
    return pos


def lowpass(
    positions: np.ndarray,
    rate: float,
    cutoff_hz: float,
    order: int = 4,
) -> np.ndarray:
    """Zero-phase Butterworth low-pass of every contiguous visible run of every marker.

    ``scipy.signal.sosfiltfilt`` (forward and backward, so no phase lag and an effective
    order of ``2 * order``) is applied to each run of consecutive visible frames on its
    own, so nothing is smeared across a gap. Runs not longer than sosfiltfilt's default
    padding length are left unfiltered; NaN stays NaN.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        mm, NaN where occluded.
    rate : float
        Frame rate, Hz.
    cutoff_hz : float
        -3 dB cutoff of the single pass, Hz, in (0, rate / 2).
    order : int
        Butterworth order of the single pass.

    Returns
    -------
    ndarray, shape (n_frames, n_markers, 3)
        A new array.
    """
    pos = _check_positions(positions).copy()
    if not rate > 0:
        raise InputError(None, "rate", f"frame rate must be > 0 Hz, got {rate}",
                         "give the capture's frame rate")
    if not 0 < cutoff_hz < rate / 2:
        raise InputError(None, "lowpass cutoff_hz",
                         f"cutoff {cutoff_hz} Hz is outside (0, {rate / 2:g}) Hz for {rate:g} Hz",
                         "choose a cutoff below half the frame rate, e.g. 10 Hz")
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    from scipy import signal  # imported here: scipy.signal costs ~1 s at start-up

    sos = signal.butter(order, cutoff_hz, fs=rate, output="sos")
    padlen = 3 * (2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()),
                                         int((sos[:, 5] == 0).sum())))
    miss = _missing(pos)
    pos[miss] = np.nan
    col, s, e = column_runs(~miss)
    long = (e - s) > padlen
    col, s, e = col[long], s[long], e[long]
    if col.size == 0:
        return pos
    # One sosfiltfilt call per distinct (start, stop): markers sharing a run go together.
    key = s.astype(np.int64) * (pos.shape[0] + 1) + e
    order_ = np.argsort(key, kind="stable")
    key, col, s, e = key[order_], col[order_], s[order_], e[order_]
    bounds = np.flatnonzero(np.diff(key)) + 1
    for grp in np.split(np.arange(key.size), bounds):
        a, b = int(s[grp[0]]), int(e[grp[0]])
        cols = col[grp]
        pos[a:b, cols] = signal.sosfiltfilt(sos, pos[a:b, cols], axis=0)
    return pos


@dataclass(frozen=True, eq=False)
class StabilisedTake:
    """A take through the stabilise stage (:func:`stabilise_take`).

    Attributes
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        Markers in the head-fixed frame, mm, short gaps filled, low-passed when asked.
    fit : Stabilised
        The rigid fit (per-frame residual and transforms).
    head_frame : HeadFrame
        The rigid markers and reference shape used (given, or built from this take).
    missing_fraction_raw, missing_fraction_filled : float
        Fraction of marker samples missing before and after gap filling.
    """

    positions: np.ndarray
    fit: Stabilised
    head_frame: HeadFrame
    missing_fraction_raw: float
    missing_fraction_filled: float

    @property
    def rigid_residual_mm_median(self) -> float:
        """Median per-frame rigid residual, mm (NaN when no frame was fitted)."""
        return nanmedian(self.fit.residual_mm)


def stabilise_take(
    positions: np.ndarray,
    labels: Sequence[str],
    roles: Sequence[str],
    rate: float,
    *,
    head_frame: HeadFrame | None = None,
    max_gap_s: float = 0.1,
    lowpass_hz: float = 0.0,
    filter_order: int = 4,
    n_rigid: int = 6,
    rigid_spread_mm: float = 2.5,
) -> StabilisedTake:
    """The stabilise stage of one take: rigid set, rigid fit, gap filling, low-pass.

    Parameters
    ----------
    positions : ndarray, shape (n_frames, n_markers, 3)
        The mapped markers of the raw take, mm, NaN where occluded.
    labels, roles : sequence of str
        The markers' labels and marker-map roles (``head`` markers are the rigid
        candidates).
    rate : float
        Frame rate, Hz.
    head_frame : HeadFrame, optional
        The actor's head frame (its rigid labels must be among ``labels``); default: the
        take is its own head frame
        (:func:`lsfcorpus.synthesis.headframe.head_frame` over all its frames, with
        ``n_rigid`` and ``rigid_spread_mm``).
    max_gap_s : float
        Longest gap filled (:func:`fill_gaps`).
    lowpass_hz, filter_order
        :func:`lowpass` cutoff (0: no filter) and order.

    Returns
    -------
    StabilisedTake
    """
    pos = _check_positions(positions)
    labels = list(labels)
    hf = head_frame
    if hf is None:
        # Imported here: headframe builds on this module.
        from lsfcorpus.synthesis.headframe import head_frame as build_head_frame

        hf = build_head_frame([pos], labels, roles, rigid_spread_mm=rigid_spread_mm,
                              n_rigid=n_rigid, max_frames=max(pos.shape[0], 1))
    rigid = np.array([labels.index(lab) for lab in hf.rigid], dtype=np.int64)
    st = stabilise(pos, rigid, reference=hf.reference_mm)
    out = fill_gaps(st.positions, rate, max_gap_s)
    if lowpass_hz > 0:
        out = lowpass(out, rate, lowpass_hz, order=filter_order)
    return StabilisedTake(
        positions=out, fit=st, head_frame=hf,
        missing_fraction_raw=float(np.isnan(pos[..., 0]).mean()),
        missing_fraction_filled=float(np.isnan(out[..., 0]).mean()),
    )
