"""One EM fit of a GMM-HMM, done carefully: our own reproducible initialisation, repairs and
the covariance floor in the M-step, hmmlearn's log captured, and a real convergence check
(the steps :mod:`lsfcorpus.annotation.train` and :mod:`lsfcorpus.annotation.segment` build on;
the reasons are in :mod:`lsfcorpus.annotation.train`'s notes).
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections import Counter
from collections.abc import Sequence

import numpy as np
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning

from lsfcorpus.annotation.gmmhmm import FastGMMHMM, blas_threads_limit

#: Relative drop of the log-likelihood tolerated as rounding noise by :func:`check_convergence`.
REL_DROP_TOL = 1e-10
#: Absolute drop tolerated (hmmlearn uses sqrt(eps) ~ 1.5e-8 in its own warning).
ABS_DROP_TOL = 1.5e-8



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
    cache: dict | None = None,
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
    cache : dict, optional
        The k-means results of earlier calls on the same ``X``, ``lengths`` and
        ``covar_floor`` (the caller keeps one dict per training set): the state groups are
        shared by every ``n_mix`` and covariance type of a ``n_states``, the mixture
        components by both covariance types of a size. The result is the same as without.

    Returns
    -------
    dict with ``startprob_, transmat_, weights_, means_, covars_``
    """
    n, nf = X.shape
    floor = np.broadcast_to(np.asarray(covar_floor, dtype=float), (nf,))
    key = (int(n_states), int(n_mix), int(seed), int(max_kmeans_frames))
    groups = None if cache is None else cache.get(key)
    if groups is None:
        groups = _kmeans_groups(X, n_states, n_mix, seed, floor, max_kmeans_frames, cache)
        if cache is not None:
            cache[key] = groups
    labels, means, group_var, group_cov = groups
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
            "means_": means.copy(), "covars_": covars}


def _kmeans_groups(
    X: np.ndarray, n_states: int, n_mix: int, seed: int, floor: np.ndarray,
    max_kmeans_frames: int, cache: dict | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`initial_parameters`' k-means: state label per frame, component means, and each
    group's floored variances and covariance (the state k-means from ``cache`` when it has
    that of ``n_states`` and ``seed``)."""
    rng = np.random.default_rng(seed)
    n, nf = X.shape
    sub = np.linspace(0, n - 1, min(n, max_kmeans_frames)).astype(np.int64)
    # One thread: these k-means are small, and the workflow runs jobs side by side (measured:
    # OpenMP threads made them 5x slower on a busy 2-core machine).
    with warnings.catch_warnings(), blas_threads_limit(1, user_api=None):
        warnings.simplefilter("ignore", ConvergenceWarning)  # duplicated frames (zeros)
        skey = ("states", int(n_states), int(seed), int(max_kmeans_frames))
        labels = None if cache is None else cache.get(skey)
        if labels is None:
            km = KMeans(n_clusters=min(n_states, len(sub)), n_init=3, random_state=seed)
            km.fit(X[sub])
            labels = km.predict(X)
            # order states by activation (sum of the centre), so that seeds are comparable
            order = np.argsort(np.abs(km.cluster_centers_).sum(axis=1), kind="stable")
            relabel = np.empty_like(order)
            relabel[order] = np.arange(order.size)
            labels = relabel[labels]
            if cache is not None:
                cache[skey] = labels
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
    return labels, means, group_var, group_cov


class _LogCollector(logging.Handler):
    """Collect hmmlearn's log records during a fit (they would otherwise go to stderr)."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


class EMRun:
    """One EM fit of a GMM-HMM from :func:`initial_parameters` (or given parameters), with
    repairs and the covariance floor, that can be advanced a few iterations at a time.

    hmmlearn's ``fit`` loop (E-step, lower bound, M-step, monitor, its warnings), run by
    :meth:`advance`: ``advance(k)`` then ``advance()`` gives the same iterations as one
    ``advance()``, so a caller can start several fits, compare them early and finish only
    some (:func:`lsfcorpus.annotation.train.train_class_model`'s restarts, the model
    choice's candidates). :func:`fit_gmmhmm` is one run advanced to the end.

    Parameters
    ----------
    X, lengths, n_states, n_mix, seed, n_iter, tol, covariance_type, covar_floor,
    transmat_prior
        As :func:`fit_gmmhmm`.
    init : dict of str to array, optional
        Starting parameters (``startprob_, transmat_, weights_, means_, covars_``) instead of
        :func:`initial_parameters` of ``seed``.
    """

    def __init__(
        self,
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
        init: dict[str, np.ndarray] | None = None,
    ) -> None:
        from sklearn.utils import check_array

        floor = covar_floor
        floor_arr = np.asarray(floor, dtype=float)
        if covariance_type in ("full", "tied") and floor_arr.ndim:
            floor = float(floor_arr.min())  # eigenvalue floor is a scalar
        self.model = model = FastGMMHMM(
            n_components=n_states, n_mix=n_mix, covariance_type=covariance_type,
            n_iter=n_iter, tol=tol, init_params="", params="stmcw", random_state=seed,
            covar_floor=floor, repair=True, transmat_prior=transmat_prior,
        )
        if init is None:
            init = initial_parameters(X, lengths, n_states, n_mix, covariance_type, seed,
                                      floor_arr)
        for name, value in init.items():
            setattr(model, name, np.array(value, dtype=float))
        self.X = check_array(X)
        self.lengths = np.asarray([len(self.X)] if lengths is None else lengths)
        self.tol, self.n_iter = tol, n_iter
        self.done = False
        self._collector = _LogCollector()
        model.repairs_ = Counter()
        model.log_likelihood_history_ = []
        model.keep_frame_terms(True)  # every advance reuses the frames' products
        with self._hmmlearn_log():
            model._init(self.X, self.lengths)
            model._check()
        model.monitor_._reset()

    def __getstate__(self) -> dict:
        """Picklable (the model choice sends runs between processes): the log collector as
        its messages (the model leaves out its frame products, made again from ``X``)."""
        state = dict(self.__dict__)
        state["_collector"] = list(self._collector.messages)
        return state

    def __setstate__(self, state: dict) -> None:
        messages = state.pop("_collector")
        self.__dict__.update(state)
        self._collector = _LogCollector()
        self._collector.messages = messages

    @contextlib.contextmanager
    def _hmmlearn_log(self):
        """hmmlearn's log records go to this run's collector, not to stderr."""
        hm_log = logging.getLogger("hmmlearn")
        old_propagate = hm_log.propagate
        hm_log.addHandler(self._collector)
        hm_log.propagate = False
        try:
            yield
        finally:
            hm_log.removeHandler(self._collector)
            hm_log.propagate = old_propagate

    def release(self) -> None:
        """Drop the frame products kept between advances (memory); the next advance makes
        them again, the same numbers, so the run's iterations do not change."""
        self.model.keep_frame_terms(True)

    @property
    def history(self) -> list[float]:
        """Monitored EM objective per iteration so far."""
        return [float(h) for h in self.model.monitor_.history]

    def advance(self, n: int | None = None) -> bool:
        """Run up to ``n`` more EM iterations (None: until converged or ``n_iter``); True
        when the run is finished."""
        model, X, lengths = self.model, self.X, self.lengths
        done_here = 0
        with self._hmmlearn_log(), blas_threads_limit(model.blas_threads), \
                np.errstate(under="ignore"):
            while not self.done and (n is None or done_here < n):
                stats, curr_logprob = model._do_estep(X, lengths)
                lower_bound = model._compute_lower_bound(curr_logprob)
                model._do_mstep(stats)
                model.monitor_.report(lower_bound)
                done_here += 1
                if model.monitor_.converged:
                    self.done = True
                elif (model.transmat_.sum(axis=1) == 0).any():
                    logging.getLogger("hmmlearn.base").warning(
                        "Some rows of transmat_ have zero sum because no transition from the "
                        "state was ever observed.")
        return self.done

    def result(self) -> tuple[FastGMMHMM, list[float], str, str, list[str]]:
        """What :func:`fit_gmmhmm` returns, for the iterations run so far."""
        model = self.model
        model.keep_frame_terms(False)
        history = self.history
        status, message = check_convergence(history, tol=self.tol, n_iter=self.n_iter)
        if status in ("converged", "max_iter") and not _parameters_ok(model):
            status, message = "nonfinite", "parameters are not finite or not stochastic after fit"
        seen: dict[str, None] = {}
        for m in self._collector.messages:
            seen.setdefault(m.split(" Current:")[0], None)
        return model, history, status, message, list(seen)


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
    run = EMRun(X, lengths, n_states=n_states, n_mix=n_mix, seed=seed, n_iter=n_iter, tol=tol,
                covariance_type=covariance_type, covar_floor=covar_floor,
                transmat_prior=transmat_prior)
    run.advance()
    return run.result()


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
