"""Solve strengths chosen from the markers alone: leave-markers-out cross-validation.

The ``sparse`` and ``temporal`` solves (:mod:`lsfcorpus.synthesis.solve`) have three
strengths, ``tikhonov``, ``l1`` and ``temporal_s``, whose best values depend on the rig
(how well its shapes are observed by the markers), the marker set and the capture noise:
measured, the best Tikhonov strength on the ICT rig is about 10× smaller than on the demo
rig. No fixed default carries across rigs, and real captures have no ground truth. So,
per actor: hold out a fold of the face markers, solve with the others, and measure how far
the solved face is from the held-out markers. Frames are a regular subsample of the actor's
takes (the per-frame strengths), or one contiguous stretch (the roughness time constant,
which couples frames).

Which candidate is chosen (``rule``): ``min`` (the default) takes the lowest held-out
error; ``one_se`` takes the sparsest candidate (largest ``l1``, then largest ``tikhonov``)
whose pooled held-out error exceeds the lowest by at most one standard error of its paired
per-fold differences to the lowest-error candidate: the one-standard-error rule of Hastie,
Tibshirani and Friedman (*The Elements of Statistical Learning*, §7.10), with the error of
the *difference*, since every candidate is scored on the same folds. The held-out error is
flat near its minimum (on the demo, actor01: 1.4912 mm at ``l1`` 0.001, 1.4965 mm at
0.01), so ``one_se`` buys sparsity the markers cannot see; measured against the demo's
ground truth it costs a little accuracy (the README, "The solve: modes and strengths"),
hence not the default.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from lsfcorpus.synthesis.solve import SolveParams, solve_frames

__all__ = [
    "CV_RULES",
    "L1_GRID",
    "TEMPORAL_GRID",
    "TIKHONOV_GRID",
    "StrengthChoice",
    "choose_strengths",
    "held_out_error_mm",
    "held_out_fold_sums",
    "held_out_frames_error_mm",
    "held_out_grid_sums",
    "marker_folds",
]

#: Candidate strengths (units of the data term, :mod:`lsfcorpus.synthesis.solve`).
TIKHONOV_GRID = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)
L1_GRID = (0.0, 1e-4, 1e-3, 1e-2, 3e-2, 0.1)
#: How the per-frame strengths are picked from the candidates' held-out errors (module doc).
CV_RULES = ("min", "one_se")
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
        when not measured); ``cv_error_min_mm``: the lowest per-frame error of all
        candidates (equal to ``cv_error_mm`` under the ``min`` rule).
    chosen_by : str
        ``cv`` (cross-validated), ``config`` (fixed by the user; the error is still
        measured) or ``cv+config`` (some of each).
    rule : str
        How the per-frame candidate was picked (:data:`CV_RULES`); moot when ``chosen_by``
        is ``config`` (one candidate).
    table : DataFrame
        Every candidate tried: ``stage, tikhonov, l1, temporal_s, cv_error_mm, n_samples``
        and, per-frame rows, ``cv_excess_mm`` (its error minus the lowest) and ``cv_se_mm``
        (the standard error of its per-fold differences to the lowest-error candidate).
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
    rule: str = "min"
    cv_error_min_mm: float = float("nan")

    def to_dict(self) -> dict:
        """JSON-ready summary (the table as a list of rows)."""
        return {
            "tikhonov": self.tikhonov,
            "l1": self.l1,
            "temporal_s": self.temporal_s,
            "cv_error_mm": self.cv_error_mm,
            "cv_error_temporal_mm": self.cv_error_temporal_mm,
            "chosen_by": self.chosen_by,
            "rule": self.rule,
            "cv_error_min_mm": self.cv_error_min_mm,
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


def held_out_fold_sums(
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    params: SolveParams,
    folds: Sequence[np.ndarray],
    rate: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per fold: the sum of squared distances (mm²) between its held-out markers and the
    face solved without them, and the number of held-out samples.

    Each fold's markers are set missing, the take is solved, and the solved face
    ``rest + X·basis`` is compared with the held-out markers at the frames the solve
    kept valid. The folds are solved in one call (:func:`_stacked`).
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
    sq, n = np.zeros(len(folds)), np.zeros(len(folds), dtype=np.int64)
    for k, (fold, r) in enumerate(zip(folds, rows, strict=True)):
        ok = res.valid[r]
        if not ok.any():
            continue
        pred = rest[None] + (res.X[r][ok] @ flat).reshape(-1, m, 3)
        d2 = np.sum((T[ok][:, fold] - pred[:, fold]) ** 2, axis=-1)
        seen = np.isfinite(d2)
        sq[k], n[k] = float(d2[seen].sum()), int(seen.sum())
    return sq, n


def held_out_error_mm(
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    params: SolveParams,
    folds: Sequence[np.ndarray],
    rate: float | None = None,
) -> tuple[float, int]:
    """RMS distance (mm) between held-out markers and the face solved without them, over
    all folds (:func:`held_out_fold_sums`), and the number of held-out samples."""
    sq, n = held_out_fold_sums(targets, rest, basis, params, folds, rate)
    total = int(n.sum())
    return (float(np.sqrt(sq.sum() / total)) if total else float("nan")), total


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


def _pick(table: pd.DataFrame, fold_err: np.ndarray, rule: str) -> tuple[int, pd.DataFrame]:
    """(row of the chosen candidate, the table with ``cv_excess_mm`` and ``cv_se_mm``).

    ``fold_err`` is (candidates, folds) of per-fold RMS errors, NaN where a fold had no
    held-out sample. ``cv_excess_mm`` is a candidate's pooled error minus the lowest;
    ``cv_se_mm`` the standard error of its per-fold differences to the lowest-error
    candidate (paired: the same folds). ``min``: the lowest pooled error. ``one_se``: among
    the candidates with ``cv_excess_mm <= cv_se_mm``, the largest ``l1``, then the largest
    ``tikhonov`` (module doc)."""
    err = table["cv_error_mm"].to_numpy(float)
    best = int(np.nanargmin(err))
    d = fold_err - fold_err[best]
    se = np.full(len(err), np.nan)
    for i, row in enumerate(d):  # a few dozen candidates
        row = row[np.isfinite(row)]
        if row.size:
            se[i] = row.std(ddof=1) / np.sqrt(row.size) if row.size > 1 else 0.0
    excess = err - err[best]
    out = table.assign(cv_excess_mm=excess, cv_se_mm=se)
    if rule == "min":
        return best, out
    ok = np.isfinite(excess) & (excess <= se + 1e-12)
    ok[best] = True
    cand = np.flatnonzero(ok)
    order = np.lexsort((table["tikhonov"].to_numpy(float)[cand], table["l1"].to_numpy(float)[cand]))
    return int(cand[order[-1]]), out


def held_out_grid_sums(
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    params: SolveParams,
    folds: Sequence[np.ndarray],
    grid_t: Sequence[float],
    grid_l: Sequence[float],
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`held_out_fold_sums` of the ``sparse`` solve for every (tikhonov, l1) of a grid
    at once: ``sq`` (candidates, folds), tikhonov-major (``grid_l`` varies fastest), and ``n``
    (folds,), the same for every candidate.

    One kernel call (:func:`lsfcorpus.synthesis.kernels._box_grid`): each frame's normal
    equations with a fold held out are built once for all candidates, and each candidate
    starts its active set from its neighbour's solution on the grid (the previous tikhonov
    at the same l1; along the first tikhonov, the previous l1; the very first candidate from
    the clipped unconstrained solution). The optimum is unique, so the sums equal one
    :func:`held_out_fold_sums` per candidate up to rounding (checked in the tests); measured
    on the demo actors (54 candidates, 10 folds, 602 frames, one thread): 0.9–1.1 CPU-s
    instead of 12.6–15.1."""
    import numba as nb

    from lsfcorpus.synthesis.jit import ensure_disk_cache
    from lsfcorpus.synthesis.kernels import _box_grid
    from lsfcorpus.synthesis.solve import _flat_basis, objective_scales

    T = np.asarray(targets, dtype=np.float64)
    B = np.asarray(basis, dtype=np.float64)
    b, m, _ = B.shape
    f = len(T)
    D = _flat_basis(B)
    kappa, _ = objective_scales(B, None)
    Dm = (T - np.asarray(rest, dtype=np.float64)[None]).reshape(f, 3 * m)
    seen = ~np.isnan(T).any(axis=-1)
    in_fold = np.zeros((len(folds), m), bool)
    for k, fold in enumerate(folds):
        in_fold[k, fold] = True
    vis = np.ascontiguousarray((seen[None] & ~in_fold[:, None]).reshape(-1, m))
    held = np.ascontiguousarray((seen[None] & in_fold[:, None]).reshape(-1, m))
    Dm_all = np.ascontiguousarray(np.broadcast_to(Dm, (len(folds), f, 3 * m)).reshape(-1, 3 * m))
    Cm = np.where(np.repeat(vis, 3, axis=1), Dm_all, 0.0) @ D
    valid = vis.sum(axis=1) >= params.min_markers(m)
    tiks = np.repeat(np.asarray(grid_t, dtype=np.float64), len(grid_l))
    l1s = np.tile(np.asarray(grid_l, dtype=np.float64), len(grid_t))
    k = np.arange(tiks.size)
    start = np.where(k >= len(grid_l), k - len(grid_l), k - 1).astype(np.int64)
    sq = np.empty((tiks.size, len(vis)))
    iters = np.empty((tiks.size, len(vis)), dtype=np.int64)
    ensure_disk_cache()
    _box_grid(Cm, vis, valid, D, D.T @ D, kappa, float(params.l_inf), float(params.l_sup),
              params.ridge + tiks, 0.5 * l1s, start, int(max(params.max_iter, 4 * b)),
              int(min(len(vis), 16 * nb.get_num_threads())), Dm_all, held, sq, iters)
    # Rows are fold-major: fold k's frames are rows k·f … (k + 1)·f − 1.
    n = (held & valid[:, None]).reshape(len(folds), -1).sum(axis=1).astype(np.int64)
    return sq.reshape(tiks.size, len(folds), f).sum(axis=2), n


def _per_frame_search(
    frames: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    base: SolveParams,
    folds: Sequence[np.ndarray],
    grid_t: Sequence[float],
    grid_l: Sequence[float],
) -> tuple[pd.DataFrame, np.ndarray]:
    """Every (tikhonov, l1) candidate's held-out marker error: the table (pooled RMS) and
    the per-fold RMS errors (candidates, folds), NaN for a fold without samples."""
    sq, n = held_out_grid_sums(frames, rest, basis, base, folds, grid_t, grid_l)
    total = int(n.sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        fold_err = np.where(n > 0, np.sqrt(sq / np.maximum(n, 1)), np.nan)
    rows = [{"stage": "per-frame", "tikhonov": float(t), "l1": float(lam), "temporal_s": 0.0,
             "cv_error_mm": float(np.sqrt(sq[k].sum() / total)) if total else float("nan"),
             "n_samples": total}
            for k, (t, lam) in enumerate((t, lam) for t in grid_t for lam in grid_l)]
    table = pd.DataFrame(rows)
    if not np.isfinite(table["cv_error_mm"]).any():
        raise ValueError("no frame stays solvable with a fold of markers held out "
                         "(too few face markers visible)")
    return table, fold_err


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
    rule: str = "min",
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
    rule : str
        How the per-frame candidate is picked (:data:`CV_RULES`, module doc); τ is always
        the one with the lowest held-out frame error.
    progress : callable, optional
        Called with one line per stage of the search.
    """
    if not takes:
        raise ValueError("no takes to cross-validate on")
    if rule not in CV_RULES:
        raise ValueError(f"unknown strengths rule {rule!r}; one of {', '.join(CV_RULES)}")
    m = basis.shape[1]
    folds = marker_folds(m, min(n_folds, m), seed)
    frames = _subsample(takes, max_frames)
    grid_t = TIKHONOV_GRID if tikhonov is None else (float(tikhonov),)
    grid_l = L1_GRID if l1 is None else (float(l1),)
    table, fold_err = _per_frame_search(frames, rest, basis, replace(params, mode="sparse"),
                                        folds, grid_t, grid_l)
    at, table = _pick(table, fold_err, rule)
    e_min = float(table["cv_error_mm"].min())
    t_best, l_best = float(table.at[at, "tikhonov"]), float(table.at[at, "l1"])
    e_best = float(table.at[at, "cv_error_mm"])
    if progress:
        how = "" if rule == "min" else (
            f"; the sparsest within one standard error of the lowest, {e_min:.3f} mm")
        progress(f"tikhonov {t_best:g}, l1 {l_best:g}: held-out marker error {e_best:.3f} mm"
                 f"{how} ({len(table)} candidates, {n_folds} marker folds, {len(frames)} "
                 "frames)")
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
        n_folds=len(folds), n_frames=len(frames), table=table, rule=rule,
        cv_error_min_mm=e_min,
    )
