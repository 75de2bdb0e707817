"""Exact Viterbi, forward and backward passes that use the zeros of the transition matrix.

hmmlearn's compiled passes (:mod:`lsfcorpus.annotation._hmmlearn`) visit every pair of states
at every frame: ``O(n_frames * n_states**2)``. The chains the annotation wing decodes are
mostly zeros: the minimum-duration chain of :mod:`lsfcorpus.annotation.durations` (about 200
sub-states for 7 labels, each with one or two predecessors besides the labels' exits) has
about ``n_states + n_labels**2`` non-zero transitions, not ``n_states**2``. Here the same
three passes run over the non-zero transitions only (:class:`SparseTransitions`, predecessors
and successors of every state in ascending order), in numba: ``O(n_frames * nnz)``.

The arithmetic is hmmlearn 0.3's, term for term: the same log of every probability, the same
maximum-shifted log-sum-exp accumulated in the same order (a zero transition only adds
``exp(-inf) = 0`` there), the same maximum in the Viterbi recursion, and its tie rules (the
last state of the path is the first maximum of the last frame; the backtrack keeps the last
predecessor among equal scores). The lattices therefore equal hmmlearn's to the last bit
where both use the same ``exp`` and ``log`` (the C library's), and the Viterbi paths are the
same; ``tests/annotation/test_passes.py`` checks both against hmmlearn's dense passes on
random sparse models.

No ``fastmath``: the kernels are compiled with IEEE semantics, so a kernel compiled in the
running process and the same kernel loaded from numba's disk cache give the same bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

__all__ = ["SparseTransitions", "backward_log", "forward_log", "group_log_posteriors",
           "viterbi", "viterbi_forward_backward"]


@dataclass(frozen=True)
class SparseTransitions:
    """A start vector and the non-zero entries of a transition matrix, both ways round.

    Attributes
    ----------
    startprob : (n_states,) float
    pred_ptr, pred_state, pred_prob : int, int, float arrays
        Predecessors of state ``j``: ``pred_state[pred_ptr[j]:pred_ptr[j + 1]]`` (ascending)
        with the transition probabilities ``pred_prob[...]`` (``transmat[i, j]``).
    succ_ptr, succ_state, succ_prob : int, int, float arrays
        Successors of state ``i`` (ascending), likewise (``transmat[i, j]``).
    """

    startprob: np.ndarray
    pred_ptr: np.ndarray
    pred_state: np.ndarray
    pred_prob: np.ndarray
    succ_ptr: np.ndarray
    succ_state: np.ndarray
    succ_prob: np.ndarray

    @property
    def n_states(self) -> int:
        """Number of states."""
        return int(self.startprob.size)

    @property
    def nnz(self) -> int:
        """Number of non-zero transitions."""
        return int(self.pred_state.size)

    @classmethod
    def from_dense(cls, startprob: np.ndarray, transmat: np.ndarray) -> SparseTransitions:
        """The non-zero entries of a dense ``(n_states, n_states)`` transition matrix.

        Raises
        ------
        ValueError
            Shapes that do not match.
        """
        pi = np.ascontiguousarray(startprob, dtype=float)
        A = np.asarray(transmat, dtype=float)
        n = pi.size
        if A.shape != (n, n):
            raise ValueError(f"transmat must have shape {(n, n)}, got {A.shape}")
        dst, src = np.nonzero(A.T)  # column by column, rows ascending
        pred_ptr = np.searchsorted(dst, np.arange(n + 1)).astype(np.int64)
        rows, cols = np.nonzero(A)  # row by row, columns ascending
        succ_ptr = np.searchsorted(rows, np.arange(n + 1)).astype(np.int64)
        return cls(pi, pred_ptr, src.astype(np.int64), np.ascontiguousarray(A[src, dst]),
                   succ_ptr, cols.astype(np.int64), np.ascontiguousarray(A[rows, cols]))

    def _check(self, log_frameprob: np.ndarray) -> np.ndarray:
        lp = np.ascontiguousarray(log_frameprob, dtype=float)
        if lp.ndim != 2 or lp.shape[1] != self.n_states or lp.shape[0] < 1:
            raise ValueError(f"log_frameprob must have shape (n_frames >= 1, {self.n_states}), "
                             f"got {lp.shape}")
        return lp


@nb.njit(cache=True)
def _logs(p: np.ndarray) -> np.ndarray:
    """Elementwise natural log with the C library's ``log`` (as hmmlearn's ``_hmmc.log``)."""
    out = np.empty(p.size)
    for i in range(p.size):
        out[i] = np.log(p[i]) if p[i] > 0 else -np.inf
    return out


@nb.njit(cache=True)
def _lse_row(v: np.ndarray) -> float:
    """hmmlearn's ``logsumexp`` of one row: maximum, then the shifted sum in order."""
    m = -np.inf
    for i in range(v.size):
        if v[i] > m:
            m = v[i]
    if np.isinf(m):
        return m
    acc = 0.0
    for i in range(v.size):
        acc += np.exp(v[i] - m)
    return np.log(acc) + m


@nb.njit(cache=True)
def _lse_list(v: np.ndarray, k: int) -> float:
    """Maximum-shifted log-sum-exp of ``v[:k]``."""
    m = -np.inf
    for i in range(k):
        if v[i] > m:
            m = v[i]
    if np.isinf(m):
        return m
    acc = 0.0
    for i in range(k):
        acc += np.exp(v[i] - m)
    return np.log(acc) + m


@nb.njit(cache=True)
def _forward(startprob, ptr, state, prob, lfp):
    n_frames, n = lfp.shape
    log_start = _logs(startprob)
    log_a = _logs(prob)
    fwd = np.empty((n_frames, n))
    for i in range(n):
        fwd[0, i] = log_start[i] + lfp[0, i]
    for t in range(1, n_frames):
        for j in range(n):
            a, b = ptr[j], ptr[j + 1]
            if b - a == 1:  # one predecessor: hmmlearn's sum is exp(0) = 1, log(1) = 0
                fwd[t, j] = fwd[t - 1, state[a]] + log_a[a] + lfp[t, j]
                continue
            m = -np.inf
            for p in range(a, b):
                v = fwd[t - 1, state[p]] + log_a[p]
                if v > m:
                    m = v
            if np.isinf(m):
                fwd[t, j] = m + lfp[t, j]
                continue
            acc = 0.0
            for p in range(a, b):
                acc += np.exp(fwd[t - 1, state[p]] + log_a[p] - m)
            fwd[t, j] = (np.log(acc) + m) + lfp[t, j]
    return _lse_row(fwd[n_frames - 1]), fwd


@nb.njit(cache=True)
def _backward(ptr, state, prob, lfp):
    n_frames, n = lfp.shape
    log_a = _logs(prob)
    bwd = np.empty((n_frames, n))
    for i in range(n):
        bwd[n_frames - 1, i] = 0.0
    for t in range(n_frames - 2, -1, -1):
        for i in range(n):
            a, b = ptr[i], ptr[i + 1]
            if b - a == 1:  # one successor (see _forward)
                j = state[a]
                bwd[t, i] = log_a[a] + lfp[t + 1, j] + bwd[t + 1, j]
                continue
            m = -np.inf
            for p in range(a, b):
                j = state[p]
                v = log_a[p] + lfp[t + 1, j] + bwd[t + 1, j]
                if v > m:
                    m = v
            if np.isinf(m):
                bwd[t, i] = m
                continue
            acc = 0.0
            for p in range(a, b):
                j = state[p]
                acc += np.exp(log_a[p] + lfp[t + 1, j] + bwd[t + 1, j] - m)
            bwd[t, i] = np.log(acc) + m
    return bwd


@nb.njit(cache=True)
def _viterbi(startprob, ptr, state, prob, lfp):
    n_frames, n = lfp.shape
    log_start = _logs(startprob)
    log_a = _logs(prob)
    lat = np.empty((n_frames, n))
    for i in range(n):
        lat[0, i] = log_start[i] + lfp[0, i]
    for t in range(1, n_frames):
        for j in range(n):
            m = -np.inf
            for p in range(ptr[j], ptr[j + 1]):
                v = lat[t - 1, state[p]] + log_a[p]
                if v > m:
                    m = v
            lat[t, j] = m + lfp[t, j]
    path = np.empty(n_frames, dtype=np.int64)
    best = 0  # first maximum of the last frame (std::max_element)
    for i in range(1, n):
        if lat[n_frames - 1, i] > lat[n_frames - 1, best]:
            best = i
    path[n_frames - 1] = best
    for t in range(n_frames - 2, -1, -1):
        nxt = path[t + 1]
        top = -np.inf
        arg = n - 1  # hmmlearn's choice when every predecessor scores -inf
        for p in range(ptr[nxt], ptr[nxt + 1]):
            v = lat[t, state[p]] + log_a[p]
            if v >= top and v > -np.inf:  # ties: the last predecessor (std::max of pairs)
                top = v
                arg = state[p]
        path[t] = arg
    return lat[n_frames - 1, best], path


def viterbi(trans: SparseTransitions, log_frameprob: np.ndarray) -> tuple[float, np.ndarray]:
    """Log probability and state sequence of the Viterbi path (as ``_hmmc.viterbi``).

    Parameters
    ----------
    trans : SparseTransitions
    log_frameprob : (n_frames, n_states) float
        Emission log-likelihoods.

    Returns
    -------
    log_prob : float
    states : (n_frames,) int
    """
    lp = trans._check(log_frameprob)
    log_prob, path = _viterbi(trans.startprob, trans.pred_ptr, trans.pred_state,
                              trans.pred_prob, lp)
    return float(log_prob), path


def forward_log(trans: SparseTransitions, log_frameprob: np.ndarray) -> tuple[float, np.ndarray]:
    """Log-likelihood and forward log lattice (as ``_hmmc.forward_log``)."""
    lp = trans._check(log_frameprob)
    ll, fwd = _forward(trans.startprob, trans.pred_ptr, trans.pred_state, trans.pred_prob, lp)
    return float(ll), fwd


def backward_log(trans: SparseTransitions, log_frameprob: np.ndarray) -> np.ndarray:
    """Backward log lattice (as ``_hmmc.backward_log``)."""
    lp = trans._check(log_frameprob)
    return _backward(trans.succ_ptr, trans.succ_state, trans.succ_prob, lp)


def viterbi_forward_backward(
    trans: SparseTransitions, log_frameprob: np.ndarray
) -> tuple[float, np.ndarray, float, np.ndarray, np.ndarray]:
    """The Viterbi path and both log lattices of one sequence: ``(path log probability,
    states, log-likelihood, forward lattice, backward lattice)``, as
    :func:`lsfcorpus.annotation._hmmlearn.viterbi_forward_backward` gives them for the dense
    matrix."""
    lp = trans._check(log_frameprob)
    path_lp, path = _viterbi(trans.startprob, trans.pred_ptr, trans.pred_state,
                             trans.pred_prob, lp)
    ll, fwd = _forward(trans.startprob, trans.pred_ptr, trans.pred_state, trans.pred_prob, lp)
    bwd = _backward(trans.succ_ptr, trans.succ_state, trans.succ_prob, lp)
    return float(path_lp), path, float(ll), fwd, bwd


@nb.njit(cache=True)
def _group_log_posteriors(fwd, bwd, starts):
    n_frames, n = fwd.shape
    k = starts.size
    out = np.empty((n_frames, k))
    grp = np.empty(k)
    for t in range(n_frames):
        for g in range(k):
            a = starts[g]
            b = starts[g + 1] if g + 1 < k else n
            m = -np.inf
            for i in range(a, b):
                v = fwd[t, i] + bwd[t, i]
                if v > m:
                    m = v
            if np.isinf(m):
                grp[g] = m
                continue
            acc = 0.0
            for i in range(a, b):
                acc += np.exp(fwd[t, i] + bwd[t, i] - m)
            grp[g] = np.log(acc) + m
        norm = _lse_list(grp, k)
        for g in range(k):
            out[t, g] = grp[g] - norm
    return out


def group_log_posteriors(fwd: np.ndarray, bwd: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Log posterior of groups of contiguous states from the two log lattices.

    ``log sum_{i in group} exp(fwd + bwd) - log sum_i exp(fwd + bwd)`` per frame, each sum
    shifted by its own maximum (so a group far below the others keeps a finite log
    posterior, as the normalise-then-``logaddexp.reduceat`` it replaces gave).

    Parameters
    ----------
    fwd, bwd : (n_frames, n_states) float
    starts : (n_groups,) int
        First state of each group, ascending from 0.

    Returns
    -------
    (n_frames, n_groups) float
    """
    return _group_log_posteriors(np.ascontiguousarray(fwd, dtype=float),
                                 np.ascontiguousarray(bwd, dtype=float),
                                 np.ascontiguousarray(starts, dtype=np.int64))
