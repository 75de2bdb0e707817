"""Solve strengths chosen from the markers alone: leave-markers-out cross-validation.

The ``sparse`` and ``temporal`` solves (:mod:`lsfcorpus.synthesis.solve`) have three
strengths, ``tikhonov``, ``l1`` and ``temporal_s``, whose best values depend on the rig
(how well its shapes are observed by the markers), the marker set and the capture noise:
measured, the best Tikhonov strength on the ICT rig is about 10× smaller than on the demo
rig. No fixed default carries across rigs, and real captures have no ground truth. So,
per actor: hold out a fold of the face markers, solve with the others, and measure how far
the solved face is from the held-out markers; the strengths with the lowest held-out error
over all folds are chosen. Frames are a regular subsample of the actor's takes (the
per-frame strengths), or one contiguous stretch (the roughness time constant, which
couples frames).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from lsfcorpus.synthesis.solve import SolveParams, solve_frames

__all__ = [
    "L1_GRID",
    "TEMPORAL_GRID",
    "TIKHONOV_GRID",
    "StrengthChoice",
    "choose_strengths",
    "held_out_error_mm",
    "held_out_frames_error_mm",
    "marker_folds",
]

#: Candidate strengths (units of the data term, :mod:`lsfcorpus.synthesis.solve`).
TIKHONOV_GRID = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)
L1_GRID = (0.0, 1e-4, 1e-3, 1e-2)
#: Candidate roughness time constants τ (s) of the ``temporal`` mode.
TEMPORAL_GRID = (0.005, 0.01, 0.02, 0.04, 0.08)


@dataclass(frozen=True)
class StrengthChoice:
    """The strengths chosen for one actor and how.

    Attributes
    ----------
    tikhonov, l1, temporal_s : float
        The strengths to solve with.
    cv_error_mm : float
        Held-out marker error (RMS over held-out samples, mm) at the chosen per-frame
        strengths; ``cv_error_temporal_mm``: held-out *frame* error at the chosen τ (NaN
        when not measured).
    chosen_by : str
        ``cv`` (cross-validated), ``config`` (fixed by the user; the error is still
        measured) or ``cv+config`` (some of each).
    table : DataFrame
        Every candidate tried: ``stage, tikhonov, l1, temporal_s, cv_error_mm, n_frames``.
    """

    tikhonov: float
    l1: float
    temporal_s: float
    cv_error_mm: float
    cv_error_temporal_mm: float
    chosen_by: str
    n_folds: int
    n_frames: int
    table: pd.DataFrame = field(repr=False, compare=False)

    def to_dict(self) -> dict:
        """JSON-ready summary (the table as a list of rows)."""
        return {
            "tikhonov": self.tikhonov,
            "l1": self.l1,
            "temporal_s": self.temporal_s,
            "cv_error_mm": self.cv_error_mm,
            "cv_error_temporal_mm": self.cv_error_temporal_mm,
            "chosen_by": self.chosen_by,
            "n_folds": self.n_folds,
            "n_frames": self.n_frames,
            "candidates": self.table.to_dict(orient="records"),
        }


def marker_folds(n_markers: int, n_folds: int, seed: int) -> list[np.ndarray]:
    """A seeded partition of the marker indices into ``n_folds`` folds of near-equal size."""
    if n_folds < 2 or n_folds > n_markers:
        raise ValueError(f"need 2 <= n_folds <= {n_markers} markers, got {n_folds}")
    order = np.random.default_rng(seed).permutation(n_markers)
    return [np.sort(f) for f in np.array_split(order, n_folds)]


def _stacked(blocks: Sequence[np.ndarray], gap: int) -> tuple[np.ndarray, list[slice]]:
    """The blocks one after the other, ``gap`` all-missing frames between them, and each
    block's rows: the folds of a search solved in one call (one kernel launch instead of one
    per fold; with a gap longer than ``temporal_gap_s`` the ``temporal`` chains of the
    blocks are separate, so each block's optimum is its own)."""
    m = blocks[0].shape[1]
    parts, rows, at = [], [], 0
    for k, blk in enumerate(blocks):
        if k and gap:
            parts.append(np.full((gap, m, 3), np.nan))
            at += gap
        parts.append(blk)
        rows.append(slice(at, at + len(blk)))
        at += len(blk)
    return np.concatenate(parts), rows


def _gap_frames(params: SolveParams, rate: float | None) -> int:
    """Missing frames between stacked folds: enough to cut the ``temporal`` chain."""
    if params.mode != "temporal" or rate is None:
        return 0
    return int(np.ceil(params.temporal_gap_s * rate)) + 2


def held_out_error_mm(
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    params: SolveParams,
    folds: Sequence[np.ndarray],
    rate: float | None = None,
) -> tuple[float, int]:
    """RMS distance (mm) between held-out markers and the face solved without them.

    Each fold's markers are set missing, the take is solved, and the solved face
    ``rest + X·basis`` is compared with the held-out markers at the frames the solve
    kept valid. Returns (error, number of held-out samples). The folds are solved in one
    call (:func:`_stacked`).
    """
    T = np.asarray(targets, dtype=np.float64)
    b, m, _ = basis.shape
    flat = basis.reshape(b, m * 3)
    masked = []
    for fold in folds:
        blk = T.copy()
        blk[:, fold] = np.nan
        masked.append(blk)
    stack, rows = _stacked(masked, _gap_frames(params, rate))
    res = solve_frames(stack, rest, basis, None, params, rate=rate)
    sq, n = 0.0, 0
    for fold, r in zip(folds, rows, strict=True):
        ok = res.valid[r]
        if not ok.any():
            continue
        pred = rest[None] + (res.X[r][ok] @ flat).reshape(-1, m, 3)
        d2 = np.sum((T[ok][:, fold] - pred[:, fold]) ** 2, axis=-1)
        seen = np.isfinite(d2)
        sq += float(d2[seen].sum())
        n += int(seen.sum())
    return (float(np.sqrt(sq / n)) if n else float("nan")), n


def held_out_frames_error_mm(
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    params: SolveParams,
    n_folds: int,
    rate: float,
) -> tuple[float, int]:
    """RMS distance (mm) between the markers of held-out frames and the face the
    ``temporal`` chain gives them from their neighbours (every ``n_folds``-th frame held out
    per fold): the classic cross-validation of a smoother's strength. The folds are solved
    in one call, as separate chains (:func:`_stacked`)."""
    T = np.asarray(targets, dtype=np.float64)
    b, m, _ = basis.shape
    flat = basis.reshape(b, m * 3)
    p = replace(params, bridge_invalid=True)
    idx = np.arange(len(T))
    outs, masked = [], []
    for k in range(n_folds):
        out = idx[(idx % n_folds == k) & (idx > 0) & (idx < len(T) - 1)]
        blk = T.copy()
        blk[out] = np.nan
        outs.append(out)
        masked.append(blk)
    stack, rows = _stacked(masked, _gap_frames(p, rate))
    res = solve_frames(stack, rest, basis, None, p, rate=rate)
    sq, n = 0.0, 0
    for out, r in zip(outs, rows, strict=True):
        X = res.X[r][out]
        ok = np.isfinite(X).all(axis=1)
        pred = rest[None] + (X[ok] @ flat).reshape(-1, m, 3)
        d2 = np.sum((T[out][ok] - pred) ** 2, axis=-1)
        seen = np.isfinite(d2)
        sq += float(d2[seen].sum())
        n += int(seen.sum())
    return (float(np.sqrt(sq / n)) if n else float("nan")), n


def _subsample(takes: Sequence[np.ndarray], max_frames: int) -> np.ndarray:
    """Every k-th frame of every take, k chosen so at most ``max_frames`` frames remain."""
    total = sum(len(t) for t in takes)
    step = max(1, int(np.ceil(total / max(max_frames, 1))))
    return np.concatenate([np.asarray(t, dtype=np.float64)[::step] for t in takes])


def _stretch(takes: Sequence[np.ndarray], n_frames: int) -> tuple[int, np.ndarray]:
    """(index, frames): the middle ``n_frames`` consecutive frames of the longest take."""
    k = int(np.argmax([len(t) for t in takes]))
    t = np.asarray(takes[k], dtype=np.float64)
    a = max(0, (len(t) - n_frames) // 2)
    return k, t[a : a + n_frames]


def choose_strengths(
    takes: Sequence[np.ndarray],
    rates: Sequence[float],
    rest: np.ndarray,
    basis: np.ndarray,
    params: SolveParams,
    *,
    tikhonov: float | None = None,
    l1: float | None = None,
    temporal_s: float | None = None,
    n_folds: int = 10,
    max_frames: int = 600,
    temporal_frames: int = 1000,
    seed: int = 0,
    progress=None,
) -> StrengthChoice:
    """Choose ``tikhonov``, ``l1`` (and ``temporal_s`` for the ``temporal`` mode) for one
    actor by leave-markers-out cross-validation; a strength given here is kept as is.

    Parameters
    ----------
    takes : sequence of ndarray, each (n_frames, m, 3)
        The actor's retargeted takes (avatar space, mm, NaN where missing).
    rates : sequence of float
        Their frame rates, Hz.
    rest, basis : ndarray
        As for :func:`lsfcorpus.synthesis.solve.solve_frames`.
    params : SolveParams
        Everything else of the solve (bounds, min_visible, …); its mode decides whether
        τ is cross-validated (``temporal``) or 0.
    tikhonov, l1, temporal_s : float, optional
        Fixed values (from the config); None means "choose".
    n_folds, max_frames, temporal_frames, seed : int
        Marker folds, frames of the per-frame search, frames of the τ search, fold seed.
    progress : callable, optional
        Called with one line per stage of the search.
    """
    if not takes:
        raise ValueError("no takes to cross-validate on")
    m = basis.shape[1]
    folds = marker_folds(m, min(n_folds, m), seed)
    frames = _subsample(takes, max_frames)
    rows = []
    base = replace(params, mode="sparse")
    grid_t = TIKHONOV_GRID if tikhonov is None else (float(tikhonov),)
    grid_l = L1_GRID if l1 is None else (float(l1),)
    for t in grid_t:
        for lam in grid_l:
            err, n = held_out_error_mm(frames, rest, basis, replace(base, tikhonov=t, l1=lam),
                                       folds)
            rows.append({"stage": "per-frame", "tikhonov": t, "l1": lam, "temporal_s": 0.0,
                         "cv_error_mm": err, "n_samples": n})
    table = pd.DataFrame(rows)
    finite = table[np.isfinite(table["cv_error_mm"])]
    if finite.empty:
        raise ValueError("no frame stays solvable with a fold of markers held out "
                         "(too few face markers visible)")
    best = finite.loc[finite["cv_error_mm"].idxmin()]
    t_best, l_best, e_best = float(best["tikhonov"]), float(best["l1"]), float(best["cv_error_mm"])
    if progress:
        progress(f"tikhonov {t_best:g}, l1 {l_best:g}: held-out marker error {e_best:.3f} mm "
                 f"({len(rows)} candidates, {n_folds} marker folds, {len(frames)} frames)")
    tau, e_tau = 0.0, float("nan")
    if params.mode == "temporal":
        # Whole frames held out and predicted by the chain from their neighbours: the
        # roughness is a smoother, and this is how a smoother's strength is validated
        # (held-out markers barely feel it: measured on the demo, 1.444 mm at τ = 0 and
        # 1.451 mm at 5 ms, although τ = 5 ms lowers the coefficient error by a third).
        k, stretch = _stretch(takes, temporal_frames)
        grid_tau = TEMPORAL_GRID if temporal_s is None else (float(temporal_s),)
        cvp = replace(params, tikhonov=t_best, l1=l_best, admm_tol=max(params.admm_tol, 1e-3))
        trows = []
        for tv in grid_tau:
            err, n = held_out_frames_error_mm(stretch, rest, basis, replace(cvp, temporal_s=tv),
                                              n_folds, rates[k])
            trows.append({"stage": "temporal", "tikhonov": t_best, "l1": l_best,
                          "temporal_s": tv, "cv_error_mm": err, "n_samples": n})
        tt = pd.DataFrame(trows)
        ok = tt[np.isfinite(tt["cv_error_mm"])]
        pick = ok.loc[ok["cv_error_mm"].idxmin()] if not ok.empty else tt.iloc[0]
        tau, e_tau = float(pick["temporal_s"]), float(pick["cv_error_mm"])
        table = pd.concat([table, tt], ignore_index=True)
        if progress:
            progress(f"temporal_s {tau:g} s: held-out frame error {e_tau:.3f} mm on "
                     f"{len(stretch)} consecutive frames")
    fixed = [v is not None for v in (tikhonov, l1)] + (
        [temporal_s is not None] if params.mode == "temporal" else [])
    chosen_by = "config" if all(fixed) else ("cv" if not any(fixed) else "cv+config")
    return StrengthChoice(
        tikhonov=t_best, l1=l_best, temporal_s=tau if params.mode == "temporal" else 0.0,
        cv_error_mm=e_best, cv_error_temporal_mm=e_tau, chosen_by=chosen_by,
        n_folds=len(folds), n_frames=len(frames), table=table,
    )
