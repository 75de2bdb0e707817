"""Training of GMM-HMMs: several seeds, a real convergence check, repairs and fallbacks.

The paper trains one GMM-HMM per class (5 states, 20 components; section 2.3). Trained
directly with hmmlearn 0.3.3 on blendshape coefficients that model is fragile (see
method-notes, "What a straightforward implementation runs into"): states that lose all
responsibility come back with NaN mixture weights, states never left come back with all-zero
``transmat_`` rows, dimensions that sit at 0 give degenerate covariances, and
``monitor_.converged`` says True while the likelihood falls. Here:

* **initialisation** is our own and reproducible (k-means over states, then over mixture
  components inside each state; start and transition probabilities counted from the k-means
  labels): hmmlearn's own initialisation draws from the global NumPy RNG for small clusters;
* **M-step repairs** (:class:`~lsfcorpus.annotation.gmmhmm.FastGMMHMM` with ``repair=True``):
  dead states and components keep their previous parameters, empty ``transmat_`` rows keep
  their previous row; each repair is counted and reported in :attr:`TrainResult.warnings`;
* **covariance floor**: after every M-step each variance is raised to at least
  ``covar_floor`` (default 1e-3 in feature units: with standardised features, 1e-3 of the
  pooled training variance of each feature; a shape that never moves inside one class would
  otherwise get a variance of 0 there and make any later movement infinitely unlikely).
  Per-feature floors from the pooled training frames: :func:`default_covar_floor`. It is an
  explicit floor, not a prior, because hmmlearn ignores ``min_covar`` during fit (its issue
  #365) and an inverse-gamma prior's effect vanishes for well-populated components; clamping
  is the exact constrained maximiser, so EM stays monotone;
* **convergence is checked for real** by :func:`check_convergence` on the likelihood history;
* **seeds**: each seed is trained, the best likelihood among the acceptable ones is kept;
* **fallback**: when a size cannot be trained (too few frames for its components) or every
  seed fails (falling or non-finite likelihood), the next size of the ladder is tried: fewer
  mixture components (n_mix, n_mix/2, n_mix/4, 3, 1), then fewer states with one component.
  The result names the fallback in :attr:`TrainResult.fallback`. If nothing can be trained,
  :class:`TrainingError` names the class and the fix;
* **model size by data** (option, off by default so the paper's parameters are the
  defaults): ``select_n_mix=(1, 2, 3, 5, 10, 20)`` trains each size and keeps the lowest BIC.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning

from lsfcorpus.annotation.features import decimate, runs, valid_frames
from lsfcorpus.annotation.gmmhmm import FastGMMHMM, blas_threads_limit
from lsfcorpus.errors import TrainingError

#: Relative drop of the log-likelihood tolerated as rounding noise by :func:`check_convergence`.
REL_DROP_TOL = 1e-10
#: Absolute drop tolerated (hmmlearn uses sqrt(eps) ~ 1.5e-8 in its own warning).
ABS_DROP_TOL = 1.5e-8


@dataclass
class TrainResult:
    """A trained GMM-HMM and how it was obtained.

    Attributes
    ----------
    model : FastGMMHMM
        The kept model (best log-likelihood among the acceptable seeds of the kept size).
    log_likelihood : float
        Final training log-likelihood of the kept model (natural log, summed over frames).
    converged : bool
        True when the history is monotone (within rounding) and the last gain is below
        ``tol``: checked by :func:`check_convergence`, not hmmlearn's flag.
    history : list of float
        Log-likelihood after each EM iteration.
    seed : int
        Seed of the kept model.
    warnings : list of str
        Everything a user should know: repairs, fallbacks, seeds that failed, hmmlearn's own
        log messages.
    fallback : str or None
        Description of the fallback taken, None if the requested size was trained.
    status : str
        ``"converged"``, ``"max_iter"`` (monotone, still improving at ``n_iter``),
        ``"falling"`` or ``"nonfinite"``.
    class_name : str or None
    n_frames : int
        Training frames used (after decimation).
    n_states, n_mix : int
        Size of the kept model.
    repairs : dict of str to int
        Repairs made while training the kept model (see ``FastGMMHMM.repairs_``).
    attempts : list of dict
        One entry per (size, seed) tried: ``n_states, n_mix, seed, log_likelihood, status,
        n_iter``.
    selection : dict or None
        With ``select_n_mix``: the grid, the BIC per size and the chosen size.
    bic : float
        BIC of the kept model on its training frames.
    """

    model: FastGMMHMM
    log_likelihood: float
    converged: bool
    history: list[float]
    seed: int
    warnings: list[str] = field(default_factory=list)
    fallback: str | None = None
    status: str = "converged"
    class_name: str | None = None
    n_frames: int = 0
    n_states: int = 0
    n_mix: int = 0
    repairs: dict[str, int] = field(default_factory=dict)
    attempts: list[dict[str, Any]] = field(default_factory=list)
    selection: dict[str, Any] | None = None
    bic: float = float("nan")


def check_convergence(
    history: Sequence[float], *, tol: float, n_iter: int
) -> tuple[str, str]:
    """Classify an EM log-likelihood history.

    hmmlearn's ``monitor_.converged`` is True whenever the last gain is below ``tol``, which
    includes a *fall*; this function treats any fall beyond rounding as a failure.

    Parameters
    ----------
    history : sequence of float
        Log-likelihood after each iteration.
    tol : float
        Convergence threshold on the last gain (as hmmlearn's ``tol``, natural-log units).
    n_iter : int
        Maximum number of iterations allowed.

    Returns
    -------
    status : str
        ``"converged"``, ``"max_iter"``, ``"falling"`` or ``"nonfinite"``.
    message : str
        One line for the log.

    Examples
    --------
    >>> check_convergence([-10.0, -5.0, -4.999], tol=0.01, n_iter=100)[0]
    'converged'
    >>> check_convergence([-10.0, -5.0, -6.0, -5.999], tol=0.01, n_iter=100)[0]
    'falling'
    """
    h = np.asarray(list(history), dtype=float)
    if h.size == 0:
        return "nonfinite", "no EM iteration was run"
    if not np.isfinite(h).all():
        bad = int(np.flatnonzero(~np.isfinite(h))[0])
        return "nonfinite", f"log-likelihood is not finite at iteration {bad + 1}"
    if h.size >= 2:
        d = np.diff(h)
        allowed = np.maximum(ABS_DROP_TOL, REL_DROP_TOL * np.abs(h[1:]))
        drops = np.flatnonzero(d < -allowed)
        if drops.size:
            i = int(drops[0])
            return "falling", (f"log-likelihood fell from {h[i]:.6g} to {h[i + 1]:.6g} at "
                               f"iteration {i + 2} ({drops.size} fall(s) in {h.size} iterations)")
        if d[-1] < tol:
            return "converged", f"converged after {h.size} iterations (last gain {d[-1]:.3g})"
    if h.size >= n_iter:
        last = float(h[-1] - h[-2]) if h.size >= 2 else float("nan")
        return "max_iter", (f"not converged after {n_iter} iterations (last gain {last:.3g} "
                            f">= tol {tol:g})")
    return "converged", f"stopped after {h.size} iterations"


def default_covar_floor(X: np.ndarray, rel: float = 1e-3, abs_min: float = 1e-8) -> np.ndarray:
    """Per-feature variance floor: ``max(rel * var(X[:, d]), abs_min)``.

    Parameters
    ----------
    X : (n_frames, n_features) float
        Training frames (finite).
    rel : float
        Fraction of each feature's training variance.
    abs_min : float
        Absolute minimum, for features constant on these frames.

    Returns
    -------
    (n_features,) float
    """
    return np.maximum(rel * np.var(X, axis=0), abs_min)


def n_free_parameters(n_states: int, n_mix: int, n_features: int, covariance_type: str) -> int:
    """Free scalars of a GMM-HMM (as hmmlearn's ``_get_n_fit_scalars_per_param``, summed)."""
    per_cov = {
        "spherical": n_states * n_mix,
        "diag": n_states * n_mix * n_features,
        "full": n_states * n_mix * n_features * (n_features + 1) // 2,
        "tied": n_states * n_features * (n_features + 1) // 2,
    }[covariance_type]
    return ((n_states - 1) + n_states * (n_states - 1) + n_states * n_mix * n_features
            + per_cov + n_states * (n_mix - 1))


def size_ladder(n_states: int, n_mix: int) -> list[tuple[int, int]]:
    """Sizes tried in order: the requested one, fewer components, then fewer states.

    Examples
    --------
    >>> size_ladder(5, 20)
    [(5, 20), (5, 10), (5, 5), (5, 3), (5, 1), (4, 1), (3, 1), (2, 1), (1, 1)]
    """
    mixes = sorted({m for m in (n_mix, n_mix // 2, n_mix // 4, 3, 1) if 1 <= m <= n_mix},
                   reverse=True)
    ladder = [(n_states, m) for m in mixes]
    ladder += [(s, 1) for s in range(n_states - 1, 0, -1)]
    return ladder


def _prepare_sequences(
    sequences: Sequence[np.ndarray], frame_step: int
) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate the valid runs of every sequence (NaN rows split a sequence)."""
    parts: list[np.ndarray] = []
    width: int | None = None
    for seq in sequences:
        seq = np.asarray(seq, dtype=float)
        if seq.ndim != 2:
            raise ValueError(f"each training sequence must be (n_frames, n_features), got "
                             f"shape {seq.shape}")
        if width is None:
            width = seq.shape[1]
        elif seq.shape[1] != width:
            raise ValueError(f"training sequences have different widths ({width} and "
                             f"{seq.shape[1]})")
        for a, b in runs(valid_frames(seq)):
            part = decimate(seq[a:b], frame_step)
            if len(part):
                parts.append(part)
    if not parts:
        return np.empty((0, width or 0)), np.empty(0, dtype=np.int64)
    return np.concatenate(parts), np.array([len(p) for p in parts], dtype=np.int64)


def initial_parameters(
    X: np.ndarray,
    lengths: np.ndarray,
    n_states: int,
    n_mix: int,
    covariance_type: str,
    seed: int,
    covar_floor: np.ndarray | float,
    *,
    max_kmeans_frames: int = 20_000,
) -> dict[str, np.ndarray]:
    """Reproducible starting parameters for EM.

    k-means (``n_init=3``) splits the frames into ``n_states`` groups; k-means again splits
    each group into ``n_mix`` components (groups with fewer distinct frames than components
    take frames of the group, jittered by a tenth of the group's spread, from the seeded
    RNG). Covariances start at each group's (floored) covariance; start and transition
    probabilities are counted from the k-means labels, plus one (Laplace smoothing).

    Parameters
    ----------
    X : (n_frames, n_features) float
    lengths : (n_sequences,) int
    n_states, n_mix : int
    covariance_type : {"diag", "spherical", "full", "tied"}
    seed : int
    covar_floor : float or (n_features,) float
    max_kmeans_frames : int
        k-means runs on at most this many frames (evenly spaced), for speed.

    Returns
    -------
    dict with ``startprob_, transmat_, weights_, means_, covars_``
    """
    rng = np.random.default_rng(seed)
    n, nf = X.shape
    floor = np.broadcast_to(np.asarray(covar_floor, dtype=float), (nf,))
    sub = np.linspace(0, n - 1, min(n, max_kmeans_frames)).astype(np.int64)
    # One thread: these k-means are small, and the workflow runs jobs side by side (measured:
    # OpenMP threads made them 5x slower on a busy 2-core machine).
    with warnings.catch_warnings(), blas_threads_limit(1, user_api=None):
        warnings.simplefilter("ignore", ConvergenceWarning)  # duplicated frames (zeros)
        km = KMeans(n_clusters=min(n_states, len(sub)), n_init=3, random_state=seed)
        km.fit(X[sub])
        labels = km.predict(X)
        centres = km.cluster_centers_
        # order states by activation (sum of the centre), so that seeds are comparable
        order = np.argsort(np.abs(centres).sum(axis=1), kind="stable")
        relabel = np.empty_like(order)
        relabel[order] = np.arange(order.size)
        labels = relabel[labels]
        global_var = np.maximum(X.var(axis=0), floor)
        means = np.empty((n_states, n_mix, nf))
        group_var = np.empty((n_states, nf))
        group_cov = np.empty((n_states, nf, nf))
        for s in range(n_states):  # loop over states (few), not frames
            Xs = X[labels == s]
            if len(Xs) == 0:
                Xs = X[rng.integers(0, n, size=max(n_mix, 2))]
            var = np.maximum(Xs.var(axis=0), floor) if len(Xs) >= 2 else global_var
            group_var[s] = var
            cov = np.cov(Xs.T).reshape(nf, nf) if len(Xs) >= 2 else np.diag(global_var)
            group_cov[s] = cov + np.diag(floor)
            pick = np.linspace(0, len(Xs) - 1, min(len(Xs), max_kmeans_frames)).astype(int)
            n_distinct = len(np.unique(Xs[pick], axis=0))
            if n_distinct >= n_mix and n_mix > 1:
                km2 = KMeans(n_clusters=n_mix, n_init=1, random_state=seed).fit(Xs[pick])
                means[s] = km2.cluster_centers_
            elif n_mix == 1:
                means[s, 0] = Xs.mean(axis=0)
            else:
                idx = rng.integers(0, len(Xs), size=n_mix)
                means[s] = Xs[idx] + rng.normal(0.0, 0.1, (n_mix, nf)) * np.sqrt(var)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    startprob = np.bincount(labels[starts], minlength=n_states) + 1.0
    startprob /= startprob.sum()
    same_seq = np.ones(n - 1, dtype=bool)
    same_seq[starts[1:] - 1] = False
    trans = np.ones((n_states, n_states))
    np.add.at(trans, (labels[:-1][same_seq], labels[1:][same_seq]), 1.0)
    trans /= trans.sum(axis=1, keepdims=True)
    weights = np.full((n_states, n_mix), 1.0 / n_mix)
    if covariance_type == "diag":
        covars = np.repeat(group_var[:, None, :], n_mix, axis=1)
    elif covariance_type == "spherical":
        covars = np.repeat(group_var.mean(axis=1)[:, None], n_mix, axis=1)
    elif covariance_type == "full":
        covars = np.repeat(group_cov[:, None], n_mix, axis=1)
    elif covariance_type == "tied":
        covars = group_cov.copy()
    else:
        raise ValueError("covariance_type must be one of 'spherical', 'diag', 'full', 'tied'; "
                         f"got {covariance_type!r}")
    return {"startprob_": startprob, "transmat_": trans, "weights_": weights,
            "means_": means, "covars_": covars}


class _LogCollector(logging.Handler):
    """Collect hmmlearn's log records during a fit (they would otherwise go to stderr)."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def fit_gmmhmm(
    X: np.ndarray,
    lengths: np.ndarray,
    *,
    n_states: int,
    n_mix: int,
    seed: int,
    n_iter: int,
    tol: float,
    covariance_type: str = "diag",
    covar_floor: np.ndarray | float = 1e-3,
    transmat_prior: np.ndarray | float = 1.0,
) -> tuple[FastGMMHMM, list[float], str, str, list[str]]:
    """One EM run from :func:`initial_parameters`, with repairs and the covariance floor.

    Parameters
    ----------
    X : (n_frames, n_features) float
        Finite training frames, sequences concatenated.
    lengths : (n_sequences,) int
    n_states, n_mix, seed, n_iter, tol, covariance_type
        As :func:`train_class_model`.
    covar_floor : float or (n_features,) float
        Variance floor in feature units.
    transmat_prior : float or (n_states, n_states) float
        Dirichlet concentration of each ``transmat_`` row (hmmlearn's ``transmat_prior``;
        1, the default, is no prior: maximum likelihood). With a prior EM maximises the
        log posterior, and that is what ``history`` holds (see
        :meth:`~lsfcorpus.annotation.gmmhmm.FastGMMHMM.log_prior`); the plain
        log-likelihoods are in ``model.log_likelihood_history_``.

    Returns
    -------
    model : FastGMMHMM
    history : list of float
        Monitored EM objective per iteration (the log-likelihood without a prior).
    status, message : str
        From :func:`check_convergence`.
    log_messages : list of str
        hmmlearn's warnings during the fit (deduplicated, in order).
    """
    floor = covar_floor
    floor_arr = np.asarray(floor, dtype=float)
    if covariance_type in ("full", "tied") and floor_arr.ndim:
        floor = float(floor_arr.min())  # eigenvalue floor is a scalar
    model = FastGMMHMM(
        n_components=n_states, n_mix=n_mix, covariance_type=covariance_type,
        n_iter=n_iter, tol=tol, init_params="", params="stmcw", random_state=seed,
        covar_floor=floor, repair=True, transmat_prior=transmat_prior,
    )
    for name, value in initial_parameters(X, lengths, n_states, n_mix, covariance_type,
                                          seed, floor_arr).items():
        setattr(model, name, value)
    collector = _LogCollector()
    hm_log = logging.getLogger("hmmlearn")
    old_propagate = hm_log.propagate
    hm_log.addHandler(collector)
    hm_log.propagate = False
    try:
        with np.errstate(under="ignore"):
            model.fit(X, lengths)
    finally:
        hm_log.removeHandler(collector)
        hm_log.propagate = old_propagate
    history = [float(h) for h in model.monitor_.history]
    status, message = check_convergence(history, tol=tol, n_iter=n_iter)
    if status in ("converged", "max_iter") and not _parameters_ok(model):
        status, message = "nonfinite", "parameters are not finite or not stochastic after fit"
    seen: dict[str, None] = {}
    for m in collector.messages:
        seen.setdefault(m.split(" Current:")[0], None)
    return model, history, status, message, list(seen)


def _parameters_ok(model: FastGMMHMM) -> bool:
    """All parameters finite, probabilities stochastic, covariances positive."""
    for name in ("startprob_", "transmat_", "weights_", "means_", "covars_"):
        if not np.isfinite(getattr(model, name)).all():
            return False
    rows_ok = np.allclose(model.transmat_.sum(axis=1), 1.0) and np.isclose(
        model.startprob_.sum(), 1.0) and np.allclose(model.weights_.sum(axis=1), 1.0)
    if model.covariance_type in ("diag", "spherical"):
        return rows_ok and bool((model.covars_ > 0).all())
    return rows_ok and bool((np.linalg.eigvalsh(model.covars_) > 0).all())


def _bic(model: FastGMMHMM, log_likelihood: float, n_frames: int) -> float:
    p = n_free_parameters(model.n_components, model.n_mix, model.means_.shape[-1],
                          model.covariance_type)
    return float(-2.0 * log_likelihood + p * np.log(max(n_frames, 1)))


def _train_size(
    X: np.ndarray, lengths: np.ndarray, n_states: int, n_mix: int, seeds: Sequence[int],
    n_iter: int, tol: float, covariance_type: str, covar_floor: Any,
    attempts: list[dict[str, Any]], notes: list[str], label: str,
) -> dict[str, Any] | None:
    """Train every seed at one size; return the best acceptable run, or None."""
    best: dict[str, Any] | None = None
    for seed in seeds:
        model, history, status, message, logs = fit_gmmhmm(
            X, lengths, n_states=n_states, n_mix=n_mix, seed=int(seed), n_iter=n_iter,
            tol=tol, covariance_type=covariance_type, covar_floor=covar_floor)
        ll = history[-1] if history else float("nan")
        attempts.append({"n_states": n_states, "n_mix": n_mix, "seed": int(seed),
                         "log_likelihood": ll, "status": status, "n_iter": len(history)})
        if status not in ("converged", "max_iter"):
            notes.append(f"{label}: {n_states} states x {n_mix} components, seed {seed}: "
                         f"{message}; seed rejected")
            continue
        if best is None or ll > best["ll"]:
            best = {"model": model, "history": history, "status": status, "message": message,
                    "ll": ll, "seed": int(seed), "logs": logs}
    return best


def train_class_model(
    sequences: Sequence[np.ndarray],
    *,
    n_states: int = 5,
    n_mix: int = 20,
    seeds: Sequence[int] = (0, 1, 2),
    n_iter: int = 100,
    tol: float = 1e-2,
    tol_per_frame: float | None = None,
    covariance_type: str = "diag",
    covar_floor: float | np.ndarray = 1e-3,
    frame_step: int = 1,
    min_frames_per_component: float = 5.0,
    min_frames: int = 10,
    select_n_mix: Sequence[int] | None = None,
    fallback: bool = True,
    class_name: str | None = None,
) -> TrainResult:
    """Train one class GMM-HMM (paper section 2.3: ``HMM[expr]`` or ``HMM[neutral_expr]``).

    Parameters
    ----------
    sequences : sequence of (n_frames_i, n_features) float
        Training sub-sequences (features already scaled); NaN rows split a sequence.
    n_states, n_mix : int
        Requested size (paper: 5 states, 20 components).
    seeds : sequence of int
        One EM run per seed; the best final log-likelihood among acceptable runs is kept.
    n_iter, tol : int, float
        EM iterations and convergence threshold on the gain of the total log-likelihood
        (hmmlearn's meaning, natural-log units).
    tol_per_frame : float, optional
        If given, the threshold is ``tol_per_frame * n_frames`` instead of ``tol`` (a
        scale-free criterion: hmmlearn's absolute 1e-2 is rarely reached within 100
        iterations on thousands of frames; measured here: gain ~7 nats/iteration after 100
        iterations on a 3,300-frame take, 5.6e5 total).
    covariance_type : {"diag", "spherical", "full", "tied"}
    covar_floor : float or (n_features,) float
        Variance floor in feature units (default 1e-3: meant for standardised features;
        for raw coefficients pass :func:`default_covar_floor` of the pooled training frames).
    frame_step : int
        Train on every ``frame_step``-th frame of each sequence (decode at the same step).
    min_frames_per_component : float
        A size needs at least ``min_frames_per_component * n_states * n_mix`` frames.
    min_frames : int
        Below this many frames nothing is trained: :class:`TrainingError`.
    select_n_mix : sequence of int, optional
        If given, train each of these ``n_mix`` (feasible ones) and keep the lowest BIC.
    fallback : bool
        Walk :func:`size_ladder` when a size is infeasible or fails; if False, raise instead.
    class_name : str, optional
        For messages.

    Returns
    -------
    TrainResult

    Raises
    ------
    TrainingError
        Too few frames for even one state and one component, or every size failed.
    """
    label = f"class {class_name!r}" if class_name else "model"
    X, lengths = _prepare_sequences(sequences, frame_step)
    n = X.shape[0]
    if tol_per_frame is not None:
        tol = float(tol_per_frame) * n
    if n < max(min_frames, 2):
        raise TrainingError(
            f"{label}: only {n} valid training frames (need at least {max(min_frames, 2)}). "
            "Fix: annotate or capture more of this class, check that its IE segmentation "
            "found peak/neutral frames, or lower frame_step")
    notes: list[str] = []
    attempts: list[dict[str, Any]] = []
    selection: dict[str, Any] | None = None

    def feasible(s: int, m: int) -> bool:
        return n >= min_frames_per_component * s * m

    if select_n_mix:
        grid = sorted({int(m) for m in select_n_mix if int(m) >= 1})
        table = []
        best_sel: tuple[float, int, dict[str, Any]] | None = None
        for m in grid:
            if not feasible(n_states, m):
                table.append({"n_mix": m, "bic": None, "reason": "too few frames"})
                continue
            run = _train_size(X, lengths, n_states, m, seeds, n_iter, tol, covariance_type,
                              covar_floor, attempts, notes, label)
            if run is None:
                table.append({"n_mix": m, "bic": None, "reason": "every seed failed"})
                continue
            bic = _bic(run["model"], run["ll"], n)
            table.append({"n_mix": m, "bic": bic, "log_likelihood": run["ll"]})
            if best_sel is None or bic < best_sel[0]:
                best_sel = (bic, m, run)
        if best_sel is not None:
            selection = {"criterion": "bic", "grid": grid, "table": table,
                         "chosen_n_mix": best_sel[1]}
            notes.append(f"{label}: n_mix chosen by BIC from {grid}: {best_sel[1]}")
            return _result(best_sel[2], n, notes, attempts, None, class_name, selection)
        notes.append(f"{label}: no size of the BIC grid {grid} could be trained; "
                     "falling back to the size ladder")

    ladder = size_ladder(n_states, n_mix) if fallback else [(n_states, n_mix)]
    reasons: list[str] = []
    for s, m in ladder:
        if not feasible(s, m):
            reasons.append(f"{s}x{m}: {n} frames < {min_frames_per_component:g} x {s} x {m}")
            continue
        run = _train_size(X, lengths, s, m, seeds, n_iter, tol, covariance_type, covar_floor,
                          attempts, notes, label)
        if run is None:
            reasons.append(f"{s}x{m}: every seed failed")
            continue
        fb = None
        if (s, m) != (n_states, n_mix):
            fb = (f"{n_states} states x {n_mix} components -> {s} x {m} "
                  f"({'; '.join(reasons)})")
            notes.append(f"{label}: fallback {fb}")
        return _result(run, n, notes, attempts, fb, class_name, selection)
    raise TrainingError(
        f"{label}: no model could be trained from {n} frames ({'; '.join(reasons)}). "
        "Fix: provide more training frames for this class, lower n_states/n_mix, "
        "or raise covar_floor" + ("" if fallback else ", or enable the fallback"))


def _result(
    run: dict[str, Any], n: int, notes: list[str], attempts: list[dict[str, Any]],
    fallback: str | None, class_name: str | None, selection: dict[str, Any] | None,
) -> TrainResult:
    model: FastGMMHMM = run["model"]
    label = f"class {class_name!r}" if class_name else "model"
    repairs = {k: int(v) for k, v in sorted(getattr(model, "repairs_", {}).items()) if v}
    warn = list(notes)
    if run["status"] == "max_iter":
        warn.append(f"{label}: {run['message']}")
    explain = {
        "dead_states": "state(s) lost all responsibility and kept their previous parameters "
                       "(hmmlearn would give NaN mixture weights)",
        "dead_components": "mixture component(s) lost all responsibility and kept their "
                           "previous mean/covariance",
        "zero_transmat_rows": "all-zero transmat_ row(s) kept their previous row",
        "nonfinite_restored": "non-finite parameter value(s) restored",
        "covars_floored": "variance(s) (or eigenvalues) held at the covariance floor in the "
                          "final model",
    }
    if "covars_floored" in repairs:
        floor = np.asarray(model.covar_floor, dtype=float)
        if model.covariance_type == "diag":
            at_floor = int((model.covars_ <= floor * (1 + 1e-9)).sum())
        elif model.covariance_type == "spherical":
            at_floor = int((model.covars_ <= floor.min() * (1 + 1e-9)).sum())
        else:
            at_floor = int((np.linalg.eigvalsh(model.covars_) <= floor.min() * (1 + 1e-6)).sum())
        repairs["covars_floored"] = at_floor
        if not at_floor:
            del repairs["covars_floored"]
    for k, v in repairs.items():
        warn.append(f"{label}: repaired over EM: {v} {explain.get(k, k)}")
    for m in run["logs"]:
        warn.append(f"{label}: hmmlearn: {m}")
    return TrainResult(
        model=model,
        log_likelihood=float(run["ll"]),
        converged=run["status"] == "converged",
        history=list(run["history"]),
        seed=int(run["seed"]),
        warnings=warn,
        fallback=fallback,
        status=run["status"],
        class_name=class_name,
        n_frames=n,
        n_states=int(model.n_components),
        n_mix=int(model.n_mix),
        repairs=repairs,
        attempts=attempts,
        selection=selection,
        bic=_bic(model, float(run["ll"]), n),
    )
