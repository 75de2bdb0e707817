"""Per-frame blendshape coefficients from avatar-space markers (eqs. 2–6), batched.

Notation (method notes §Synthesis): f frames, m markers, b blendshapes; ``rest = B0[V]``
(m, 3) the neutral avatar at the marker vertices, ``basis = B[V]`` (b, m, 3) the
blendshape deltas there, flattened to ``D`` (3m, b) with row ``3k + c`` = coordinate c of
marker k. Per frame ``Dm = targets − rest`` (eq. 2) and the paper's objective (eq. 6) is

    ||Dm − D X||² + α_thinShell · Xᵀ G X + α_bounds · E_bounds(X),
    E_bounds(X) = Σ_j exp((l_inf − X_j) / s) + exp((X_j − l_sup) / s)          (eq. 4)

with ``G = ABuᵀ ABu`` (eq. 5, :mod:`lsfcorpus.synthesis.thinshell`). Only the markers
visible in a frame enter its data term: missing markers drop their rows (never a zero,
never a stale value). Frames with fewer than ``min_visible`` visible markers get NaN
coefficients and ``valid = False``.

Scale conventions (so the α's are dimensionless and carry over between rigs, marker
sets, units and frames with different visibility). With ``n_c = 3 × visible markers``,

- ``κ = ||D||_F² / (3m · b)``: the mean squared marker-coordinate displacement per unit
  coefficient (mm²) at full visibility;
- the data term is taken **per visible coordinate**: ``||Dm − D X||² / n_c``;
- G is rescaled to ``Ĝ = G · κ · b / trace(G)``, i.e. ``trace(Ĝ) = trace(DᵀD) / 3m``: the
  prior has the same total curvature as the (per-coordinate) data term, so only the
  *shape* of G matters (k_s, k_b scale out, their ratio stays);
- the bounds energy is measured in units of κ.

The objective minimised is therefore

    J(X) = ||Dm − D X||² / n_c + α_thinShell · Xᵀ Ĝ X + α_bounds · κ · E_bounds(X),

which for one frame is exactly eq. 6 with ``α'_thinShell = α_thinShell · n_c κ b / trace(G)``
and ``α'_bounds = α_bounds · n_c κ``. Both α = 1 mean "as strong as the data term".

Modes:

- ``sparse`` (default): the data term under hard bounds ``l_inf <= X <= l_sup`` plus a
  sparsity prior ``l1 · Σ X_j`` (ℓ1, linear under ``X >= l_inf >= 0``) and a Tikhonov term
  ``tikhonov · ||X||²`` toward 0, both in the units of the data term above. Zero
  coefficients cost nothing beyond the data term, so the solve is neutral at rest.
- ``temporal``: ``sparse`` plus a roughness penalty on the second differences over the
  take, ``(τ · rate)⁴ · Σ_i ||X_{i−1} − 2 X_i + X_{i+1}||²`` with ``τ = temporal_s``
  seconds: for a shape of mean data curvature this is a smoother with a cut-off near
  ``1/(2πτ)`` Hz at any frame rate. Solved over the whole take at once (ADMM below).
- ``paper``: eq. 6 exactly as written (the bounds energy of eq. 4 and the thin-shell
  energy): kept for the fig.-2 comparison. With ``l_inf = 0`` eq. 4's gradient at
  ``X = 0`` is ``−1/s``: it pushes every coefficient off zero, so a face at rest gets many
  non-zero coefficients (measured on the demo: coefficient sum 8.8 on neutral frames).
- ``bounds`` (α_thinShell = 0), ``thinshell`` (α_bounds = 0, a linear solve): the paper's
  two halves, as in fig. 2.
- ``box``: the data term only, under hard bounds (bounded least squares, as
  ``scipy.optimize.lsq_linear``); ``none``: plain least squares (minimum-norm if rank
  deficient).

Every mode but ``none`` adds ``ridge · κ · ||X||²`` (default 1e-9) so that shapes no
visible marker and no prior sees stay determined; it moves a coefficient by about
ridge / (its curvature), i.e. by nothing measurable except in such unseen directions.

Note what eq. 4 does to a shape that no visible marker sees (and, in ``bounds`` mode, no
G constrains): the bounds energy alone is minimal at ``(l_inf + l_sup) / 2``, so it goes
to 0.5, not to 0. Drop such shapes from the rig or give the solve a thin-shell prior.

Algorithm: the objective is strictly convex and smooth. Each frame is solved by damped
Newton (exact Hessian ``2Q + α_b κ diag(E''(X))``, Cholesky, Armijo backtracking),
started at the previous frame's solution (``warm_start``) or the clipped unconstrained
solution, stopped when the Newton step is below ``tol`` in every coefficient. Once the
steps are small (below 5 % of s, so E'' changes by less than about 5 %) the last Hessian
factor is reused (chord steps): same optimum, ~13 % less CPU time per frame. Frames run in
parallel in a numba kernel; each frame builds its normal equations by downdating the
full-visibility ``DᵀD`` with its missing rows (so frames need no grouping by visibility
pattern). ``box`` and ``sparse`` use a primal active-set method in the same kernel style (the ℓ1
term only shifts the linear term); ``none``
groups frames by visibility pattern and calls ``numpy.linalg.lstsq`` once per pattern.

``temporal``: proximal ADMM over the take with two copies of X, one carrying the data,
ℓ1, Tikhonov and roughness terms (solved in the eigenbasis of the full-visibility data
Hessian, where the majorised X-step is one pentadiagonal system per coefficient and
chain), one the bounds (a clip); over-relaxed (1.6), ρ balanced, accelerated (momentum
with adaptive restart), started from the per-frame ``sparse`` solution, float32 to
``admm_tol`` and float64 to confirm it, stopped when the copies agree and W moves by less
than ``admm_tol`` (:mod:`lsfcorpus.synthesis.temporal`). The chain runs
across invalid frames (their data term is empty, they are output as NaN) and is cut at
runs of invalid frames longer than ``temporal_gap_s``.

Where the code lives: this module holds the parameters, the result, the energies in numpy
(``bounds_energy``, ``frame_objective``, ``roughness_energy``, ``take_objective``) and the
driver :func:`solve_frames`; the compiled per-frame kernels are in
:mod:`lsfcorpus.synthesis.kernels`, the ``temporal`` ADMM in
:mod:`lsfcorpus.synthesis.temporal`, numba's disk-cache handling in
:mod:`lsfcorpus.synthesis.jit`.

The strengths ``tikhonov``, ``l1`` and ``temporal_s`` are rig- and capture-dependent: the
workflow chooses them per actor by leave-markers-out cross-validation
(:mod:`lsfcorpus.synthesis.strengths`). The ``paper`` mode's defaults (s = 0.05,
α_bounds = 0.01, α_thinShell = 0.1) come from a measured sweep,
``python benchmarks/bench_solve.py --sweep --frames 3000``: the ICT rig, 60 face markers,
sparse true coefficients in [0, 1], markers from a basis perturbed by 10 % per marker
(actor/avatar mismatch) plus 0.3 mm noise, 3 % missing. Coefficient RMSE / marker
residual / fraction outside [0, 1]: ``none`` 5.0 / 0.45 mm / 55 %, ``box`` 0.29 / 0.50 mm
/ 0 %, ``thinshell`` (α 0.1) 0.28 / 0.52 mm / 50 %, ``bounds`` (s 0.05, α 0.01) 0.28 /
0.70 mm / 0 %, ``paper`` (then called ``both``) at the defaults 0.20 / 0.72 mm / 0.2 %.
Along α_thinShell, in ``paper``, RMSE falls (0.24, 0.22, 0.20, 0.18 for 0.01, 0.03, 0.1,
0.3) while the residual grows (0.70, 0.70, 0.72, 0.78 mm): 0.1 is the knee, not the
minimum. Smaller α_bounds or s lower the RMSE of this synthetic truth (which lives in [0, 1]
by construction) further; s = 0.05 and α_bounds = 0.01 keep the bounds soft (0.2 % outside)
without tuning to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from lsfcorpus.config import default
from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.jit import ensure_disk_cache
from lsfcorpus.synthesis.kernels import _solve_box, _solve_none, _solve_smooth
from lsfcorpus.synthesis.temporal import _temporal, temporal_chains

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "MODES",
    "SolveParams",
    "SolveResult",
    "bounds_energy",
    "frame_objective",
    "objective_scales",
    "roughness_energy",
    "roughness_weight",
    "solve_frames",
    "solve_metadata",
    "solve_result_from_table",
    "solve_table",
    "take_objective",
    "temporal_chains",
]

MODES = ("sparse", "temporal", "paper", "bounds", "thinshell", "box", "none")
#: Modes with hard bounds, an ℓ1 and a Tikhonov term (solved by the active-set kernel).
SPARSE_MODES = ("sparse", "temporal")


@dataclass(frozen=True)
class SolveParams:
    """Parameters of the solve (see the module docstring for the scale conventions).

    The fields the config has (``solve.mode``, ``l_inf``, ``l_sup``, ``s``, ``alpha_*``,
    ``min_visible``) default to the schema's values; ``tikhonov``, ``l1`` and ``temporal_s``
    are ``auto`` there (cross-validated per actor), and numbers here.

    Attributes
    ----------
    mode : str
        One of :data:`MODES` (module docstring); ``both``, the former name of ``paper``,
        is accepted.
    l_inf, l_sup : float
        Coefficient bounds of eq. 4 (and the hard bounds of ``box``).
    s : float
        Softness of the bounds energy, in coefficient units.
    alpha_bounds, alpha_thinshell : float
        Dimensionless weights (module docstring).
    max_iter : int
        Newton (or active-set) iterations per frame at most.
    tol : float
        Convergence: largest Newton step component, coefficient units. Newton converges
        quadratically, so the error after the last step is of order ``tol²``.
    min_visible : float
        Fewer visible markers than this gives an invalid (NaN) frame. A value below 1 is a
        fraction of the markers, 1 or more a count.
    ridge : float
        Tiny relative Tikhonov term of every mode but ``none`` (module docstring).
    tikhonov, l1 : float
        Strengths of the Tikhonov term toward 0 and of the ℓ1 sparsity term of the
        ``sparse`` and ``temporal`` modes, in units of the data term (a coefficient of
        mean observability has data curvature 1). The workflow chooses them per actor by
        cross-validation; these defaults are what that chose on the demo rig.
    temporal_s : float
        Roughness time constant τ of the ``temporal`` mode, seconds.
    temporal_gap_s : float
        The ``temporal`` chain is cut at runs of invalid frames longer than this.
    admm_tol, admm_iter : float, int
        ``temporal`` stops when the ADMM copies agree and move by less than ``admm_tol``
        (coefficient units), or after ``admm_iter`` iterations.
    admm_rho : float
        Initial ADMM penalty, in units of the data term's mean curvature (then balanced).
    bridge_invalid : bool
        ``temporal`` only: invalid frames inside a chain get the chain's coefficients (the
        roughness interpolation) instead of NaN; ``valid`` stays False. Used by the
        cross-validation of τ, which holds out whole frames.
    warm_start : bool
        Start each frame from the previous frame's solution (within a block of consecutive
        frames; the first frame of a block, or every frame if False, from the clipped
        unconstrained solution). The optimum is unique, so this changes the result only
        within ``tol``. Measured on synthetic ICT takes (benchmarks/bench_solve.py): 6.1
        Newton iterations per frame in take order, 9.3 with the frames shuffled, 12.0
        without warm start (the clipped least-squares start is poor when the basis is
        ill-conditioned; a solution of another frame of the take is a better guess). The
        active-set kernel (box, sparse) starts cold: there a warm start costs iterations.
    """

    mode: str = default("solve.mode")
    l_inf: float = default("solve.l_inf")
    l_sup: float = default("solve.l_sup")
    s: float = default("solve.s")
    alpha_bounds: float = default("solve.alpha_bounds")
    alpha_thinshell: float = default("solve.alpha_thinshell")
    max_iter: int = 100
    tol: float = 1e-6
    min_visible: float = default("solve.min_visible")
    ridge: float = 1e-9
    warm_start: bool = True
    tikhonov: float = 0.03
    l1: float = 0.001
    temporal_s: float = 0.02
    temporal_gap_s: float = 0.25
    admm_tol: float = 1e-4
    admm_iter: int = 2000
    admm_rho: float = 1.0
    bridge_invalid: bool = False

    def __post_init__(self) -> None:
        def bad(field: str, problem: str, fix: str) -> InputError:
            return InputError(None, f"solve.{field}", problem, fix)

        if self.mode == "both":  # the paper mode's former name
            object.__setattr__(self, "mode", "paper")
        if self.mode not in MODES:
            raise bad("mode", f"unknown mode {self.mode!r}", f"use one of {', '.join(MODES)}")
        if not np.isfinite(self.l_inf) or not np.isfinite(self.l_sup) or self.l_inf >= self.l_sup:
            raise bad("l_inf", f"need finite l_inf < l_sup, got {self.l_inf}, {self.l_sup}",
                      "set e.g. l_inf: 0.0 and l_sup: 1.0")
        if not self.s > 0:
            raise bad("s", f"softness must be > 0, got {self.s}", "set s, e.g. 0.05")
        for name in ("alpha_bounds", "alpha_thinshell", "ridge", "tikhonov", "l1", "temporal_s",
                     "temporal_gap_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise bad(name, f"must be a finite number >= 0, got {v}", f"set {name} >= 0")
        if self.mode in SPARSE_MODES and self.l1 > 0 and self.l_inf < 0:
            raise bad("l1", f"the l1 term is linear only under X >= 0, but l_inf = {self.l_inf}",
                      "set l_inf >= 0, or l1: 0")
        if not (self.admm_tol > 0 and self.admm_rho > 0 and self.admm_iter >= 1):
            raise bad("admm_tol", "admm_tol and admm_rho must be > 0 and admm_iter >= 1",
                      "keep the defaults (1e-4, 1.0, 2000)")
        if self.max_iter < 1:
            raise bad("max_iter", f"must be >= 1, got {self.max_iter}", "set max_iter, e.g. 100")
        if not self.tol > 0:
            raise bad("tol", f"must be > 0, got {self.tol}", "set tol, e.g. 1e-9")
        if not self.min_visible >= 0:
            raise bad("min_visible", f"must be >= 0, got {self.min_visible}",
                      "give a fraction of the markers (< 1) or a count (>= 1)")

    @property
    def effective_alphas(self) -> tuple[float, float]:
        """(α_bounds, α_thinShell) after the mode switches terms off (0 outside the paper's)."""
        if self.mode == "paper":
            return self.alpha_bounds, self.alpha_thinshell
        if self.mode == "bounds":
            return self.alpha_bounds, 0.0
        if self.mode == "thinshell":
            return 0.0, self.alpha_thinshell
        return 0.0, 0.0

    @property
    def effective_priors(self) -> tuple[float, float, float]:
        """(tikhonov, l1, roughness τ in s) after the mode switches terms off."""
        if self.mode == "temporal":
            return self.tikhonov, self.l1, self.temporal_s
        if self.mode == "sparse":
            return self.tikhonov, self.l1, 0.0
        return 0.0, 0.0, 0.0

    def min_markers(self, n_markers: int) -> int:
        """``min_visible`` as a marker count for ``n_markers`` markers (at least 1)."""
        if self.min_visible < 1:
            return max(1, int(np.ceil(self.min_visible * n_markers)))
        return int(self.min_visible)


@dataclass(frozen=True, eq=False)
class SolveResult:
    """Coefficients of a take and per-frame diagnostics.

    Attributes
    ----------
    X : ndarray, shape (n_frames, b)
        Coefficients; NaN in invalid frames.
    residual_mm : ndarray, shape (n_frames,)
        RMS over visible markers of the 3-D marker residual ``||Dm_k − (D X)_k||``, mm,
        avatar space; NaN in invalid frames.
    n_visible : ndarray of int64, shape (n_frames,)
        Visible markers per frame.
    valid : ndarray of bool, shape (n_frames,)
        Frames solved (enough visible markers).
    iterations : ndarray of int64, shape (n_frames,)
        Newton / active-set iterations used (0 for ``none`` and invalid frames).
    converged : ndarray of bool, shape (n_frames,)
        The stopping test was met (always True for ``none``; False for invalid frames).
    """

    X: np.ndarray
    residual_mm: np.ndarray
    n_visible: np.ndarray
    valid: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


def solve_table(result: SolveResult, shape_names, time_s: np.ndarray) -> pd.DataFrame:
    """The solve table: ``frame, time_s, bs_<shape>`` (float32), ``marker_rmse_mm,
    n_visible`` (int32), ``valid``, one row per frame of ``result``."""
    import pandas as pd

    n = result.X.shape[0]
    cols: dict[str, np.ndarray] = {
        "frame": np.arange(n, dtype=np.int64),
        "time_s": np.asarray(time_s, dtype=np.float64),
    }
    for j, name in enumerate(shape_names):
        cols[f"bs_{name}"] = result.X[:, j].astype(np.float32)
    cols["marker_rmse_mm"] = result.residual_mm
    cols["n_visible"] = result.n_visible.astype(np.int32)
    cols["valid"] = result.valid
    return pd.DataFrame(cols)


def solve_result_from_table(table: pd.DataFrame, shape_names, iterations_mean: float = 0.0
                            ) -> SolveResult:
    """A solve table (:func:`solve_table`) back as a SolveResult; the per-frame iterations
    are the table's recorded mean (rounded) on valid frames, every valid frame converged."""
    X = table[[f"bs_{n}" for n in shape_names]].to_numpy(dtype=np.float64)
    valid = table["valid"].to_numpy(bool)
    iters = np.where(valid, round(float(iterations_mean)), 0).astype(np.int64)
    return SolveResult(X, table["marker_rmse_mm"].to_numpy(float),
                       table["n_visible"].to_numpy(np.int64), valid, iters, valid.copy())


def solve_metadata(result: SolveResult, params: SolveParams, shape_names, *, rate: float,
                   source: str | None, n_markers: int, strengths: dict) -> dict:
    """The metadata of a solve table: stage, rate, source, shapes, the parameters solved
    with, the strengths record and how well the frames converged."""
    ok = result.valid.any()
    return {
        "stage": "solve",
        "rate": rate,
        "source": source,
        "shapes": list(shape_names),
        "units": "mm",
        "params": {k: getattr(params, k) for k in params.__dataclass_fields__},
        "n_markers": n_markers,
        "strengths": strengths,
        "converged_fraction": float(result.converged[result.valid].mean()) if ok else 0.0,
        "iterations_mean": float(result.iterations[result.valid].mean()) if ok else 0.0,
    }


def bounds_energy(X: np.ndarray, l_inf: float, l_sup: float, s: float) -> np.ndarray:
    """``E_bounds`` of eq. 4, summed over the last axis.

    Parameters
    ----------
    X : ndarray, shape (..., b)
        Coefficients.
    l_inf, l_sup, s : float
        Bounds and softness.

    Returns
    -------
    ndarray, shape (...)
        ``Σ_j exp((l_inf − X_j)/s) + exp((X_j − l_sup)/s)``.

    Examples
    --------
    >>> float(bounds_energy(np.array([0.0, 1.0]), 0.0, 1.0, 0.1).round(6))
    2.000091
    """
    X = np.asarray(X, dtype=np.float64)
    return (np.exp((l_inf - X) / s) + np.exp((X - l_sup) / s)).sum(axis=-1)


def _flat_basis(basis: np.ndarray) -> np.ndarray:
    """(b, m, 3) -> D (3m, b), row 3k + c."""
    return np.ascontiguousarray(basis.transpose(1, 2, 0).reshape(-1, basis.shape[0]))


def objective_scales(basis: np.ndarray, G: np.ndarray | None) -> tuple[float, float]:
    """The module docstring's scales: ``(κ in mm², g = b / trace(G))`` so ``Ĝ/κ = g·G``.

    ``g`` is 0 when G is None or has zero trace.
    """
    basis = np.asarray(basis, dtype=np.float64)
    b = basis.shape[0]
    kappa = float(np.sum(basis**2)) / (basis.shape[1] * 3 * b)
    if G is None:
        return kappa, 0.0
    tr = float(np.trace(G))
    return kappa, (b / tr if tr > 0 else 0.0)


def frame_objective(
    x: np.ndarray,
    dm: np.ndarray,
    D: np.ndarray,
    G: np.ndarray | None,
    params: SolveParams,
    kappa: float,
    g_scale: float,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Objective J of one frame (module docstring), gradient and Hessian, in plain numpy.

    The reference the compiled kernels are tested against (for every mode), and what the
    per-frame baseline of benchmarks/bench_solve.py minimises. J is divided by κ. The hard
    bounds of ``box``, ``sparse`` and ``temporal`` are constraints, not part of J; the
    roughness of ``temporal`` couples frames (:func:`take_objective`).

    Parameters
    ----------
    x : ndarray, shape (b,)
    dm : ndarray, shape (n_c,)
        ``Dm`` at the visible coordinates, mm.
    D : ndarray, shape (n_c, b)
        The basis rows of the visible coordinates, mm.
    G : ndarray, shape (b, b) or None
    params : SolveParams
    kappa, g_scale : float
        From :func:`objective_scales` (full-visibility basis).

    Returns
    -------
    J : float
    grad : ndarray, shape (b,)
    hess : ndarray, shape (b, b)
    """
    a_b, a_t = params.effective_alphas
    tik, l1, _ = params.effective_priors
    n_c = dm.shape[0]
    r = D @ x - dm
    w = 1.0 / (n_c * kappa)
    ridge = 0.0 if params.mode == "none" else params.ridge + tik
    J = w * float(r @ r) + ridge * float(x @ x) + l1 * float(np.sum(x))
    grad = 2 * w * (D.T @ r) + 2 * ridge * x + l1
    hess = 2 * w * (D.T @ D) + 2 * ridge * np.eye(x.size)
    if a_t > 0 and G is not None:
        Gs = a_t * g_scale * np.asarray(G)
        J += float(x @ Gs @ x)
        grad = grad + 2 * Gs @ x
        hess = hess + 2 * Gs
    if a_b > 0:
        e1 = np.exp((params.l_inf - x) / params.s)
        e2 = np.exp((x - params.l_sup) / params.s)
        J += a_b * float(np.sum(e1 + e2))
        grad = grad + a_b * (e2 - e1) / params.s
        hess = hess + np.diag(a_b * (e1 + e2) / params.s**2)
    return J, grad, hess


def roughness_weight(temporal_s: float, rate: float) -> float:
    """Per-frame weight ``(τ · rate)⁴`` of the second-difference roughness (module docstring)."""
    return float((temporal_s * rate) ** 4)


def roughness_energy(X: np.ndarray, temporal_s: float, rate: float) -> float:
    """``(τ·rate)⁴ Σ_i ||X_{i−1} − 2X_i + X_{i+1}||²`` over one chain of frames (no NaN)."""
    X = np.asarray(X, dtype=np.float64)
    if len(X) < 3:
        return 0.0
    d2 = X[:-2] - 2 * X[1:-1] + X[2:]
    return roughness_weight(temporal_s, rate) * float(np.sum(d2**2))


def take_objective(
    X: np.ndarray,
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    G: np.ndarray | None,
    params: SolveParams,
    rate: float,
) -> tuple[float, np.ndarray]:
    """The ``temporal`` objective of a whole take (one chain) and its gradient, in numpy.

    ``Σ_i J_i(X_i)`` over the frames with visible markers (:func:`frame_objective`) plus
    :func:`roughness_energy`; the reference the ADMM kernel is tested against (its
    minimiser under the bounds, checked by the KKT conditions).
    """
    T = np.asarray(targets, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    kappa, g_scale = objective_scales(basis, G)
    D = _flat_basis(np.asarray(basis, dtype=np.float64))
    Dm = (T - np.asarray(rest)[None]).reshape(len(T), -1)
    total, grad = 0.0, np.zeros_like(X)
    for i in range(len(T)):
        rows = ~np.isnan(Dm[i])
        if rows.any():
            J, g, _ = frame_objective(X[i], Dm[i, rows], D[rows], G, params, kappa, g_scale)
            total += J
            grad[i] = g
    _, _, tau = params.effective_priors
    if tau > 0 and len(X) >= 3:
        w = roughness_weight(tau, rate)
        d2 = X[:-2] - 2 * X[1:-1] + X[2:]
        total += w * float(np.sum(d2**2))
        gd = 2 * w * d2
        grad[:-2] += gd
        grad[1:-1] -= 2 * gd
        grad[2:] += gd
    return total, grad


def _check_inputs(targets, rest, basis, G):
    T = np.asarray(targets, dtype=np.float64)
    R = np.asarray(rest, dtype=np.float64)
    B = np.asarray(basis, dtype=np.float64)
    if T.ndim != 3 or T.shape[2] != 3:
        raise ValueError(f"targets must be (n_frames, m, 3), got {T.shape}")
    m = T.shape[1]
    if R.shape != (m, 3):
        raise ValueError(f"rest must be ({m}, 3), got {R.shape}")
    if B.ndim != 3 or B.shape[1:] != (m, 3):
        raise ValueError(f"basis must be (b, {m}, 3), got {B.shape}")
    if not (np.isfinite(R).all() and np.isfinite(B).all()):
        raise ValueError("rest and basis must be finite")
    if G is not None:
        G = np.asarray(G, dtype=np.float64)
        if G.shape != (B.shape[0], B.shape[0]):
            raise ValueError(f"G must be ({B.shape[0]}, {B.shape[0]}), got {G.shape}")
        if not np.isfinite(G).all():
            raise ValueError("G must be finite")
    return T, R, B, G


def solve_frames(
    targets: np.ndarray,
    rest: np.ndarray,
    basis: np.ndarray,
    G: np.ndarray | None,
    params: SolveParams | None = None,
    rate: float | None = None,
) -> SolveResult:
    """Solve every frame of a take for its blendshape coefficients (eqs. 2–6 and the modes
    of the module docstring).

    Parameters
    ----------
    targets : ndarray, shape (n_frames, m, 3)
        Retargeted markers in avatar space, mm, NaN where missing; consecutive frames of one
        take (the ``temporal`` mode couples them).
    rest : ndarray, shape (m, 3)
        ``B0[V]``: the neutral avatar at the marker vertices, mm.
    basis : ndarray, shape (b, m, 3)
        ``B[V]``: the blendshape deltas at the marker vertices, mm.
    G : ndarray, shape (b, b) or None
        Thin-shell Gram matrix (eq. 5); required when the mode uses it.
    params : SolveParams, optional
        Default ``SolveParams()``.
    rate : float, optional
        Frame rate, Hz; required by the ``temporal`` mode.

    Returns
    -------
    SolveResult

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> basis = rng.normal(size=(4, 10, 3)); rest = np.zeros((10, 3))
    >>> X = np.array([[0.2, 0.0, 0.7, 0.4]])
    >>> targets = rest + np.einsum("fb,bmc->fmc", X, basis)
    >>> res = solve_frames(targets, rest, basis, None, SolveParams(mode="none"))
    >>> bool(np.allclose(res.X, X))
    True
    """
    params = SolveParams() if params is None else params
    T, R, B, G = _check_inputs(targets, rest, basis, G)
    f, m = T.shape[:2]
    b = B.shape[0]
    a_b, a_t = params.effective_alphas
    tik, l1, tau = params.effective_priors
    if a_t > 0 and G is None:
        raise InputError(None, "solve.mode",
                         f"mode {params.mode!r} uses the thin-shell energy but no G was given",
                         "build G with thinshell_gram (or use mode 'sparse', 'box' or 'none')")
    if params.mode == "temporal" and not (rate is not None and np.isfinite(rate) and rate > 0):
        raise InputError(None, "solve.mode", "mode 'temporal' needs the take's frame rate",
                         "pass rate= (Hz), or use mode 'sparse'")
    vis = ~np.isnan(T).any(axis=-1)
    n_visible = vis.sum(axis=1).astype(np.int64)
    valid = n_visible >= params.min_markers(m)
    D = _flat_basis(B)
    Dm = np.ascontiguousarray((T - R[None]).reshape(f, 3 * m))
    X = np.full((f, b), np.nan)
    resid = np.full(f, np.nan)
    iters = np.zeros(f, dtype=np.int64)
    conv = np.zeros(f, dtype=bool)
    if f == 0:
        return SolveResult(X, resid, n_visible, valid, iters, conv)
    if params.mode == "none":
        _solve_none(Dm, vis, valid, D, X, resid)
        conv[valid] = True
        return SolveResult(X, resid, n_visible, valid, iters, conv)
    kappa, g_scale = objective_scales(B, G)
    if not kappa > 0:
        raise ValueError("the basis is zero at every marker: nothing to solve for")
    P = (params.ridge + tik) * np.eye(b)
    if a_t > 0:
        P = P + a_t * g_scale * 0.5 * (G + G.T)
    QD = D.T @ D
    vis_c = np.ascontiguousarray(vis)
    # D_visᵀ Dm_vis for every frame in one BLAS call: the missing coordinates are set to 0
    # only here, where a zero contributes nothing; they never enter the normal matrix.
    Cm = np.where(np.repeat(vis, 3, axis=1), Dm, 0.0) @ D
    n_chunks = int(min(f, 16 * nb.get_num_threads()))
    ensure_disk_cache()
    lo, hi = float(params.l_inf), float(params.l_sup)
    if params.mode in ("box", *SPARSE_MODES):
        # Warm starts do not pay in the active-set kernel (benchmarks/bench_solve.py, ICT:
        # 19.9 iterations per frame warm, 14.8 cold), so only the smooth modes use them.
        _solve_box(Dm, Cm, vis_c, valid, D, QD, P, kappa, lo, hi, 0.5 * float(l1),
                   int(max(params.max_iter, 4 * b)), n_chunks, False, X, resid, iters, conv)
        if params.mode == "temporal" and valid.sum() >= 3:
            _temporal(Dm, Cm, vis_c, valid, D, QD, kappa, params.ridge + tik, l1,
                      roughness_weight(tau, float(rate)), float(rate), params, n_chunks, X,
                      resid, iters, conv)
    else:
        _solve_smooth(Dm, Cm, vis_c, valid, D, QD, P, kappa, float(a_b), lo, hi, float(params.s),
                      int(params.max_iter), float(params.tol), n_chunks, params.warm_start, X,
                      resid, iters, conv)
    return SolveResult(X, resid, n_visible, valid, iters, conv)


