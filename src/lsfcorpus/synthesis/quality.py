"""Quality of a solve, measured (issue 3 §7, issue 10 §6): what the paper only showed as
pictures.

Per take and mode: coefficient RMSE against ground truth (when known), marker residual in
mm in avatar space, fraction of coefficients outside ``[l_inf, l_sup]``, thin-shell energy
``Xᵀ G X``, and the numbers that say whether the coefficients can be trusted without truth
(:mod:`lsfcorpus.synthesis.metrics`): coefficient sum on neutral frames (0 at rest),
cardinality (shapes active per frame) and roughness (mean |second difference|). The
cross-validated marker error of the production solve's strengths is read from the solve
table (:func:`mark_default`).

The comparison runs on a sample of each take (issue 27 §3): windows of consecutive frames
around its most expressive and its quietest frame
(:func:`lsfcorpus.synthesis.sample.sample_windows`, config
``quality.window_s``), so the report's table costs a fraction of a solve of every frame in
every mode. The corpus mode is not solved again: its rows are the corpus solve on the
sample's frames. Per-frame modes solve the sample's frames, which gives them the values a
solve of the whole take gives; the ``temporal`` mode (when it is not the corpus mode, and
the kernel row) solves each window with a margin of frames on either side, so its edges
do not flatter it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from lsfcorpus.synthesis.metrics import cardinality, rest_coef_sum, roughness
from lsfcorpus.synthesis.sample import frames_read, restrict, sample_windows, solve_windows
from lsfcorpus.synthesis.solve import MODES, SolveParams, SolveResult, solve_frames

__all__ = [
    "TakeQuality",
    "caption",
    "compare_modes",
    "error_reference",
    "figure_peak",
    "mark_default",
    "marker_quality",
    "marker_residual_mm",
    "marker_residuals",
    "peak_frame",
    "production_mode",
    "solve_quality",
    "take_quality",
]

_OUTSIDE_EPS = 1e-9  # coefficients this close to a bound count as inside


def marker_residuals(
    X: np.ndarray, targets: np.ndarray, rest: np.ndarray, basis: np.ndarray
) -> np.ndarray:
    """Per frame and marker, the 3-D residual distance ``||M_k − (B0_k + X·B_k)||``, mm.

    Arguments as for :func:`marker_residual_mm`; returns shape (n_frames, m), NaN where
    the marker is missing or the frame's coefficients are NaN.
    """
    b, m, _ = basis.shape
    pred = rest[None] + (X @ basis.reshape(b, m * 3)).reshape(-1, m, 3)  # one BLAS product
    return np.sqrt(np.sum((np.asarray(targets) - pred) ** 2, axis=-1))


def marker_residual_mm(
    X: np.ndarray, targets: np.ndarray, rest: np.ndarray, basis: np.ndarray
) -> np.ndarray:
    """Per-frame RMS over visible markers of the 3-D residual ``||M − (B0[V] + X·B[V])||``.

    Parameters
    ----------
    X : ndarray, shape (n_frames, b)
    targets : ndarray, shape (n_frames, m, 3)
        Avatar-space markers, mm, NaN where missing.
    rest : ndarray, shape (m, 3)
    basis : ndarray, shape (b, m, 3)

    Returns
    -------
    ndarray, shape (n_frames,)
        mm; NaN for frames with NaN coefficients or no visible marker.
    """
    d2 = marker_residuals(X, targets, rest, basis) ** 2  # (f, m), NaN where missing
    ok = ~np.isnan(d2)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sqrt(np.where(ok, d2, 0.0).sum(axis=1) / ok.sum(axis=1))
    out[np.isnan(X).any(axis=1)] = np.nan
    return out


#: Columns of :func:`marker_quality` (README "What comes out").
MARKER_COLUMNS = ("marker", "x_mm", "y_mm", "z_mm", "median_mm", "p95_mm", "visible_fraction")


def marker_quality(
    names: Sequence[str], X: np.ndarray, targets: np.ndarray, rest: np.ndarray,
    basis: np.ndarray,
) -> pd.DataFrame:
    """Where a take's residual comes from: per marker, over the solved frames it is seen
    in, the median and 95th percentile of its residual distance (mm) and the fraction of
    solved frames it is seen in; with its rest position on the avatar (x, y, z, mm) for
    the report's face map. A marker never seen has NaN residuals."""
    d = marker_residuals(X, targets, rest, basis)[~np.isnan(X).any(axis=1)]
    seen = ~np.isnan(d)
    n_seen = seen.sum(axis=0)
    med, p95 = np.full(d.shape[1], np.nan), np.full(d.shape[1], np.nan)
    cols = np.flatnonzero(n_seen)
    if cols.size:
        sub = d[:, cols]
        med[cols] = np.nanmedian(sub, axis=0)
        p95[cols] = np.nanpercentile(sub, 95, axis=0)
    frac = n_seen / max(d.shape[0], 1)
    return pd.DataFrame({"marker": list(names), "x_mm": rest[:, 0], "y_mm": rest[:, 1],
                         "z_mm": rest[:, 2], "median_mm": med, "p95_mm": p95,
                         "visible_fraction": frac}, columns=list(MARKER_COLUMNS))


def solve_quality(
    X: np.ndarray,
    X_true: np.ndarray | None,
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    G: np.ndarray | None,
    params: SolveParams,
    neutral: np.ndarray | None = None,
    chain_start: np.ndarray | None = None,
) -> dict[str, float | int | str]:
    """Quality metrics of one take (or of a sample of its frames) solved in one mode.

    Parameters
    ----------
    X : ndarray, shape (n_frames, b)
        Solved coefficients (NaN rows = invalid frames, left out of every metric).
    X_true : ndarray, shape (n_frames, b) or None
        Ground-truth coefficients (demo captures), or None.
    targets, rest, basis
        As for :func:`lsfcorpus.synthesis.solve.solve_frames`.
    G : ndarray, shape (b, b) or None
        Thin-shell Gram matrix (raw, as built by ``thinshell_gram``).
    params : SolveParams
        Gives the mode and the bounds.
    neutral : ndarray of bool, shape (n_frames,), optional
        The actor's neutral frames (manual label ``neutral``, or its neutral take).
    chain_start : ndarray of bool, shape (n_frames,), optional
        Frames that start a new run of consecutive frames (a sample of several windows):
        the roughness differences nothing across them.

    Returns
    -------
    dict
        ``mode``, ``n_frames``, ``n_valid``, ``coef_rmse`` (NaN without truth),
        ``coef_max_abs_err``, ``marker_residual_mm`` (mean over valid frames of the
        per-frame RMS), ``marker_residual_p95_mm``, ``fraction_outside`` (of all valid
        coefficients, outside ``[l_inf, l_sup]`` by more than 1e-9), ``thinshell_energy``
        (mean over valid frames of ``Xᵀ G X``, mm² for the default Laplacian; NaN without
        G), ``rest_coef_sum`` (mean ``Σ|x|`` over valid neutral frames; NaN without them),
        ``rest_coef_sum_true`` (the same for the truth on the same frames; NaN without truth),
        ``cardinality`` (mean number of shapes with ``|x| > 0.05`` per valid frame) and
        ``roughness`` (mean ``|second difference|`` over consecutive valid frames).
    """
    X = np.asarray(X, dtype=np.float64)
    valid = ~np.isnan(X).any(axis=1)
    Xv = X[valid]
    out: dict[str, float | int | str] = {
        "mode": params.mode,
        "n_frames": int(X.shape[0]),
        "n_valid": int(valid.sum()),
    }
    if X_true is not None and valid.any():
        err = Xv - np.asarray(X_true, dtype=np.float64)[valid]
        out["coef_rmse"] = float(np.sqrt(np.mean(err**2)))
        out["coef_max_abs_err"] = float(np.max(np.abs(err)))
    else:
        out["coef_rmse"] = float("nan")
        out["coef_max_abs_err"] = float("nan")
    res = marker_residual_mm(X, targets, rest, basis)[valid]
    out["marker_residual_mm"] = float(np.mean(res)) if res.size else float("nan")
    out["marker_residual_p95_mm"] = float(np.percentile(res, 95)) if res.size else float("nan")
    if Xv.size:
        outside = (Xv < params.l_inf - _OUTSIDE_EPS) | (Xv > params.l_sup + _OUTSIDE_EPS)
        out["fraction_outside"] = float(outside.mean())
    else:
        out["fraction_outside"] = float("nan")
    if G is not None and Xv.size:
        out["thinshell_energy"] = float(np.mean(((Xv @ G) * Xv).sum(axis=1)))  # Xᵀ G X
    else:
        out["thinshell_energy"] = float("nan")
    out["rest_coef_sum"] = rest_coef_sum(X, neutral)
    # The truth's own sum on the same frames: a captured "neutral" face is rarely exactly at
    # rest (the demo's idle motion and blinks), and rest_coef_sum is read against it.
    out["rest_coef_sum_true"] = (
        rest_coef_sum(np.asarray(X_true, dtype=np.float64), None if neutral is None
                      else np.asarray(neutral, dtype=bool) & valid)
        if X_true is not None else float("nan"))
    out["cardinality"] = cardinality(X)
    out["roughness"] = roughness(X, chain_start)
    return out


def _solve(targets, rest, basis, G, p: SolveParams, rate: float | None) -> SolveResult:
    """``solve_frames`` with the take's frame rate (the temporal mode needs it)."""
    return solve_frames(targets, rest, basis, G, p, rate=rate)


def compare_modes(
    take: str,
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    G: np.ndarray | None,
    params: SolveParams,
    *,
    X_true: np.ndarray | None = None,
    modes: Sequence[str] = MODES,
    return_results: bool = False,
    neutral: np.ndarray | None = None,
    rate: float | None = None,
    solved: Mapping[str, SolveResult] | None = None,
    sample: tuple[np.ndarray, np.ndarray] | None = None,
) -> pd.DataFrame | tuple[pd.DataFrame, dict[str, SolveResult]]:
    """Solve one take in every mode and tabulate :func:`solve_quality`.

    Parameters
    ----------
    take : str
        Take name (first column of the table).
    targets, rest, basis, G
        As for :func:`lsfcorpus.synthesis.solve.solve_frames`. Modes that need G are
        skipped when G is None.
    params : SolveParams
        Everything but the mode is shared by all modes.
    X_true : ndarray, shape (n_frames, b), optional
        Ground truth.
    modes : sequence of str
        Modes to run, in table order.
    return_results : bool
        Also return ``{mode: SolveResult}`` (at the sample's frames).
    neutral : ndarray of bool, shape (n_frames,), optional
        Neutral frames, for ``rest_coef_sum``.
    rate : float, optional
        Frame rate (Hz); without it the ``temporal`` mode is skipped.
    solved : mapping, optional
        Results already solved with ``params`` over the whole take (e.g. the corpus solve of
        the default mode): used as they are instead of solving that mode again.
    sample : (starts, ends), optional
        The windows of frames compared (:func:`lsfcorpus.synthesis.sample.sample_windows`);
        default every frame.

    Returns
    -------
    DataFrame
        One row per mode: ``take, mode`` then the metrics (over the sample), ``solve_s``
        (wall time) and ``iterations_mean``.
    """
    n = len(targets)
    windows = sample if sample is not None else (np.array([0]), np.array([n]))
    idx = np.concatenate([np.arange(a, b) for a, b in zip(*windows, strict=True)])
    whole = len(idx) == n
    first = np.zeros(len(idx), dtype=bool)
    first[np.cumsum([0, *(b - a for a, b in zip(*windows, strict=True))])[:-1]] = True
    sub = (lambda a: a) if whole else (lambda a: None if a is None else np.asarray(a)[idx])
    rows = []
    results: dict[str, SolveResult] = {}
    for mode in modes:
        p = replace(params, mode=mode)
        if (p.effective_alphas[1] > 0 and G is None) or (mode == "temporal" and rate is None):
            continue
        t0 = time.perf_counter()
        if solved and mode in solved:
            res = solved[mode] if whole else restrict(solved[mode], idx)
        elif whole:
            res = _solve(targets, rest, basis, G, p, rate)
        elif mode == "temporal":
            res = solve_windows(targets, rest, basis, G, p, float(rate), windows)
        else:  # frame by frame: the sample's frames solve as in the whole take
            res = _solve(targets[idx], rest, basis, G, p, rate)
        dt = time.perf_counter() - t0
        q = solve_quality(res.X, sub(X_true), sub(targets), rest, basis, G, p,
                          neutral=sub(neutral), chain_start=first)
        q["solve_s"] = dt
        q["iterations_mean"] = float(res.iterations[res.valid].mean()) if res.valid.any() else 0.0
        rows.append({"take": take, **q})
        results[mode] = res
    df = pd.DataFrame(rows)
    return (df, results) if return_results else df


def mark_default(
    table: pd.DataFrame, default_mode: str, strengths: Mapping | None = None
) -> pd.DataFrame:
    """Mark the production mode's rows (``default``) and give them ``cv_error_mm``.

    ``strengths`` is the solve table's ``strengths`` metadata (the strengths chosen by
    cross-validation and their held-out-marker error, mm); the error belongs to the mode
    they were chosen for, so other modes get NaN, as do all without ``strengths``.
    """
    out = table.copy()
    cv = float((strengths or {}).get("cv_error_mm", np.nan))
    is_default = out["mode"].to_numpy(object) == default_mode
    out["default"] = is_default
    out["cv_error_mm"] = np.where(is_default, cv, np.nan)
    return out


def peak_frame(X: np.ndarray) -> int:
    """Index of the valid frame with the largest total activation ``Σ_j |X_j|``.

    For the fig.-2-style comparison: pass the ground truth when known, else the production
    solution. Raises ValueError if no frame is valid.
    """
    X = np.asarray(X, dtype=np.float64)
    score = np.abs(X).sum(axis=1)
    score[np.isnan(score)] = -np.inf
    if not np.isfinite(score).any():
        raise ValueError("no valid frame")
    return int(np.argmax(score))


def production_mode(production_params: Mapping | None, mode: str | None = None
                    ) -> tuple[str, dict]:
    """The quality stage's default mode and the production solve's parameters every mode
    shares (strengths chosen by cross-validation included), so the comparison is of the
    modes, not of their settings.

    ``production_params`` is the ``params`` metadata of the take's solve table; its mode
    wins over ``mode``, which wins over the SolveParams default.
    """
    used = {k: v for k, v in (production_params or {}).items()
            if k in SolveParams.__dataclass_fields__}
    return used.pop("mode", None) or mode or SolveParams().mode, used


def caption(q: Mapping) -> str:
    """A mode's panel caption from its :func:`solve_quality` row."""
    # Short lines (<= 20 characters): legible at the report's size under five panels.
    parts = [q["mode"]]
    if np.isfinite(q["coef_rmse"]):
        parts.append(f"coef. RMSE {q['coef_rmse']:.3f}")
    parts.append(f"residual {q['marker_residual_mm']:.2f} mm")
    parts.append(f"outside bounds {100 * q['fraction_outside']:.0f}%")
    if np.isfinite(q["thinshell_energy"]):
        parts.append(f"thin-shell {q['thinshell_energy']:.3g}")
    return "\n".join(parts)


@dataclass(frozen=True, eq=False)
class TakeQuality:
    """The quality stage of one take (:func:`take_quality`).

    Attributes
    ----------
    table : DataFrame
        One row per mode: ``actor, take, mode``, the metrics, ``default`` and
        ``cv_error_mm`` (no wall times: a rerun rewrites it byte for byte).
    seconds : dict of str to float
        Wall time of each mode's solve, s.
    peak : dict
        The most expressive frame solved in every mode: actor, take, frame, activation,
        coefficients and captions per mode, and the frame's ground truth (or None).
    results : dict of str to SolveResult
        Each mode's solve at the sample's frames.
    default : SolveResult
        The default mode over every frame of the take (the corpus solve when given).
    """

    table: pd.DataFrame
    seconds: dict[str, float]
    peak: dict
    results: dict[str, SolveResult]
    default: SolveResult


def take_quality(
    actor: str,
    take: str,
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    G: np.ndarray | None,
    params: SolveParams,
    default_mode: str,
    *,
    X_true: np.ndarray | None = None,
    neutral: np.ndarray | None = None,
    rate: float | None = None,
    solved: Mapping[str, SolveResult] | None = None,
    strengths: Mapping | None = None,
    variant: tuple[str, np.ndarray | Callable[[np.ndarray], np.ndarray]] | None = None,
    window_s: float | None = None,
) -> TakeQuality:
    """The quality stage: one take solved in every mode, measured, and its peak frame.

    ``params`` is shared by every mode (:func:`production_mode`); ``default_mode`` is the
    production mode, marked in the table and the reference of the peak frame when there
    is no ground truth; ``strengths`` is the production solve's strengths record (its
    cross-validated error goes to the default row). ``variant`` is (label, targets, or a
    function giving the targets of the frames it is given, called for the frames the
    comparison reads only): the
    take retargeted another way (the other RBF kernel), solved in the default mode with
    the same parameters and measured against its own targets, one more row whose mode is
    ``"<default mode>, <label>"`` (not in the peak figure). ``window_s``: the sample compared
    (:func:`lsfcorpus.synthesis.sample.sample_windows`; None, every frame); the table's
    ``take_frames`` is the take's length, ``n_frames`` the sample's. Other arguments as for
    :func:`compare_modes`.
    """
    # The reference of the sample and of the fig.-2 frame: the ground truth when known, else
    # the production mode's solve (solved here when it was not given).
    if not (solved and default_mode in solved):
        solved = {**(solved or {}), default_mode: _solve(
            targets, rest, basis, G, replace(params, mode=default_mode), rate)}
    ref = X_true if X_true is not None else solved[default_mode].X
    sample = sample_windows(ref, float(rate or 1.0), window_s) if window_s else None
    table, results = compare_modes(
        take, targets, rest, basis, G, params, X_true=X_true, return_results=True,
        neutral=neutral, rate=rate, solved=solved, sample=sample,
    )
    if variant is not None:
        other = variant[1]
        if callable(other):  # only the frames the comparison reads are retargeted
            n = len(targets)
            need = (np.arange(n) if sample is None else
                    frames_read(sample, n, replace(params, mode=default_mode), rate))
            other = np.full_like(np.asarray(targets, dtype=np.float64), np.nan)
            other[need] = variant[1](need)
        extra = compare_modes(take, other, rest, basis, G, params, X_true=X_true,
                              modes=[default_mode], neutral=neutral, rate=rate, sample=sample)
        extra["mode"] = f"{default_mode}, {variant[0]}"
        table = pd.concat([table, extra], ignore_index=True)
    table = mark_default(table, default_mode, strengths)
    table.insert(0, "actor", actor)
    table.insert(3, "take_frames", len(targets))
    seconds = dict(zip(table["mode"], table.pop("solve_s"), strict=True))
    frame = peak_frame(ref)  # in the sample: a window is centred on it
    at = frame if sample is None else int(np.flatnonzero(np.concatenate(
        [np.arange(a, b) for a, b in zip(*sample, strict=True)]) == frame)[0])
    coeffs, captions = {}, {}
    one = slice(frame, frame + 1)
    for mode, res in results.items():
        x = res.X[at:at + 1]
        q = solve_quality(x, None if X_true is None else X_true[one], targets[one],
                          rest, basis, G, replace(params, mode=mode))
        coeffs[mode] = x[0].tolist()
        captions[mode] = caption(q)
    peak = {
        "actor": actor,
        "take": take,
        "frame": int(frame),
        "activation": float(np.abs(ref[frame]).sum()),
        "coefficients": coeffs,
        "captions": captions,
        # The frame's ground truth (demo takes): the report's per-vertex error map.
        "truth": None if X_true is None else X_true[frame].tolist(),
    }
    return TakeQuality(table=table, seconds=seconds, peak=peak, results=results,
                       default=solved[default_mode])


def figure_peak(peaks: Sequence[Mapping]) -> Mapping:
    """The peak record the solve-mode figure shows: the IE take whose peak is the most
    expressive (a fixed, data-driven choice)."""
    return max(peaks, key=lambda p: (p["take"].startswith("IE_"), p["activation"]))


def error_reference(peak: Mapping, table: pd.DataFrame) -> tuple[np.ndarray, str]:
    """The coefficients the figure's error map measures each mode against, and what they
    are: the peak's ground truth (demo takes), else the mode the corpus is solved in
    (the ``default`` row of ``table`` for the peak's take)."""
    if peak.get("truth") is not None:
        return np.asarray(peak["truth"]), "the ground truth"
    coeffs = {mode: np.asarray(c) for mode, c in peak["coefficients"].items()}
    default = table.get("default", pd.Series(False, index=table.index)).astype(str)
    chosen = table.loc[(table["take"] == peak["take"]) & (table["actor"] == peak["actor"])
                       & (default == "True"), "mode"]
    mode = str(chosen.iloc[0]) if len(chosen) else next(iter(coeffs))
    return coeffs[mode], f"the {mode} mode"
