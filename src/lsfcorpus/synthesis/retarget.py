"""Actor-to-avatar adaptation by radial basis functions (eq. 1).

Read as the usual expression-cloning fit (method notes §Synthesis 1): the interpolant's
centres are the actor's **neutral** marker positions and it is fitted so that every
neutral marker lands exactly on its avatar vertex ``B0[V]``; it is then applied to every
marker of every frame. Both sides must already be in millimetres.

The kernel (:data:`KERNELS`): eq. 1's cubic ``r³`` (the default), or the thin-plate spline
``r² log r``, both with a linear polynomial. They agree at the neutral markers and differ
in how a marker's motion away from them is carried over. Measured side by side (README,
"The retarget kernel"), the thin-plate spline gives the lower held-out marker error and
residual on Facial-Sing.c3d (3.114 against 3.215 mm, 1.550 against 1.567 mm) and about the
same on the demo (coefficient RMSE 0.0567 against 0.0569), but a lower leave-one-actor-out
HMM accuracy on the demo (0.9735 against 0.9763), so it is not the default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import RBFInterpolator

from lsfcorpus.errors import InputError
from lsfcorpus.io.rig import RIG_UNITS

__all__ = ["KERNELS", "Retargeter", "check_scale", "fit_retarget", "retarget"]

#: The retarget kernels of the config (``retarget.kernel``), the default first.
KERNELS = ("cubic", "thin_plate_spline")


@dataclass(frozen=True, eq=False)
class Retargeter:
    """A fitted actor-space → avatar-space map (eq. 1). Call it on marker frames.

    Attributes
    ----------
    source : ndarray, shape (m, 3)
        Actor neutral markers (the RBF centres), mm.
    target : ndarray, shape (m, 3)
        Avatar marker vertices ``B0[V]``, mm.
    interpolator : scipy.interpolate.RBFInterpolator
        The fitted interpolant.
    """

    source: np.ndarray
    target: np.ndarray
    interpolator: RBFInterpolator

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        """Map marker positions to avatar space.

        Parameters
        ----------
        positions : ndarray, shape (..., 3)
            Actor-space positions, mm (e.g. ``(n_frames, m, 3)``); NaN rows stay NaN.

        Returns
        -------
        ndarray, same shape
            Avatar-space positions, mm.
        """
        x = np.asarray(positions, dtype=np.float64)
        if x.shape[-1] != 3:
            raise ValueError(f"positions must end in a coordinate axis of 3, got {x.shape}")
        flat = x.reshape(-1, 3)
        ok = ~np.isnan(flat).any(axis=1)
        out = np.full_like(flat, np.nan)
        if ok.any():
            out[ok] = self.interpolator(flat[ok])
        return out.reshape(x.shape)


def fit_retarget(
    source: np.ndarray,
    target: np.ndarray,
    *,
    kernel: str = KERNELS[0],
    degree: int = 1,
    epsilon: float | None = None,
    smoothing: float = 0.0,
) -> Retargeter:
    """Fit the eq. 1 interpolant: an RBF plus a linear polynomial.

    ``f(x) = Σ_k w_k φ(||x − c_k||) + a·x + d`` with centres ``c_k`` the actor's neutral
    markers, solved so that ``f(c_k) = target_k`` exactly (``smoothing=0``). This is
    ``scipy.interpolate.RBFInterpolator(kernel=kernel, degree=1)``; the default
    ``kernel="cubic"`` (φ(r) = r³) is eq. 1 as written, ``"thin_plate_spline"`` (φ(r) = r²
    log r) the alternative (module doc).

    Parameters
    ----------
    source : ndarray, shape (m, 3)
        Actor neutral marker positions, mm (distinct, finite, not all coplanar).
    target : ndarray, shape (m, 3)
        Avatar vertex positions ``B0[V]`` of the same markers, mm.
    kernel, degree, epsilon, smoothing
        Passed to ``RBFInterpolator``; :data:`KERNELS` are the config's choices. Other
        values exist for reference checks (e.g. a Gaussian kernel with ``degree=-1``).

    Returns
    -------
    Retargeter

    Raises
    ------
    InputError
        Non-finite or duplicate neutral markers (the interpolation system is singular).
    """
    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or tgt.shape != src.shape:
        raise ValueError(f"source and target must both be (m, 3), got {src.shape}, {tgt.shape}")
    bad = np.nonzero(~np.isfinite(src).all(axis=1) | ~np.isfinite(tgt).all(axis=1))[0]
    if bad.size:
        raise InputError(None, "neutral markers",
                         f"markers {bad.tolist()} have no finite neutral or vertex position",
                         "fill the neutral reference (the marker is missing in every neutral "
                         "frame) or drop the marker from the marker map")
    _, first, counts = np.unique(src, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        raise InputError(None, "neutral markers",
                         f"markers {sorted(first[counts > 1].tolist())} share a position with "
                         "another marker",
                         "remove duplicated markers from the capture or the marker map")
    kw = {} if epsilon is None else {"epsilon": float(epsilon)}
    try:
        interp = RBFInterpolator(src, tgt, kernel=kernel, degree=degree,
                                 smoothing=smoothing, **kw)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise InputError(None, "neutral markers", f"the RBF fit failed ({exc})",
                         "check that the neutral markers are distinct and not coplanar") from None
    return Retargeter(source=src.copy(), target=tgt.copy(), interpolator=interp)


def retarget(positions: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Fit eq. 1 on (source, target) and apply it to ``positions`` (..., 3), mm."""
    return fit_retarget(source, target)(positions)


def check_scale(
    source: np.ndarray, target: np.ndarray, rig_units: str, rig: str, capture: str
) -> None:
    """Refuse a face 10x too large or too small for the rig: almost always a units mistake.

    ``source`` (m, 3) is the actor's neutral pose and ``target`` (m, 3) the rig's marker
    vertices, both in mm; their RMS spread about the centroid is compared. ``rig_units``,
    ``rig`` (the rig folder) and ``capture`` name the suspects in the error.
    """

    def spread(x: np.ndarray) -> float:
        return float(np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()))

    ratio = spread(source) / max(spread(target), 1e-12)
    if 0.2 < ratio < 5.0:
        return
    step = 10.0 ** round(float(np.log10(ratio))) if ratio > 0 else float("inf")
    size = "large" if ratio > 1 else "small"
    times = f"{step:g}" if ratio > 1 else f"{1 / step:g}"
    # The rig unit that would make the sizes agree, if there is one.
    factor = RIG_UNITS.get(rig_units, 1.0) * ratio
    rig_fix = [u for u, f in RIG_UNITS.items() if u != rig_units and 0.5 < factor / f < 2]
    hint = (
        f"if the rig's OBJ files are in {rig_fix[0]}, set rig_units: {rig_fix[0]}; otherwise "
        if rig_fix
        else ""
    )
    raise InputError(
        capture,
        "units",
        f"the face is {ratio:.3g}x the size of the rig at the marker-map vertices (about "
        f"{times}x too {size}; capture converted to mm from its own units, rig {rig} "
        f"read as '{rig_units}')",
        f"{hint}check the capture's units (C3D POINT:UNITS, TRC Units, markers.csv_units for "
        "CSV) and rig_units in the config (ICT-FaceKit is cm)",
    )
